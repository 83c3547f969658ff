// Torch operators over the compiled PointConv kernels (pointconv_kernels.c):
// torch.ops.defgoal_native.<name>, loaded with torch.ops.load_library.
//
// Each operator checks its tensors (CPU, contiguous, float32 or int64, shapes) and raises a
// ValueError naming the operator and argument, with the expected and the actual value, then
// calls the C kernel on the tensors' buffers. A kernel that still rejects its sizes (or, in
// layer_features, an index outside the cloud) raises a RuntimeError. Outputs are written
// into caller-allocated tensors (annotated `(x!)` in the schemas); work space the caller
// does not share is allocated here. Parameter blocks arrive as tensor lists:
//
//   MLP (weight_net, density_net): [weight_0, bias_0, gamma_0, beta_0, weight_1, ...], four
//     tensors per Linear -> GroupNorm(1) -> ReLU block (weight (width, in), the rest (width,)),
//     with the blocks' GroupNorm eps in a separate float list.
//   Layer: [*weight_net, *density_net, density_out_weight (1, w), first_weight_t (3 + C_in, C1),
//     first_bias (C1), xyz_weight_t (3, C1), first_gamma (C1), first_beta (C1),
//     aggregate_gamma (C_out), aggregate_beta (C_out)], the weight net's block count, and the
//     scalars [*weight_net_eps, *density_net_eps, density_out_bias, first_eps, aggregate_eps].

#include <ATen/core/Tensor.h>
#include <torch/library.h>

#include <algorithm>
#include <cstdint>
#include <memory>
#include <optional>
#include <tuple>
#include <vector>

#include "pointconv_kernels.h"

namespace {

// Sizes the callers guarantee to be multiples of (the kernels work in 8 or 16 lanes).
constexpr int64_t kLanes = 16;
// Fixed entries of a layer block after its two MLPs (tensors) and eps values (scalars).
constexpr size_t kLayerTensors = 8;
constexpr size_t kLayerScalars = 3;

const char *dtype_name(at::ScalarType type) {
  switch (type) {
    case at::kFloat: return "float32";
    case at::kDouble: return "float64";
    case at::kLong: return "int64";
    case at::kInt: return "int32";
    default: return c10::toString(type);
  }
}

void check_buffer(const at::Tensor &tensor, at::ScalarType type, const char *op, const char *name) {
  TORCH_CHECK_VALUE(tensor.defined() && tensor.scalar_type() == type && tensor.device().is_cpu() &&
                        tensor.is_contiguous(),
                    op, ": ", name, " must be a contiguous CPU ", dtype_name(type), " tensor, got ",
                    tensor.defined() ? dtype_name(tensor.scalar_type()) : "undefined", " on ",
                    tensor.defined() ? tensor.device().str() : "-", " (contiguous: ",
                    tensor.defined() && tensor.is_contiguous() ? "yes" : "no", ")");
}

float *floats(const at::Tensor &tensor, const char *op, const char *name) {
  check_buffer(tensor, at::kFloat, op, name);
  return tensor.data_ptr<float>();
}

int64_t *longs(const at::Tensor &tensor, const char *op, const char *name) {
  check_buffer(tensor, at::kLong, op, name);
  return tensor.data_ptr<int64_t>();
}

bool has_shape(const at::Tensor &tensor, std::initializer_list<int64_t> shape) {
  return tensor.sizes() == c10::IntArrayRef(shape);
}

void check_status(int status, const char *op) {
  TORCH_CHECK(status == 0, op, ": the kernel rejected its sizes (or an index outside the cloud)");
}

// Float32 entries of neighbour_weights' work space for `length` neighbours (rows padded by
// 64 floats, pre_stride in the C file).
int64_t neighbour_weights_work_size(int64_t length) { return 2 * MAX_WIDTH * (length + 64); }

// N rounded up to MAX_WIDTH.
int64_t padded(int64_t num_points) { return (num_points + MAX_WIDTH - 1) / MAX_WIDTH * MAX_WIDTH; }

// One MLP's parameter arrays, filled from its tensor list (see the file comment).
struct Mlp {
  int depth = 0;
  int in_width = 0;
  int out_width = 0;
  int widths[4] = {};
  const float *weights[4] = {};
  const float *biases[4] = {};
  const float *gammas[4] = {};
  const float *betas[4] = {};
  const double *eps = nullptr;

  Mlp(at::TensorList tensors, c10::ArrayRef<double> eps_values, const char *op, const char *name) {
    TORCH_CHECK_VALUE(tensors.size() % 4 == 0 && tensors.size() >= 4 && tensors.size() <= 16 &&
                          eps_values.size() == tensors.size() / 4,
                      op, ": ", name, " expected 1-4 blocks of (weight, bias, gamma, beta) and one eps each, got ",
                      tensors.size(), " tensors and ", eps_values.size(), " eps values");
    depth = static_cast<int>(tensors.size() / 4);
    eps = eps_values.data();
    for (int block = 0; block < depth; block++) {
      const at::Tensor &weight = tensors[4 * block];
      TORCH_CHECK_VALUE(weight.dim() == 2 && weight.size(0) >= 1 && weight.size(0) <= MAX_WIDTH &&
                            weight.size(1) >= 1 && weight.size(1) <= MAX_WIDTH &&
                            (block == 0 || weight.size(1) == widths[block - 1]),
                        op, ": ", name, " block ", block, " expected a (width, in) weight with width, in <= ",
                        MAX_WIDTH, " chained to the previous block, got ", weight.sizes());
      widths[block] = static_cast<int>(weight.size(0));
      weights[block] = floats(weight, op, "an MLP weight");
      const float **vectors[3] = {&biases[block], &gammas[block], &betas[block]};
      for (int part = 0; part < 3; part++) {
        const at::Tensor &vector = tensors[4 * block + 1 + part];
        TORCH_CHECK_VALUE(has_shape(vector, {widths[block]}), op, ": ", name, " block ", block,
                          " expected bias, gamma and beta of (", widths[block], "), got ", vector.sizes());
        *vectors[part] = floats(vector, op, "an MLP bias, gamma or beta");
      }
    }
    in_width = static_cast<int>(tensors[0].size(1));
    out_width = widths[depth - 1];
  }

  MlpArguments arguments() const { return {depth, widths, weights, biases, gammas, betas, eps}; }
};

// The weight net maps 3 -> ... -> WEIGHT_OUT, the density net 1 -> ... -> w, its output weight is (1, w).
void check_nets(const Mlp &weight_net, const Mlp &density_net, const at::Tensor &out_weight, const char *op) {
  TORCH_CHECK_VALUE(weight_net.in_width == 3 && weight_net.out_width == WEIGHT_OUT && density_net.in_width == 1 &&
                        has_shape(out_weight, {1, density_net.out_width}),
                    op, ": expected a 3 -> ... -> ", WEIGHT_OUT, " weight net, a 1 -> ... -> w density net and a",
                    " (1, w) density output weight, got ", weight_net.in_width, " -> ", weight_net.out_width, ", ",
                    density_net.in_width, " -> ", density_net.out_width, " and ", out_weight.sizes());
}

// A layer block (see the file comment), with the MLPs' arrays it points into.
struct Layer {
  std::optional<Mlp> weight_net;
  std::optional<Mlp> density_net;
  LayerParameters p{};

  Layer(at::TensorList tensors, c10::ArrayRef<double> scalars, int64_t weight_net_depth, const char *op) {
    const int64_t mlp_tensors = static_cast<int64_t>(tensors.size()) - static_cast<int64_t>(kLayerTensors);
    const int64_t density_net_depth = mlp_tensors / 4 - weight_net_depth;
    TORCH_CHECK_VALUE(mlp_tensors > 0 && mlp_tensors % 4 == 0 && weight_net_depth >= 1 && density_net_depth >= 1 &&
                          scalars.size() == static_cast<size_t>(mlp_tensors / 4) + kLayerScalars,
                      op, ": expected a parameter block of 4 (weight net + density net blocks) + ", kLayerTensors,
                      " tensors and one eps per block + ", kLayerScalars, " scalars, got ", tensors.size(),
                      " tensors, ", scalars.size(), " scalars and a weight net of ", weight_net_depth, " blocks");
    const int64_t wn_end = 4 * weight_net_depth, dn_end = 4 * (weight_net_depth + density_net_depth);
    weight_net.emplace(tensors.slice(0, wn_end), scalars.slice(0, weight_net_depth), op, "weight net");
    density_net.emplace(tensors.slice(wn_end, dn_end - wn_end),
                        scalars.slice(weight_net_depth, density_net_depth), op, "density net");
    const at::Tensor *rest = tensors.data() + dn_end;
    const double *values = scalars.data() + weight_net_depth + density_net_depth;
    const at::Tensor &first_weight = rest[1];
    TORCH_CHECK_VALUE(first_weight.dim() == 2, op, ": expected a (3 + C_in, C1) first weight, got ",
                      first_weight.sizes());
    const int64_t in_channels = first_weight.size(0), channels = first_weight.size(1);
    const int64_t out_channels = rest[6].dim() == 1 ? rest[6].size(0) : -1;
    check_nets(*weight_net, *density_net, rest[0], op);
    TORCH_CHECK_VALUE(in_channels >= 3 && channels >= 1 && channels % kLanes == 0 && has_shape(rest[2], {channels}) &&
                          has_shape(rest[3], {3, channels}) && has_shape(rest[4], {channels}) &&
                          has_shape(rest[5], {channels}) && out_channels >= 1 && has_shape(rest[7], {out_channels}),
                      op, ": expected first_weight_t (3 + C_in, C1) with C1 a multiple of ", kLanes,
                      ", first_bias, first_gamma, first_beta (C1), xyz_weight_t (3, C1) and aggregate gamma and beta"
                      " (C_out), got ", first_weight.sizes(), ", ", rest[2].sizes(), ", ", rest[4].sizes(), ", ",
                      rest[5].sizes(), ", ", rest[3].sizes(), ", ", rest[6].sizes(), " and ", rest[7].sizes());
    p.weight_net = weight_net->arguments();
    p.density_net = density_net->arguments();
    p.density_out_weight = floats(rest[0], op, "density_out_weight");
    p.density_out_bias = static_cast<float>(values[0]);
    p.channels = channels;
    p.in_channels = in_channels;
    p.first_weight = floats(first_weight, op, "first_weight_t");
    p.first_bias = floats(rest[2], op, "first_bias");
    p.xyz_weight = floats(rest[3], op, "xyz_weight_t");
    p.first_gamma = floats(rest[4], op, "first_gamma");
    p.first_beta = floats(rest[5], op, "first_beta");
    p.first_eps = values[1];
    p.out_channels = out_channels;
    p.aggregate_gamma = floats(rest[6], op, "aggregate_gamma");
    p.aggregate_beta = floats(rest[7], op, "aggregate_beta");
    p.aggregate_eps = values[2];
  }

  Layer(const Layer &) = delete;
  Layer &operator=(const Layer &) = delete;
};

int64_t lanes() { return vector_lanes(); }

void knn_select_op(const at::Tensor &rows, int64_t k, const at::Tensor &out) {
  constexpr const char *op = "knn_select";
  TORCH_CHECK_VALUE(rows.dim() == 2 && k >= 1 && k <= rows.size(1), op,
                    ": expected (S, N) rows and 1 <= k <= N, got ", rows.sizes(), " and k=", k);
  TORCH_CHECK_VALUE(has_shape(out, {rows.size(0), k}), op, ": expected out [", rows.size(0), ", ", k, "], got ",
                    out.sizes());
  std::unique_ptr<uint32_t[]> work(new uint32_t[2 * (rows.size(1) + kLanes)]);  // keys, then the partition's indices
  check_status(knn_select(floats(rows, op, "rows"), rows.size(0), rows.size(1), k, work.get(), longs(out, op, "out")),
               op);
}

void neighbour_weights_op(const at::Tensor &relative, const at::Tensor &density, at::TensorList weight_net,
                          c10::ArrayRef<double> weight_net_eps, at::TensorList density_net,
                          c10::ArrayRef<double> density_net_eps, const at::Tensor &density_out_weight,
                          double density_out_bias, const at::Tensor &work, const at::Tensor &out) {
  constexpr const char *op = "neighbour_weights";
  const int64_t length = relative.dim() == 2 ? relative.size(0) : -1;
  TORCH_CHECK_VALUE(has_shape(relative, {length, 3}) && has_shape(density, {length}) && length >= 1 &&
                        length % kLanes == 0,
                    op, ": expected (L, 3) and (L,) with L a multiple of ", kLanes, ", got ", relative.sizes(), " and ",
                    density.sizes());
  TORCH_CHECK_VALUE(has_shape(out, {length, WEIGHT_OUT}), op, ": expected out [", length, ", ", WEIGHT_OUT, "], got ",
                    out.sizes());
  TORCH_CHECK_VALUE(work.numel() >= neighbour_weights_work_size(length), op, ": expected work of at least ",
                    neighbour_weights_work_size(length), " entries, got ", work.numel());
  const Mlp wn(weight_net, weight_net_eps, op, "weight net"), dn(density_net, density_net_eps, op, "density net");
  check_nets(wn, dn, density_out_weight, op);
  check_status(neighbour_weights(floats(relative, op, "relative"), floats(density, op, "density"), length, wn.depth,
                                 wn.widths, wn.weights, wn.biases, wn.gammas, wn.betas, wn.eps, dn.depth, dn.widths,
                                 dn.weights, dn.biases, dn.gammas, dn.betas, dn.eps,
                                 floats(density_out_weight, op, "density_out_weight"),
                                 static_cast<float>(density_out_bias), floats(work, op, "work"),
                                 floats(out, op, "out")),
               op);
}

void combine_op(const at::Tensor &points, const at::Tensor &shift, const at::Tensor &index, const at::Tensor &weights,
                const at::Tensor &out) {
  constexpr const char *op = "combine";
  const int64_t centroids = index.dim() == 2 ? index.size(0) : -1, group = index.dim() == 2 ? index.size(1) : -1;
  const int64_t channels = points.dim() == 2 ? points.size(1) : -1;
  TORCH_CHECK_VALUE(centroids >= 0 && group >= 1 && channels >= 1 && channels % kLanes == 0 &&
                        has_shape(shift, {centroids, channels}) &&
                        has_shape(weights, {centroids * group, WEIGHT_OUT}) &&
                        has_shape(out, {centroids, WEIGHT_OUT, channels}),
                    op, ": inconsistent shapes points ", points.sizes(), ", shift ", shift.sizes(), ", index ",
                    index.sizes(), ", weights ", weights.sizes(), ", out ", out.sizes(), " (C a multiple of ", kLanes,
                    ")");
  check_status(combine(floats(points, op, "points"), floats(shift, op, "shift"), longs(index, op, "index"),
                       floats(weights, op, "weights"), centroids, group, channels, floats(out, op, "out")),
               op);
}

std::tuple<double, double> group_statistics_op(const at::Tensor &points, const at::Tensor &offsets,
                                               const at::Tensor &index) {
  constexpr const char *op = "group_statistics";
  const int64_t centroids = index.dim() == 2 ? index.size(0) : -1, group = index.dim() == 2 ? index.size(1) : -1;
  const int64_t channels = points.dim() == 2 ? points.size(1) : -1;
  TORCH_CHECK_VALUE(centroids >= 0 && group >= 1 && channels >= 1 && channels % kLanes == 0 &&
                        has_shape(offsets, {centroids, channels}),
                    op, ": inconsistent shapes points ", points.sizes(), ", offsets ", offsets.sizes(), ", index ",
                    index.sizes(), " (C a multiple of ", kLanes, ")");
  double result[2];
  check_status(group_statistics(floats(points, op, "points"), floats(offsets, op, "offsets"), longs(index, op, "index"),
                                centroids, group, channels, result),
               op);
  return {result[0], result[1]};
}

void inverse_density_op(const at::Tensor &sq_distances, double bandwidth, const at::Tensor &out) {
  constexpr const char *op = "inverse_density";
  TORCH_CHECK_VALUE(sq_distances.dim() == 2 && sq_distances.size(1) >= 1 && bandwidth > 0, op,
                    ": expected (R, M) distances with M >= 1 and a bandwidth > 0, got ", sq_distances.sizes(), " and ",
                    bandwidth);
  TORCH_CHECK_VALUE(has_shape(out, {sq_distances.size(0)}), op, ": expected out [", sq_distances.size(0), "], got ",
                    out.sizes());
  check_status(inverse_density(floats(sq_distances, op, "sq_distances"), sq_distances.size(0), sq_distances.size(1),
                               static_cast<float>(-0.5 / (bandwidth * bandwidth)), floats(out, op, "out")),
               op);
}

void group_geometry_op(const at::Tensor &xyz, const at::Tensor &new_xyz, const at::Tensor &index,
                       const at::Tensor &inverse, const at::Tensor &relative, const at::Tensor &density_input) {
  constexpr const char *op = "group_geometry";
  const int64_t centroids = index.dim() == 2 ? index.size(0) : -1, group = index.dim() == 2 ? index.size(1) : -1;
  const int64_t num_points = xyz.dim() == 2 ? xyz.size(0) : -1;
  TORCH_CHECK_VALUE(group >= 1 && has_shape(xyz, {num_points, 3}) && has_shape(new_xyz, {centroids, 3}) &&
                        has_shape(inverse, {num_points}) && has_shape(relative, {centroids, group, 3}) &&
                        has_shape(density_input, {centroids, group}),
                    op, ": inconsistent shapes xyz ", xyz.sizes(), ", new_xyz ", new_xyz.sizes(), ", index ",
                    index.sizes(), ", inverse_density ", inverse.sizes(), ", relative ", relative.sizes(),
                    ", density_input ", density_input.sizes());
  check_status(group_geometry(floats(xyz, op, "xyz"), floats(new_xyz, op, "new_xyz"), longs(index, op, "index"),
                              floats(inverse, op, "inverse_density"), centroids, group,
                              floats(relative, op, "relative"), floats(density_input, op, "density_input")),
               op);
}

void farthest_point_sample_op(const at::Tensor &points, int64_t k, int64_t start, const at::Tensor &out) {
  constexpr const char *op = "farthest_point_sample";
  const int64_t num_points = points.dim() == 2 ? points.size(0) : -1;
  TORCH_CHECK_VALUE(has_shape(points, {num_points, 3}) && k >= 1 && k <= num_points && start >= 0 &&
                        start < num_points,
                    op, ": expected (N, 3) points, 1 <= k <= N and 0 <= start < N, got ", points.sizes(), ", k=", k,
                    ", start=", start);
  TORCH_CHECK_VALUE(has_shape(out, {k}), op, ": expected out [", k, "], got ", out.sizes());
  std::unique_ptr<float[]> work(new float[4 * padded(num_points)]);
  check_status(farthest_point_sample(floats(points, op, "points"), num_points, k, start, work.get(),
                                     longs(out, op, "out")),
               op);
}

void sq_distances_op(const at::Tensor &centred, const at::Tensor &out) {
  constexpr const char *op = "sq_distances";
  const int64_t num_points = centred.dim() == 2 ? centred.size(0) : -1;
  TORCH_CHECK_VALUE(has_shape(centred, {num_points, 3}) && num_points >= 1, op,
                    ": expected (N, 3) points with N >= 1, got ", centred.sizes());
  TORCH_CHECK_VALUE(has_shape(out, {num_points, num_points}), op, ": expected out [", num_points, ", ", num_points,
                    "], got ", out.sizes());
  std::unique_ptr<float[]> work(new float[4 * padded(num_points)]);
  check_status(sq_distances(floats(centred, op, "centred"), num_points, work.get(), floats(out, op, "out")), op);
}

void layer_grouping_op(const at::Tensor &sq, const at::Tensor &xyz, int64_t npoint, int64_t k, double bandwidth,
                       const std::optional<at::Tensor> &centroid_index, const std::optional<at::Tensor> &new_xyz,
                       const std::optional<at::Tensor> &centroid_rows, const std::optional<at::Tensor> &next_sq,
                       const at::Tensor &neighbour_index, const at::Tensor &relative, const at::Tensor &density_input) {
  constexpr const char *op = "layer_grouping";
  const int64_t num_points = xyz.dim() == 2 ? xyz.size(0) : -1;
  const bool sampled = npoint < num_points;
  const bool buffers = !sampled || (centroid_index && new_xyz && centroid_rows && next_sq &&
                                    has_shape(*centroid_index, {npoint}) && has_shape(*new_xyz, {npoint, 3}) &&
                                    has_shape(*centroid_rows, {npoint, num_points}) &&
                                    has_shape(*next_sq, {npoint, npoint}));
  TORCH_CHECK_VALUE(has_shape(xyz, {num_points, 3}) && has_shape(sq, {num_points, num_points}) && npoint >= 1 &&
                        npoint <= num_points && k >= 1 && k <= num_points && bandwidth > 0 && buffers,
                    op, ": expected (N, N) distances, (N, 3) points, 1 <= npoint, k <= N, a bandwidth > 0 and (S,),",
                    " (S, 3), (S, N), (S, S) buffers when S < N, got ", sq.sizes(), ", ", xyz.sizes(), ", npoint=",
                    npoint, ", k=", k, ", bandwidth=", bandwidth);
  TORCH_CHECK_VALUE(has_shape(neighbour_index, {npoint, k}) && has_shape(relative, {npoint, k, 3}) &&
                        has_shape(density_input, {npoint, k}),
                    op, ": expected neighbour_index [", npoint, ", ", k, "], relative [", npoint, ", ", k,
                    ", 3] and density_input [", npoint, ", ", k, "], got ", neighbour_index.sizes(), ", ",
                    relative.sizes(), " and ", density_input.sizes());
  // 32-bit words: FPS's 4 padded coordinate rows, then knn_select's keys and indices.
  std::unique_ptr<uint32_t[]> work(new uint32_t[std::max(4 * padded(num_points), 2 * (num_points + kLanes))]);
  std::unique_ptr<float[]> inverse(new float[num_points]);
  check_status(layer_grouping(floats(sq, op, "sq_distances"), floats(xyz, op, "xyz"), num_points, npoint, k,
                              static_cast<float>(-0.5 / (bandwidth * bandwidth)), work.get(), inverse.get(),
                              sampled ? longs(*centroid_index, op, "centroid_index") : nullptr,
                              sampled ? floats(*new_xyz, op, "new_xyz") : nullptr,
                              sampled ? floats(*centroid_rows, op, "centroid_rows") : nullptr,
                              sampled ? floats(*next_sq, op, "next_sq") : nullptr,
                              longs(neighbour_index, op, "neighbour_index"), floats(relative, op, "relative"),
                              floats(density_input, op, "density_input")),
               op);
}

void group_all_grouping_op(const at::Tensor &sq, const at::Tensor &xyz, double bandwidth, const at::Tensor &new_xyz,
                           const at::Tensor &relative, const at::Tensor &density_input) {
  constexpr const char *op = "group_all_grouping";
  const int64_t num_points = xyz.dim() == 2 ? xyz.size(0) : -1;
  TORCH_CHECK_VALUE(has_shape(xyz, {num_points, 3}) && has_shape(sq, {num_points, num_points}) && num_points >= 1 &&
                        bandwidth > 0,
                    op, ": expected (N, N) distances, (N, 3) points and a bandwidth > 0, got ", sq.sizes(), ", ",
                    xyz.sizes(), " and ", bandwidth);
  TORCH_CHECK_VALUE(has_shape(new_xyz, {1, 3}) && has_shape(relative, {num_points, 3}) &&
                        has_shape(density_input, {num_points}),
                    op, ": expected new_xyz [1, 3], relative [", num_points, ", 3] and density_input [", num_points,
                    "], got ", new_xyz.sizes(), ", ", relative.sizes(), " and ", density_input.sizes());
  std::unique_ptr<float[]> inverse(new float[num_points]);
  check_status(group_all_grouping(floats(sq, op, "sq_distances"), floats(xyz, op, "xyz"), num_points,
                                  static_cast<float>(-0.5 / (bandwidth * bandwidth)), inverse.get(),
                                  floats(new_xyz, op, "new_xyz"), floats(relative, op, "relative"),
                                  floats(density_input, op, "density_input")),
               op);
}

void layer_features_op(at::TensorList parameters, c10::ArrayRef<double> scalars, int64_t weight_net_depth,
                       const at::Tensor &point_input, const at::Tensor &new_xyz, const at::Tensor &index,
                       const at::Tensor &relative, const at::Tensor &density, const at::Tensor &points,
                       const at::Tensor &work, const at::Tensor &centre_work, const at::Tensor &weights,
                       const at::Tensor &out) {
  constexpr const char *op = "layer_features";
  const Layer layer(parameters, scalars, weight_net_depth, op);
  const int64_t channels = layer.p.channels;
  const int64_t centroids = index.dim() == 2 ? index.size(0) : -1, group = index.dim() == 2 ? index.size(1) : -1;
  const int64_t num_points = point_input.dim() == 2 ? point_input.size(0) : -1, length = centroids * group;
  TORCH_CHECK_VALUE(centroids >= 1 && group >= 1 && num_points >= 1 &&
                        has_shape(point_input, {num_points, layer.p.in_channels}) &&
                        has_shape(points, {num_points, channels}) && has_shape(new_xyz, {centroids, 3}) &&
                        has_shape(relative, {length, 3}) && has_shape(density, {length}) && length % kLanes == 0 &&
                        has_shape(weights, {length, WEIGHT_OUT}) && has_shape(out, {centroids, WEIGHT_OUT, channels}) &&
                        work.numel() >= neighbour_weights_work_size(length) &&
                        centre_work.numel() >= 2 * centroids * channels,
                    op, ": inconsistent shapes (3 + C_in = ", layer.p.in_channels, ", C1 = ", channels,
                    "): point_input ", point_input.sizes(), ", points ", points.sizes(), ", new_xyz ", new_xyz.sizes(),
                    ", index ", index.sizes(), ", relative ", relative.sizes(), ", density ", density.sizes(),
                    ", weights ", weights.sizes(), ", out ", out.sizes(), ", work ", work.sizes(), " (at least ",
                    neighbour_weights_work_size(length), "), centre_work ", centre_work.sizes(), " (at least ",
                    2 * centroids * channels, ")");
  check_status(layer_features(&layer.p, floats(point_input, op, "point_input"), floats(points, op, "points"),
                              num_points, floats(new_xyz, op, "new_xyz"), longs(index, op, "index"), centroids, group,
                              floats(relative, op, "relative"), floats(density, op, "density"),
                              floats(work, op, "work"), floats(centre_work, op, "centre_work"),
                              floats(weights, op, "weights"), floats(out, op, "out")),
               op);
}

void group_all_features_op(at::TensorList parameters, c10::ArrayRef<double> scalars, int64_t weight_net_depth,
                           const at::Tensor &point_input, const at::Tensor &new_xyz, const at::Tensor &relative,
                           const at::Tensor &density, const at::Tensor &points, const at::Tensor &work,
                           const at::Tensor &weights, const at::Tensor &out) {
  constexpr const char *op = "group_all_features";
  const Layer layer(parameters, scalars, weight_net_depth, op);
  const int64_t channels = layer.p.channels;
  const int64_t num_points = relative.dim() == 2 ? relative.size(0) : -1;
  TORCH_CHECK_VALUE(num_points >= 1 && num_points % kLanes == 0 &&
                        has_shape(point_input, {num_points, layer.p.in_channels}) &&
                        has_shape(points, {num_points, channels}) && has_shape(new_xyz, {1, 3}) &&
                        has_shape(relative, {num_points, 3}) && has_shape(density, {num_points}) &&
                        has_shape(weights, {num_points, WEIGHT_OUT}) && has_shape(out, {WEIGHT_OUT, channels}) &&
                        work.numel() >= neighbour_weights_work_size(num_points),
                    op, ": inconsistent shapes (3 + C_in = ", layer.p.in_channels, ", C1 = ", channels,
                    "): point_input ", point_input.sizes(), ", points ", points.sizes(), ", new_xyz ", new_xyz.sizes(),
                    ", relative ", relative.sizes(), ", density ", density.sizes(), ", weights ", weights.sizes(),
                    ", out ", out.sizes(), ", work ", work.sizes(), " (at least ",
                    neighbour_weights_work_size(num_points), ")");
  check_status(group_all_features(&layer.p, floats(point_input, op, "point_input"), floats(points, op, "points"),
                                  num_points, floats(new_xyz, op, "new_xyz"), floats(relative, op, "relative"),
                                  floats(density, op, "density"), floats(work, op, "work"),
                                  floats(weights, op, "weights"), floats(out, op, "out")),
               op);
}

void aggregate_norm_relu_op(const at::Tensor &gamma, const at::Tensor &beta, double eps, const at::Tensor &values) {
  constexpr const char *op = "aggregate_norm_relu";
  const int64_t channels = gamma.dim() == 1 ? gamma.size(0) : -1;
  TORCH_CHECK_VALUE(channels >= 1 && has_shape(beta, {channels}), op,
                    ": expected gamma and beta of (C_out), got ", gamma.sizes(), " and ", beta.sizes());
  TORCH_CHECK_VALUE(values.dim() == 2 && values.size(1) == channels && values.size(0) >= 1, op, ": expected (R, ",
                    channels, ") values, got ", values.sizes());
  LayerParameters p{};
  p.out_channels = channels;
  p.aggregate_gamma = floats(gamma, op, "gamma");
  p.aggregate_beta = floats(beta, op, "beta");
  p.aggregate_eps = eps;
  check_status(aggregate_norm_relu(&p, floats(values, op, "values"), values.size(0)), op);
}

}  // namespace

TORCH_LIBRARY(defgoal_native, m) {
  m.def("vector_lanes() -> int", &lanes);
  m.def("knn_select(Tensor rows, int k, Tensor(a!) out) -> ()", &knn_select_op);
  m.def("neighbour_weights(Tensor relative, Tensor density, Tensor[] weight_net, float[] weight_net_eps, "
        "Tensor[] density_net, float[] density_net_eps, Tensor density_out_weight, float density_out_bias, "
        "Tensor(a!) work, Tensor(b!) out) -> ()",
        &neighbour_weights_op);
  m.def("combine(Tensor points, Tensor shift, Tensor index, Tensor weights, Tensor(a!) out) -> ()", &combine_op);
  m.def("group_statistics(Tensor points, Tensor offsets, Tensor index) -> (float, float)", &group_statistics_op);
  m.def("inverse_density(Tensor sq_distances, float bandwidth, Tensor(a!) out) -> ()", &inverse_density_op);
  m.def("group_geometry(Tensor xyz, Tensor new_xyz, Tensor index, Tensor inverse_density, Tensor(a!) relative, "
        "Tensor(b!) density_input) -> ()",
        &group_geometry_op);
  m.def("farthest_point_sample(Tensor points, int k, int start, Tensor(a!) out) -> ()", &farthest_point_sample_op);
  m.def("sq_distances(Tensor centred, Tensor(a!) out) -> ()", &sq_distances_op);
  m.def("layer_grouping(Tensor sq_distances, Tensor xyz, int npoint, int k, float bandwidth, "
        "Tensor(a!)? centroid_index, Tensor(b!)? new_xyz, Tensor(c!)? centroid_rows, Tensor(d!)? next_sq, "
        "Tensor(e!) neighbour_index, Tensor(f!) relative, Tensor(g!) density_input) -> ()",
        &layer_grouping_op);
  m.def("group_all_grouping(Tensor sq_distances, Tensor xyz, float bandwidth, Tensor(a!) new_xyz, "
        "Tensor(b!) relative, Tensor(c!) density_input) -> ()",
        &group_all_grouping_op);
  m.def("layer_features(Tensor[] parameters, float[] scalars, int weight_net_depth, Tensor point_input, "
        "Tensor new_xyz, Tensor index, Tensor relative, Tensor density, Tensor(a!) points, Tensor(b!) work, "
        "Tensor(c!) centre_work, Tensor(d!) weights, Tensor(e!) out) -> ()",
        &layer_features_op);
  m.def("group_all_features(Tensor[] parameters, float[] scalars, int weight_net_depth, Tensor point_input, "
        "Tensor new_xyz, Tensor relative, Tensor density, Tensor(a!) points, Tensor(b!) work, Tensor(c!) weights, "
        "Tensor(d!) out) -> ()",
        &group_all_features_op);
  m.def("aggregate_norm_relu(Tensor gamma, Tensor beta, float eps, Tensor(a!) values) -> ()", &aggregate_norm_relu_op);
}
