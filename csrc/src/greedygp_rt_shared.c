/*
 * greedygp_rt_shared: loader and predictor for shared-kernel multi-output model files
 * (format version 2, docs/model-format.md "Shared section"; the maths in
 * greedygp_rt_shared.h and src/greedygp/multi_output.py).
 *
 * Layout in memory, for m active points, d features and k outputs:
 *   z_active [m][d]   active inputs divided by the shared length scales
 *   mean_w   [k][m]   sf2_j * alpha_j, so that mean_j = r . mean_w[j]
 *   G        [m][m]   U^T L^-1, row-major (double, or float with GGRT_SHARED_LOAD_FLOAT32)
 *   nu       [k][m]   variance weights sf2_j^2 lam_i / (sn2_j + sf2_j lam_i)
 * Files are little-endian; this reader assumes a little-endian host (as the main
 * loader does).
 */
#include "greedygp_rt_shared.h"

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "ggrt_crc32.h"
#include "ggrt_exp.h"
#include "ggrt_layout.h"
#include "ggrt_pool_internal.h"
#include "ggrt_simd.h"


#define HEADER_SIZE 64u
#define TRAILER_SIZE 8u
#define FLAG_VARIANCE 1u
#define FLAG_SHARED 2u

struct ggrt_shared_model {
    size_t d, k, m;
    int kernel;
    int has_variance;
    int float32;
    double *x_mean;    /* [d] */
    double *inv_scale; /* [d] 1 / (x_scale * ell): z = (x - x_mean) * inv_scale */
    double *z_active;  /* [m][d] */
    double *y_mean, *y_scale, *sf2, *sn2; /* [k] */
    double *mean_w;    /* [k][m] */
    double *G;         /* [m][m] or NULL */
    float *G32;        /* [m][m] or NULL */
    double *nu;        /* [k][m] or NULL */
};

static void set_error(char *err, size_t err_len, const char *fmt, const char *what) {
    if (err && err_len) snprintf(err, err_len, fmt, what);
}

typedef struct reader {
    const unsigned char *data;
    size_t pos, end;
} reader;

static uint32_t read_u32(const unsigned char *p) {
    uint32_t v;
    memcpy(&v, p, 4);
    return v;
}

static uint64_t read_u64(const unsigned char *p) {
    uint64_t v;
    memcpy(&v, p, 8);
    return v;
}

/* count doubles at the reader's position, finite; NULL (and no advance) if they do not fit */
static const unsigned char *take_doubles(reader *r, uint64_t count, int *bad_value) {
    if (count > (r->end - r->pos) / 8u) return NULL;
    const unsigned char *p = r->data + r->pos;
    for (uint64_t i = 0; i < count; i++) {
        double v;
        memcpy(&v, p + 8u * i, 8);
        if (!isfinite(v)) *bad_value = 1;
    }
    r->pos += (size_t)(8u * count);
    return p;
}

static double get_double(const unsigned char *p, size_t i) {
    double v;
    memcpy(&v, p + 8u * i, 8);
    return v;
}

void ggrt_shared_free(ggrt_shared_model *model) {
    if (!model) return;
    free(model->x_mean);
    free(model->inv_scale);
    free(model->z_active);
    free(model->y_mean);
    free(model->mean_w);
    free(model->G);
    free(model->G32);
    free(model->nu);
    free(model);
}

#define FAIL(status, fmt, what)                  \
    do {                                         \
        set_error(err, err_len, fmt, what);      \
        ggrt_shared_free(model);                 \
        return (status);                         \
    } while (0)

int ggrt_shared_load_memory(const void *data, size_t size, unsigned flags,
                            ggrt_shared_model **out, char *err, size_t err_len) {
    ggrt_shared_model *model = NULL;
    if (!out) return GGRT_E_ARGUMENT;
    *out = NULL;
    if (!data || (flags & ~GGRT_SHARED_LOAD_FLOAT32)) FAIL(GGRT_E_ARGUMENT, "%s", "bad argument");
    const unsigned char *bytes = (const unsigned char *)data;
    if (size < HEADER_SIZE + TRAILER_SIZE) FAIL(GGRT_E_SIZE, "%s", "too short to be a model file");
    if (memcmp(bytes, "GREEDYGP", 8) != 0) FAIL(GGRT_E_NOT_MODEL, "%s", "bad magic");
    uint32_t version = read_u32(bytes + 8);
    if (version != GGRT_SHARED_FORMAT_VERSION)
        FAIL(GGRT_E_VERSION, "%s",
             version == 1 ? "format version 1 has no shared section (use ggrt_load_file)"
                          : "unsupported format version");
    uint32_t file_flags = read_u32(bytes + 12);
    if (read_u64(bytes + 16) != (uint64_t)size)
        FAIL(GGRT_E_SIZE, "%s", "file size differs from total_size (truncated or padded)");
    if (ggrt_crc32(bytes, size - TRAILER_SIZE) != read_u32(bytes + size - TRAILER_SIZE))
        FAIL(GGRT_E_CHECKSUM, "%s", "checksum mismatch (the file is corrupted)");
    uint32_t kernel = read_u32(bytes + 24);
    uint32_t d = read_u32(bytes + 28), k = read_u32(bytes + 32);
    uint64_t meta = read_u64(bytes + 40);
    if (read_u32(bytes + 36) || read_u64(bytes + 48) || read_u64(bytes + 56) ||
        read_u32(bytes + size - 4))
        FAIL(GGRT_E_INVALID, "%s", "non-zero reserved field");
    if ((file_flags & ~(FLAG_VARIANCE | FLAG_SHARED)) || !(file_flags & FLAG_SHARED))
        FAIL(GGRT_E_INVALID, "%s", "flags: unknown bits, or the shared flag missing");
    if (kernel < GGRT_KERNEL_SE_ARD || kernel > GGRT_KERNEL_MATERN32_ARD)
        FAIL(GGRT_E_INVALID, "%s", "unknown kernel id");
    if (d < 1 || k < 1) FAIL(GGRT_E_INVALID, "%s", "n_features and n_outputs must be >= 1");
    reader r = {bytes, HEADER_SIZE, size - TRAILER_SIZE};
    uint64_t meta_padded = meta + ((8u - meta % 8u) % 8u);
    if (meta > r.end - r.pos || meta_padded > r.end - r.pos)
        FAIL(GGRT_E_SIZE, "%s", "file ends inside the metadata");
    for (uint64_t i = meta; i < meta_padded; i++)
        if (bytes[r.pos + i]) FAIL(GGRT_E_INVALID, "%s", "non-zero metadata padding");
    r.pos += (size_t)meta_padded;

    int bad = 0;
    const unsigned char *x_mean = take_doubles(&r, d, &bad);
    const unsigned char *x_scale = take_doubles(&r, d, &bad);
    if (!x_mean || !x_scale) FAIL(GGRT_E_SIZE, "%s", "file ends inside the standardisation");
    /* every output block holds at least n_active, its head [d + 4], one active point
     * [d] and its alpha: refuse a k (and below an n_active) that the bytes left cannot
     * hold before allocating by it (a 400-byte file with k = 2^31 - 1 asked malloc for
     * 64 GiB, found by the fuzzer) */
    if (k > (r.end - r.pos) / (8u * (2u * (uint64_t)d + 6u)))
        FAIL(GGRT_E_SIZE, "%s", "file ends inside an output block");

    model = calloc(1, sizeof *model);
    if (!model) FAIL(GGRT_E_NOMEM, "%s", "out of memory");
    model->d = d;
    model->k = k;
    model->kernel = (int)kernel;
    model->has_variance = (file_flags & FLAG_VARIANCE) != 0;
    model->float32 = (flags & GGRT_SHARED_LOAD_FLOAT32) != 0;
    model->x_mean = malloc(sizeof(double) * d);
    model->inv_scale = malloc(sizeof(double) * d);
    model->y_mean = malloc(sizeof(double) * 4u * k);
    if (!model->x_mean || !model->inv_scale || !model->y_mean)
        FAIL(GGRT_E_NOMEM, "%s", "out of memory");
    model->y_scale = model->y_mean + k;
    model->sf2 = model->y_mean + 2u * k;
    model->sn2 = model->y_mean + 3u * k;

    const unsigned char *first_active = NULL, *first_ell = NULL;
    uint64_t m = 0;
    for (uint32_t j = 0; j < k; j++) {
        if (r.end - r.pos < 8u) FAIL(GGRT_E_SIZE, "%s", "file ends inside an output block");
        uint64_t mj = read_u64(bytes + r.pos);
        r.pos += 8u;
        if (j == 0) {
            m = mj;
            /* the k blocks hold m (d + 1) doubles each at least */
            if (m < 1 || m > (r.end - r.pos) / 8u / ((uint64_t)d + 1u) / k)
                FAIL(GGRT_E_SIZE, "%s", "implausible n_active");
            model->m = (size_t)m;
            model->mean_w = malloc(sizeof(double) * (size_t)m * k);
            model->z_active = malloc(sizeof(double) * (size_t)m * d);
            if (!model->mean_w || !model->z_active) FAIL(GGRT_E_NOMEM, "%s", "out of memory");
        } else if (mj != m) {
            FAIL(GGRT_E_INVALID, "%s", "the outputs of a shared model differ in n_active");
        }
        const unsigned char *head = take_doubles(&r, (uint64_t)d + 4u, &bad);
        if (!head) FAIL(GGRT_E_SIZE, "%s", "file ends inside an output block");
        const unsigned char *active = take_doubles(&r, m * d, &bad);
        const unsigned char *alpha = take_doubles(&r, m, &bad);
        if (!active || !alpha) FAIL(GGRT_E_SIZE, "%s", "file ends inside an output block");
        if (model->has_variance) {
            uint64_t tri = m * (m + 1u) / 2u;
            if (!take_doubles(&r, tri, &bad) || !take_doubles(&r, tri, &bad))
                FAIL(GGRT_E_SIZE, "%s", "file ends inside an output's factors");
        }
        if (j == 0) {
            first_active = active;
            first_ell = head + 16;
        } else if (memcmp(active, first_active, (size_t)(8u * m * d)) != 0 ||
                   memcmp(head + 16, first_ell, 8u * (size_t)d) != 0) {
            FAIL(GGRT_E_INVALID, "%s",
                 "the outputs of a shared model differ in active inputs or length scales");
        }
        model->y_mean[j] = get_double(head, 0);
        model->y_scale[j] = get_double(head, 1);
        model->sf2[j] = exp(get_double(head, 2u + d));
        model->sn2[j] = exp(get_double(head, 3u + d));
        if (!(model->y_scale[j] > 0) || !(model->sf2[j] > 0) || !isfinite(model->sf2[j]) ||
            !(model->sn2[j] > 0) || !isfinite(model->sn2[j]))
            FAIL(GGRT_E_INVALID, "%s", "y_scale, sf2 and sn2 must be positive and finite");
        /* as ggrt_load_*: the raw variances y_scale^2 (latent + sn2), latent in [0, sf2],
         * must not overflow (they came back as inf, or NaN = inf * 0, with GGRT_OK) */
        if (!isfinite(model->y_scale[j] * model->y_scale[j] * (model->sf2[j] + model->sn2[j])))
            FAIL(GGRT_E_INVALID, "%s", "y_scale^2 (sf2 + sn2) overflows");
        for (uint64_t i = 0; i < m; i++)
            model->mean_w[j * m + i] = model->sf2[j] * get_double(alpha, (size_t)i);
    }
    for (uint32_t c = 0; c < d; c++) {
        double scale = get_double(x_scale, c), ell = exp(get_double(first_ell, c));
        if (!(scale > 0)) FAIL(GGRT_E_INVALID, "%s", "x_scale must be positive");
        if (!(ell > 0)) FAIL(GGRT_E_INVALID, "%s", "a length scale vanishes");
        model->x_mean[c] = get_double(x_mean, c);
        model->inv_scale[c] = 1.0 / (scale * ell);
        for (uint64_t i = 0; i < m; i++)
            model->z_active[i * d + c] = get_double(first_active, (size_t)(i * d + c)) / ell;
    }
    if (model->has_variance) {
        const unsigned char *G = take_doubles(&r, m * m, &bad);
        const unsigned char *nu = take_doubles(&r, m * k, &bad);
        if (!G || !nu) FAIL(GGRT_E_SIZE, "%s", "file ends inside the shared section");
        size_t mm = (size_t)(m * m);
        if (model->float32) {
            model->G32 = malloc(sizeof(float) * mm);
            if (!model->G32) FAIL(GGRT_E_NOMEM, "%s", "out of memory");
            for (size_t i = 0; i < mm; i++) model->G32[i] = (float)get_double(G, i);
        } else {
            model->G = malloc(sizeof(double) * mm);
            if (!model->G) FAIL(GGRT_E_NOMEM, "%s", "out of memory");
            memcpy(model->G, G, sizeof(double) * mm);
        }
        model->nu = malloc(sizeof(double) * (size_t)(m * k));
        if (!model->nu) FAIL(GGRT_E_NOMEM, "%s", "out of memory");
        memcpy(model->nu, nu, sizeof(double) * (size_t)(m * k));
        for (size_t i = 0; i < (size_t)(m * k); i++)
            if (!(model->nu[i] >= 0)) FAIL(GGRT_E_INVALID, "%s", "negative variance weight");
    }
    if (bad) FAIL(GGRT_E_INVALID, "%s", "non-finite number in the file");
    if (r.pos != r.end) FAIL(GGRT_E_SIZE, "%s", "unexpected bytes before the trailer");
    *out = model;
    return GGRT_OK;
}

int ggrt_shared_load_file(const char *path, unsigned flags, ggrt_shared_model **out, char *err,
                          size_t err_len) {
    if (!out) return GGRT_E_ARGUMENT;
    *out = NULL;
    if (!path) return GGRT_E_ARGUMENT;
    /* as ggrt_load_file: regular files only (a FIFO never blocks the caller), the header
     * checked before the body is read; the messages start with the path */
    unsigned char *buf = NULL;
    size_t size = 0;
    int status = ggrt_internal_read_file(path, 0, &buf, &size, err, err_len);
    if (status != GGRT_OK) return status;
    status = ggrt_shared_load_memory(buf, size, flags, out, err, err_len);
    free(buf);
    if (status != GGRT_OK && err && err_len) {
        char message[256];
        snprintf(message, sizeof message, "%s", err);
        snprintf(err, err_len, "%s: %s", path, message);
    }
    return status;
}

size_t ggrt_shared_n_features(const ggrt_shared_model *model) { return model ? model->d : 0; }
size_t ggrt_shared_n_outputs(const ggrt_shared_model *model) { return model ? model->k : 0; }
size_t ggrt_shared_n_active(const ggrt_shared_model *model) { return model ? model->m : 0; }
int ggrt_shared_has_variance(const ggrt_shared_model *model) {
    return model ? model->has_variance : 0;
}
size_t ggrt_shared_workspace_size(const ggrt_shared_model *model) {
    return model ? 2u * model->m + model->d : 0;
}

/* correlations r[i] = k(z, z_active[i]) / sf2 for i < m */
GGRT_HOT
static void correlations(const ggrt_shared_model *model, const double *z, double *r) {
    const size_t m = model->m, d = model->d;
    for (size_t i = 0; i < m; i++) {
        const double *zi = model->z_active + i * d;
        double a = 0.0;
        GGRT_SIMD_SUM(a)
        for (size_t c = 0; c < d; c++) {
            double diff = z[c] - zi[c];
            a += diff * diff;
        }
        r[i] = a;
    }
    if (model->kernel == GGRT_KERNEL_SE_ARD) {
        for (size_t i = 0; i < m; i++) r[i] = exp(-0.5 * r[i]);
    } else if (model->kernel == GGRT_KERNEL_MATERN52_ARD) {
        /* r^2 clamped where k is 0 anyway (ggrt_exp.h): inf gives 0, not inf * 0 = NaN */
        for (size_t i = 0; i < m; i++) {
            const double a = r[i] < GGRT_FAR_SQUARED_DISTANCE ? r[i] : GGRT_FAR_SQUARED_DISTANCE;
            double s = sqrt(5.0 * a);
            r[i] = (1.0 + s + 5.0 * a / 3.0) * exp(-s);
        }
    } else {
        for (size_t i = 0; i < m; i++) {
            const double a = r[i] < GGRT_FAR_SQUARED_DISTANCE ? r[i] : GGRT_FAR_SQUARED_DISTANCE;
            double s = sqrt(3.0 * a);
            r[i] = (1.0 + s) * exp(-s);
        }
    }
}

/* w2[i] = (G r)_i^2 for the rows i0 <= i < i1 of G. Four rows per pass over r (four
 * independent sums) was measured as well: 1.6x faster with G in L1, no faster with G
 * from L2 or memory, where the call's time is (session 7, docs/multi_output.md). */
GGRT_HOT
static void g_rows_squared(const ggrt_shared_model *model, const double *r, double *w2,
                           size_t i0, size_t i1) {
    const size_t m = model->m;
    for (size_t i = i0; i < i1; i++) {
        double s = 0.0;
        if (model->G32) {
            const float *row = model->G32 + i * m;
            GGRT_SIMD_SUM(s)
            for (size_t l = 0; l < m; l++) s += (double)row[l] * r[l];
        } else {
            const double *row = model->G + i * m;
            GGRT_SIMD_SUM(s)
            for (size_t l = 0; l < m; l++) s += row[l] * r[l];
        }
        w2[i] = s * s;
    }
}

/* rows of G per pooled task: 64 rows of m doubles (512 KB at m = 1000) */
#define G_ROWS_PER_TASK 64u

typedef struct {
    const ggrt_shared_model *model;
    const double *r;
    double *w2;
} g_rows_job;

static void g_rows_task(void *p, size_t task, size_t thread) {
    (void)thread; /* each task writes its own rows of w2 */
    const g_rows_job *job = (const g_rows_job *)p;
    const size_t i0 = task * G_ROWS_PER_TASK, m = job->model->m;
    g_rows_squared(job->model, job->r, job->w2, i0,
                   i0 + G_ROWS_PER_TASK < m ? i0 + G_ROWS_PER_TASK : m);
}

static int shared_predict(const ggrt_shared_model *model, ggrt_pool *pool, const double *x,
                          double *mean, double *latent_var, double *noisy_var, double *work,
                          size_t work_len) {
    if (!model || !x || !mean) return GGRT_E_ARGUMENT;
    const size_t m = model->m, d = model->d, k = model->k;
    if (!work || work_len < ggrt_shared_workspace_size(model)) return GGRT_E_WORKSPACE;
    const int want_var = latent_var != NULL || noisy_var != NULL;
    if (want_var && !model->has_variance) return GGRT_E_NO_VARIANCE;
    double *z = work, *r = work + d, *w2 = work + d + m;
    for (size_t c = 0; c < d; c++) {
        if (!isfinite(x[c])) return GGRT_E_INPUT;
        z[c] = (x[c] - model->x_mean[c]) * model->inv_scale[c];
    }
    correlations(model, z, r);
    int status = GGRT_OK;
    for (size_t j = 0; j < k; j++) {
        const double *wj = model->mean_w + j * m;
        double s = 0.0;
        GGRT_SIMD_SUM(s)
        for (size_t i = 0; i < m; i++) s += r[i] * wj[i];
        mean[j] = model->y_mean[j] + model->y_scale[j] * s;
        /* as ggrt_predict: NaN marks a broken mean (an overflow to inf was returned
         * as is, found by the fuzzer: sf2 alpha near DBL_MAX) */
        if (!isfinite(mean[j])) {
            mean[j] = NAN;
            status = GGRT_E_NUMERIC;
        }
    }
    if (!want_var) return status;
    /* w = G r, one m x m product for every output; keep w_i^2 (row blocks on the pool's
     * threads: each w_i by the same loop, so the same bits) */
    const size_t n_blocks = (m + G_ROWS_PER_TASK - 1) / G_ROWS_PER_TASK;
    if (pool && n_blocks > 1 && n_blocks <= GGRT_POOL_MAX_TASKS) {
        g_rows_job job = {model, r, w2};
        const int rc = ggrt_internal_pool_run(pool, n_blocks, g_rows_task, &job);
        if (rc != GGRT_OK) return rc;
    } else {
        g_rows_squared(model, r, w2, 0, m);
    }
    for (size_t j = 0; j < k; j++) {
        const double *nu = model->nu + j * m;
        double s = 0.0;
        GGRT_SIMD_SUM(s)
        for (size_t i = 0; i < m; i++) s += w2[i] * nu[i];
        const double sf2 = model->sf2[j], scale2 = model->y_scale[j] * model->y_scale[j];
        double latent = sf2 - s;
        if (!(latent >= -GGRT_VARIANCE_RTOL * sf2)) { /* also catches NaN */
            status = GGRT_E_NUMERIC;
            latent = NAN;
        } else if (latent < 0.0) {
            latent = 0.0;
        }
        if (latent_var) latent_var[j] = scale2 * latent;
        if (noisy_var) noisy_var[j] = scale2 * (latent + model->sn2[j]);
    }
    return status;
}

int ggrt_shared_predict(const ggrt_shared_model *model, const double *x, double *mean,
                        double *latent_var, double *noisy_var, double *work, size_t work_len) {
    return shared_predict(model, NULL, x, mean, latent_var, noisy_var, work, work_len);
}

int ggrt_shared_predict_pool(const ggrt_shared_model *model, ggrt_pool *pool, const double *x,
                             double *mean, double *latent_var, double *noisy_var, double *work,
                             size_t work_len) {
    return shared_predict(model, pool, x, mean, latent_var, noisy_var, work, work_len);
}
