/*
 * Internal to the greedygp_rt library (not installed): the one model-file reader.
 *
 * parse() in greedygp_rt.c validates a model file completely; besides building the
 * predictor it can report where the numbers of the validated file lie, so that the
 * online library (greedygp_rt_online.c) reads the same files with the same checks
 * and the same error messages instead of a reader of its own. These functions have
 * hidden visibility in the shared library.
 */
#ifndef GGRT_LAYOUT_H
#define GGRT_LAYOUT_H

#include <stddef.h>
#include <stdint.h>

/* Byte offsets of one output block's sections in the file (docs/model-format.md). */
typedef struct {
    uint64_t m;        /* n_active */
    uint64_t head_at;  /* y_mean, y_scale, log lengthscale [d], log sf2, log sn2 */
    uint64_t act_at;   /* active inputs [m][d], raw units */
    uint64_t alpha_at; /* alpha [m] */
    uint64_t l_at;     /* chol_active, packed by rows (0 without the factors) */
    uint64_t lm_at;    /* chol_m, packed by rows (0 without the factors) */
} ggrt_layout_output;

typedef struct {
    uint32_t kernel; /* ggrt_kernel_id */
    int has_var;     /* the file holds chol_active and chol_m */
    uint64_t d, k;
    uint64_t xm_at, xs_at; /* x_mean [d], x_scale [d] */
    ggrt_layout_output *out; /* [k] filled when not NULL (k from a first call) */
} ggrt_layout;

/*
 * Validate data[size] exactly as ggrt_load_memory() does, without building a model
 * (no allocation), and fill *layout. Status and message as ggrt_load_memory().
 */
int ggrt_internal_read_layout(const void *data, size_t size, ggrt_layout *layout, char *err,
                              size_t err_len);

/*
 * Read a model file as ggrt_load_file() does (regular files only, the header checked
 * before the rest is read, GGRT_MAX_FILE_SIZE), into *data (malloc'ed, the caller
 * frees it) of *size bytes. The body is not validated: pass it to
 * ggrt_internal_read_layout(). Status and message as ggrt_load_file(). version: the
 * format version the caller reads (GGRT_E_VERSION for another), or 0 for any.
 */
int ggrt_internal_read_file(const char *path, uint32_t version, unsigned char **data,
                            size_t *size, char *err, size_t err_len);

#endif /* GGRT_LAYOUT_H */
