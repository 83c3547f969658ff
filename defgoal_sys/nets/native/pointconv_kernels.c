/*
 * Compiled inner loops of the PointConv inference fast path (defgoal_sys.nets.pointconv).
 *
 * Plain C with GCC vector extensions (VL float lanes: 16 with AVX-512, else 8); no Python
 * or torch headers. The loader (defgoal_sys/nets/native/__init__.py) builds this file with
 * the system C compiler
 * and calls it through ctypes on contiguous float32 / int64 buffers. Every function
 * computes a value the torch implementation also computes; tests compare the two.
 *
 * Shapes (one cloud, row-major, contiguous):
 *   knn_select:        rows (S, N) -> index (S, k)
 *   neighbour_weights: relative (L, 3), density (L) -> weights (L, W), L = S K, L % 16 == 0
 *   combine:           points (N, C), shift (S, C), index (S, K), weights (L, W) -> (S, W, C)
 *   group_statistics:  points (N, C), offsets (S, C), index (S, K) -> sum, sum of squares
 *   inverse_density:   rows (R, M) -> (R)
 *   group_geometry:    xyz (N, 3), new_xyz (S, 3), index (S, K) -> relative (S, K, 3), (S, K)
 *   farthest_point_sample: points (N, 3) -> index (k)
 *
 * Measured on a 2-core AMD EPYC (Zen 3, AVX2; bench/defgoalnet.py's native_part lines):
 * cache-set conflicts cost more than arithmetic here. Rows of a power-of-two length stored
 * channels-first (16 rows 64 KiB apart) evicted each other from the 8-way L1 cache until
 * their stride was padded (neighbour_weights, 1.5x); blocks gathered per centroid and
 * multiplied in register tiles beat re-rectifying each neighbour per weight column
 * (combine, 1.1-1.3x).
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>
#if defined(__AVX__)
#include <immintrin.h>
#endif

/*
 * Vector width in float lanes. With AVX-512's 32 registers the 16-lane accumulators of
 * combine and the MLP blocks stay in registers; with AVX2's 16 (256-bit) registers they
 * would spill, so there the kernels work 8 lanes at a time. Callers guarantee sizes that
 * are multiples of 16, which serve both widths. POINTCONV_LANES (8 or 16) overrides the
 * choice: the tests build the 16-lane code on an AVX2 CPU too (GCC then splits each vector
 * operation in two), so that both variants are checked wherever they run.
 */
#if defined(POINTCONV_LANES)
#define VL POINTCONV_LANES
#elif defined(__AVX512F__)
#define VL 16
#else
#define VL 8
#endif
#define MAX_WIDTH 16
#define WEIGHT_OUT 16

/* The vector width this build uses (the loader and tests read it). */
int vector_lanes(void) { return VL; }

typedef float vf __attribute__((vector_size(VL * 4), aligned(4)));
typedef int32_t vi __attribute__((vector_size(VL * 4), aligned(4)));

/* ---- kNN selection ---------------------------------------------------------------- */

typedef uint32_t vu __attribute__((vector_size(VL * 4), aligned(4)));

/* Candidates left when the bisection stops and sorts them. It also sets the order of each
 * row's output (the indices below the bracket ascending, then the sorted candidates), and
 * that order is the order in which combine sums a group: 4 would be faster (512 x 512 rows,
 * k = 32: 1.1 against 1.5 us per row) but changes every group's float rounding, which was
 * enough to make one closed-loop wrapping test episode diverge (tests/tasks). */
#define SELECT_CANDIDATES 32

/* Bit l set where lane l of the comparison result `mask` (all ones or zero) is set. */
static inline uint32_t lane_bits(vi mask) {
#if VL == 8 && defined(__AVX__)
  return (uint32_t)_mm256_movemask_ps((__m256)mask);
#elif VL == 16 && defined(__AVX512F__)
  return (uint32_t)_mm512_cmplt_epi32_mask((__m512i)mask, _mm512_setzero_si512());
#else
  uint32_t bits = 0;
  for (int lane = 0; lane < VL; lane++) bits |= (uint32_t)(mask[lane] & 1) << lane;
  return bits;
#endif
}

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
 * k - count(keys < low) taken, after every index with a key below `low` (ascending).
 * `work` is work space for 2 (N + 16) 32-bit words. Requires 1 <= k <= N and no NaN.
 * Returns 0, or -1 on bad sizes.
 *
 * With AVX-512 the partition compresses each vector's selected lane indices into place
 * and the candidates are placed by rank (their pairs are distinct), both branch-free:
 * 2.3x over visiting the selected lanes one by one and an insertion sort, which mispredicted
 * a branch per candidate (512 x 512 rows, k = 32, Zen 5; the same output, order included).
 * Counting two bisection steps per pass (three bounds) was 10 % slower than one.
 */
int knn_select(const float *restrict rows, int64_t num_rows, int64_t num_columns, int64_t k,
               uint32_t *restrict work, int64_t *restrict out) {
  if (k < 1 || k > num_columns) return -1;
  int64_t padded = (num_columns + VL - 1) / VL * VL;
  int64_t full = num_columns / VL * VL;
  uint32_t *restrict keys = work;
  for (int64_t row = 0; row < num_rows; row++) {
    const float *r = rows + row * num_columns;
    vu smallest = {0}, largest = {0};
    smallest += UINT32_MAX;
    for (int64_t j = 0; j < full; j += VL) {
      vu bits = *(const vu *)(r + j);
      vu key = bits ^ ((vu)((vi)bits >> 31) | 0x80000000u);
      *(vu *)(keys + j) = key;
      vu less = (vu)(key < smallest), more = (vu)(key > largest);
      smallest = (key & less) | (smallest & ~less);
      largest = (key & more) | (largest & ~more);
    }
    uint32_t low = UINT32_MAX, high = 0;
    for (int lane = 0; lane < VL && full > 0; lane++) {
      low = smallest[lane] < low ? smallest[lane] : low;
      high = largest[lane] > high ? largest[lane] : high;
    }
    for (int64_t j = full; j < num_columns; j++) {
      uint32_t bits;
      memcpy(&bits, r + j, sizeof(bits));
      keys[j] = bits & 0x80000000u ? ~bits : bits | 0x80000000u;
      low = keys[j] < low ? keys[j] : low;
      high = keys[j] > high ? keys[j] : high;
    }
    for (int64_t j = num_columns; j < padded; j++) keys[j] = UINT32_MAX;
    /* Invariant: below = count(keys < low) < k <= count(keys <= high) = at_most_high. Every
     * real key is <= high and every padding key above it (no NaN: no real key is
     * UINT32_MAX), so at_most_high starts at num_columns. */
    int64_t below = 0, at_most_high = num_columns;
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
    /* Partition: `below` indices under `low` (ascending), at most SELECT_CANDIDATES in range
     * as (key, index) pairs; the padding keys are never below `low` or in range (no NaN). */
    uint64_t candidates[SELECT_CANDIDATES] __attribute__((aligned(64)));
    int64_t num_candidates = 0;
#if VL == 16 && defined(__AVX512F__)
    int32_t *restrict below_index = (int32_t *)(work + padded);
    int32_t range_index[SELECT_CANDIDATES + VL];
    const __m512i lane_index = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    const __m512i low_key = _mm512_set1_epi32((int32_t)low), high_key = _mm512_set1_epi32((int32_t)high);
    for (int64_t start = 0; start < padded; start += VL) {
      __m512i chunk = _mm512_loadu_si512(keys + start);
      __m512i index = _mm512_add_epi32(lane_index, _mm512_set1_epi32((int32_t)start));
      __mmask16 below_mask = _mm512_cmplt_epu32_mask(chunk, low_key);
      __mmask16 range_mask = _mm512_mask_cmple_epu32_mask((__mmask16)~below_mask, chunk, high_key);
      /* Full-vector stores: below_index has N + 16 words, range_index 16 beyond the cap. */
      _mm512_storeu_si512(below_index + count, _mm512_maskz_compress_epi32(below_mask, index));
      _mm512_storeu_si512(range_index + num_candidates, _mm512_maskz_compress_epi32(range_mask, index));
      count += __builtin_popcount(below_mask);
      num_candidates += __builtin_popcount(range_mask);
    }
    for (int64_t i = 0; i < count; i++) indices[i] = below_index[i];
    for (int64_t i = 0; i < num_candidates; i++)
      candidates[i] = (uint64_t)keys[range_index[i]] << 32 | (uint64_t)range_index[i];
    for (int64_t i = num_candidates; i < SELECT_CANDIDATES; i++) candidates[i] = UINT64_MAX;
    /* The pairs are distinct, so each one's rank is its place in (key, index) order. */
    int64_t need = k - count;
    for (int64_t i = 0; i < num_candidates; i++) {
      __m512i value = _mm512_set1_epi64((int64_t)candidates[i]);
      int64_t place = 0;
      for (int64_t j = 0; j < SELECT_CANDIDATES; j += 8)
        place += __builtin_popcount(_mm512_cmplt_epu64_mask(_mm512_load_si512(candidates + j), value));
      if (place < need) indices[count + place] = (int64_t)(candidates[i] & 0xffffffffu);
    }
#else
    for (int64_t start = 0; start < padded; start += VL) {
      vu chunk = *(const vu *)(keys + start);
      uint32_t below_bits = lane_bits((vi)(chunk < low));
      uint32_t range_bits = lane_bits((vi)((chunk >= low) & (chunk <= high)));
      for (; below_bits; below_bits &= below_bits - 1) indices[count++] = start + __builtin_ctz(below_bits);
      for (; range_bits; range_bits &= range_bits - 1) {
        int64_t j = start + __builtin_ctz(range_bits);
        candidates[num_candidates++] = (uint64_t)keys[j] << 32 | (uint64_t)j;
      }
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
#endif
  }
  return 0;
}

/* ---- Vectorised exp -------------------------------------------------------------------- */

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

/* ---- Weight net x density net ------------------------------------------------------ */

/*
 * A small MLP of Linear -> GroupNorm(1, C) -> ReLU blocks on neighbour-major (L, C_in)
 * inputs, evaluated VL neighbours (vector lanes) at a time. `weights[b]` is
 * (widths[b], in_width_b) row-major, `biases`, `gammas`, `betas` (widths[b]).
 *
 * mlp_normalise evaluates the blocks one pass each: a pass reads the previous block's
 * stored pre-activations, normalises and rectifies them, and stores this block's
 * pre-activations in place (the lanes of one chunk are read before they are written) while
 * summing them and their squares (float32 per chunk, float64 across chunks). Those sums
 * give the block's GroupNorm(1) as a per-channel affine map, y = relu(scale z + shift).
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
  float scale[4][MAX_WIDTH];
  float shift[4][MAX_WIDTH];
} Mlp;

/* out[o] = W x + b for one block (pre-activation), o < width. Inlined with constant sizes
 * (see block_pass) so that the loops unroll and the accumulators stay in registers. */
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

static inline vf relu_lanes(vf value) {
  const vf zero = {0};
  return (vf)((vi)value & (value > zero));
}

/* Lanes [start, start + VL) of a neighbour-major (L, channels) array, one vector per
 * channel (a plain load for one channel; element by element otherwise). */
static inline __attribute__((always_inline)) void load_interleaved(const float *restrict source, int channels,
                                                                  int64_t start, vf *restrict x) {
  if (channels == 1) {
    x[0] = *(const vf *)(source + start);
    return;
  }
  for (int c = 0; c < channels; c++) {
    vf value = {0};
    for (int lane = 0; lane < VL; lane++) value[lane] = source[(start + lane) * channels + c];
    x[c] = value;
  }
}

/* Row stride (floats) of stored pre-activations of `length` neighbours: padded by 64 so that
 * rows of a power-of-two length do not all map to the same cache sets (with 16 rows 64 KiB
 * apart, every chunk's loads and stores evicted each other from the 8-way L1 cache). */
static inline int64_t pre_stride(int64_t length) { return length + 64; }

/* Lanes [start, start + VL) of block `block`'s output, normalised and rectified, from its
 * stored pre-activations `pre` (channels-first, MAX_WIDTH rows pre_stride(L) apart). */
static inline void normalised_lanes(const Mlp *mlp, int block, const float *pre, int64_t length, int64_t start,
                                    vf *restrict x) {
  int width = mlp->widths[block];
  int64_t stride = pre_stride(length);
  for (int c = 0; c < width; c++)
    x[c] = relu_lanes(*(const vf *)(pre + c * stride + start) * mlp->scale[block][c] + mlp->shift[block][c]);
}

/* Float64 vectors of half the float lanes; widen_lanes adds a float vector's two halves in
 * float64 (block_pass_fixed: per-chunk sums in float32, running totals in float64). */
typedef double vd __attribute__((vector_size(VL * 4), aligned(8)));
typedef float vh __attribute__((vector_size(VL * 2), aligned(4)));

static inline vd widen_lanes(vf value) {
  vh low, high;
  memcpy(&low, &value, sizeof(low));
  memcpy(&high, (const char *)&value + sizeof(low), sizeof(high));
  return __builtin_convertvector(low, vd) + __builtin_convertvector(high, vd);
}

/* Block `block`'s GroupNorm(1) as scale and shift per channel, from the float64 sum and sum
 * of squares of its pre-activations over `count` entries. */
static void set_normalisation(Mlp *mlp, int block, double sum, double sum_sq, double count) {
  double mean = sum / count;
  double variance = sum_sq / count - mean * mean;
  if (variance < 0.0) variance = 0.0;
  double inv_std = 1.0 / sqrt(variance + mlp->eps[block]);
  for (int o = 0; o < mlp->widths[block]; o++) {
    double scale = (double)mlp->gammas[block][o] * inv_std;
    mlp->scale[block][o] = (float)scale;
    mlp->shift[block][o] = (float)((double)mlp->betas[block][o] - scale * mean);
  }
}

/*
 * One block's pass over the cloud: its pre-activations from the input (block 0) or from
 * the previous block's stored ones, written to `pre` in place, and their float64 sum and
 * sum of squares. Inlined with constant widths (see block_pass) so that the loops unroll and
 * the accumulators stay in registers.
 */
static inline __attribute__((always_inline)) void block_pass_fixed(const Mlp *mlp, int block, int width, int in_width,
                                                                  const float *restrict input, float *pre,
                                                                  int64_t length, double *sum, double *sum_sq) {
  vf x[MAX_WIDTH], values[MAX_WIDTH];
  vd total = {0}, total_sq = {0};
  int64_t stride = pre_stride(length);
  const float *weight = mlp->weights[block], *bias = mlp->biases[block];
  for (int64_t start = 0; start < length; start += VL) {
    if (block == 0)
      load_interleaved(input, in_width, start, x);
    else
      for (int c = 0; c < in_width; c++)
        x[c] = relu_lanes(*(const vf *)(pre + c * stride + start) * mlp->scale[block - 1][c] +
                          mlp->shift[block - 1][c]);
    linear_fixed(weight, bias, width, in_width, x, values);
    vf lane_sum = {0}, lane_sq = {0};
    for (int o = 0; o < width; o++) {
      *(vf *)(pre + o * stride + start) = values[o];
      lane_sum += values[o];
      lane_sq += values[o] * values[o];
    }
    total += widen_lanes(lane_sum);
    total_sq += widen_lanes(lane_sq);
  }
  *sum = 0.0;
  *sum_sq = 0.0;
  for (int lane = 0; lane < VL / 2; lane++) {
    *sum += total[lane];
    *sum_sq += total_sq[lane];
  }
}

static void block_pass(const Mlp *mlp, int block, const float *restrict input, float *pre, int64_t length,
                       double *sum, double *sum_sq) {
  int width = mlp->widths[block];
  int in_width = block == 0 ? mlp->in_width : mlp->widths[block - 1];
#define BLOCK_CASE(W, I)                                                          \
  if (width == (W) && in_width == (I)) {                                         \
    block_pass_fixed(mlp, block, W, I, input, pre, length, sum, sum_sq);         \
    return;                                                                      \
  }
  BLOCK_CASE(8, 3) BLOCK_CASE(8, 8) BLOCK_CASE(16, 8) BLOCK_CASE(16, 1) BLOCK_CASE(8, 16)
  BLOCK_CASE(16, 16) BLOCK_CASE(16, 3) BLOCK_CASE(8, 1)
#undef BLOCK_CASE
  block_pass_fixed(mlp, block, width, in_width, input, pre, length, sum, sum_sq);
}

/*
 * Runs every block over the cloud (see Mlp): afterwards `pre` (MAX_WIDTH rows pre_stride(L)
 * apart, channels-first) holds the last block's pre-activations and mlp->scale/shift every
 * block's normalisation.
 */
static void mlp_normalise(Mlp *mlp, const float *restrict input, int64_t length, float *pre) {
  for (int block = 0; block < mlp->depth; block++) {
    double sum, sum_sq;
    block_pass(mlp, block, input, pre, length, &sum, &sum_sq);
    set_normalisation(mlp, block, sum, sum_sq, (double)length * mlp->widths[block]);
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

/* sigmoid(x) = 1 / (1 + exp(-x)), from e = exp(-|x|) (clamped at exp(-80)) so that the
 * exponential stays in exp_lanes' range: 1 / (1 + e) for x >= 0, e / (1 + e) below. */
static inline vf sigmoid_lanes(vf x) {
  const vf zero = {0};
  const vf one = zero + 1.0f;
  const vf floor_value = zero + -80.0f;
  const vi sign_bit = (vi){0} + INT32_MIN;
  vf negative_abs = (vf)((vi)x | sign_bit);
  vi keep = negative_abs > floor_value;
  negative_abs = (vf)(((vi)negative_abs & keep) | ((vi)floor_value & ~keep));
  vf e = exp_lanes(negative_abs);
  vf positive = one / (one + e);
  vi non_negative = x >= zero;
  return (vf)(((vi)positive & non_negative) | ((vi)(e * positive) & ~non_negative));
}

/*
 * PointConv per-neighbour weights: weight_net(relative) * sigmoid(density_net(density)).
 *
 * The weight net is `wn_depth` Linear -> GroupNorm(1) -> ReLU blocks on the (L, 3) relative
 * coordinates (neighbour-major, as group_geometry writes them), its last width WEIGHT_OUT;
 * the density net is `dn_depth` such blocks on the (L) scalar densities followed by
 * Linear(width, 1) and a sigmoid. GroupNorm statistics are over all L x C pre-activations
 * of the cloud (float64 sums). `work` holds 2 MAX_WIDTH (L + 64) floats. Output
 * (L, WEIGHT_OUT), neighbour-major (the layout combine reads). Returns 0, or -1 on
 * unsupported sizes.
 */
int neighbour_weights(const float *restrict relative, const float *restrict density, int64_t length,
                      int wn_depth, const int *wn_widths, const float *const *wn_weights,
                      const float *const *wn_biases, const float *const *wn_gammas, const float *const *wn_betas,
                      const double *wn_eps, int dn_depth, const int *dn_widths, const float *const *dn_weights,
                      const float *const *dn_biases, const float *const *dn_gammas, const float *const *dn_betas,
                      const double *dn_eps, const float *restrict dn_out_weight, float dn_out_bias,
                      float *restrict work, float *restrict out) {
  Mlp wn, dn;
  if (mlp_init(&wn, wn_depth, 3, wn_widths, wn_weights, wn_biases, wn_gammas, wn_betas, wn_eps) ||
      mlp_init(&dn, dn_depth, 1, dn_widths, dn_weights, dn_biases, dn_gammas, dn_betas, dn_eps) ||
      wn_widths[wn_depth - 1] != WEIGHT_OUT || length < 1 || length % VL)
    return -1;
  float *wn_pre = work, *dn_pre = work + MAX_WIDTH * pre_stride(length);
  mlp_normalise(&wn, relative, length, wn_pre);
  mlp_normalise(&dn, density, length, dn_pre);
  int dn_width = dn_widths[dn_depth - 1];
  vf hidden[MAX_WIDTH], weights[WEIGHT_OUT];
  for (int64_t start = 0; start < length; start += VL) {
    normalised_lanes(&dn, dn_depth - 1, dn_pre, length, start, hidden);
    vf logit = dn_out_bias + (vf){0};
    for (int i = 0; i < dn_width; i++) logit += dn_out_weight[i] * hidden[i];
    vf scale = sigmoid_lanes(logit);
    normalised_lanes(&wn, wn_depth - 1, wn_pre, length, start, weights);
    for (int o = 0; o < WEIGHT_OUT; o++) weights[o] *= scale;
    float *target = out + start * WEIGHT_OUT; /* neighbour-major: (L, WEIGHT_OUT) */
    for (int lane = 0; lane < VL; lane++)
      for (int o = 0; o < WEIGHT_OUT; o++) target[lane * WEIGHT_OUT + o] = weights[o][lane];
  }
  return 0;
}

/* ---- Weighted neighbour sum ---------------------------------------------------------- */

/*
 * Register tile of the per-centroid product out (W x C) = weights^T (W x K) . grouped (K x C):
 * `tile` weight columns from `first` times the `vectors` (1 or 2) vectors of channels from
 * `column` that `grouped` holds (K x vectors VL, gathered for this block of channels), summed
 * over the K neighbours. Inlined with constant `tile` and `vectors` so that the accumulators
 * stay in registers (at most 12 of AVX2's 16, 16 of AVX-512's 32).
 */
static inline __attribute__((always_inline)) void combine_tile(const float *restrict grouped,
                                                              const float *restrict weight_rows, int64_t group_size,
                                                              int64_t channels, int first, int tile, int vectors,
                                                              int64_t column, float *restrict out) {
  vf acc[16][2];
  for (int i = 0; i < tile; i++)
    for (int v = 0; v < vectors; v++) acc[i][v] = (vf){0};
  for (int64_t k = 0; k < group_size; k++) {
    vf row[2];
    for (int v = 0; v < vectors; v++) row[v] = *(const vf *)(grouped + (k * vectors + v) * VL);
    const float *w = weight_rows + k * WEIGHT_OUT + first;
    for (int i = 0; i < tile; i++)
      for (int v = 0; v < vectors; v++) acc[i][v] += w[i] * row[v];
  }
  for (int i = 0; i < tile; i++)
    for (int v = 0; v < vectors; v++) *(vf *)(out + (first + i) * channels + column + v * VL) = acc[i][v];
}

/* One centroid's block of `vectors` (1 or 2, a constant after inlining) vectors of channels
 * from `column`: gathers the shifted, rectified neighbours into `grouped`, then the tiles. */
static inline __attribute__((always_inline)) void combine_block(const float *restrict points,
                                                               const float *restrict centroid_shift,
                                                               const int64_t *restrict neighbours,
                                                               const float *restrict weight_rows, int64_t group_size,
                                                               int64_t channels, int64_t column, int vectors,
                                                               float *restrict grouped, float *restrict target) {
  vf shift_lanes[2];
  for (int v = 0; v < vectors; v++) shift_lanes[v] = *(const vf *)(centroid_shift + column + v * VL);
  for (int64_t k = 0; k < group_size; k++) {
    const float *row = points + neighbours[k] * channels + column;
    for (int v = 0; v < vectors; v++)
      *(vf *)(grouped + (k * vectors + v) * VL) = relu_lanes(*(const vf *)(row + v * VL) + shift_lanes[v]);
  }
#if VL == 16
  if (vectors == 2) {
    combine_tile(grouped, weight_rows, group_size, channels, 0, 8, 2, column, target);
    combine_tile(grouped, weight_rows, group_size, channels, 8, 8, 2, column, target);
  } else {
    combine_tile(grouped, weight_rows, group_size, channels, 0, 16, 1, column, target);
  }
#else
  if (vectors == 2) {
    combine_tile(grouped, weight_rows, group_size, channels, 0, 6, 2, column, target);
    combine_tile(grouped, weight_rows, group_size, channels, 6, 6, 2, column, target);
    combine_tile(grouped, weight_rows, group_size, channels, 12, 4, 2, column, target);
  } else {
    combine_tile(grouped, weight_rows, group_size, channels, 0, 8, 1, column, target);
    combine_tile(grouped, weight_rows, group_size, channels, 8, 8, 1, column, target);
  }
#endif
}

/*
 * combined[s, w, c] = sum_k weights[s K + k, w] * relu(points[index[s, k], c] + shift[s, c]).
 * Per centroid and block of 2 VL channels (VL for a last odd block), the shifted and
 * rectified neighbours are gathered into a K x 2 VL block (4 KiB for K = 64 with AVX2: it
 * stays in the L1 cache), then multiplied by the centroid's weights in register tiles
 * (combine_tile). Requires channels % VL == 0 and W == 16. Returns 0, or -1 on unsupported
 * sizes or when the block cannot be allocated.
 */
int combine(const float *restrict points, const float *restrict shift, const int64_t *restrict index,
            const float *restrict weights, int64_t num_centroids, int64_t group_size, int64_t channels,
            float *restrict out) {
  if (channels % VL || group_size < 1) return -1;
  float *grouped = malloc((size_t)(group_size * 2 * VL) * sizeof(float));
  if (grouped == NULL) return -1;
  for (int64_t s = 0; s < num_centroids; s++) {
    const int64_t *neighbours = index + s * group_size;
    const float *weight_rows = weights + s * group_size * WEIGHT_OUT;
    float *target = out + s * WEIGHT_OUT * channels;
    const float *centroid_shift = shift + s * channels;
    int64_t column = 0;
    for (; column + 2 * VL <= channels; column += 2 * VL)
      combine_block(points, centroid_shift, neighbours, weight_rows, group_size, channels, column, 2, grouped, target);
    if (column < channels)
      combine_block(points, centroid_shift, neighbours, weight_rows, group_size, channels, column, 1, grouped, target);
  }
  free(grouped);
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

/* ---- Farthest point sampling ------------------------------------------------------------ */

static inline vf select_lanes(vi mask, vf when_set, vf otherwise) {
  return (vf)(((vi)when_set & mask) | ((vi)otherwise & ~mask));
}

/*
 * Farthest point sampling of one (N, 3) cloud from index `start`: out[0] = start, then each
 * next index is the point whose squared distance to the nearest chosen point is largest,
 * the lowest such index on ties; a chosen point is never chosen again (its distance is set
 * to -inf). Distances are ((dx dx + dy dy) + dz dz) in float32 without fused multiply-adds:
 * the arithmetic and tie rule of the NumPy loop in defgoal_sys/ops/farthest_point_sample.py,
 * so the indices are the same. `work` holds 4 (N rounded up to VL) floats. Requires
 * 1 <= k <= N, 0 <= start < N and no NaN. Returns 0, or -1 on bad sizes.
 */
__attribute__((optimize("fp-contract=off"))) int farthest_point_sample(const float *restrict points,
                                                                       int64_t num_points, int64_t k,
                                                                       int64_t start, float *restrict work,
                                                                       int64_t *restrict out) {
  if (k < 1 || k > num_points || start < 0 || start >= num_points || num_points > INT32_MAX) return -1;
  int64_t padded = (num_points + VL - 1) / VL * VL;
  float *xs = work, *ys = work + padded, *zs = work + 2 * padded, *nearest = work + 3 * padded;
  for (int64_t i = 0; i < num_points; i++) {
    xs[i] = points[3 * i];
    ys[i] = points[3 * i + 1];
    zs[i] = points[3 * i + 2];
    nearest[i] = INFINITY;
  }
  for (int64_t i = num_points; i < padded; i++) {
    xs[i] = ys[i] = zs[i] = 0.0f;
    nearest[i] = -INFINITY; /* padding: never the farthest */
  }
  vi lane_ids;
  for (int lane = 0; lane < VL; lane++) lane_ids[lane] = lane;
  const vf lowest = (vf){0} - INFINITY;
  int64_t current = start;
  out[0] = start;
  for (int64_t step = 1; step < k; step++) {
    nearest[current] = -INFINITY;
    const float cx = xs[current], cy = ys[current], cz = zs[current];
    vf top = lowest;
    vi top_index = {0};
    for (int64_t j = 0; j < padded; j += VL) {
      vf dx = *(const vf *)(xs + j) - cx;
      vf dy = *(const vf *)(ys + j) - cy;
      vf dz = *(const vf *)(zs + j) - cz;
      vf distance = dx * dx;
      distance = distance + dy * dy;
      distance = distance + dz * dz;
      vf value = *(const vf *)(nearest + j);
      value = select_lanes(distance < value, distance, value);
      *(vf *)(nearest + j) = value;
      vi farther = value > top;
      top = select_lanes(farther, value, top);
      top_index = (top_index & ~farther) | ((lane_ids + (int32_t)j) & farther);
    }
    float best = -INFINITY;
    int32_t best_index = INT32_MAX;
    for (int lane = 0; lane < VL; lane++)
      if (top[lane] > best || (top[lane] == best && top_index[lane] < best_index)) {
        best = top[lane];
        best_index = top_index[lane];
      }
    current = best_index;
    out[step] = current;
  }
  return 0;
}
