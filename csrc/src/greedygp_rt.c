/*
 * greedygp_rt: real-time prediction from a greedygp model file. See greedygp_rt.h and
 * docs/model-format.md (format version 1) and docs/realtime.md.
 *
 * Layout after load (one allocation, 64-byte aligned arrays), per output j:
 *   s      [d]          c / (ell_k * x_scale_k): raw (x - x_mean) to the pre-scaled
 *                       space in which a = ||zs - zt_i||^2 = c^2 r^2 and the kernel is
 *                       sf2 exp(-a) (SE, c = sqrt(1/2)), sf2 (1 + s + a/3) exp(-s)
 *                       (Matern-5/2, c = sqrt(5), s = sqrt(a)) or sf2 (1 + s) exp(-s)
 *                       (Matern-3/2, c = sqrt(3)); see kernel_scale()
 *   zt     [d][m_pad]   active inputs pre-scaled by c/ell, transposed so that
 *                       the loop over active points is contiguous (vectorisable);
 *                       columns m..m_pad-1 are 0
 *   alpha2 [m_pad]      alpha * sf2 * y_scale (0 in the padding)
 *   T      [m(m+1)/2]   variance factor (variance files, default): lower triangular
 *                       with ||T k||^2 = ||L^-1 k||^2 - sn2 ||L_M^-1 L^-1 k||^2, so the
 *                       latent variance is sf2 - ||T k||^2, one triangular mat-vec
 *                       (half the data of two solves, no dependency chain); see
 *                       build_variance_factor()
 *   T_hi, T_q, T_scale  GGRT_LOAD_COMPACT_VARIANCE: T ~ T_hi + T_q * T_scale[row], float32
 *                       [m(m+1)/2] and int16 [m(m+1)/2] in T's storage (6 of its 8 bytes
 *                       per entry), the per-row scales [m] in L_M's (unused with T); the
 *                       reconstruction error is at most max_row |T - T_hi| / 65534, about
 *                       2^-40 max_row |T|, against 2^-25 |T| for float32 alone
 *   L, LM  [m(m+1)/2]   the two packed Cholesky factors as in the file, used by exact
 *                       forward solves instead when GGRT_LOAD_SOLVE_VARIANCE is given or
 *                       the factor T does not exist (I - sn2 M^-1 not positive definite)
 * Prediction writes nothing but the caller's arrays and stack buffers.
 */
#if !defined(_WIN32) && !defined(_POSIX_C_SOURCE)
#define _POSIX_C_SOURCE 200809L /* open, fstat, read, close (the file loader only) */
#endif
#include "greedygp_rt.h"
#include "ggrt_crc32.h"
#include "ggrt_exp.h"
#include "ggrt_layout.h"
#include "ggrt_simd.h"

#include <errno.h>
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#if !defined(_WIN32)
#include <fcntl.h>
#include <unistd.h>
#endif

#define GGRT_ALIGN 64u
#define GGRT_PAD 8u   /* m is padded to a multiple of this many doubles */

typedef struct ggrt_output {
    int kernel; /* ggrt_kernel_id, the same for every output of a model */
    size_t m, m_pad;
    double y_mean, y_scale, sf2, sn2;
    double var_scale; /* y_scale^2 */
    int method;       /* GGRT_VARIANCE_FACTOR: L holds T; GGRT_VARIANCE_COMPACT: T_hi, T_q
                         (in L's storage) and T_scale (in LM's) hold T; GGRT_VARIANCE_SOLVES:
                         L, LM */
    const double *s, *zt, *alpha2, *L, *LM;
    const float *T_hi;         /* [m(m+1)/2] float32(T), packed by rows */
    const int16_t *T_q;        /* [m(m+1)/2] round((T - T_hi) / T_scale[row]) */
    const double *T_scale;     /* [m] per row: max |T - T_hi| / 32767 */
} ggrt_output;

struct ggrt_model {
    void *raw; /* the malloc'ed block holding this struct and every array */
    size_t d, k, work_len;
    int has_var;
    int kernel; /* ggrt_kernel_id */
    const double *x_mean;
    const ggrt_output *out;
};

/* ------------------------------------------------------------------ messages */

const char *ggrt_strerror(int status) {
    switch (status) {
    case GGRT_OK: return "success";
    case GGRT_E_ARGUMENT: return "invalid argument";
    case GGRT_E_IO: return "cannot read the model file";
    case GGRT_E_NOMEM: return "out of memory";
    case GGRT_E_NOT_MODEL: return "not a greedygp model file";
    case GGRT_E_VERSION: return "unsupported model format version";
    case GGRT_E_SIZE: return "model file truncated, padded or with inconsistent sizes";
    case GGRT_E_CHECKSUM: return "model file checksum mismatch (corrupted)";
    case GGRT_E_INVALID: return "invalid value in the model file";
    case GGRT_E_NO_VARIANCE: return "the model file holds no variance factors";
    case GGRT_E_WORKSPACE: return "workspace missing or too small";
    case GGRT_E_INPUT: return "non-finite value in the input";
    case GGRT_E_NUMERIC: return "non-finite or negative prediction (numerically broken model)";
    case GGRT_E_THREAD: return "a worker thread could not be started or pinned to its CPU";
    case 20: return "busy: the pool serves another call, or every spare buffer is held by a reader";
    default: return "unknown error";
    }
}

#define GGRT_STR_(x) #x
#define GGRT_STR(x) GGRT_STR_(x)
const char *ggrt_version(void) {
    return GGRT_STR(GGRT_VERSION_MAJOR) "." GGRT_STR(GGRT_VERSION_MINOR) "." GGRT_STR(
        GGRT_VERSION_PATCH);
}

typedef struct {
    char *buf;
    size_t len;
    const char *name;
} errsink;

#if defined(__GNUC__)
__attribute__((format(printf, 3, 4)))
#endif
static int fail(errsink *e, int code, const char *fmt, ...) {
    if (e->buf && e->len > 0) {
        int n = snprintf(e->buf, e->len, "%s: ", e->name ? e->name : "model");
        if (n < 0) n = 0;
        if ((size_t)n < e->len) {
            va_list ap;
            va_start(ap, fmt);
            vsnprintf(e->buf + n, e->len - (size_t)n, fmt, ap);
            va_end(ap);
        }
    }
    return code;
}

/* ------------------------------------------------------------ byte helpers */

static uint32_t rd32(const unsigned char *p) {
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
           ((uint32_t)p[3] << 24);
}

static uint64_t rd64(const unsigned char *p) {
    return (uint64_t)rd32(p) | ((uint64_t)rd32(p + 4) << 32);
}

static double rdf64(const unsigned char *p) {
    uint64_t u = rd64(p);
    double v;
    memcpy(&v, &u, sizeof v);
    return v;
}

static int mul_ok(uint64_t a, uint64_t b, uint64_t *r) {
    if (a != 0 && b > UINT64_MAX / a) return 0;
    *r = a * b;
    return 1;
}

static int add_ok(uint64_t a, uint64_t b, uint64_t *r) {
    if (b > UINT64_MAX - a) return 0;
    *r = a + b;
    return 1;
}

/* ----------------------------------------------------------------- parser */

#define HEADER_SIZE 64u
#define TRAILER_SIZE 8u

typedef struct {
    const unsigned char *p;
    uint64_t pos, end; /* end = start of the trailer */
    errsink *e;
} cursor;

/* Claim count doubles at the cursor (checked); *at receives their offset. */
static int take_doubles(cursor *c, uint64_t count, uint64_t *at, const char *what, size_t j) {
    uint64_t bytes;
    if (!mul_ok(count, 8u, &bytes) || bytes > c->end - c->pos)
        return fail(c->e, GGRT_E_SIZE, "file ends inside output %zu %s (truncated or corrupted)",
                    j, what);
    *at = c->pos;
    c->pos += bytes;
    return GGRT_OK;
}

static int all_finite(const unsigned char *p, uint64_t count) {
    for (uint64_t i = 0; i < count; i++)
        if (!isfinite(rdf64(p + 8u * i))) return 0;
    return 1;
}

/* Bump allocator over the model block; with base == NULL it only measures. */
typedef struct {
    unsigned char *base;
    uint64_t off;
    int overflow;
} arena;

static void *arena_take(arena *a, uint64_t bytes) {
    uint64_t start, end;
    if (!add_ok(a->off, GGRT_ALIGN - 1u, &start) || !add_ok(start & ~(uint64_t)(GGRT_ALIGN - 1u),
                                                            bytes, &end)) {
        a->overflow = 1;
        return NULL;
    }
    start &= ~(uint64_t)(GGRT_ALIGN - 1u);
    a->off = end;
    return a->base ? (void *)(a->base + start) : NULL;
}

static double *arena_doubles(arena *a, uint64_t count) {
    uint64_t bytes;
    if (!mul_ok(count, 8u, &bytes)) {
        a->overflow = 1;
        return NULL;
    }
    return (double *)arena_take(a, bytes);
}

/*
 * Validate the file (both passes) and, when a->base != NULL, fill the model placed at
 * the start of the arena; when lay != NULL, report the file's layout there
 * (ggrt_layout.h). Returns a status; the message is in e.
 */
static int build_variance_factor(ggrt_output *o, double *T);
static int compact_factor(ggrt_output *o, double *L, double *LM, uint64_t tri);

/* The input scaling c of the layout comment: a = c^2 r^2 is what the profile reads. */
static double kernel_scale(uint32_t kernel) {
    switch (kernel) {
    case GGRT_KERNEL_SE_ARD: return sqrt(0.5);
    case GGRT_KERNEL_MATERN52_ARD: return sqrt(5.0);
    case GGRT_KERNEL_MATERN32_ARD: return sqrt(3.0);
    default: return 0.0;
    }
}

static int parse(const unsigned char *p, size_t size, unsigned flags_in, arena *a, errsink *e,
                 ggrt_layout *lay) {
    if (size < HEADER_SIZE + TRAILER_SIZE)
        return fail(e, GGRT_E_SIZE, "only %zu bytes, too short to be a greedygp model", size);
    if (memcmp(p, "GREEDYGP", 8) != 0)
        return fail(e, GGRT_E_NOT_MODEL, "not a greedygp model file (bad magic)");
    uint32_t version = rd32(p + 8), flags = rd32(p + 12);
    uint64_t total = rd64(p + 16);
    uint32_t kernel = rd32(p + 24), d32 = rd32(p + 28), k32 = rd32(p + 32), res0 = rd32(p + 36);
    uint64_t meta = rd64(p + 40), res1 = rd64(p + 48), res2 = rd64(p + 56);
    if (version != GGRT_FORMAT_VERSION)
        return fail(e, GGRT_E_VERSION,
                    "unsupported format version %u (this library reads version %d)",
                    (unsigned)version, GGRT_FORMAT_VERSION);
    if (total != (uint64_t)size)
        return fail(e, GGRT_E_SIZE,
                    "header says %llu bytes but the file has %zu (truncated or padded)",
                    (unsigned long long)total, size);
    uint32_t crc = rd32(p + size - 8), res3 = rd32(p + size - 4);
    if (crc != ggrt_crc32(p, size - 8))
        return fail(e, GGRT_E_CHECKSUM, "checksum mismatch (the file is corrupted)");
    if (!(kernel_scale(kernel) > 0.0))
        return fail(e, GGRT_E_INVALID, "unknown kernel id %u", (unsigned)kernel);
    if ((flags & ~1u) || res0 || res1 || res2 || res3)
        return fail(e, GGRT_E_INVALID, "unknown flags or non-zero reserved fields");
    if (d32 < 1 || k32 < 1)
        return fail(e, GGRT_E_INVALID, "n_features=%u, n_outputs=%u; both must be >= 1",
                    (unsigned)d32, (unsigned)k32);
    const int has_var = (int)(flags & 1u);
    const uint64_t d = d32, k = k32;
    cursor c = {p, HEADER_SIZE, (uint64_t)size - TRAILER_SIZE, e};
    if (lay) {
        lay->kernel = kernel;
        lay->has_var = has_var;
        lay->d = d;
        lay->k = k;
    }

    /* metadata and its padding to a multiple of 8 */
    uint64_t meta_padded;
    if (!add_ok(meta, 7u, &meta_padded) || (meta_padded & ~(uint64_t)7u) > c.end - c.pos)
        return fail(e, GGRT_E_SIZE, "file ends inside the metadata (truncated or corrupted)");
    for (uint64_t i = meta; i < (meta_padded & ~(uint64_t)7u); i++)
        if (p[c.pos + i] != 0) return fail(e, GGRT_E_INVALID, "non-zero metadata padding");
    c.pos += meta_padded & ~(uint64_t)7u;

    uint64_t xm_at, xs_at;
    if (d > (c.end - c.pos) / 16u)
        return fail(e, GGRT_E_SIZE, "file ends inside x_mean/x_scale (truncated or corrupted)");
    xm_at = c.pos;
    xs_at = c.pos + 8u * d;
    c.pos += 16u * d;
    if (lay) {
        lay->xm_at = xm_at;
        lay->xs_at = xs_at;
    }
    if (!all_finite(p + xm_at, 2u * d))
        return fail(e, GGRT_E_INVALID, "non-finite value in x_mean or x_scale");
    for (uint64_t i = 0; i < d; i++)
        if (!(rdf64(p + xs_at + 8u * i) > 0.0))
            return fail(e, GGRT_E_INVALID, "x_scale must be positive");

    /* the model struct, the output table and x_mean come first in the block */
    ggrt_model *model = (ggrt_model *)arena_take(a, sizeof(ggrt_model));
    uint64_t out_bytes;
    ggrt_output *outs = NULL;
    if (mul_ok(k, sizeof(ggrt_output), &out_bytes)) outs = (ggrt_output *)arena_take(a, out_bytes);
    else a->overflow = 1;
    double *x_mean = arena_doubles(a, d);
    if (a->base) {
        model->raw = a->base;
        model->d = (size_t)d;
        model->k = (size_t)k;
        model->has_var = has_var;
        model->kernel = (int)kernel;
        model->x_mean = x_mean;
        model->out = outs;
        model->work_len = 0;
        for (uint64_t i = 0; i < d; i++) x_mean[i] = rdf64(p + xm_at + 8u * i);
    }

    const double input_scale = kernel_scale(kernel);
    uint64_t max_pad = 0;
    for (uint64_t j = 0; j < k; j++) {
        size_t jj = (size_t)j;
        if (c.end - c.pos < 8u)
            return fail(e, GGRT_E_SIZE, "file ends inside output %zu header (truncated or corrupted)",
                        jj);
        uint64_t m = rd64(p + c.pos);
        c.pos += 8u;
        if (m < 1) return fail(e, GGRT_E_INVALID, "output %zu has n_active=0", jj);
        uint64_t head_at = 0, act_at = 0, alpha_at = 0, l_at = 0, lm_at = 0, md = 0, tri = 0, m_pad;
        int rc;
        if ((rc = take_doubles(&c, d + 4u, &head_at, "header", jj)) != GGRT_OK) return rc;
        if (!mul_ok(m, d, &md))
            return fail(e, GGRT_E_SIZE, "output %zu: n_active=%llu overflows", jj,
                        (unsigned long long)m);
        if ((rc = take_doubles(&c, md, &act_at, "active_inputs", jj)) != GGRT_OK) return rc;
        if ((rc = take_doubles(&c, m, &alpha_at, "alpha", jj)) != GGRT_OK) return rc;
        if (has_var) {
            /* m <= file size / 8 here, so m * (m + 1) cannot overflow 64 bits */
            tri = (m % 2u == 0) ? (m / 2u) * (m + 1u) : m * ((m + 1u) / 2u);
            if ((rc = take_doubles(&c, tri, &l_at, "chol_active", jj)) != GGRT_OK) return rc;
            if ((rc = take_doubles(&c, tri, &lm_at, "chol_m", jj)) != GGRT_OK) return rc;
        }
        /* every double of the block is finite */
        if (!all_finite(p + head_at, d + 4u))
            return fail(e, GGRT_E_INVALID, "non-finite value in output %zu header", jj);
        if (!all_finite(p + act_at, md))
            return fail(e, GGRT_E_INVALID, "non-finite value in output %zu active_inputs", jj);
        if (!all_finite(p + alpha_at, m))
            return fail(e, GGRT_E_INVALID, "non-finite value in output %zu alpha", jj);
        if (has_var && !(all_finite(p + l_at, tri) && all_finite(p + lm_at, tri)))
            return fail(e, GGRT_E_INVALID, "non-finite value in output %zu Cholesky factors",
                        jj);
        if (lay && lay->out)
            lay->out[j] = (ggrt_layout_output){m, head_at, act_at, alpha_at, l_at, lm_at};
        const double y_mean = rdf64(p + head_at), y_scale = rdf64(p + head_at + 8u);
        if (!(y_scale > 0.0)) return fail(e, GGRT_E_INVALID, "output %zu has y_scale <= 0", jj);
        if (has_var) {
            uint64_t off = 0;
            for (uint64_t i = 0; i < m; off += i + 1u, i++) {
                if (!(rdf64(p + l_at + 8u * (off + i)) > 0.0) ||
                    !(rdf64(p + lm_at + 8u * (off + i)) > 0.0))
                    return fail(e, GGRT_E_INVALID,
                                "output %zu has a Cholesky factor with diagonal <= 0", jj);
            }
        }
        /* derived quantities must be finite and positive (no overflow in exp/scaling) */
        const double sf2 = exp(rdf64(p + head_at + 8u * (d + 2u)));
        const double sn2 = exp(rdf64(p + head_at + 8u * (d + 3u)));
        const double var_scale = y_scale * y_scale;
        if (!(isfinite(sf2) && sf2 > 0.0 && isfinite(sn2) && sn2 > 0.0 && isfinite(var_scale) &&
              var_scale > 0.0 && isfinite(var_scale * sn2) && isfinite(sf2 * y_scale)))
            return fail(e, GGRT_E_INVALID,
                        "output %zu: signal/noise variance or y_scale out of range", jj);
        for (uint64_t i = 0; i < d; i++) {
            double ell = exp(rdf64(p + head_at + 8u * (2u + i)));
            double cs = input_scale / ell;
            double s = cs / rdf64(p + xs_at + 8u * i);
            /* ell = +inf (cs = 0) ignores the feature, as the Python formula does */
            if (!(ell > 0.0 && isfinite(cs) && isfinite(s)))
                return fail(e, GGRT_E_INVALID, "output %zu: length scale %llu out of range", jj,
                            (unsigned long long)i);
        }
        const double ascale = sf2 * y_scale;
        for (uint64_t i = 0; i < m; i++)
            if (!isfinite(rdf64(p + alpha_at + 8u * i) * ascale))
                return fail(e, GGRT_E_INVALID, "output %zu: alpha out of range", jj);

        m_pad = (m + (GGRT_PAD - 1u)) / GGRT_PAD * GGRT_PAD; /* m <= size / 8: no overflow */
        if (m_pad > max_pad) max_pad = m_pad;
        uint64_t dm_pad;
        if (!mul_ok(d, m_pad, &dm_pad)) {
            a->overflow = 1;
            dm_pad = 0;
        }
        double *s = arena_doubles(a, d);
        double *zt = arena_doubles(a, dm_pad);
        double *alpha2 = arena_doubles(a, m_pad);
        double *L = has_var ? arena_doubles(a, tri) : NULL;
        double *LM = has_var ? arena_doubles(a, tri) : NULL;
        if (a->base) {
            ggrt_output *o = &outs[j];
            o->kernel = (int)kernel;
            o->m = (size_t)m;
            o->m_pad = (size_t)m_pad;
            o->y_mean = y_mean;
            o->y_scale = y_scale;
            o->sf2 = sf2;
            o->sn2 = sn2;
            o->var_scale = var_scale;
            for (uint64_t i = 0; i < d; i++) {
                double cs = input_scale / exp(rdf64(p + head_at + 8u * (2u + i)));
                s[i] = cs / rdf64(p + xs_at + 8u * i);
                for (uint64_t r = 0; r < m_pad; r++)
                    zt[i * m_pad + r] = r < m ? rdf64(p + act_at + 8u * (r * d + i)) * cs : 0.0;
            }
            for (uint64_t r = 0; r < m_pad; r++)
                alpha2[r] = r < m ? rdf64(p + alpha_at + 8u * r) * ascale : 0.0;
            if (has_var) {
                for (uint64_t i = 0; i < tri; i++) {
                    L[i] = rdf64(p + l_at + 8u * i);
                    LM[i] = rdf64(p + lm_at + 8u * i);
                }
            }
            o->s = s;
            o->zt = zt;
            o->alpha2 = alpha2;
            o->L = L;
            o->LM = LM;
            o->T_hi = NULL;
            o->T_q = NULL;
            o->T_scale = NULL;
            o->method = has_var ? GGRT_VARIANCE_SOLVES : 0;
            if (has_var && !(flags_in & GGRT_LOAD_SOLVE_VARIANCE)) {
                int vr = build_variance_factor(o, L);
                if (vr == GGRT_E_NOMEM)
                    return fail(e, GGRT_E_NOMEM, "cannot allocate load-time buffers");
                if (vr == GGRT_OK && (flags_in & GGRT_LOAD_COMPACT_VARIANCE)) {
                    if (compact_factor(o, L, LM, tri) != GGRT_OK)
                        return fail(e, GGRT_E_NOMEM, "cannot allocate load-time buffers");
                } else if (vr == GGRT_OK) {
                    o->method = GGRT_VARIANCE_FACTOR;
                } else { /* no factor: restore L (overwritten) for the exact solves */
                    for (uint64_t i = 0; i < tri; i++) L[i] = rdf64(p + l_at + 8u * i);
                }
            }
        }
    }
    if (c.pos != c.end)
        return fail(e, GGRT_E_SIZE, "%llu unexpected bytes before the trailer",
                    (unsigned long long)(c.end - c.pos));
    if (a->base) model->work_len = (size_t)max_pad;
    (void)arena_take(a, 0);
    if (a->overflow) return fail(e, GGRT_E_NOMEM, "model too large for this machine");
    return GGRT_OK;
}

static int load_named(const unsigned char *p, size_t size, unsigned flags, ggrt_model **out,
                      errsink *e) {
    arena measure = {NULL, 0, 0};
    int rc = parse(p, size, flags, &measure, e, NULL);
    if (rc != GGRT_OK) return rc;
    uint64_t bytes;
    if (!add_ok(measure.off, GGRT_ALIGN, &bytes) || bytes > (uint64_t)SIZE_MAX)
        return fail(e, GGRT_E_NOMEM, "model too large for this machine");
    void *raw = malloc((size_t)bytes);
    if (!raw) return fail(e, GGRT_E_NOMEM, "cannot allocate %llu bytes for the model",
                          (unsigned long long)bytes);
    uintptr_t base = ((uintptr_t)raw + (GGRT_ALIGN - 1u)) & ~(uintptr_t)(GGRT_ALIGN - 1u);
    arena fill = {(unsigned char *)base, 0, 0};
    rc = parse(p, size, flags, &fill, e, NULL);
    if (rc != GGRT_OK) { /* only allocation of load-time buffers can fail here */
        free(raw);
        return rc;
    }
    ggrt_model *model = (ggrt_model *)fill.base;
    model->raw = raw;
    *out = model;
    return GGRT_OK;
}

static int check_load_flags(unsigned flags, errsink *e) {
    if (flags & ~(unsigned)(GGRT_LOAD_SOLVE_VARIANCE | GGRT_LOAD_COMPACT_VARIANCE))
        return fail(e, GGRT_E_ARGUMENT, "unknown load flags 0x%x", flags);
    if ((flags & GGRT_LOAD_SOLVE_VARIANCE) && (flags & GGRT_LOAD_COMPACT_VARIANCE))
        return fail(e, GGRT_E_ARGUMENT,
                    "GGRT_LOAD_SOLVE_VARIANCE and GGRT_LOAD_COMPACT_VARIANCE are exclusive");
    return GGRT_OK;
}

int ggrt_load_memory(const void *data, size_t size, ggrt_model **out, char *err,
                     size_t err_len) {
    return ggrt_load_memory_ex(data, size, 0u, out, err, err_len);
}

int ggrt_load_file(const char *path, ggrt_model **out, char *err, size_t err_len) {
    return ggrt_load_file_ex(path, 0u, out, err, err_len);
}

int ggrt_load_memory_ex(const void *data, size_t size, unsigned flags, ggrt_model **out,
                        char *err, size_t err_len) {
    errsink e = {err, err_len, "model"};
    if (err && err_len) err[0] = '\0';
    if (!out) return fail(&e, GGRT_E_ARGUMENT, "out is NULL");
    *out = NULL;
    if (!data) return fail(&e, GGRT_E_ARGUMENT, "data is NULL");
    int rc = check_load_flags(flags, &e);
    if (rc != GGRT_OK) return rc;
    return load_named((const unsigned char *)data, size, flags, out, &e);
}

/*
 * The file loader reads the 64-byte header first and checks the magic, the version and
 * the declared total size against the file's size and GGRT_MAX_FILE_SIZE; only then
 * does it allocate and read exactly that many bytes. Non-regular files (directories,
 * FIFOs, devices such as /dev/zero) are refused before any read; a FIFO is opened
 * without blocking (O_NONBLOCK) so that it cannot hang the caller.
 */
#if defined(_WIN32)
typedef struct {
    FILE *f;
} model_file;

static int file_open(model_file *mf, const char *path, uint64_t *size, errsink *e) {
    struct _stat64 st;
    if (_stat64(path, &st) != 0) return fail(e, GGRT_E_IO, "cannot open the model file");
    if ((st.st_mode & _S_IFMT) != _S_IFREG)
        return fail(e, GGRT_E_IO, "not a regular file (a directory or a device?)");
    mf->f = fopen(path, "rb");
    if (!mf->f) return fail(e, GGRT_E_IO, "cannot open the model file");
    *size = (uint64_t)st.st_size;
    return GGRT_OK;
}

/* Read exactly n bytes; returns the number read (< n at end of file or on error). */
static size_t file_read(model_file *mf, unsigned char *buf, size_t n) {
    return fread(buf, 1, n, mf->f);
}

static void file_close(model_file *mf) {
    if (mf->f) fclose(mf->f);
}
#else
typedef struct {
    int fd;
} model_file;

static int file_open(model_file *mf, const char *path, uint64_t *size, errsink *e) {
    mf->fd = open(path, O_RDONLY | O_NONBLOCK | O_CLOEXEC);
    if (mf->fd < 0) return fail(e, GGRT_E_IO, "cannot open the model file");
    struct stat st;
    if (fstat(mf->fd, &st) != 0) return fail(e, GGRT_E_IO, "cannot read the model file");
    if (!S_ISREG(st.st_mode))
        return fail(e, GGRT_E_IO,
                    "not a regular file (is it a directory, a FIFO or a device?)");
    if (st.st_size < 0) return fail(e, GGRT_E_IO, "cannot read the model file");
    *size = (uint64_t)st.st_size;
    return GGRT_OK;
}

static size_t file_read(model_file *mf, unsigned char *buf, size_t n) {
    size_t got = 0;
    while (got < n) {
        size_t chunk = n - got > ((size_t)1 << 30) ? ((size_t)1 << 30) : n - got;
        ssize_t r = read(mf->fd, buf + got, chunk);
        if (r < 0 && errno == EINTR) continue;
        if (r <= 0) break;
        got += (size_t)r;
    }
    return got;
}

static void file_close(model_file *mf) {
    if (mf->fd >= 0) close(mf->fd);
}
#endif

/* Read the whole file into *data (malloc'ed) after the header checks above. */
/* version: the format version the caller reads; 0 leaves the check to the caller's parser. */
static int read_file_checked(model_file *mf, const char *path, uint32_t version,
                             unsigned char **data, size_t *size, errsink *e) {
    uint64_t file_size = 0;
    int rc = file_open(mf, path, &file_size, e);
    if (rc != GGRT_OK) return rc;
    unsigned char head[HEADER_SIZE];
    const size_t head_len = file_size < HEADER_SIZE ? (size_t)file_size : HEADER_SIZE;
    if (file_read(mf, head, head_len) != head_len)
        return fail(e, GGRT_E_IO, "cannot read the model file header");
    if (file_size < HEADER_SIZE + TRAILER_SIZE) {
        if (head_len >= 8 && memcmp(head, "GREEDYGP", 8) != 0)
            return fail(e, GGRT_E_NOT_MODEL, "not a greedygp model file (bad magic)");
        return fail(e, GGRT_E_SIZE, "only %llu bytes, too short to be a greedygp model",
                    (unsigned long long)file_size);
    }
    if (memcmp(head, "GREEDYGP", 8) != 0)
        return fail(e, GGRT_E_NOT_MODEL, "not a greedygp model file (bad magic)");
    if (version != 0 && rd32(head + 8) != version)
        return fail(e, GGRT_E_VERSION,
                    "unsupported format version %u (this library reads version %u)",
                    (unsigned)rd32(head + 8), (unsigned)version);
    const uint64_t total = rd64(head + 16);
    if (total != file_size)
        return fail(e, GGRT_E_SIZE,
                    "header says %llu bytes but the file has %llu (truncated or padded)",
                    (unsigned long long)total, (unsigned long long)file_size);
    if (total > (uint64_t)GGRT_MAX_FILE_SIZE || total > (uint64_t)SIZE_MAX)
        return fail(e, GGRT_E_SIZE, "%llu bytes is over the loader's limit of %llu "
                    "(GGRT_MAX_FILE_SIZE)", (unsigned long long)total,
                    (unsigned long long)GGRT_MAX_FILE_SIZE);
    unsigned char *buf = (unsigned char *)malloc((size_t)total);
    if (!buf) return fail(e, GGRT_E_NOMEM, "cannot allocate %llu bytes to read the file",
                          (unsigned long long)total);
    memcpy(buf, head, HEADER_SIZE);
    unsigned char extra;
    const size_t rest = (size_t)total - HEADER_SIZE;
    if (file_read(mf, buf + HEADER_SIZE, rest) != rest) {
        rc = fail(e, GGRT_E_SIZE, "the file ended before its declared %llu bytes "
                  "(truncated while reading?)", (unsigned long long)total);
    } else if (file_read(mf, &extra, 1) != 0) {
        rc = fail(e, GGRT_E_SIZE, "the file is longer than its declared %llu bytes "
                  "(written to while reading?)", (unsigned long long)total);
    } else {
        *data = buf;
        *size = (size_t)total;
        return GGRT_OK;
    }
    free(buf);
    return rc;
}

static int load_file_checked(model_file *mf, const char *path, unsigned flags, ggrt_model **out,
                             errsink *e) {
    unsigned char *buf = NULL;
    size_t size = 0;
    int rc = read_file_checked(mf, path, GGRT_FORMAT_VERSION, &buf, &size, e);
    if (rc != GGRT_OK) return rc;
    rc = load_named(buf, size, flags, out, e);
    free(buf);
    return rc;
}

int ggrt_load_file_ex(const char *path, unsigned flags, ggrt_model **out, char *err,
                      size_t err_len) {
    errsink e = {err, err_len, path ? path : "model"};
    if (err && err_len) err[0] = '\0';
    if (!out) return fail(&e, GGRT_E_ARGUMENT, "out is NULL");
    *out = NULL;
    if (!path) return fail(&e, GGRT_E_ARGUMENT, "path is NULL");
    int rc = check_load_flags(flags, &e);
    if (rc != GGRT_OK) return rc;
#if defined(_WIN32)
    model_file mf = {NULL};
#else
    model_file mf = {-1};
#endif
    rc = load_file_checked(&mf, path, flags, out, &e);
    file_close(&mf);
    return rc;
}

int ggrt_internal_read_layout(const void *data, size_t size, ggrt_layout *layout, char *err,
                              size_t err_len) {
    errsink e = {err, err_len, "model"};
    if (err && err_len) err[0] = '\0';
    if (!data || !layout) return fail(&e, GGRT_E_ARGUMENT, "data or layout is NULL");
    arena measure = {NULL, 0, 0};
    return parse((const unsigned char *)data, size, GGRT_LOAD_SOLVE_VARIANCE, &measure, &e,
                 layout);
}

int ggrt_internal_read_file(const char *path, uint32_t version, unsigned char **data,
                            size_t *size, char *err, size_t err_len) {
    errsink e = {err, err_len, path ? path : "model"};
    if (err && err_len) err[0] = '\0';
    if (!path || !data || !size) return fail(&e, GGRT_E_ARGUMENT, "NULL argument");
    *data = NULL;
    *size = 0;
#if defined(_WIN32)
    model_file mf = {NULL};
#else
    model_file mf = {-1};
#endif
    int rc = read_file_checked(&mf, path, version, data, size, &e);
    file_close(&mf);
    return rc;
}

void ggrt_free(ggrt_model *model) {
    if (model) free(model->raw);
}

size_t ggrt_n_features(const ggrt_model *model) { return model ? model->d : 0; }
size_t ggrt_n_outputs(const ggrt_model *model) { return model ? model->k : 0; }
int ggrt_kernel(const ggrt_model *model) { return model ? model->kernel : 0; }
size_t ggrt_n_active(const ggrt_model *model, size_t j) {
    return (model && j < model->k) ? model->out[j].m : 0;
}
int ggrt_has_variance(const ggrt_model *model) { return model ? model->has_var : 0; }
size_t ggrt_workspace_size(const ggrt_model *model) { return model ? model->work_len : 0; }
int ggrt_variance_method(const ggrt_model *model, size_t j) {
    return (model && j < model->k) ? model->out[j].method : 0;
}

/* ------------------------------------------------- load-time linear algebra */

/*
 * Load-time kernels. They work on rows in blocks of four, so that every row read
 * from memory serves four updates (the m x m matrices do not fit in cache).
 */

/* x_r[0..n) -= l_r * y[0..n) for the four rows x_0..x_3 */
static inline void axpy4_sub(size_t n, const double *y, double *x0, double *x1, double *x2,
                             double *x3, double l0, double l1, double l2, double l3) {
    GGRT_SIMD
    for (size_t j = 0; j < n; j++) {
        const double v = y[j];
        x0[j] -= l0 * v;
        x1[j] -= l1 * v;
        x2[j] -= l2 * v;
        x3[j] -= l3 * v;
    }
}

/*
 * Dense row-major X (m x m) = inverse of the packed lower triangular P; the strictly
 * upper part of X is set to 0.
 */
GGRT_HOT
static void invert_lower_packed(const double *P, size_t m, double *X) {
    for (size_t i0 = 0; i0 < m; i0 += 4) {
        const size_t nb = (m - i0) < 4 ? (m - i0) : 4;
        for (size_t r = 0; r < nb; r++) {
            double *xi = X + (i0 + r) * m;
            for (size_t j = 0; j < m; j++) xi[j] = 0.0;
            xi[i0 + r] = 1.0;
        }
        /* rows before the block are final: four rows updated per row read */
        if (nb == 4) {
            const double *p0 = P + i0 * (i0 + 1) / 2, *p1 = p0 + i0 + 1, *p2 = p1 + i0 + 2,
                         *p3 = p2 + i0 + 3;
            double *x0 = X + i0 * m;
            for (size_t k = 0; k < i0; k++)
                axpy4_sub(k + 1, X + k * m, x0, x0 + m, x0 + 2 * m, x0 + 3 * m, p0[k], p1[k],
                          p2[k], p3[k]);
        } else {
            for (size_t r = 0; r < nb; r++) {
                const size_t i = i0 + r;
                const double *pi = P + i * (i + 1) / 2;
                double *xi = X + i * m;
                for (size_t k = 0; k < i0; k++) {
                    const double lik = pi[k];
                    const double *xk = X + k * m;
                    GGRT_SIMD
                    for (size_t j = 0; j <= k; j++) xi[j] -= lik * xk[j];
                }
            }
        }
        /* within the block, in order */
        for (size_t r = 0; r < nb; r++) {
            const size_t i = i0 + r;
            const double *pi = P + i * (i + 1) / 2;
            double *xi = X + i * m;
            for (size_t k = i0; k < i; k++) {
                const double lik = pi[k];
                const double *xk = X + k * m;
                GGRT_SIMD
                for (size_t j = 0; j <= k; j++) xi[j] -= lik * xk[j];
            }
            const double inv = 1.0 / pi[i];
            for (size_t j = 0; j <= i; j++) xi[j] *= inv;
        }
    }
}

/*
 * Lower part of B = A^T A for a lower triangular A stored dense with zeros above the
 * diagonal: B(a, b) = sum_k A(k, a) A(k, b), b <= a, accumulated four rows k at a time.
 */
GGRT_HOT
static void gram_lower(const double *A, size_t m, double *B) {
    for (size_t a = 0; a < m; a++)
        for (size_t b = 0; b <= a; b++) B[a * m + b] = 0.0;
    for (size_t k0 = 0; k0 < m; k0 += 4) {
        const size_t nb = (m - k0) < 4 ? (m - k0) : 4;
        const double *r0 = A + k0 * m;
        const double *r1 = nb > 1 ? r0 + m : r0, *r2 = nb > 2 ? r0 + 2 * m : r0,
                     *r3 = nb > 3 ? r0 + 3 * m : r0;
        const double w1 = nb > 1 ? 1.0 : 0.0, w2 = nb > 2 ? 1.0 : 0.0, w3 = nb > 3 ? 1.0 : 0.0;
        const size_t amax = k0 + nb; /* A(k, a) = 0 for a > k */
        for (size_t a = 0; a < amax; a++) {
            const double c0 = r0[a], c1 = w1 * r1[a], c2 = w2 * r2[a], c3 = w3 * r3[a];
            double *ba = B + a * m;
            GGRT_SIMD
            for (size_t b = 0; b <= a; b++)
                ba[b] += c0 * r0[b] + c1 * r1[b] + c2 * r2[b] + c3 * r3[b];
        }
    }
}

/*
 * In-place Cholesky of the dense row-major lower part of A (A = F F^T, F lower);
 * returns 0 when A is not numerically positive definite. Four rows at a time.
 */
GGRT_HOT
static int cholesky_dense_lower(double *A, size_t m) {
    for (size_t i0 = 0; i0 < m; i0 += 4) {
        const size_t nb = (m - i0) < 4 ? (m - i0) : 4;
        double *a0 = A + i0 * m;
        double *a1 = nb > 1 ? a0 + m : a0, *a2 = nb > 2 ? a0 + 2 * m : a0,
               *a3 = nb > 3 ? a0 + 3 * m : a0;
        /* columns j < i0: rows j are final */
        for (size_t j = 0; j < i0; j++) {
            const double *aj = A + j * m;
            double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
            GGRT_SIMD_SUM4(s0, s1, s2, s3)
            for (size_t k = 0; k < j; k++) {
                const double v = aj[k];
                s0 += a0[k] * v;
                s1 += a1[k] * v;
                s2 += a2[k] * v;
                s3 += a3[k] * v;
            }
            const double inv = aj[j];
            a0[j] = (a0[j] - s0) / inv;
            if (nb > 1) a1[j] = (a1[j] - s1) / inv;
            if (nb > 2) a2[j] = (a2[j] - s2) / inv;
            if (nb > 3) a3[j] = (a3[j] - s3) / inv;
        }
        /* the block itself, in order */
        for (size_t r = 0; r < nb; r++) {
            const size_t i = i0 + r;
            double *ai = A + i * m;
            for (size_t j = i0; j <= i; j++) {
                const double *aj = A + j * m;
                double acc = 0.0;
                GGRT_SIMD_SUM(acc)
                for (size_t k = 0; k < j; k++) acc += ai[k] * aj[k];
                const double v = ai[j] - acc;
                if (j == i) {
                    if (!(v > 0.0) || !isfinite(v)) return 0;
                    ai[i] = sqrt(v);
                } else {
                    ai[j] = v / aj[j];
                }
            }
        }
    }
    return 1;
}

/*
 * The variance factor. With S = L^-1, M^-1 = L_M^-T L_M^-1 and P = I - sn2 M^-1 (the
 * positive definite matrix of a DTC model: M = sn2 I + V V^T), factor P = R R^T with R
 * upper triangular (Cholesky of P in reversed order); then T = R^T S is lower
 * triangular and
 *     ||L^-1 k||^2 - sn2 ||L_M^-1 L^-1 k||^2 = k^T S^T P S k = ||T k||^2,
 * computed as T^T = L^-T R by back substitution (S itself is never formed).
 * L_M^-1 is formed on purpose: sn2 M^-1 is the quantity P needs, not an intermediate
 * that a solve could replace, and P = I - sn2 M^-1 is the Schur complement of the SPD
 * matrix [[M, sqrt(sn2) I], [sqrt(sn2) I, I]], whose Cholesky factor's off-diagonal
 * block is sqrt(sn2) L_M^-T: the forward substitution against the identity below is
 * that block, and the subtraction is at the scale of 1 (sn2 M^-1 <= I). The form
 * without an inverse, R = L_M^-T chol_rev(L_M^T L_M - sn2 I) by back substitution,
 * cancels at the scale of ||M|| instead: measured on 66 fitted models (DTC and FITC,
 * SE and Matern-5/2; benchmarks/bench_c_variance_accuracy.py, docs/realtime.md
 * Accuracy) it was up to 11 times less accurate, while this form is within 6.6 times
 * the exact T rounded to double.
 * Cost O(m^3) once at load; returns GGRT_E_INVALID when P is not numerically positive
 * definite or T is not finite (the caller then keeps the exact solves), GGRT_E_NOMEM
 * when the two m x m temporaries cannot be allocated.
 */
GGRT_HOT
static int build_variance_factor(ggrt_output *o, double *T) {
    const size_t m = o->m;
    if (m > SIZE_MAX / sizeof(double) / m) return GGRT_E_NOMEM;
    double *A = (double *)malloc(m * m * sizeof(double));
    double *B = (double *)malloc(m * m * sizeof(double));
    if (!A || !B) {
        free(A);
        free(B);
        return GGRT_E_NOMEM;
    }
    int rc = GGRT_OK;
    /* A = L_M^-1; B = lower part of M^-1 = A^T A */
    invert_lower_packed(o->LM, m, A);
    gram_lower(A, m, B);
    /* A = reversed P: Pf(i, j) = P(m-1-i, m-1-j) = P(m-1-j, m-1-i) for j <= i */
    for (size_t i = 0; i < m; i++)
        for (size_t j = 0; j <= i; j++) {
            const size_t a = m - 1 - j, b = m - 1 - i; /* a >= b */
            A[i * m + j] = (a == b ? 1.0 : 0.0) - o->sn2 * B[a * m + b];
        }
    if (!cholesky_dense_lower(A, m)) rc = GGRT_E_INVALID;
    if (rc == GGRT_OK) {
        /* T = R^T L^-1 by back substitution, T^T = L^-T R, not by forming L^-1: the
         * explicit inverse carries errors of order eps cond(L) |L^-1| into every entry,
         * which the cancellation sf2 - ||T k||^2 then amplified (a FITC Matern-5/2 model,
         * m = 20, cond(L) = 4e4: 4.2e-13 of the prior instead of 2e-14). Row i of T
         * solves L^T t = R[:, i] (entries 0..i); B = U = L^T dense (row j of U is column
         * j of L, contiguous), and the rows of T go four at a time so that each row of
         * U read serves four dot products. R_ji = Lf(m-1-j, m-1-i) is in A. */
        const double *Lp = o->L; /* read into B before T (the same storage) is written */
        for (size_t l = 0; l < m; l++) {
            const double *row = Lp + l * (l + 1) / 2;
            for (size_t j = 0; j <= l; j++) B[j * m + l] = row[j];
        }
        for (size_t i0 = 0; i0 < m && rc == GGRT_OK; i0 += 4) {
            const size_t nb = (m - i0) < 4 ? (m - i0) : 4;
            double *t0 = T + i0 * (i0 + 1) / 2;
            double *tr[4] = {t0, t0 + i0 + 1, t0 + 2 * i0 + 3, t0 + 3 * i0 + 6};
            /* j > i0: the rows i >= j alone, dot products shorter than 4 */
            for (size_t j = i0 + nb - 1; j > i0; j--) {
                const double *uj = B + j * m;
                for (size_t r = j - i0; r < nb; r++) {
                    const size_t i = i0 + r;
                    double acc = 0.0;
                    for (size_t l = j + 1; l <= i; l++) acc += uj[l] * tr[r][l];
                    tr[r][j] = (A[(m - 1 - j) * m + (m - 1 - i)] - acc) / uj[j];
                }
            }
            /* j <= i0: every row of the block; sum over l = j+1..i0 shared, then each
             * row's tail l = i0+1..i */
            for (size_t jj = i0 + 1; jj-- > 0;) {
                const double *uj = B + jj * m;
                const double *x0 = tr[0], *x1 = nb > 1 ? tr[1] : tr[0],
                             *x2 = nb > 2 ? tr[2] : tr[0], *x3 = nb > 3 ? tr[3] : tr[0];
                double s0 = 0.0, s1 = 0.0, s2 = 0.0, s3 = 0.0;
                GGRT_SIMD_SUM4(s0, s1, s2, s3)
                for (size_t l = jj + 1; l <= i0; l++) {
                    const double u = uj[l];
                    s0 += u * x0[l];
                    s1 += u * x1[l];
                    s2 += u * x2[l];
                    s3 += u * x3[l];
                }
                double sums[4] = {s0, s1, s2, s3};
                for (size_t r = 0; r < nb; r++) {
                    const size_t i = i0 + r;
                    double acc = sums[r];
                    for (size_t l = i0 + 1; l <= i; l++) acc += uj[l] * tr[r][l];
                    tr[r][jj] = (A[(m - 1 - jj) * m + (m - 1 - i)] - acc) / uj[jj];
                }
            }
            for (size_t r = 0; r < nb; r++)
                for (size_t j = 0; j <= i0 + r; j++)
                    if (!isfinite(tr[r][j])) rc = GGRT_E_INVALID;
        }
    }
    free(A);
    free(B);
    return rc;
}

/*
 * Replace the double factor T (packed by rows in L) with its compact form:
 * T_hi = float32(T) and T_q = round((T - T_hi) / scale_i) in [-32767, 32767] (int16)
 * in L's storage, scale_i = max_j |T_ij - T_hi,ij| / 32767 in LM's storage (both unused
 * once T exists). Goes through a temporary of 6 m(m+1)/2 bytes; GGRT_E_NOMEM if it
 * cannot be allocated. (An 8-bit correction is not enough: on a fitted SARCOS model,
 * m = 1000, the variance's cancellation sf2 - ||T k||^2 left errors up to 2e-3.)
 */
static int compact_factor(ggrt_output *o, double *L, double *LM, uint64_t tri) {
    const size_t m = o->m, n = (size_t)tri;
    unsigned char *tmp = (unsigned char *)malloc(6u * n);
    if (!tmp) return GGRT_E_NOMEM;
    float *hi = (float *)(void *)tmp;
    int16_t *q = (int16_t *)(void *)(tmp + 4u * n);
    const double *row = L;
    float *hrow = hi;
    int16_t *qrow = q;
    for (size_t i = 0; i < m; i++) {
        double rmax = 0.0;
        for (size_t j = 0; j <= i; j++) {
            hrow[j] = (float)row[j];
            const double r = fabs(row[j] - (double)hrow[j]);
            if (r > rmax) rmax = r;
        }
        const double scale = rmax / 32767.0;
        for (size_t j = 0; j <= i; j++) {
            double v = scale > 0.0 ? (row[j] - (double)hrow[j]) / scale : 0.0;
            v = v > 32767.0 ? 32767.0 : (v < -32767.0 ? -32767.0 : v);
            qrow[j] = (int16_t)lrint(v);
        }
        LM[i] = scale;
        row += i + 1;
        hrow += i + 1;
        qrow += i + 1;
    }
    memcpy(L, tmp, 6u * n);
    free(tmp);
    o->T_hi = (const float *)(const void *)L;
    o->T_q = (const int16_t *)(const void *)((const unsigned char *)L + 4u * n);
    o->T_scale = LM;
    o->L = NULL;
    o->LM = NULL;
    o->method = GGRT_VARIANCE_COMPACT;
    return GGRT_OK;
}

/* -------------------------------------------------------------- prediction */


/*
 * Matern profiles in place: a[i] = c^2 r^2 (see the layout comment) becomes k_i / sf2,
 * (1 + s + a/3) exp(-s) (Matern-5/2) or (1 + s) exp(-s) (Matern-3/2), s = sqrt(a);
 * a is clamped at GGRT_FAR_SQUARED_DISTANCE (ggrt_exp.h), where k is 0 anyway, so that
 * an a that overflowed to inf gives 0 and not inf * 0 = NaN.
 */
GGRT_HOT
static void matern_profile(int kernel, double *a, size_t n) {
    const double far = GGRT_FAR_SQUARED_DISTANCE;
    if (kernel == GGRT_KERNEL_MATERN52_ARD) {
        GGRT_SIMD
        for (size_t i = 0; i < n; i++) {
            const double ac = a[i] < far ? a[i] : far;
            const double s = sqrt(ac);
            a[i] = (1.0 + s + ac * (1.0 / 3.0)) * ggrt_exp_neg(-s);
        }
    } else {
        GGRT_SIMD
        for (size_t i = 0; i < n; i++) {
            const double ac = a[i] < far ? a[i] : far;
            const double s = sqrt(ac);
            a[i] = (1.0 + s) * ggrt_exp_neg(-s);
        }
    }
}

/*
 * Mean of one output for the raw input x [d]; when e != NULL also store
 * e_i = k_i / sf2 for i < m_pad (exp(-||zs - zt_i||^2) for SE), where
 * zs = (x - x_mean) * s is the input pre-scaled the same way as zt.
 *
 * Active points go in tiles of GGRT_TILE (a compile-time constant, so that the tile's
 * squared distances stay in vector registers across the loop over the d features).
 */
#define GGRT_TILE 32
GGRT_HOT
static double output_mean(const ggrt_output *o, size_t d, const double *x,
                          const double *x_mean, double *e) {
    double sum = 0.0;
    const size_t m_pad = o->m_pad;
    const double *s = o->s;
    for (size_t i0 = 0; i0 < m_pad; i0 += GGRT_TILE) {
        double acc[GGRT_TILE];
        const size_t nb = (m_pad - i0) < GGRT_TILE ? (m_pad - i0) : GGRT_TILE;
        if (nb == GGRT_TILE) {
            GGRT_SIMD
            for (size_t i = 0; i < GGRT_TILE; i++) acc[i] = 0.0;
            for (size_t k = 0; k < d; k++) {
                const double zk = (x[k] - x_mean[k]) * s[k];
                const double *col = o->zt + k * m_pad + i0;
                GGRT_SIMD
                for (size_t i = 0; i < GGRT_TILE; i++) {
                    const double t = zk - col[i];
                    acc[i] += t * t;
                }
            }
        } else {
            for (size_t i = 0; i < nb; i++) acc[i] = 0.0;
            for (size_t k = 0; k < d; k++) {
                const double zk = (x[k] - x_mean[k]) * s[k];
                const double *col = o->zt + k * m_pad + i0;
                GGRT_SIMD
                for (size_t i = 0; i < nb; i++) {
                    const double t = zk - col[i];
                    acc[i] += t * t;
                }
            }
        }
        const double *al = o->alpha2 + i0;
        if (o->kernel != GGRT_KERNEL_SE_ARD) {
            matern_profile(o->kernel, acc, nb);
            if (e) {
                double *eb = e + i0;
                GGRT_SIMD_SUM(sum)
                for (size_t i = 0; i < nb; i++) {
                    eb[i] = acc[i];
                    sum += acc[i] * al[i];
                }
            } else {
                GGRT_SIMD_SUM(sum)
                for (size_t i = 0; i < nb; i++) sum += acc[i] * al[i];
            }
        } else if (e) {
            double *eb = e + i0;
            GGRT_SIMD_SUM(sum)
            for (size_t i = 0; i < nb; i++) {
                const double v = ggrt_exp_neg(-acc[i]);
                eb[i] = v;
                sum += v * al[i];
            }
        } else {
            GGRT_SIMD_SUM(sum)
            for (size_t i = 0; i < nb; i++) sum += ggrt_exp_neg(-acc[i]) * al[i];
        }
    }
    return o->y_mean + sum;
}

/* ||T v||^2 for a lower triangular T packed by rows. */
GGRT_HOT
static double tri_matvec_norm2_packed(const double *T, size_t m, const double *v) {
    double norm2 = 0.0;
    const double *row = T;
    for (size_t i = 0; i < m; i++) {
        double s = 0.0;
        GGRT_SIMD_SUM(s)
        for (size_t j = 0; j <= i; j++) s += row[j] * v[j];
        norm2 += s * s;
        row += i + 1;
    }
    return norm2;
}

/*
 * ||T v||^2 for the compact factor, T ~ T_hi + T_q * scale[row] (see compact_factor):
 * per row, the float32 part and the int16 correction are dotted with v in double and
 * combined, s_i = (T_hi v)_i + scale_i (T_q v)_i.
 */
GGRT_HOT
static double tri_matvec_norm2_compact(const float *T_hi, const int16_t *T_q,
                                       const double *scale, size_t m, const double *v) {
    double norm2 = 0.0;
    const float *hrow = T_hi;
    const int16_t *qrow = T_q;
    for (size_t i = 0; i < m; i++) {
        double s_hi = 0.0, s_q = 0.0;
        GGRT_SIMD_SUM2(s_hi, s_q)
        for (size_t j = 0; j <= i; j++) {
            s_hi += (double)hrow[j] * v[j];
            s_q += (double)qrow[j] * v[j];
        }
        const double s = s_hi + scale[i] * s_q;
        norm2 += s * s;
        hrow += i + 1;
        qrow += i + 1;
    }
    return norm2;
}

/* v <- P^-1 v for a lower triangular P packed by rows; returns ||P^-1 v||^2. */
GGRT_HOT
static double forward_solve_packed(const double *P, size_t m, double *v) {
    double norm2 = 0.0;
    const double *row = P;
    for (size_t i = 0; i < m; i++) {
        double s = 0.0;
        GGRT_SIMD_SUM(s)
        for (size_t j = 0; j < i; j++) s += row[j] * v[j];
        const double vi = (v[i] - s) / row[i];
        v[i] = vi;
        norm2 += vi * vi;
        row += i + 1;
    }
    return norm2;
}

/*
 * Output j for an input already checked finite; mean always, variance when asked.
 * Returns GGRT_OK, or GGRT_E_NUMERIC with NaN written in place of a non-finite mean or
 * a variance that is non-finite or negative beyond round-off (GGRT_VARIANCE_RTOL).
 */
static int predict_output(const ggrt_model *model, size_t j, const double *x, double *mean,
                          double *latent_var, double *noisy_var, double *work) {
    const ggrt_output *o = &model->out[j];
    const int want_var = latent_var != NULL || noisy_var != NULL;
    int rc = GGRT_OK;
    const double mu = output_mean(o, model->d, x, model->x_mean, want_var ? work : NULL);
    if (isfinite(mu)) {
        *mean = mu;
    } else {
        *mean = NAN;
        rc = GGRT_E_NUMERIC;
    }
    if (want_var) {
        const double sf2 = o->sf2;
        double lat;
        if (o->method == GGRT_VARIANCE_FACTOR) {
            lat = sf2 - sf2 * sf2 * tri_matvec_norm2_packed(o->L, o->m, work);
        } else if (o->method == GGRT_VARIANCE_COMPACT) {
            lat = sf2 - sf2 * sf2 * tri_matvec_norm2_compact(o->T_hi, o->T_q, o->T_scale, o->m,
                                                             work);
        } else {
            const double w2 = forward_solve_packed(o->L, o->m, work);
            const double u2 = forward_solve_packed(o->LM, o->m, work);
            lat = sf2 - sf2 * sf2 * w2 + o->sn2 * sf2 * sf2 * u2;
        }
        /* NaN fails every comparison and -inf the second: neither can become 0 */
        if (lat >= 0.0 && isfinite(lat * o->var_scale)) {
            lat *= o->var_scale;
        } else if (lat < 0.0 && lat >= -GGRT_VARIANCE_RTOL * sf2) {
            lat = 0.0; /* round-off below an exact 0 */
        } else {
            lat = NAN;
            rc = GGRT_E_NUMERIC;
        }
        double noisy = lat + o->var_scale * o->sn2;
        if (!isnan(lat) && !isfinite(noisy)) {
            /* a finite latent variance near DBL_MAX plus the noise overflows: broken too */
            lat = noisy = NAN;
            rc = GGRT_E_NUMERIC;
        }
        if (latent_var) *latent_var = lat;
        if (noisy_var) *noisy_var = noisy;
    }
    return rc;
}

static int input_finite(const double *x, size_t d) {
    for (size_t i = 0; i < d; i++)
        if (!isfinite(x[i])) return 0;
    return 1;
}

static int predict_one(const ggrt_model *model, const double *x, double *mean,
                       double *latent_var, double *noisy_var, double *work) {
    if (!input_finite(x, model->d)) return GGRT_E_INPUT;
    int rc = GGRT_OK;
    for (size_t j = 0; j < model->k; j++)
        if (predict_output(model, j, x, mean + j, latent_var ? latent_var + j : NULL,
                           noisy_var ? noisy_var + j : NULL, work) != GGRT_OK)
            rc = GGRT_E_NUMERIC;
    return rc;
}

static int check_call(const ggrt_model *model, const void *x, const double *mean,
                      const double *latent_var, const double *noisy_var, const double *work,
                      size_t work_len) {
    if (!model || !x || !mean) return GGRT_E_ARGUMENT;
    if (latent_var || noisy_var) {
        if (!model->has_var) return GGRT_E_NO_VARIANCE;
        if (!work || work_len < model->work_len) return GGRT_E_WORKSPACE;
    }
    return GGRT_OK;
}

int ggrt_predict(const ggrt_model *model, const double *x, double *mean, double *latent_var,
                 double *noisy_var, double *work, size_t work_len) {
    int rc = check_call(model, x, mean, latent_var, noisy_var, work, work_len);
    if (rc != GGRT_OK) return rc;
    return predict_one(model, x, mean, latent_var, noisy_var, work);
}

int ggrt_predict_output(const ggrt_model *model, size_t j, const double *x, double *mean,
                        double *latent_var, double *noisy_var, double *work, size_t work_len) {
    int rc = check_call(model, x, mean, latent_var, noisy_var, work, work_len);
    if (rc != GGRT_OK) return rc;
    if (j >= model->k) return GGRT_E_ARGUMENT;
    if (!input_finite(x, model->d)) return GGRT_E_INPUT;
    return predict_output(model, j, x, mean, latent_var, noisy_var, work);
}

int ggrt_predict_batch(const ggrt_model *model, size_t n, const double *X, double *mean,
                       double *latent_var, double *noisy_var, double *work, size_t work_len,
                       size_t *failed_row) {
    if (failed_row) *failed_row = 0;
    if (n == 0) {
        if (!model) return GGRT_E_ARGUMENT;
        return GGRT_OK;
    }
    int rc = check_call(model, X, mean, latent_var, noisy_var, work, work_len);
    if (rc != GGRT_OK) return rc;
    const size_t d = model->d, k = model->k;
    for (size_t r = 0; r < n; r++) {
        rc = predict_one(model, X + r * d, mean + r * k, latent_var ? latent_var + r * k : NULL,
                         noisy_var ? noisy_var + r * k : NULL, work);
        if (rc != GGRT_OK) {
            if (failed_row) *failed_row = r;
            return rc;
        }
    }
    if (failed_row) *failed_row = n;
    return GGRT_OK;
}
