/*
 * Compiled inner loops of the PointConv inference fast path (defgoal_sys.nets.pointconv).
 *
 * Plain C with GCC vector extensions (VL float lanes: 16 with AVX-512, else 8); no Python
 * or torch headers. The entry points are declared in pointconv_kernels.h; pointconv_ops.cpp
 * registers them as torch operators (it checks the tensors and passes their contiguous
 * float32 / int64 buffers), and defgoal_sys/nets/native/__init__.py builds both into one
 * library per ISA level with the system C and C++ compilers. Every function computes a
 * value the torch implementation also computes; tests compare the two.
 *
 * Shapes (one cloud, row-major, contiguous):
 *   knn_select:        rows (S, N) -> index (S, k)
 *   neighbour_weights: relative (L, 3), density (L) -> weights (L, W), L = S K, L % 16 == 0
 *   combine:           points (N, C), shift (S, C), index (S, K), weights (L, W) -> (S, W, C)
 *   group_statistics:  points (N, C), offsets (S, C), index (S, K) -> sum, sum of squares
 *   inverse_density:   rows (R, M) -> (R)
 *   group_geometry:    xyz (N, 3), new_xyz (S, 3), index (S, K) -> relative (S, K, 3), (S, K)
 *   farthest_point_sample: points (N, 3) -> index (k)
 *   sq_distances:      centred (N, 3) -> (N, N)
 * and the fused steps the fast path calls (one per layer step and cloud; see the section
 * at the end): layer_grouping, group_all_grouping, layer_features, group_all_features,
 * aggregate_norm_relu.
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

#include "pointconv_kernels.h"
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
/* MlpArguments (the parameters) is declared in pointconv_kernels.h. */

typedef struct {
  MlpArguments net;
  int in_width;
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
  if (channels == 3) {
    /* Three vectors hold the lanes' 3 VL interleaved floats; each channel is picked out by
     * two two-input shuffles (lane l takes float 3 l + c): 4x fewer instructions than one
     * load and insert per float. */
    vf part[3];
    memcpy(part, source + 3 * start, sizeof(part));
    for (int c = 0; c < 3; c++) {
      vi from_first, from_last;
      for (int lane = 0; lane < VL; lane++) {
        int position = 3 * lane + c;
        from_first[lane] = position < 2 * VL ? position : 0;
        from_last[lane] = position < 2 * VL ? lane : VL + position - 2 * VL;
      }
      x[c] = __builtin_shuffle(__builtin_shuffle(part[0], part[1], from_first), part[2], from_last);
    }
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
  int width = mlp->net.widths[block];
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
  double inv_std = 1.0 / sqrt(variance + mlp->net.eps[block]);
  for (int o = 0; o < mlp->net.widths[block]; o++) {
    double scale = (double)mlp->net.gammas[block][o] * inv_std;
    mlp->scale[block][o] = (float)scale;
    mlp->shift[block][o] = (float)((double)mlp->net.betas[block][o] - scale * mean);
  }
}

/*
 * One block's pass over the cloud: its pre-activations from the input (block 0), from block
 * 0 recomputed from a scalar input (block 1 when `scalar_first`: see mlp_normalise) or from
 * the previous block's stored ones, written to `pre` in place, and their float64 sum and sum
 * of squares. Inlined with constant widths (see block_pass) so that the loops unroll and the
 * accumulators stay in registers.
 */
static inline __attribute__((always_inline)) void block_pass_fixed(const Mlp *mlp, int block, int width, int in_width,
                                                                  int scalar_first, const float *restrict input,
                                                                  float *pre, int64_t length, double *sum,
                                                                  double *sum_sq) {
  vf x[MAX_WIDTH], values[MAX_WIDTH];
  vd total = {0}, total_sq = {0};
  int64_t stride = pre_stride(length);
  const float *weight = mlp->net.weights[block], *bias = mlp->net.biases[block];
  for (int64_t start = 0; start < length; start += VL) {
    if (block == 0) {
      load_interleaved(input, in_width, start, x);
    } else if (scalar_first) {
      const vf u = *(const vf *)(input + start);
      for (int c = 0; c < in_width; c++)
        x[c] = relu_lanes((u * mlp->net.weights[0][c] + mlp->net.biases[0][c]) * mlp->scale[0][c] +
                          mlp->shift[0][c]);
    } else {
      for (int c = 0; c < in_width; c++)
        x[c] = relu_lanes(*(const vf *)(pre + c * stride + start) * mlp->scale[block - 1][c] +
                          mlp->shift[block - 1][c]);
    }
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

static void block_pass(const Mlp *mlp, int block, int scalar_first, const float *restrict input, float *pre,
                       int64_t length, double *sum, double *sum_sq) {
  int width = mlp->net.widths[block];
  int in_width = block == 0 ? mlp->in_width : mlp->net.widths[block - 1];
#define BLOCK_CASE(W, I, F)                                                            \
  if (width == (W) && in_width == (I) && scalar_first == (F)) {                       \
    block_pass_fixed(mlp, block, W, I, F, input, pre, length, sum, sum_sq);            \
    return;                                                                            \
  }
  /* The shipped nets: weight net 3 -> 8 -> 8 -> 16, density net 1 -> 16 -> 8. */
  BLOCK_CASE(8, 3, 0) BLOCK_CASE(8, 8, 0) BLOCK_CASE(16, 8, 0) BLOCK_CASE(8, 16, 1)
  BLOCK_CASE(16, 16, 0) BLOCK_CASE(16, 3, 0) BLOCK_CASE(8, 1, 0) BLOCK_CASE(16, 1, 0)
#undef BLOCK_CASE
  block_pass_fixed(mlp, block, width, in_width, scalar_first, input, pre, length, sum, sum_sq);
}

/*
 * Block 0's float64 sum and sum of squares over a scalar input u (L values) in closed form,
 * z_o = w_o u + b_o: sum z = sum_o (w_o S1 + L b_o), sum z^2 = sum_o (w_o^2 S2 + 2 w_o b_o S1 +
 * L b_o^2) with S1 = sum u, S2 = sum u^2 (as the torch fast path's scalar-input block).
 */
static void scalar_block_sums(const Mlp *mlp, const float *restrict input, int64_t length, double *sum,
                              double *sum_sq) {
  vd first = {0}, second = {0};
  for (int64_t start = 0; start < length; start += VL) {
    const vf u = *(const vf *)(input + start);
    first += widen_lanes(u);
    second += widen_lanes(u * u);
  }
  double s1 = 0.0, s2 = 0.0;
  for (int lane = 0; lane < VL / 2; lane++) {
    s1 += first[lane];
    s2 += second[lane];
  }
  *sum = 0.0;
  *sum_sq = 0.0;
  for (int o = 0; o < mlp->net.widths[0]; o++) {
    const double w = mlp->net.weights[0][o], b = mlp->net.biases[0][o];
    *sum += w * s1 + (double)length * b;
    *sum_sq += w * w * s2 + 2.0 * w * b * s1 + (double)length * b * b;
  }
}

/*
 * Runs every block over the cloud (see Mlp): afterwards `pre` (MAX_WIDTH rows pre_stride(L)
 * apart, channels-first) holds the last block's pre-activations and mlp->scale/shift every
 * block's normalisation.
 */
static void mlp_normalise(Mlp *mlp, const float *restrict input, int64_t length, float *pre) {
  /* A scalar input's first block (the density net's) is never stored: its statistics follow
   * in closed form and block 1 recomputes it (a few multiply-adds per lane cost less than
   * writing and reading its rows). */
  const int scalar_first = mlp->in_width == 1 && mlp->net.depth > 1;
  for (int block = 0; block < mlp->net.depth; block++) {
    double sum, sum_sq;
    if (block == 0 && scalar_first)
      scalar_block_sums(mlp, input, length, &sum, &sum_sq);
    else
      block_pass(mlp, block, block == 1 && scalar_first, input, pre, length, &sum, &sum_sq);
    set_normalisation(mlp, block, sum, sum_sq, (double)length * mlp->net.widths[block]);
  }
}

static int mlp_init(Mlp *mlp, int depth, int in_width, const int *widths, const float *const *weights,
                    const float *const *biases, const float *const *gammas, const float *const *betas,
                    const double *eps) {
  if (depth < 1 || depth > 4 || in_width < 1 || in_width > MAX_WIDTH) return -1;
  for (int block = 0; block < depth; block++)
    if (widths[block] < 1 || widths[block] > MAX_WIDTH) return -1;
  mlp->net = (MlpArguments){depth, widths, weights, biases, gammas, betas, eps};
  mlp->in_width = in_width;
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

/* ---- Squared distances ------------------------------------------------------------------ */

/*
 * out (N, N) = max(|a_i|^2 + |a_j|^2 - 2 a_i . a_j, 0) for the N points `centred` (N, 3)
 * (already centred on their mean), in the float operations of the torch path there
 * (defgoal_sys.nets.pointconv._pairwise_sq_distances_chunked): |a|^2 = (x x + y y) + z z
 * rounded after every operation, the norms' sum rounded, the dot product as MKL's sgemm
 * computes a K = 3 product on AVX-512 (z z' + (y y' + x x'), fused multiply-adds) and one
 * rounding for the sum with -2 times it. On the AVX-512 machine measured every entry equals
 * the torch matrix bit for bit; where the BLAS rounds the product differently they differ
 * by an ulp. `work` holds 4 (N rounded up to VL) floats. Returns 0, or -1 on bad sizes.
 */
__attribute__((optimize("fp-contract=off"))) int sq_distances(const float *restrict centred, int64_t num_points,
                                                              float *restrict work, float *restrict out) {
  if (num_points < 1) return -1;
  int64_t padded = (num_points + VL - 1) / VL * VL;
  float *xs = work, *ys = work + padded, *zs = work + 2 * padded, *norms = work + 3 * padded;
  for (int64_t i = 0; i < padded; i++) {
    float x = i < num_points ? centred[3 * i] : 0.0f, y = i < num_points ? centred[3 * i + 1] : 0.0f;
    float z = i < num_points ? centred[3 * i + 2] : 0.0f;
    xs[i] = x;
    ys[i] = y;
    zs[i] = z;
    float xx = x * x, yy = y * y, zz = z * z;
    float partial = xx + yy;
    norms[i] = partial + zz;
  }
  const int64_t full = num_points / VL * VL;
  const vf zero = {0};
  for (int64_t i = 0; i < num_points; i++) {
    const float xi = xs[i], yi = ys[i], zi = zs[i], ni = norms[i];
    float *row = out + i * num_points;
    int64_t j = 0;
    for (; j < full; j += VL) {
      vf product = *(const vf *)(xs + j) * xi;
      vf dot, base, value;
#if defined(__FMA__) || defined(__AVX512F__)
      for (int lane = 0; lane < VL; lane++) {
        dot[lane] = __builtin_fmaf(ys[j + lane], yi, product[lane]);
        dot[lane] = __builtin_fmaf(zs[j + lane], zi, dot[lane]);
      }
#else
      for (int lane = 0; lane < VL; lane++) dot[lane] = fmaf(zs[j + lane], zi, fmaf(ys[j + lane], yi, product[lane]));
#endif
      base = *(const vf *)(norms + j) + ni;
      dot = dot * -2.0f;
      value = base + dot;
      value = (vf)((vi)value & (value > zero));
      memcpy(row + j, &value, sizeof(value));
    }
    for (; j < num_points; j++) {
      float dot = fmaf(zs[j], zi, fmaf(ys[j], yi, xs[j] * xi));
      float value = (norms[j] + ni) + -2.0f * dot;
      row[j] = value > 0.0f ? value : 0.0f;
    }
  }
  return 0;
}

/* ---- Fused layer steps ------------------------------------------------------------------ */

/*
 * The fused entry points below run one PointConv layer's steps for one cloud in a single
 * call each (the steps above, in the order the torch fast path runs them), so that a layer
 * costs the inference path a few operator calls instead of some thirty torch and NumPy
 * operations. Their parameters arrive in one LayerParameters block, which pointconv_ops.cpp
 * fills from the layer's parameter tensors on every call.
 */

/* LayerParameters (a PointConv layer's parameters) is declared in pointconv_kernels.h. */

static int layer_neighbour_weights(const LayerParameters *p, const float *relative, const float *density,
                                   int64_t length, float *work, float *weights) {
  const MlpArguments *wn = &p->weight_net, *dn = &p->density_net;
  return neighbour_weights(relative, density, length, wn->depth, wn->widths, wn->weights, wn->biases, wn->gammas,
                           wn->betas, wn->eps, dn->depth, dn->widths, dn->weights, dn->biases, dn->gammas, dn->betas,
                           dn->eps, p->density_out_weight, p->density_out_bias, work, weights);
}

/* Per-channel GroupNorm(1) affine map y = scale x + shift from the mean and variance. */
static void norm_affine(const float *gamma, const float *beta, double eps, int64_t channels, double mean,
                        double variance, float *scale, float *shift) {
  double inv_std = 1.0 / sqrt((variance > 0.0 ? variance : 0.0) + eps);
  for (int64_t c = 0; c < channels; c++) {
    double factor = (double)gamma[c] * inv_std;
    scale[c] = (float)factor;
    shift[c] = (float)((double)beta[c] - factor * mean);
  }
}

/*
 * One layer's grouping (kNN layers): inverse densities of the N input points from their
 * squared distances `sq` (N, N) (inverse_density, factor = -1 / (2 h^2)); when npoint < N
 * the FPS centroids (centroid_index, new_xyz (S, 3)), their distance rows (centroid_rows
 * (S, N)) and the centroids' own distances (next_sq (S, S), for the next layer), else every
 * point in order (those four untouched); then the kNN groups (S, k) of the rows and each
 * group's relative coordinates (S, k, 3) and normalised densities (S, k) (group_geometry).
 * Copies are exact, so everything equals the separate kernels' results bit for bit.
 * `work` holds max(4 (N rounded up to VL), 2 (N + VL)) 32-bit words. Returns 0, or -1 on
 * bad sizes.
 */
int layer_grouping(const float *restrict sq, const float *restrict xyz, int64_t num_points, int64_t npoint, int64_t k,
                   float factor, void *restrict work, float *restrict inverse, int64_t *restrict centroid_index,
                   float *restrict new_xyz, float *restrict centroid_rows, float *restrict next_sq,
                   int64_t *restrict neighbour_index, float *restrict relative, float *restrict density_input) {
  if (num_points < 1 || npoint < 1 || npoint > num_points || k < 1 || k > num_points) return -1;
  if (inverse_density(sq, num_points, num_points, factor, inverse)) return -1;
  const float *rows = sq, *centres = xyz;
  if (npoint < num_points) {
    if (farthest_point_sample(xyz, num_points, npoint, 0, (float *)work, centroid_index)) return -1;
    for (int64_t s = 0; s < npoint; s++) {
      const int64_t chosen = centroid_index[s];
      memcpy(new_xyz + 3 * s, xyz + 3 * chosen, 3 * sizeof(float));
      memcpy(centroid_rows + s * num_points, sq + chosen * num_points, (size_t)num_points * sizeof(float));
    }
    for (int64_t s = 0; s < npoint; s++) {
      const float *row = centroid_rows + s * num_points;
      float *target = next_sq + s * npoint;
      for (int64_t t = 0; t < npoint; t++) target[t] = row[centroid_index[t]];
    }
    rows = centroid_rows;
    centres = new_xyz;
  }
  if (knn_select(rows, npoint, num_points, k, (uint32_t *)work, neighbour_index)) return -1;
  return group_geometry(xyz, centres, neighbour_index, inverse, npoint, k, relative, density_input);
}

/*
 * The group-all layer's grouping: inverse densities of the N points (as layer_grouping),
 * their mean (new_xyz (3), float64 sums), coordinates relative to it (N, 3) and densities
 * over their largest (N). Returns 0, or -1 on bad sizes.
 */
int group_all_grouping(const float *restrict sq, const float *restrict xyz, int64_t num_points, float factor,
                       float *restrict inverse, float *restrict new_xyz, float *restrict relative,
                       float *restrict density_input) {
  if (num_points < 1 || inverse_density(sq, num_points, num_points, factor, inverse)) return -1;
  double total[3] = {0.0, 0.0, 0.0};
  float largest = -INFINITY;
  for (int64_t i = 0; i < num_points; i++) {
    for (int d = 0; d < 3; d++) total[d] += xyz[3 * i + d];
    largest = inverse[i] > largest ? inverse[i] : largest;
  }
  for (int d = 0; d < 3; d++) new_xyz[d] = (float)(total[d] / (double)num_points);
  for (int64_t i = 0; i < num_points; i++) {
    for (int d = 0; d < 3; d++) relative[3 * i + d] = xyz[3 * i + d] - new_xyz[d];
    density_input[i] = inverse[i] / largest;
  }
  return 0;
}

/* The sum of a vector's lanes, in lane order. */
static inline float lane_total(vf lanes) {
  float total = 0.0f;
  for (int lane = 0; lane < VL; lane++) total += lanes[lane];
  return total;
}

/* Mean and variance of all R C entries of `values` (R, C), in two passes (float32 within a
 * row, float64 across rows): deviations from the float32 mean m, corrected by (mean - m)^2,
 * so that no large sum of squares cancels (as torch's layer_norm statistics). */
static void two_pass_moments(const float *restrict values, int64_t rows, int64_t channels, double *mean,
                             double *variance) {
  const double count = (double)rows * (double)channels;
  const int64_t full = channels / VL * VL;
  double total = 0.0;
  for (int64_t r = 0; r < rows; r++) {
    const float *row = values + r * channels;
    vf lanes = {0};
    for (int64_t c = 0; c < full; c += VL) lanes += *(const vf *)(row + c);
    float row_sum = lane_total(lanes);
    for (int64_t c = full; c < channels; c++) row_sum += row[c];
    total += row_sum;
  }
  const float centre = (float)(total / count);
  double deviations = 0.0;
  for (int64_t r = 0; r < rows; r++) {
    const float *row = values + r * channels;
    vf lanes = {0};
    for (int64_t c = 0; c < full; c += VL) {
      const vf deviation = *(const vf *)(row + c) - centre;
      lanes += deviation * deviation;
    }
    float row_sq = lane_total(lanes);
    for (int64_t c = full; c < channels; c++) row_sq += (row[c] - centre) * (row[c] - centre);
    deviations += row_sq;
  }
  *mean = total / count;
  *variance = deviations / count - (*mean - centre) * (*mean - centre);
}

/*
 * Register tile of the first Linear, out[j, c] = bias[c] + sum_i input[j, i] weight[i, c]:
 * `rows` points from `row` times `vectors` vectors of channels from `column`. Inlined with
 * constant `rows` and `vectors` so that the accumulators stay in registers.
 */
static inline __attribute__((always_inline)) void first_linear_tile(const LayerParameters *restrict p,
                                                                   const float *restrict input, int64_t row,
                                                                   int64_t column, int rows, int vectors,
                                                                   float *restrict out) {
  const int64_t channels = p->channels, in_width = p->in_channels;
  vf acc[6][4];
  for (int r = 0; r < rows; r++)
    for (int v = 0; v < vectors; v++) acc[r][v] = *(const vf *)(p->first_bias + column + v * VL);
  for (int64_t i = 0; i < in_width; i++) {
    vf weight[4];
    for (int v = 0; v < vectors; v++) weight[v] = *(const vf *)(p->first_weight + i * channels + column + v * VL);
    for (int r = 0; r < rows; r++) {
      const float value = input[(row + r) * in_width + i];
      for (int v = 0; v < vectors; v++) acc[r][v] += value * weight[v];
    }
  }
  for (int r = 0; r < rows; r++)
    for (int v = 0; v < vectors; v++) *(vf *)(out + (row + r) * channels + column + v * VL) = acc[r][v];
}

/*
 * The first Linear for every point, out (N, C1) = input (N, 3 + C_in) W^T + b (C1 % VL == 0):
 * columns in blocks of 4 vectors, points in register tiles of FIRST_ROWS (6 with AVX-512's
 * 32 registers: 24 accumulators, 4 weight vectors and a broadcast; 2 with AVX2's 16), the
 * remaining points and channels one point at a time.
 */
#if VL == 16
#define FIRST_ROWS 6
#else
#define FIRST_ROWS 2
#endif
static void first_linear_rows(const LayerParameters *restrict p, const float *restrict input, int64_t num_points,
                              float *restrict out) {
  const int64_t channels = p->channels;
  for (int64_t column = 0; column < channels; column += 4 * VL) {
    const int64_t left = (channels - column) / VL;
    const int vectors = (int)(left < 4 ? left : 4);
    int64_t row = 0;
    if (vectors == 4)
      for (; row + FIRST_ROWS <= num_points; row += FIRST_ROWS)
        first_linear_tile(p, input, row, column, FIRST_ROWS, 4, out);
    for (; row < num_points; row++) first_linear_tile(p, input, row, column, 1, vectors, out);
  }
}
#undef FIRST_ROWS

/* q[c] = W_xyz[c] . centre for the C1 channels (the centroid term of the first Linear). */
static inline void centroid_term(const LayerParameters *p, const float *centre, float *q) {
  const float *wx = p->xyz_weight, *wy = wx + p->channels, *wz = wy + p->channels;
  for (int64_t c = 0; c < p->channels; c++) q[c] = wx[c] * centre[0] + wy[c] * centre[1] + wz[c] * centre[2];
}

/*
 * Sum and sum of squares of X = P[index[s, k]] - Q_s over all s, k, c (the first GroupNorm's
 * statistics) in closed form, without gathering C channels per neighbour: with n_j the
 * neighbour count of point j, Q_s = W_xyz c_s and Y_j = W_xyz^T P_j (3 values),
 *   sum X   = sum_j n_j sum_c P_jc - K sum_s sum_c Q_sc
 *   sum X^2 = sum_j n_j |P_j|^2 - 2 sum_s c_s . (sum_k Y_index[s, k]) + K sum_s |Q_s|^2
 * (float32 within a row, float64 across rows and centroids; the torch path's closed form).
 * Returns 0, or -1 when the index buffer cannot be counted (an index outside [0, N)).
 */
static int first_layer_sums(const LayerParameters *restrict p, const float *restrict points, int64_t num_points,
                            const float *restrict new_xyz, const float *restrict q, const int64_t *restrict index,
                            int64_t num_centroids, int64_t group_size, double *restrict sums) {
  const int64_t channels = p->channels;
  double *per_point = malloc((size_t)num_points * 4 * sizeof(double)); /* n_j, then Y_j (3) */
  if (per_point == NULL) return -1;
  for (int64_t j = 0; j < num_points; j++) per_point[4 * j] = 0.0;
  for (int64_t e = 0; e < num_centroids * group_size; e++) {
    if (index[e] < 0 || index[e] >= num_points) {
      free(per_point);
      return -1;
    }
    per_point[4 * index[e]] += 1.0;
  }
  double sum = 0.0, sum_sq = 0.0;
  const float *wx = p->xyz_weight, *wy = wx + channels, *wz = wy + channels;
  for (int64_t j = 0; j < num_points; j++) {
    const float *row = points + j * channels; /* channels % VL == 0 (layer_features checks) */
    vf y0 = {0}, y1 = {0}, y2 = {0}, row_sum = {0}, row_sq = {0};
    for (int64_t c = 0; c < channels; c += VL) {
      const vf value = *(const vf *)(row + c);
      y0 += *(const vf *)(wx + c) * value;
      y1 += *(const vf *)(wy + c) * value;
      y2 += *(const vf *)(wz + c) * value;
      row_sum += value;
      row_sq += value * value;
    }
    double *entry = per_point + 4 * j;
    entry[1] = lane_total(y0);
    entry[2] = lane_total(y1);
    entry[3] = lane_total(y2);
    sum += entry[0] * lane_total(row_sum);
    sum_sq += entry[0] * lane_total(row_sq);
  }
  double cross = 0.0, centre_sum = 0.0, centre_sq = 0.0;
  for (int64_t s = 0; s < num_centroids; s++) {
    const int64_t *neighbours = index + s * group_size;
    double y0 = 0.0, y1 = 0.0, y2 = 0.0;
    for (int64_t k = 0; k < group_size; k++) {
      const double *entry = per_point + 4 * neighbours[k];
      y0 += entry[1];
      y1 += entry[2];
      y2 += entry[3];
    }
    const float *centre = new_xyz + 3 * s;
    cross += centre[0] * y0 + centre[1] * y1 + centre[2] * y2;
    vf q_sum = {0}, q_sq = {0};
    for (int64_t c = 0; c < channels; c += VL) {
      const vf value = *(const vf *)(q + s * channels + c);
      q_sum += value;
      q_sq += value * value;
    }
    centre_sum += lane_total(q_sum);
    centre_sq += lane_total(q_sq);
  }
  free(per_point);
  sums[0] = sum - (double)group_size * centre_sum;
  sums[1] = sum_sq - 2.0 * cross + (double)group_size * centre_sq;
  return 0;
}

/*
 * A kNN layer's combined features for one cloud: the first Linear per input point, `points`
 * (N, C1) = W [x_j, f_j] + b from `input` (N, 3 + C_in) (first_linear_rows; scaled in place
 * below), the weight and density nets
 * (neighbour_weights, into `weights` (L, 16), L = S K), the centroid terms Q (S, C1), the
 * first GroupNorm's statistics of X = P[index] - Q (first_layer_sums) and its affine map,
 * folded as P <- scale P and shift_s = shift - scale Q_s, then out (S, 16, C1) = combine.
 * `work` holds neighbour_weights_work floats (it may be `out`'s memory: it is dead before
 * combine writes), `centre_work` 2 S C1 floats. Requires C1 % VL == 0. Returns 0, or -1
 * on unsupported sizes.
 */
int layer_features(const LayerParameters *restrict p, const float *restrict input, float *restrict points,
                   int64_t num_points, const float *restrict new_xyz, const int64_t *restrict index, int64_t num_centroids,
                   int64_t group_size, const float *restrict relative, const float *restrict density, float *work,
                   float *restrict centre_work, float *restrict weights, float *out) {
  const int64_t channels = p->channels;
  if (channels < 1 || channels % VL || num_points < 1 || num_centroids < 1 || group_size < 1) return -1;
  first_linear_rows(p, input, num_points, points);
  if (layer_neighbour_weights(p, relative, density, num_centroids * group_size, work, weights)) return -1;
  float *q = centre_work, *shift = centre_work + num_centroids * channels;
  for (int64_t s = 0; s < num_centroids; s++) centroid_term(p, new_xyz + 3 * s, q + s * channels);
  double sums[2];
  if (first_layer_sums(p, points, num_points, new_xyz, q, index, num_centroids, group_size, sums)) return -1;
  float scale[channels], offset[channels];
  const double count = (double)num_centroids * (double)group_size * (double)channels;
  const double mean = sums[0] / count;
  norm_affine(p->first_gamma, p->first_beta, p->first_eps, channels, mean, sums[1] / count - mean * mean, scale,
              offset);
  for (int64_t i = 0; i < num_points; i++)
    for (int64_t c = 0; c < channels; c++) points[i * channels + c] *= scale[c];
  for (int64_t s = 0; s < num_centroids; s++)
    for (int64_t c = 0; c < channels; c++) shift[s * channels + c] = offset[c] - q[s * channels + c] * scale[c];
  return combine(points, shift, index, weights, num_centroids, group_size, channels, out);
}

/*
 * The group-all layer's combined features for one cloud: `points` (N, C1) = W [x_j, f_j] + b
 * from `input` (N, 3 + C_in) (first_linear_rows) becomes relu(GroupNorm(1)(P - q)) in place (q the mean's centroid term, statistics over
 * all N C1 entries, two_pass_moments), the weight and density nets give `weights` (N, 16), and
 * out (16, C1) = weights^T . points. `work` holds neighbour_weights_work floats. Requires
 * N % VL == 0 and C1 % VL == 0. Returns 0, or -1 on unsupported sizes.
 */
int group_all_features(const LayerParameters *restrict p, const float *restrict input, float *restrict points,
                       int64_t num_points, const float *restrict new_xyz, const float *restrict relative,
                       const float *restrict density, float *restrict work, float *restrict weights,
                       float *restrict out) {
  const int64_t channels = p->channels;
  if (channels < 1 || channels % VL || num_points < 1) return -1;
  first_linear_rows(p, input, num_points, points);
  if (layer_neighbour_weights(p, relative, density, num_points, work, weights)) return -1;
  float q[channels], scale[channels], offset[channels];
  centroid_term(p, new_xyz, q);
  for (int64_t i = 0; i < num_points; i++)
    for (int64_t c = 0; c < channels; c++) points[i * channels + c] -= q[c];
  double mean, variance;
  two_pass_moments(points, num_points, channels, &mean, &variance);
  norm_affine(p->first_gamma, p->first_beta, p->first_eps, channels, mean, variance, scale, offset);
  for (int64_t c = 0; c < channels; c++)
    for (int w = 0; w < WEIGHT_OUT; w++) out[w * channels + c] = 0.0f;
  for (int64_t i = 0; i < num_points; i++) {
    float *row = points + i * channels;
    for (int64_t c = 0; c < channels; c++) {
      float value = row[c] * scale[c] + offset[c];
      row[c] = value > 0.0f ? value : 0.0f;
    }
    const float *w = weights + i * WEIGHT_OUT;
    for (int o = 0; o < WEIGHT_OUT; o++) {
      float *target = out + o * channels;
      const float factor = w[o];
      for (int64_t c = 0; c < channels; c++) target[c] += factor * row[c];
    }
  }
  return 0;
}

/*
 * The aggregate block's GroupNorm(1) and ReLU in place on `values` (R, C_out): statistics
 * over all R C_out entries (two_pass_moments), then relu(gamma_c (v - mean) / sigma + beta_c).
 * Returns 0, or -1 on bad sizes.
 */
int aggregate_norm_relu(const LayerParameters *restrict p, float *restrict values, int64_t rows) {
  const int64_t channels = p->out_channels;
  if (rows < 1 || channels < 1) return -1;
  double mean, variance;
  two_pass_moments(values, rows, channels, &mean, &variance);
  float scale[channels], offset[channels];
  norm_affine(p->aggregate_gamma, p->aggregate_beta, p->aggregate_eps, channels, mean, variance, scale, offset);
  for (int64_t r = 0; r < rows; r++)
    for (int64_t c = 0; c < channels; c++) {
      float value = values[r * channels + c] * scale[c] + offset[c];
      values[r * channels + c] = value > 0.0f ? value : 0.0f;
    }
  return 0;
}
