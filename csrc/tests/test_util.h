/*
 * Test helpers for greedygp_rt: a random model builder, an independent writer of the
 * version-1 model format (docs/model-format.md) and a straightforward reference
 * predictor (libm exp, long double accumulation, the doc's formulas verbatim).
 */
#ifndef GGRT_TEST_UTIL_H
#define GGRT_TEST_UTIL_H

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static int tu_failures = 0;

/* With TU_WRAP_MALLOC (link with -Wl,--wrap=malloc,--wrap=calloc,--wrap=realloc,
 * --wrap=free): tu_n_alloc counts every allocation and free */
#ifdef TU_WRAP_MALLOC
static long tu_n_alloc = 0;
void *__real_malloc(size_t n);
void *__real_calloc(size_t a, size_t b);
void *__real_realloc(void *p, size_t n);
void __real_free(void *p);
void *__wrap_malloc(size_t n);
void *__wrap_calloc(size_t a, size_t b);
void *__wrap_realloc(void *p, size_t n);
void __wrap_free(void *p);
void *__wrap_malloc(size_t n) { tu_n_alloc++; return __real_malloc(n); }
void *__wrap_calloc(size_t a, size_t b) { tu_n_alloc++; return __real_calloc(a, b); }
void *__wrap_realloc(void *p, size_t n) { tu_n_alloc++; return __real_realloc(p, n); }
void __wrap_free(void *p) { if (p) tu_n_alloc++; __real_free(p); }
#endif

#define CHECK(cond, ...)                                                                \
    do {                                                                                \
        if (!(cond)) {                                                                  \
            tu_failures++;                                                              \
            fprintf(stderr, "%s:%d: check failed: %s: ", __FILE__, __LINE__, #cond);   \
            fprintf(stderr, __VA_ARGS__);                                               \
            fprintf(stderr, "\n");                                                      \
        }                                                                               \
    } while (0)

/* splitmix64 */
static uint64_t tu_state = 0x9E3779B97F4A7C15ull;
static inline uint64_t tu_next(void) {
    uint64_t z = (tu_state += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}
static inline double tu_uniform(void) { return (double)(tu_next() >> 11) * 0x1.0p-53; }
static inline double tu_normal(void) {
    double u = tu_uniform(), v = tu_uniform();
    if (u < 1e-300) u = 1e-300;
    return sqrt(-2.0 * log(u)) * cos(6.283185307179586 * v);
}

typedef struct {
    size_t m;
    double y_mean, y_scale, log_sf2, log_sn2;
    double *log_ell;          /* [d] */
    double *active;           /* [m][d] */
    double *alpha;            /* [m] */
    double *L, *LM;           /* packed [m(m+1)/2] or NULL */
} tu_output;

typedef struct {
    size_t d, k;
    int has_var;
    double *x_mean, *x_scale;
    tu_output *out;
} tu_model;

static inline void *tu_xmalloc(size_t n) {
    void *p = calloc(n ? n : 1, 1);
    if (!p) {
        fprintf(stderr, "out of memory in test\n");
        exit(2);
    }
    return p;
}

/* lower Cholesky of the dense symmetric A [m][m] into packed P; returns 0 on failure */
static inline int tu_cholesky(const double *A, size_t m, double *P) {
    for (size_t i = 0; i < m; i++) {
        for (size_t j = 0; j <= i; j++) {
            long double s = A[i * m + j];
            for (size_t q = 0; q < j; q++) s -= (long double)P[i * (i + 1) / 2 + q] * P[j * (j + 1) / 2 + q];
            if (i == j) {
                if (s <= 0) return 0;
                P[i * (i + 1) / 2 + i] = (double)sqrtl(s);
            } else {
                P[i * (i + 1) / 2 + j] = (double)(s / P[j * (j + 1) / 2 + j]);
            }
        }
    }
    return 1;
}

static inline double tu_kernel(const tu_model *mod, const tu_output *o, const double *z1,
                        const double *z2) {
    long double s = 0;
    for (size_t q = 0; q < mod->d; q++) {
        long double t = ((long double)z1[q] - z2[q]) / expl(o->log_ell[q]);
        s += t * t;
    }
    return (double)(expl(o->log_sf2) * expl(-0.5L * s));
}

/* A random well-formed model; outputs have m_j = ms[j]. */
static inline tu_model tu_random_model(size_t d, size_t k, const size_t *ms, int has_var) {
    tu_model mod;
    mod.d = d;
    mod.k = k;
    mod.has_var = has_var;
    mod.x_mean = tu_xmalloc(d * sizeof(double));
    mod.x_scale = tu_xmalloc(d * sizeof(double));
    for (size_t q = 0; q < d; q++) {
        mod.x_mean[q] = tu_normal();
        mod.x_scale[q] = 0.5 + 1.5 * tu_uniform();
    }
    mod.out = tu_xmalloc(k * sizeof(tu_output));
    for (size_t j = 0; j < k; j++) {
        tu_output *o = &mod.out[j];
        size_t m = ms[j];
        o->m = m;
        o->y_mean = tu_normal();
        o->y_scale = 0.5 + 2.5 * tu_uniform();
        o->log_sf2 = 0.5 * tu_normal();
        o->log_sn2 = -5.0 + 4.0 * tu_uniform();
        o->log_ell = tu_xmalloc(d * sizeof(double));
        for (size_t q = 0; q < d; q++) o->log_ell[q] = 0.3 + 0.3 * tu_normal() + 0.5 * log((double)d);
        o->active = tu_xmalloc(m * d * sizeof(double));
        for (size_t i = 0; i < m * d; i++) o->active[i] = tu_normal();
        o->alpha = tu_xmalloc(m * sizeof(double));
        for (size_t i = 0; i < m; i++) o->alpha[i] = tu_normal();
        o->L = o->LM = NULL;
        if (has_var) {
            size_t tri = m * (m + 1) / 2;
            double *A = tu_xmalloc(m * m * sizeof(double));
            o->L = tu_xmalloc(tri * sizeof(double));
            o->LM = tu_xmalloc(tri * sizeof(double));
            for (size_t i = 0; i < m; i++)
                for (size_t c = 0; c < m; c++)
                    A[i * m + c] = tu_kernel(&mod, o, o->active + i * d, o->active + c * d) +
                                   (i == c ? 1e-6 * exp(o->log_sf2) : 0.0);
            if (!tu_cholesky(A, m, o->L)) {
                fprintf(stderr, "test model: K_I not positive definite\n");
                exit(2);
            }
            size_t nv = 2 * m;
            double *V = tu_xmalloc(m * nv * sizeof(double));
            for (size_t i = 0; i < m * nv; i++) V[i] = 0.3 * tu_normal();
            for (size_t i = 0; i < m; i++)
                for (size_t c = 0; c <= i; c++) {
                    long double s = (i == c) ? expl(o->log_sn2) : 0;
                    for (size_t q = 0; q < nv; q++) s += (long double)V[i * nv + q] * V[c * nv + q];
                    A[i * m + c] = A[c * m + i] = (double)s;
                }
            if (!tu_cholesky(A, m, o->LM)) {
                fprintf(stderr, "test model: M not positive definite\n");
                exit(2);
            }
            free(V);
            free(A);
        }
    }
    return mod;
}

static inline void tu_free_model(tu_model *mod) {
    for (size_t j = 0; j < mod->k; j++) {
        free(mod->out[j].log_ell);
        free(mod->out[j].active);
        free(mod->out[j].alpha);
        free(mod->out[j].L);
        free(mod->out[j].LM);
    }
    free(mod->out);
    free(mod->x_mean);
    free(mod->x_scale);
}

/* ---------------------------------------------------------------- writer */

typedef struct {
    unsigned char *p;
    size_t len, cap;
} tu_buf;

static inline void tu_put(tu_buf *b, const void *src, size_t n) {
    if (b->len + n > b->cap) {
        size_t cap = b->cap ? b->cap : 256;
        while (cap < b->len + n) cap *= 2;
        unsigned char *np = realloc(b->p, cap);
        if (!np) exit(2);
        b->p = np;
        b->cap = cap;
    }
    memcpy(b->p + b->len, src, n);
    b->len += n;
}
static inline void tu_u32(tu_buf *b, uint32_t v) {
    unsigned char c[4] = {(unsigned char)v, (unsigned char)(v >> 8), (unsigned char)(v >> 16),
                          (unsigned char)(v >> 24)};
    tu_put(b, c, 4);
}
static inline void tu_u64(tu_buf *b, uint64_t v) {
    tu_u32(b, (uint32_t)v);
    tu_u32(b, (uint32_t)(v >> 32));
}
static inline void tu_f64(tu_buf *b, double v) {
    uint64_t u;
    memcpy(&u, &v, 8);
    tu_u64(b, u);
}
static inline void tu_set_u32(unsigned char *p, uint32_t v) {
    for (int i = 0; i < 4; i++) p[i] = (unsigned char)(v >> (8 * i));
}
static inline void tu_set_u64(unsigned char *p, uint64_t v) {
    for (int i = 0; i < 8; i++) p[i] = (unsigned char)(v >> (8 * i));
}

/* bitwise CRC-32 (zlib), independent of the library's table version */
static inline uint32_t tu_crc32(const unsigned char *p, size_t n) {
    uint32_t crc = 0xFFFFFFFFu;
    for (size_t i = 0; i < n; i++) {
        crc ^= p[i];
        for (int j = 0; j < 8; j++) crc = (crc & 1u) ? 0xEDB88320u ^ (crc >> 1) : crc >> 1;
    }
    return ~crc;
}

/* Recompute total_size and the CRC after an edit (so that deeper checks are reached). */
static inline void tu_refresh(unsigned char *p, size_t len) {
    tu_set_u64(p + 16, len);
    tu_set_u32(p + len - 8, tu_crc32(p, len - 8));
}

static const char tu_metadata[] = "{\"library\": \"greedygp\", \"test\": \"c\"}";

/* Encode mod as a version-1 model file (caller frees .p). */
static inline tu_buf tu_encode(const tu_model *mod) {
    tu_buf b = {NULL, 0, 0};
    size_t meta = sizeof tu_metadata - 1;
    tu_put(&b, "GREEDYGP", 8);
    tu_u32(&b, 1);
    tu_u32(&b, mod->has_var ? 1u : 0u);
    tu_u64(&b, 0); /* total_size, patched below */
    tu_u32(&b, 1);
    tu_u32(&b, (uint32_t)mod->d);
    tu_u32(&b, (uint32_t)mod->k);
    tu_u32(&b, 0);
    tu_u64(&b, meta);
    tu_u64(&b, 0);
    tu_u64(&b, 0);
    tu_put(&b, tu_metadata, meta);
    while (b.len % 8) tu_put(&b, "", 1);
    for (size_t q = 0; q < mod->d; q++) tu_f64(&b, mod->x_mean[q]);
    for (size_t q = 0; q < mod->d; q++) tu_f64(&b, mod->x_scale[q]);
    for (size_t j = 0; j < mod->k; j++) {
        const tu_output *o = &mod->out[j];
        tu_u64(&b, o->m);
        tu_f64(&b, o->y_mean);
        tu_f64(&b, o->y_scale);
        for (size_t q = 0; q < mod->d; q++) tu_f64(&b, o->log_ell[q]);
        tu_f64(&b, o->log_sf2);
        tu_f64(&b, o->log_sn2);
        for (size_t i = 0; i < o->m * mod->d; i++) tu_f64(&b, o->active[i]);
        for (size_t i = 0; i < o->m; i++) tu_f64(&b, o->alpha[i]);
        if (mod->has_var) {
            size_t tri = o->m * (o->m + 1) / 2;
            for (size_t i = 0; i < tri; i++) tu_f64(&b, o->L[i]);
            for (size_t i = 0; i < tri; i++) tu_f64(&b, o->LM[i]);
        }
    }
    tu_u32(&b, 0);
    tu_u32(&b, 0);
    tu_refresh(b.p, b.len);
    return b;
}

/*
 * A random shared-kernel model (version 2, docs/model-format.md "Version 2"): k outputs
 * with m active points each, output 0's active inputs and length scales copied to
 * every output (as the format requires), encoded with its shared section. The section
 * is well-formed, not the fitted one: G = L_0^-1 sqrt(sf2_0) (L_0 = chol of output 0's
 * K_I, so G r has norm <= 1 for a correlation vector r) and nu[j][i] in [0, 0.9 sf2_j],
 * so that every latent variance lies in [0.1 sf2_j, sf2_j]. Without has_var the
 * section is empty. The caller frees .p.
 */
static inline tu_buf tu_encode_shared(size_t d, size_t k, size_t m, int has_var) {
    size_t *ms = tu_xmalloc(k * sizeof(size_t));
    for (size_t j = 0; j < k; j++) ms[j] = m;
    tu_model mod = tu_random_model(d, k, ms, 1);
    free(ms);
    for (size_t j = 1; j < k; j++) {
        memcpy(mod.out[j].active, mod.out[0].active, m * d * sizeof(double));
        memcpy(mod.out[j].log_ell, mod.out[0].log_ell, d * sizeof(double));
    }
    mod.has_var = has_var;
    tu_buf v1 = tu_encode(&mod);
    tu_buf b = {NULL, 0, 0};
    tu_put(&b, v1.p, v1.len - 8);
    tu_set_u32(b.p + 8, 2);                            /* version 2 */
    tu_set_u32(b.p + 12, has_var ? 3u : 2u);           /* variance, shared */
    if (has_var) {
        /* G = (L_0 / sqrt(sf2_0))^-1, row-major, by forward substitution per column */
        const double *L = mod.out[0].L, scale = sqrt(exp(mod.out[0].log_sf2));
        double *G = tu_xmalloc(m * m * sizeof(double));
        for (size_t c = 0; c < m; c++)
            for (size_t i = c; i < m; i++) {
                long double s = i == c ? 1.0L : 0.0L;
                for (size_t q = c; q < i; q++) s -= (long double)L[i * (i + 1) / 2 + q] / scale * G[q * m + c];
                G[i * m + c] = (double)(s / (L[i * (i + 1) / 2 + i] / scale));
            }
        for (size_t i = 0; i < m * m; i++) tu_f64(&b, G[i]);
        for (size_t j = 0; j < k; j++)
            for (size_t i = 0; i < m; i++)
                tu_f64(&b, 0.9 * tu_uniform() * exp(mod.out[j].log_sf2));
        free(G);
    }
    tu_u32(&b, 0);
    tu_u32(&b, 0);
    tu_refresh(b.p, b.len);
    free(v1.p);
    tu_free_model(&mod);
    return b;
}

/* --------------------------------------------------------------- reference */

/*
 * docs/model-format.md "Prediction" for output j at raw x: mean, latent, noisy, and
 * mean_scale = |y_mean| + y_scale * sum_i |k_i alpha_i| (the size of the summed terms).
 */
static inline void tu_reference(const tu_model *mod, size_t j, const double *x, double *mean,
                         double *latent, double *noisy, double *mean_scale) {
    const tu_output *o = &mod->out[j];
    size_t d = mod->d, m = o->m;
    double *z = tu_xmalloc(d * sizeof(double));
    long double *kv = tu_xmalloc(m * sizeof(long double));
    for (size_t q = 0; q < d; q++) z[q] = (x[q] - mod->x_mean[q]) / mod->x_scale[q];
    long double s = 0, sa = 0;
    for (size_t i = 0; i < m; i++) {
        kv[i] = tu_kernel(mod, o, z, o->active + i * d);
        s += kv[i] * o->alpha[i];
        sa += fabsl(kv[i] * o->alpha[i]);
    }
    *mean = (double)(o->y_mean + o->y_scale * s);
    *mean_scale = (double)(fabs(o->y_mean) + o->y_scale * sa);
    if (mod->has_var && latent) {
        long double *w = tu_xmalloc(m * sizeof(long double));
        long double w2 = 0, u2 = 0;
        for (size_t i = 0; i < m; i++) {
            long double t = kv[i];
            for (size_t c = 0; c < i; c++) t -= o->L[i * (i + 1) / 2 + c] * w[c];
            w[i] = t / o->L[i * (i + 1) / 2 + i];
            w2 += w[i] * w[i];
        }
        for (size_t i = 0; i < m; i++) {
            long double t = w[i];
            for (size_t c = 0; c < i; c++) t -= o->LM[i * (i + 1) / 2 + c] * w[c];
            w[i] = t / o->LM[i * (i + 1) / 2 + i];
            u2 += w[i] * w[i];
        }
        long double lat = expl(o->log_sf2) - w2 + expl(o->log_sn2) * u2;
        if (lat < 0) lat = 0;
        *latent = (double)(o->y_scale * o->y_scale * lat);
        *noisy = (double)(o->y_scale * o->y_scale * (lat + expl(o->log_sn2)));
        free(w);
    }
    free(kv);
    free(z);
}

/* y_scale^2 (sf2 + sn2): the size of the terms of the variance */
static inline double tu_var_scale(const tu_model *mod, size_t j) {
    const tu_output *o = &mod->out[j];
    return o->y_scale * o->y_scale * (exp(o->log_sf2) + exp(o->log_sn2));
}

#endif
