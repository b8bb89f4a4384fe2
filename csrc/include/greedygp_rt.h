/*
 * greedygp_rt: real-time prediction from a greedygp model file (format version 1).
 *
 * A C11 library with no dependency beyond libc and libm (pthreads for the optional
 * worker pool of greedygp_rt_pool.h). ggrt_load_file() or
 * ggrt_load_memory() reads a model file written by greedygp's save(), validates it
 * completely (docs/model-format.md, "Validation a reader must do") and builds a
 * read-only model laid out for fast prediction. After loading, the predict functions
 * perform no allocation and no system call, and never write to the model: one model
 * may be shared between any number of threads, each with its own workspace.
 *
 * Errors are returned as ggrt_status codes; the load functions also write a message
 * naming the problem into a caller-supplied buffer. Nothing in this library aborts,
 * exits or prints.
 *
 * Prediction follows docs/model-format.md exactly: for a raw input x [d],
 *   z = (x - x_mean) / x_scale
 *   r_i^2 = sum_k ((z_k - active_inputs[i,k]) / ell_k)^2
 *   k_i = sf2 * exp(-0.5 r_i^2)                              kernel 1, SE-ARD
 *   k_i = sf2 * (1 + s + s^2/3) exp(-s),  s = sqrt(5) r_i     kernel 2, Matern-5/2-ARD
 *   k_i = sf2 * (1 + s) exp(-s),          s = sqrt(3) r_i     kernel 3, Matern-3/2-ARD
 *   mean = y_mean + y_scale * sum_i k_i alpha_i
 *   latent = y_scale^2 * (sf2 - ||L^-1 k||^2 + sn2 ||L_M^-1 L^-1 k||^2)
 *            (round-off below 0 clamped to 0: GGRT_VARIANCE_RTOL)
 *   noisy = latent + y_scale^2 * sn2
 *
 * A model fitted with prior_mean=f (metadata "prior_mean_required": true) holds the GP
 * of the residual y - f(x); this library does not read the metadata, so mean is the
 * residual's and the caller adds f(x) (the variances are used as they are). The
 * Python binding (greedygp.realtime) refuses such a file unless told prior_mean=.
 */
#ifndef GREEDYGP_RT_H
#define GREEDYGP_RT_H

#include <stddef.h>

#ifdef __cplusplus
extern "C" {
#endif

#if defined(_WIN32) && defined(GGRT_BUILD_SHARED)
#define GGRT_API __declspec(dllexport)
#elif defined(__GNUC__) && defined(GGRT_BUILD_SHARED)
#define GGRT_API __attribute__((visibility("default")))
#else
#define GGRT_API
#endif

#define GGRT_VERSION_MAJOR 0
#define GGRT_VERSION_MINOR 1
#define GGRT_VERSION_PATCH 0
/* The model file format version this library reads. */
#define GGRT_FORMAT_VERSION 1

/* The model file's kernel field (docs/model-format.md); ggrt_kernel() returns it. */
typedef enum ggrt_kernel_id {
    GGRT_KERNEL_SE_ARD = 1,       /* sf2 exp(-r^2 / 2) */
    GGRT_KERNEL_MATERN52_ARD = 2, /* sf2 (1 + s + s^2/3) exp(-s), s = sqrt(5) r */
    GGRT_KERNEL_MATERN32_ARD = 3  /* sf2 (1 + s) exp(-s), s = sqrt(3) r */
} ggrt_kernel_id;

/* Status codes. 0 is success; every other value is an error. */
typedef enum ggrt_status {
    GGRT_OK = 0,
    GGRT_E_ARGUMENT = 1,     /* a NULL pointer, a size of 0 or another bad argument */
    GGRT_E_IO = 2,           /* the file could not be opened or read */
    GGRT_E_NOMEM = 3,        /* memory allocation failed (load only) */
    GGRT_E_NOT_MODEL = 4,    /* bad magic: not a greedygp model file */
    GGRT_E_VERSION = 5,      /* unsupported format version */
    GGRT_E_SIZE = 6,         /* truncated, padded, or sizes inconsistent with the file */
    GGRT_E_CHECKSUM = 7,     /* CRC-32 mismatch: the file is corrupted */
    GGRT_E_INVALID = 8,      /* a field has an invalid value (kernel, flags, reserved,
                                non-finite number, non-positive scale or diagonal, ...) */
    GGRT_E_NO_VARIANCE = 9,  /* variance requested from a model saved without factors */
    GGRT_E_WORKSPACE = 10,   /* workspace missing or shorter than ggrt_workspace_size() */
    GGRT_E_INPUT = 11,       /* a non-finite value in the input vector */
    GGRT_E_NUMERIC = 12,     /* a prediction came out non-finite, or a latent variance
                                below -GGRT_VARIANCE_RTOL * sf2 * y_scale^2: the model's
                                numbers are broken. The results are still written, with
                                NaN in place of every value that is not trustworthy */
    GGRT_E_THREAD = 13       /* a worker thread of a pool (greedygp_rt_pool.h) could not
                                be started or pinned to its CPU */
} ggrt_status;

/*
 * The latent variance sf2 - ||L^-1 k||^2 + sn2 ||L_M^-1 L^-1 k||^2 cancels: round-off
 * can leave it slightly negative. Values in [-GGRT_VARIANCE_RTOL * sf2, 0) (in the
 * standardised units, i.e. relative to the prior variance) are clamped to 0; anything
 * lower, and any NaN or infinity, returns GGRT_E_NUMERIC with NaN in that output.
 */
#define GGRT_VARIANCE_RTOL 1e-6

/* An opaque, immutable, loaded model. */
typedef struct ggrt_model ggrt_model;

/* A short static English description of a status code (never NULL). */
GGRT_API const char *ggrt_strerror(int status);

/* Library version as "MAJOR.MINOR.PATCH" (static string, built from the
 * GGRT_VERSION_* macros). */
GGRT_API const char *ggrt_version(void);

/*
 * The largest model file ggrt_load_file() reads, in bytes (4 GiB: seven outputs with
 * m = 8000 and factors take 3.6 GB). Define it when compiling the library to change it.
 */
#ifndef GGRT_MAX_FILE_SIZE
#define GGRT_MAX_FILE_SIZE 4294967296ull
#endif

/*
 * Load and validate a model file. The 64-byte header is read first: a wrong magic or
 * version, or a declared size that differs from the file's or exceeds
 * GGRT_MAX_FILE_SIZE, is refused before anything else is read, and then exactly the
 * declared size is read. Only regular files are read (a directory, FIFO or device
 * gives GGRT_E_IO without blocking). On success *out receives a model to release with
 * ggrt_free() and GGRT_OK is returned; on failure *out is set to NULL, an error code
 * is returned and, when err != NULL and err_len > 0, a NUL-terminated message naming
 * the problem is written to err (truncated to err_len bytes).
 */
GGRT_API int ggrt_load_file(const char *path, ggrt_model **out, char *err, size_t err_len);

/* As ggrt_load_file(), from the size bytes at data (the buffer is not retained). */
GGRT_API int ggrt_load_memory(const void *data, size_t size, ggrt_model **out, char *err,
                              size_t err_len);

/* Load flags for the _ex functions. */
#define GGRT_LOAD_SOLVE_VARIANCE 1u /* variance by two exact triangular solves per call
                                       (as written in docs/model-format.md) instead of
                                       the precomputed factor T (see ggrt_variance_method) */
#define GGRT_LOAD_COMPACT_VARIANCE 2u /* store the precomputed factor T in 6 bytes per
                                       entry instead of 8: float32 plus a 16-bit correction
                                       scaled per row (T ~ hi + q * scale_i), products
                                       accumulated in double. 3/4 of the memory traffic of
                                       the variance; relative error up to a few 1e-6
                                       (3.3e-6 on a fitted SARCOS model, against 3.0e-8
                                       for the 8-byte factor: docs/realtime.md,
                                       "Accuracy"). Exclusive with
                                       GGRT_LOAD_SOLVE_VARIANCE */

/*
 * As ggrt_load_file() / ggrt_load_memory(), with flags (0, GGRT_LOAD_SOLVE_VARIANCE or
 * GGRT_LOAD_COMPACT_VARIANCE).
 *
 * By default a variance model precomputes, per output, one lower triangular T with
 * ||T k||^2 = ||L^-1 k||^2 - sn2 ||L_M^-1 L^-1 k||^2 (O(m^3) at load), so that the
 * variance costs one triangular matrix-vector product: half the memory traffic of the
 * two solves and no dependency chain. Where T does not exist numerically (I - sn2 M^-1
 * not positive definite, which a fitted model never gives), that output falls back to
 * the solves (in double, also under GGRT_LOAD_COMPACT_VARIANCE).
 */
GGRT_API int ggrt_load_file_ex(const char *path, unsigned flags, ggrt_model **out, char *err,
                               size_t err_len);
GGRT_API int ggrt_load_memory_ex(const void *data, size_t size, unsigned flags,
                                 ggrt_model **out, char *err, size_t err_len);

/* Release a model (NULL is allowed). No prediction may be running on it. */
GGRT_API void ggrt_free(ggrt_model *model);

/* Model shape. For a NULL model these return 0. */
GGRT_API size_t ggrt_n_features(const ggrt_model *model);
GGRT_API size_t ggrt_n_outputs(const ggrt_model *model);
/* The model's covariance function, a ggrt_kernel_id (0 for a NULL model). */
GGRT_API int ggrt_kernel(const ggrt_model *model);
/* Active-set size of output j (0 when j is out of range). */
GGRT_API size_t ggrt_n_active(const ggrt_model *model, size_t j);
/* 1 when the file holds the variance factors, else 0. */
GGRT_API int ggrt_has_variance(const ggrt_model *model);
/* How output j computes its variance: 0 (none), GGRT_VARIANCE_FACTOR, GGRT_VARIANCE_SOLVES,
 * GGRT_VARIANCE_COMPACT (the factor in 6 bytes per entry, GGRT_LOAD_COMPACT_VARIANCE). */
#define GGRT_VARIANCE_FACTOR 1
#define GGRT_VARIANCE_SOLVES 2
#define GGRT_VARIANCE_COMPACT 3
GGRT_API int ggrt_variance_method(const ggrt_model *model, size_t j);
/*
 * Number of doubles of workspace a variance prediction needs (the largest active set,
 * rounded up). A thread allocates it once, before its real-time loop; the mean alone
 * needs no workspace.
 */
GGRT_API size_t ggrt_workspace_size(const ggrt_model *model);

/*
 * Predict for one raw input x [n_features].
 *   mean       [n_outputs]  required: the predictive mean of every output.
 *   latent_var [n_outputs]  optional (NULL to skip): variance of the latent function.
 *   noisy_var  [n_outputs]  optional (NULL to skip): latent_var + noise variance.
 *   work, work_len          needed when a variance is requested: at least
 *                           ggrt_workspace_size(model) doubles, owned by the calling
 *                           thread; ignored (may be NULL) for the mean alone.
 * No allocation, no system call, no write to the model. Outputs are written only on
 * success, and on GGRT_E_NUMERIC (NaN marks each untrustworthy value; every other
 * value is as on success).
 */
GGRT_API int ggrt_predict(const ggrt_model *model, const double *x, double *mean,
                          double *latent_var, double *noisy_var, double *work,
                          size_t work_len);

/*
 * As ggrt_predict() for output j alone (mean, latent_var, noisy_var each point to one
 * double). The results equal those of ggrt_predict() bit for bit. Lets a controller
 * spread the outputs of one input over several threads, each with its own workspace:
 * the variance is memory-bound (one m x m triangle per output), so k outputs on k
 * cores take about the time of one.
 */
GGRT_API int ggrt_predict_output(const ggrt_model *model, size_t j, const double *x,
                                 double *mean, double *latent_var, double *noisy_var,
                                 double *work, size_t work_len);

/*
 * Predict for n raw inputs, X row-major [n][n_features]; results row-major
 * [n][n_outputs] (latent_var, noisy_var optional as above). Stops at the first input
 * that fails (e.g. a non-finite value) and returns its error; results for earlier rows
 * are then already written. When failed_row != NULL it receives the index of the row
 * that failed (n on success).
 */
GGRT_API int ggrt_predict_batch(const ggrt_model *model, size_t n, const double *X,
                                double *mean, double *latent_var, double *noisy_var,
                                double *work, size_t work_len, size_t *failed_row);

#ifdef __cplusplus
}
#endif

#endif /* GREEDYGP_RT_H */
