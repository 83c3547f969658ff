/*
 * Compiled inner loops of the PointConv inference fast path (defgoal_sys.nets.pointconv).
 *
 * Plain C with GCC vector extensions (VL float lanes: 16 with AVX-512, else 8); no Python
 * or torch headers. The
 * loader (defgoal_sys/nets/native/__init__.py) builds this file with the system C compiler
 * and calls it through ctypes on contiguous float32 / int64 buffers. Every function
 * computes a value the torch implementation also computes; tests compare the two.
 *
 * Shapes (one cloud, row-major, contiguous):
 *   knn_select:        rows (S, N) -> index (S, k)
 *   neighbour_weights: relative (3, L), density (L) -> weights (L, W), L = S K, L % 16 == 0
 *   combine:           points (N, C), shift (S, C), index (S, K), weights (L, W) -> (S, W, C)
 *   group_statistics:  points (N, C), offsets (S, C), index (S, K) -> sum, sum of squares
 */
#include <math.h>
#include <stdint.h>
#include <string.h>

/*
 * Vector width in float lanes. With AVX-512's 32 registers the 16-lane accumulators of
 * combine and the MLP blocks stay in registers; with AVX2's 16 (256-bit) registers they
 * would spill, so there the kernels work 8 lanes at a time. Callers guarantee sizes that
 * are multiples of 16, which serve both widths.
 */
#if defined(__AVX512F__)
#define VL 16
#else
#define VL 8
#endif
#define MAX_WIDTH 16
#define WEIGHT_OUT 16

typedef float vf __attribute__((vector_size(VL * 4), aligned(4)));
typedef int32_t vi __attribute__((vector_size(VL * 4), aligned(4)));

/* ---- kNN selection ---------------------------------------------------------------- */

typedef uint32_t vu __attribute__((vector_size(VL * 4), aligned(4)));

/* Candidates left when the bisection stops and sorts them. */
#define SELECT_CANDIDATES 32

/* Number of keys[0..count) <= bound; count a multiple of VL. */
static inline __attribute__((always_inline)) int64_t count_at_most(const uint32_t *restrict keys, int64_t count,
                                                                    uint32_t bound) {
  vu total = {0};
  for (int64_t j = 0; j < count; j += VL) total -= (vu)(*(const vu *)(keys + j) <= bound);
  int64_t sum = 0;
  for (int lane = 0; lane < VL; lane++) sum += total[lane];
  return sum;
}

/*
 * For every row of `rows` (S, N), the indices of the k smallest entries by (value, index),
 * in no set order. Values map to order-preserving unsigned keys; a bisection on the key
 * range (vectorised counting) narrows [low, high] until it holds the k-th smallest key
 * and at most SELECT_CANDIDATES keys; those are sorted by (key, index) and the first
 * k - count(keys < low) taken, after every index with a key below `low`. `keys` is work
 * space for N + 16 keys. Requires 1 <= k <= N and no NaN. Returns 0, or -1 on bad sizes.
 */
int knn_select(const float *restrict rows, int64_t num_rows, int64_t num_columns, int64_t k,
               uint32_t *restrict keys, int64_t *restrict out) {
  if (k < 1 || k > num_columns) return -1;
  int64_t padded = (num_columns + VL - 1) / VL * VL;
  int64_t full = num_columns / VL * VL;
  for (int64_t row = 0; row < num_rows; row++) {
    const float *r = rows + row * num_columns;
    for (int64_t j = 0; j < full; j += VL) {
      vu bits = *(const vu *)(r + j);
      *(vu *)(keys + j) = bits ^ ((vu)((vi)bits >> 31) | 0x80000000u);
    }
    for (int64_t j = full; j < num_columns; j++) {
      uint32_t bits;
      memcpy(&bits, r + j, sizeof(bits));
      keys[j] = bits & 0x80000000u ? ~bits : bits | 0x80000000u;
    }
    uint32_t low = UINT32_MAX, high = 0;
    for (int64_t j = 0; j < num_columns; j++) {
      low = keys[j] < low ? keys[j] : low;
      high = keys[j] > high ? keys[j] : high;
    }
    for (int64_t j = num_columns; j < padded; j++) keys[j] = UINT32_MAX;
    /* Invariant: below = count(keys < low) < k <= count(keys <= high) = at_most_high. */
    int64_t below = 0, at_most_high = count_at_most(keys, padded, high);
    while (low < high && at_most_high - below > SELECT_CANDIDATES) {
      uint32_t middle = low + (high - low) / 2;
      int64_t at_most_middle = count_at_most(keys, padded, middle);
      if (at_most_middle >= k) {
        high = middle;
        at_most_high = at_most_middle;
      } else {
        low = middle + 1;
        below = at_most_middle;
      }
    }
    int64_t *indices = out + row * k;
    int64_t count = 0;
    if (at_most_high - below > SELECT_CANDIDATES) {
      /* low == high: many equal keys; every key below, then the lowest indices of those equal. */
      for (int64_t j = 0; j < num_columns; j++)
        if (keys[j] < low) indices[count++] = j;
      for (int64_t j = 0; j < num_columns && count < k; j++)
        if (keys[j] == low) indices[count++] = j;
      continue;
    }
    /* Branch-free partition: `below` indices under `low`, at most SELECT_CANDIDATES in range. */
    uint64_t candidates[SELECT_CANDIDATES + 1];
    int64_t num_candidates = 0;
    for (int64_t j = 0; j < num_columns; j++) {
      uint32_t key = keys[j];
      indices[count < k ? count : k - 1] = j;
      count += key < low;
      candidates[num_candidates] = (uint64_t)key << 32 | (uint64_t)j;
      num_candidates += (key >= low) & (key <= high);
    }
    for (int64_t i = 1; i < num_candidates; i++) {
      uint64_t value = candidates[i];
      int64_t position = i - 1;
      while (position >= 0 && candidates[position] > value) {
        candidates[position + 1] = candidates[position];
        position--;
      }
      candidates[position + 1] = value;
    }
    for (int64_t i = 0; count < k; i++) indices[count++] = (int64_t)(candidates[i] & 0xffffffffu);
  }
  return 0;
}

/* ---- Weight net x density net ------------------------------------------------------ */

/*
 * A small MLP of Linear -> GroupNorm(1, C) -> ReLU blocks on channels-first (C_in, L)
 * inputs, evaluated VL neighbours (vector lanes) at a time. `weights[b]` is
 * (widths[b], in_width_b) row-major, `biases`, `gammas`, `betas` (widths[b]).
 *
 * Once block b's float64 sum and sum of squares over the cloud are known, its GroupNorm(1)
 * folds into its weights: n_b = relu(W'_b n_{b-1} + b'_b).
 */
typedef struct {
  int depth;
  int in_width;
  const int *widths;
  const float *const *weights;
  const float *const *biases;
  const float *const *gammas;
  const float *const *betas;
  const double *eps;
  float folded_weights[4][MAX_WIDTH * MAX_WIDTH];
  float folded_biases[4][MAX_WIDTH];
} Mlp;

/* out[o] = W x + b for one block (pre-activation), o < width. Inlined with constant sizes
 * (see linear_lanes) so that the loops unroll and the accumulators stay in registers. */
static inline __attribute__((always_inline)) void linear_fixed(const float *restrict weight, const float *restrict bias,
                                                              int width, int in_width, const vf *restrict x,
                                                              vf *restrict out) {
  for (int o = 0; o < width; o++) {
    vf acc = bias[o] + (vf){0};
    const float *w = weight + o * in_width;
    for (int i = 0; i < in_width; i++) acc += w[i] * x[i];
    out[o] = acc;
  }
}

static void linear_lanes(const float *restrict weight, const float *restrict bias, int width, int in_width,
                         const vf *restrict x, vf *restrict out) {
#define LINEAR_CASE(W, I) \
  if (width == (W) && in_width == (I)) { linear_fixed(weight, bias, W, I, x, out); return; }
  LINEAR_CASE(8, 3) LINEAR_CASE(8, 8) LINEAR_CASE(16, 8) LINEAR_CASE(16, 1) LINEAR_CASE(8, 16)
  LINEAR_CASE(16, 16) LINEAR_CASE(16, 3) LINEAR_CASE(8, 1)
  linear_fixed(weight, bias, width, in_width, x, out);
}

static inline vf relu_lanes(vf value) {
  const vf zero = {0};
  return (vf)((vi)value & (value > zero));
}

/* Loads lanes [start, start + VL) of a channels-first (channels, L) array. */
static inline void load_lanes(const float *restrict source, int64_t length, int channels, int64_t start,
                              vf *restrict x) {
  for (int c = 0; c < channels; c++) x[c] = *(const vf *)(source + c * length + start);
}

/*
 * Evaluates blocks 0 .. `blocks` - 1 (normalised with their folded weights, rectified) on
 * the input lanes `x`, then block `blocks`'s raw pre-activations if `blocks` < depth.
 * Returns the last computed vectors (`pre` or one of the buffers).
 */
static inline const vf *evaluate(const Mlp *mlp, int blocks, const vf *x, vf *restrict buffer_a,
                                  vf *restrict buffer_b, vf *restrict pre) {
  const vf *current = x;
  int in_width = mlp->in_width;
  for (int block = 0; block < blocks; block++) {
    vf *target = block % 2 ? buffer_b : buffer_a;
    int width = mlp->widths[block];
    linear_lanes(mlp->folded_weights[block], mlp->folded_biases[block], width, in_width, current, target);
    for (int o = 0; o < width; o++) target[o] = relu_lanes(target[o]);
    current = target;
    in_width = width;
  }
  if (blocks == mlp->depth) return current;
  linear_lanes(mlp->weights[blocks], mlp->biases[blocks], mlp->widths[blocks], in_width, current, pre);
  return pre;
}

/* Folds block `block`'s GroupNorm(1), from its statistics, into folded weights and bias. */
static void fold_block(Mlp *mlp, int block, double sum, double sum_sq, double count) {
  int width = mlp->widths[block];
  int in_width = block == 0 ? mlp->in_width : mlp->widths[block - 1];
  double mean = sum / count;
  double variance = sum_sq / count - mean * mean;
  if (variance < 0.0) variance = 0.0;
  double inv_std = 1.0 / sqrt(variance + mlp->eps[block]);
  for (int o = 0; o < width; o++) {
    double scale = (double)mlp->gammas[block][o] * inv_std;
    for (int i = 0; i < in_width; i++)
      mlp->folded_weights[block][o * in_width + i] = (float)(scale * mlp->weights[block][o * in_width + i]);
    mlp->folded_biases[block][o] =
        (float)(scale * ((double)mlp->biases[block][o] - mean) + (double)mlp->betas[block][o]);
  }
}

/*
 * Normalisation of every block: block b's statistics come from a pass that recomputes
 * blocks 0 .. b - 1 (cheaper here than storing their outputs, which for L = 16384
 * neighbours would not fit the CPU cache).
 */
static void mlp_fold(Mlp *mlp, const float *restrict input, int64_t length) {
  vf x[MAX_WIDTH], buffer_a[MAX_WIDTH], buffer_b[MAX_WIDTH], pre[MAX_WIDTH];
  for (int block = 0; block < mlp->depth; block++) {
    int width = mlp->widths[block];
    double sum = 0.0, sum_sq = 0.0;
    for (int64_t start = 0; start < length; start += VL) {
      load_lanes(input, length, mlp->in_width, start, x);
      const vf *values = evaluate(mlp, block, x, buffer_a, buffer_b, pre);
      vf lane_sum = {0}, lane_sq = {0};
      for (int o = 0; o < width; o++) {
        lane_sum += values[o];
        lane_sq += values[o] * values[o];
      }
      for (int lane = 0; lane < VL; lane++) {
        sum += lane_sum[lane];
        sum_sq += lane_sq[lane];
      }
    }
    fold_block(mlp, block, sum, sum_sq, (double)length * width);
  }
}

static int mlp_init(Mlp *mlp, int depth, int in_width, const int *widths, const float *const *weights,
                    const float *const *biases, const float *const *gammas, const float *const *betas,
                    const double *eps) {
  if (depth < 1 || depth > 4 || in_width < 1 || in_width > MAX_WIDTH) return -1;
  for (int block = 0; block < depth; block++)
    if (widths[block] < 1 || widths[block] > MAX_WIDTH) return -1;
  mlp->depth = depth;
  mlp->in_width = in_width;
  mlp->widths = widths;
  mlp->weights = weights;
  mlp->biases = biases;
  mlp->gammas = gammas;
  mlp->betas = betas;
  mlp->eps = eps;
  return 0;
}

/*
 * PointConv per-neighbour weights: weight_net(relative) * sigmoid(density_net(density)).
 *
 * The weight net is `wn_depth` Linear -> GroupNorm(1) -> ReLU blocks on channels-first
 * (3, L) relative coordinates, its last width WEIGHT_OUT; the density net is `dn_depth` such
 * blocks on the (L) scalar densities followed by Linear(width, 1) and a sigmoid. GroupNorm
 * statistics are over all L x C pre-activations of the cloud (float64 sums). Output (L, WEIGHT_OUT), neighbour-major (the layout
 * combine reads). Returns 0, or -1 on unsupported
 * sizes.
 */
int neighbour_weights(const float *restrict relative, const float *restrict density, int64_t length,
                      int wn_depth, const int *wn_widths, const float *const *wn_weights,
                      const float *const *wn_biases, const float *const *wn_gammas, const float *const *wn_betas,
                      const double *wn_eps, int dn_depth, const int *dn_widths, const float *const *dn_weights,
                      const float *const *dn_biases, const float *const *dn_gammas, const float *const *dn_betas,
                      const double *dn_eps, const float *restrict dn_out_weight, float dn_out_bias,
                      float *restrict out) {
  Mlp wn, dn;
  if (mlp_init(&wn, wn_depth, 3, wn_widths, wn_weights, wn_biases, wn_gammas, wn_betas, wn_eps) ||
      mlp_init(&dn, dn_depth, 1, dn_widths, dn_weights, dn_biases, dn_gammas, dn_betas, dn_eps) ||
      wn_widths[wn_depth - 1] != WEIGHT_OUT || length < 1 || length % VL)
    return -1;
  mlp_fold(&wn, relative, length);
  mlp_fold(&dn, density, length);
  int dn_width = dn_widths[dn_depth - 1];
  vf x[MAX_WIDTH], buffer_a[MAX_WIDTH], buffer_b[MAX_WIDTH];
  for (int64_t start = 0; start < length; start += VL) {
    load_lanes(density, length, 1, start, x);
    const vf *hidden = evaluate(&dn, dn_depth, x, buffer_a, buffer_b, NULL);
    vf logit = dn_out_bias + (vf){0};
    for (int i = 0; i < dn_width; i++) logit += dn_out_weight[i] * hidden[i];
    vf scale;
    for (int lane = 0; lane < VL; lane++) scale[lane] = 1.0f / (1.0f + expf(-logit[lane]));
    load_lanes(relative, length, 3, start, x);
    const vf *weights = evaluate(&wn, wn_depth, x, buffer_a, buffer_b, NULL);
    vf block[WEIGHT_OUT];
    for (int o = 0; o < WEIGHT_OUT; o++) block[o] = weights[o] * scale;
    float *target = out + start * WEIGHT_OUT; /* neighbour-major: (L, WEIGHT_OUT) */
    for (int lane = 0; lane < VL; lane++)
      for (int o = 0; o < WEIGHT_OUT; o++) target[lane * WEIGHT_OUT + o] = block[o][lane];
  }
  return 0;
}

/* ---- Weighted neighbour sum ---------------------------------------------------------- */

#define REP8(X) X(0) X(1) X(2) X(3) X(4) X(5) X(6) X(7)
#define REP16(X) REP8(X) X(8) X(9) X(10) X(11) X(12) X(13) X(14) X(15)
/* Weight columns accumulated per pass over a centroid's neighbours: all 16 with AVX-512;
 * two passes of 8 with AVX2, so that the accumulators, the row and the broadcast weight
 * fit its 16 vector registers. */
#if VL == 16
#define WEIGHT_PASS 16
#define REP_PASS REP16
#else
#define WEIGHT_PASS 8
#define REP_PASS REP8
#endif

/*
 * combined[s, w, c] = sum_k weights[s K + k, w] * relu(points[index[s, k], c] + shift[s, c]).
 * Requires channels % VL == 0 and W == 16. Returns 0, or -1 on unsupported sizes.
 */
int combine(const float *restrict points, const float *restrict shift, const int64_t *restrict index,
            const float *restrict weights, int64_t num_centroids, int64_t group_size, int64_t channels,
            float *restrict out) {
  if (channels % VL) return -1;
  const vf zero = {0};
  for (int64_t s = 0; s < num_centroids; s++) {
    const int64_t *neighbours = index + s * group_size;
    const float *weight_row = weights + s * group_size * WEIGHT_OUT;
    for (int64_t block = 0; block < channels; block += VL) {
      /* Typed vector loads and stores (the vector types are declared 4-byte aligned): taking
       * the accumulators' addresses (memcpy) would keep them in memory instead of registers. */
      const vf centroid_shift = *(const vf *)(shift + s * channels + block);
      for (int pass = 0; pass < WEIGHT_OUT; pass += WEIGHT_PASS) {
#define DECLARE(w) vf acc##w = zero;
        REP_PASS(DECLARE)
        for (int64_t k = 0; k < group_size; k++) {
          vf row = relu_lanes(*(const vf *)(points + neighbours[k] * channels + block) + centroid_shift);
          const float *w = weight_row + k * WEIGHT_OUT + pass;
#define ACCUMULATE(i) acc##i += w[i] * row;
          REP_PASS(ACCUMULATE)
        }
        float *target = out + s * WEIGHT_OUT * channels + pass * channels + block;
#define STORE(i) *(vf *)(target + (i) * channels) = acc##i;
        REP_PASS(STORE)
      }
    }
  }
  return 0;
}

/*
 * Sum and sum of squares of every x = points[index[s, k], c] - offsets[s, c] over all s, k, c
 * (the first PointConv layer's GroupNorm statistics): float32 per centroid, float64 across
 * centroids, written to result[0] and result[1]. Requires channels % VL == 0. Returns 0, or
 * -1 on unsupported sizes.
 */
int group_statistics(const float *restrict points, const float *restrict offsets, const int64_t *restrict index,
                     int64_t num_centroids, int64_t group_size, int64_t channels, double *restrict result) {
  if (channels % VL) return -1;
  double sum = 0.0, sum_sq = 0.0;
  for (int64_t s = 0; s < num_centroids; s++) {
    const int64_t *neighbours = index + s * group_size;
    vf lane_sum = {0}, lane_sq = {0};
    for (int64_t block = 0; block < channels; block += VL) {
      const vf offset = *(const vf *)(offsets + s * channels + block);
      for (int64_t k = 0; k < group_size; k++) {
        vf value = *(const vf *)(points + neighbours[k] * channels + block) - offset;
        lane_sum += value;
        lane_sq += value * value;
      }
    }
    for (int lane = 0; lane < VL; lane++) {
      sum += lane_sum[lane];
      sum_sq += lane_sq[lane];
    }
  }
  result[0] = sum;
  result[1] = sum_sq;
  return 0;
}

/* ---- Inverse kernel density ------------------------------------------------------------ */

/*
 * exp(x) for x in [-80, 0], VL lanes: x = n ln2 + r with |r| <= ln2 / 2 (n rounded to
 * nearest by adding and subtracting 1.5 * 2^23; ln2 split into a high part exact in
 * float and a low part), a degree-7 Taylor polynomial for exp(r) (truncation under 3e-9
 * relative), times 2^n built in the exponent bits (n >= -116: a normal float). Within a
 * few ulp of the correctly rounded value on that range (tests compare with torch.exp).
 */
static inline vf exp_lanes(vf x) {
  const vf zero = {0};
  const vf shifter = zero + 12582912.0f;
  vf n = (x * 1.44269504088896341f + shifter) - shifter;
  vf r = x - n * 0.693359375f;
  r = r - n * -2.12194440e-4f;
  vf p = zero + (1.0f / 5040.0f);
  p = p * r + (1.0f / 720.0f);
  p = p * r + (1.0f / 120.0f);
  p = p * r + (1.0f / 24.0f);
  p = p * r + (1.0f / 6.0f);
  p = p * r + 0.5f;
  p = p * r + 1.0f;
  p = p * r + 1.0f;
  vi bits = (__builtin_convertvector(n, vi) + 127) << 23;
  return p * (vf)bits;
}

/*
 * out[r] = M / sum_j exp(max(factor * rows[r, j], -80)) for every row of `rows` (R, M):
 * the inverse Gaussian kernel density (factor = -1 / (2 h^2), rows the squared
 * distances). Float32 lane sums, as torch's mean. Returns 0, or -1 on bad sizes.
 */
int inverse_density(const float *restrict rows, int64_t num_rows, int64_t num_columns, float factor,
                    float *restrict out) {
  if (num_rows < 0 || num_columns < 1) return -1;
  const vf zero = {0};
  const vf floor_value = zero + -80.0f;
  int64_t full = num_columns / VL * VL;
  for (int64_t row = 0; row < num_rows; row++) {
    const float *values = rows + row * num_columns;
    vf total = zero;
    for (int64_t j = 0; j < full; j += VL) {
      vf x = *(const vf *)(values + j) * factor;
      vi keep = x > floor_value;
      x = (vf)(((vi)x & keep) | ((vi)floor_value & ~keep));
      total += exp_lanes(x);
    }
    float sum = 0.0f;
    for (int lane = 0; lane < VL; lane++) sum += total[lane];
    for (int64_t j = full; j < num_columns; j++) {
      float x = values[j] * factor;
      sum += expf(x > -80.0f ? x : -80.0f);
    }
    out[row] = (float)num_columns / sum;
  }
  return 0;
}

/* ---- Group geometry --------------------------------------------------------------------- */

/*
 * For every centroid s and neighbour k (j = index[s, k]):
 *   relative[s, k, :] = xyz[j, :] - new_xyz[s, :]
 *   density_input[s, k] = inverse_density[j] / max_k' inverse_density[index[s, k']]
 * The same float operations as the torch code (one subtraction, one division), so the
 * results are bit-identical. Returns 0, or -1 on bad sizes.
 */
int group_geometry(const float *restrict xyz, const float *restrict new_xyz, const int64_t *restrict index,
                   const float *restrict inverse_density, int64_t num_centroids, int64_t group_size,
                   float *restrict relative, float *restrict density_input) {
  if (num_centroids < 0 || group_size < 1) return -1;
  for (int64_t s = 0; s < num_centroids; s++) {
    const int64_t *neighbours = index + s * group_size;
    const float *centre = new_xyz + 3 * s;
    float *rel = relative + 3 * s * group_size;
    float *dens = density_input + s * group_size;
    float largest = -INFINITY;
    for (int64_t k = 0; k < group_size; k++) {
      const float *point = xyz + 3 * neighbours[k];
      rel[3 * k] = point[0] - centre[0];
      rel[3 * k + 1] = point[1] - centre[1];
      rel[3 * k + 2] = point[2] - centre[2];
      float value = inverse_density[neighbours[k]];
      dens[k] = value;
      largest = value > largest ? value : largest;
    }
    for (int64_t k = 0; k < group_size; k++) dens[k] = dens[k] / largest;
  }
  return 0;
}
