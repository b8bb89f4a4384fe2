/*
 * greedygp_rt_shared: real-time prediction for a shared-kernel multi-output model
 * (SparseGPRegressor(multi_output="shared"), docs/multi_output.md).
 *
 * A shared model file is a version-2 model file (docs/model-format.md, "Version 2:
 * the shared section"): the k output blocks of version 1 (one active set and one set of length
 * scales for all of them) followed by the shared factorisation, G = U^T L^-1 [m, m]
 * and the variance weights nu [k, m]. For a raw input x [d]:
 *
 *   z_std = (x - x_mean) / x_scale
 *   r_i   = k(z_std, active_inputs[i]) / sf2      (the correlation, shared)      i < m
 *   mean_j   = y_mean_j + y_scale_j * sf2_j * sum_i r_i alpha_ji
 *   w     = G r                                    one m x m product for all outputs
 *   latent_j = y_scale_j^2 * max(sf2_j - sum_i w_i^2 nu_ji, 0)
 *   noisy_j  = latent_j + y_scale_j^2 * sn2_j
 *
 * so the variance of every output costs one m x m matrix-vector product plus O(m)
 * per output, instead of two triangular solves per output.
 *
 * Thread safety: a loaded model is immutable; predictions may run concurrently from
 * several threads, each with its own workspace. Prediction never allocates.
 */
#ifndef GREEDYGP_RT_SHARED_H
#define GREEDYGP_RT_SHARED_H

#include <stddef.h>

#include "greedygp_rt.h"
#include "greedygp_rt_pool.h"

#ifdef __cplusplus
extern "C" {
#endif

/* The model file format version that holds a shared section. */
#define GGRT_SHARED_FORMAT_VERSION 2
/* Load flag: keep G in float32 (half the memory traffic of the variance), products
   accumulated in double. Relative variance error of order 1e-6 instead of 1e-12. */
#define GGRT_SHARED_LOAD_FLOAT32 1u

typedef struct ggrt_shared_model ggrt_shared_model;

/*
 * Load a version-2 (shared) model file, validated as docs/model-format.md says
 * (magic, version, size, CRC, kernel, flags, reserved fields, finite values, the
 * outputs' active inputs and length scales identical). flags: 0 or
 * GGRT_SHARED_LOAD_FLOAT32. On failure *out is NULL and err (if not NULL) holds a
 * message naming the problem. Returns a ggrt_status.
 */
GGRT_API int ggrt_shared_load_file(const char *path, unsigned flags, ggrt_shared_model **out,
                                   char *err, size_t err_len);
GGRT_API int ggrt_shared_load_memory(const void *data, size_t size, unsigned flags,
                                     ggrt_shared_model **out, char *err, size_t err_len);
GGRT_API void ggrt_shared_free(ggrt_shared_model *model);

GGRT_API size_t ggrt_shared_n_features(const ggrt_shared_model *model);
GGRT_API size_t ggrt_shared_n_outputs(const ggrt_shared_model *model);
GGRT_API size_t ggrt_shared_n_active(const ggrt_shared_model *model);
GGRT_API int ggrt_shared_has_variance(const ggrt_shared_model *model);
/* Doubles of workspace that ggrt_shared_predict needs (2 m + d). */
GGRT_API size_t ggrt_shared_workspace_size(const ggrt_shared_model *model);

/*
 * Predict every output at one raw input x [d]: mean [k]; latent_var and noisy_var
 * [k] may each be NULL (both NULL: the mean only, O(m d + m k)). Returns GGRT_OK,
 * GGRT_E_ARGUMENT, GGRT_E_WORKSPACE, GGRT_E_INPUT (non-finite x), GGRT_E_NO_VARIANCE
 * or GGRT_E_NUMERIC (as in ggrt_predict: every output written, NaN in place of each
 * broken mean or variance).
 */
GGRT_API int ggrt_shared_predict(const ggrt_shared_model *model, const double *x, double *mean,
                                 double *latent_var, double *noisy_var, double *work,
                                 size_t work_len);

/*
 * ggrt_shared_predict() with the variance's product w = G r split into blocks of 64
 * rows over a pool's threads (greedygp_rt_pool.h); each w_i is computed by one thread
 * with the same loop, so the results are bit for bit those of ggrt_shared_predict. The
 * same workspace (the threads write disjoint rows of it). pool == NULL, the mean alone,
 * or m <= 64: ggrt_shared_predict. GGRT_E_BUSY when the pool serves another call
 * (the means are then written, the variances not).
 */
GGRT_API int ggrt_shared_predict_pool(const ggrt_shared_model *model, ggrt_pool *pool,
                                      const double *x, double *mean, double *latent_var,
                                      double *noisy_var, double *work, size_t work_len);

#ifdef __cplusplus
}
#endif

#endif
