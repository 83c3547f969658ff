/*
 * Entry points of pointconv_kernels.c and the parameter blocks they read, for the C file
 * itself and the torch operator bindings (pointconv_ops.cpp). Buffers are contiguous,
 * row-major, one cloud; shapes are documented at each definition in the C file. Every
 * function returns 0, or -1 on sizes it does not support.
 */
#ifndef DEFGOAL_POINTCONV_KERNELS_H
#define DEFGOAL_POINTCONV_KERNELS_H

#include <stdint.h>

/* Widest Linear -> GroupNorm(1) -> ReLU block of the weight and density nets, and the
 * weight net's output width. */
#define MAX_WIDTH 16
#define WEIGHT_OUT 16

#ifdef __cplusplus
extern "C" {
#endif

/* One Linear -> GroupNorm(1) -> ReLU stack: `depth` blocks (1-4) of widths[b] outputs,
 * each with its (widths[b], in) weight, biases, GroupNorm gamma and beta and eps. */
typedef struct {
  int depth;
  const int *widths;
  const float *const *weights;
  const float *const *biases;
  const float *const *gammas;
  const float *const *betas;
  const double *eps;
} MlpArguments;

/* A PointConv layer's parameters (float32; channels = C1, the first Linear's width). */
typedef struct {
  MlpArguments weight_net;
  MlpArguments density_net;
  const float *density_out_weight; /* (width,) of the density net's Linear(width, 1) */
  float density_out_bias;
  int64_t channels;
  int64_t in_channels;       /* the first Linear's inputs, 3 + C_in */
  const float *first_weight; /* (3 + C_in, C1): the first Linear's weight, transposed */
  const float *first_bias;   /* (C1) */
  const float *xyz_weight;   /* (3, C1): the first Linear's columns that multiply x_j - c, transposed */
  const float *first_gamma;
  const float *first_beta;
  double first_eps;
  int64_t out_channels;
  const float *aggregate_gamma;
  const float *aggregate_beta;
  double aggregate_eps;
} LayerParameters;

int vector_lanes(void);
int knn_select(const float *rows, int64_t num_rows, int64_t num_columns, int64_t k, uint32_t *work, int64_t *out);
int neighbour_weights(const float *relative, const float *density, int64_t length, int wn_depth,
                      const int *wn_widths, const float *const *wn_weights, const float *const *wn_biases,
                      const float *const *wn_gammas, const float *const *wn_betas, const double *wn_eps,
                      int dn_depth, const int *dn_widths, const float *const *dn_weights,
                      const float *const *dn_biases, const float *const *dn_gammas, const float *const *dn_betas,
                      const double *dn_eps, const float *dn_out_weight, float dn_out_bias, float *work,
                      float *out);
int combine(const float *points, const float *shift, const int64_t *index, const float *weights,
            int64_t num_centroids, int64_t group_size, int64_t channels, float *out);
int group_statistics(const float *points, const float *offsets, const int64_t *index, int64_t num_centroids,
                     int64_t group_size, int64_t channels, double *result);
int inverse_density(const float *rows, int64_t num_rows, int64_t num_columns, float factor, float *out);
int group_geometry(const float *xyz, const float *new_xyz, const int64_t *index, const float *inverse_density,
                   int64_t num_centroids, int64_t group_size, float *relative, float *density_input);
int farthest_point_sample(const float *points, int64_t num_points, int64_t k, int64_t start, float *work,
                          int64_t *out);
int sq_distances(const float *centred, int64_t num_points, float *work, float *out);
int layer_grouping(const float *sq, const float *xyz, int64_t num_points, int64_t npoint, int64_t k, float factor,
                   void *work, float *inverse, int64_t *centroid_index, float *new_xyz, float *centroid_rows,
                   float *next_sq, int64_t *neighbour_index, float *relative, float *density_input);
int group_all_grouping(const float *sq, const float *xyz, int64_t num_points, float factor, float *inverse,
                       float *new_xyz, float *relative, float *density_input);
int layer_features(const LayerParameters *p, const float *input, float *points, int64_t num_points,
                   const float *new_xyz, const int64_t *index, int64_t num_centroids, int64_t group_size,
                   const float *relative, const float *density, float *work, float *centre_work, float *weights,
                   float *out);
int group_all_features(const LayerParameters *p, const float *input, float *points, int64_t num_points,
                       const float *new_xyz, const float *relative, const float *density, float *work,
                       float *weights, float *out);
int aggregate_norm_relu(const LayerParameters *p, float *values, int64_t rows);

#ifdef __cplusplus
}
#endif

#endif
