/*
 * greedygp_rt_online: online DTC updates with a fixed active set (see the header).
 *
 * Storage. Every triangular matrix here is lower triangular, packed by columns:
 * column j (entries j..m-1) starts at col_start(m, j) = j (2m - j + 1) / 2, so the
 * forward solves, the Givens sweep and the back solves all run down contiguous
 * columns. The model file packs by rows; load and save convert.
 *
 * Publication (per output). copies[0 .. n_copies-1] each hold (L_M, b, a); `current`
 * names the one readers use. A reader pins copy i (pins[i] += 1) and keeps it only
 * if `current` is still i afterwards; a writer fills a copy that is neither current
 * nor pinned and then stores `current`. All these atomics are sequentially
 * consistent, which makes the pin check and the writer's choice exclusive.
 * Forgetting < 1 keeps S, r in three copies the same way: the writer writes a copy
 * that is neither `s_current` nor `s_pinned` (the one the refresher reads).
 */
#include "greedygp_rt_online.h"
#include "ggrt_crc32.h"

#include <math.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* Function multi-versioning as in greedygp_rt.c (GCC >= 11, x86-64 glibc: ifunc):
 * x86-64-v4 (AVX-512) and x86-64-v3 (AVX2 + FMA) versions of the hot loops next to
 * the baseline. -DGGRT_NO_MULTIVERSION turns it off. */
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && __GNUC__ >= 11 && \
    defined(__linux__) && defined(__GLIBC__) && !defined(GGRT_NO_MULTIVERSION)
#define ONLINE_HOT __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define ONLINE_HOT
#endif

#define NO_PIN ((size_t)3)
/* inputs are standardised into a stack buffer of this many doubles (load checks d) */
#define STACK_D 64

typedef struct {
    double *chol_m; /* L_M, packed by columns */
    double *b;      /* [m], L_M^-1 r */
} online_copy;

typedef struct {
    size_t m;
    double y_mean, y_scale, sf2, sn2;
    double *inv_ell;    /* [d] */
    double *scaled_act; /* [m][d] active inputs / ell */
    double *chol_act;   /* L, packed by columns */
    size_t n_copies;
    online_copy *copies;
    _Atomic size_t current;
    _Atomic unsigned *pins;
    double *S[3], *r[3]; /* forgetting < 1: S packed by columns, r [m] */
    _Atomic size_t s_current, s_pinned;
    double *writer_work; /* [2m + d]: the update's v and the step's prediction vector */
    double *refresh_work; /* [m] */
    size_t off_alpha, off_chol_m; /* byte offsets in the loaded file */
} online_output;

struct ggrt_online {
    size_t d, k, max_m;
    double forgetting;
    double *x_mean, *x_scale;
    online_output *out;
    unsigned char *file;
    size_t file_size;
};

static size_t col_start(size_t m, size_t j) { return j * (2 * m - j + 1) / 2; }

/* ------------------------------------------------------------------ errors */
static int fail(int status, char *err, size_t err_len, const char *msg) {
    if (err && err_len) {
        size_t n = strlen(msg);
        if (n >= err_len) n = err_len - 1;
        memcpy(err, msg, n);
        err[n] = '\0';
    }
    return status;
}

/* ------------------------------------------------------------ byte reading */
static uint64_t read_u64(const unsigned char *p) {
    uint64_t v;
    memcpy(&v, p, 8);
    return v;
}
static uint32_t read_u32(const unsigned char *p) {
    uint32_t v;
    memcpy(&v, p, 4);
    return v;
}
static double read_f64(const unsigned char *p) {
    double v;
    memcpy(&v, p, 8);
    return v;
}

/* ------------------------------------------------------------ linear algebra */
/* x <- L^-1 x, L packed by columns */
ONLINE_HOT
static void forward_solve(const double *L, size_t m, double *x) {
    for (size_t j = 0; j < m; j++) {
        const double *col = L + col_start(m, j);
        double xj = x[j] / col[0];
        x[j] = xj;
        for (size_t i = 1; i < m - j; i++) x[j + i] -= col[i] * xj;
    }
}

/* x <- L^-T x */
ONLINE_HOT
static void back_solve_transposed(const double *L, size_t m, double *x) {
    for (size_t jj = m; jj-- > 0;) {
        const double *col = L + col_start(m, jj);
        double s = x[jj];
        for (size_t i = 1; i < m - jj; i++) s -= col[i] * x[jj + i];
        x[jj] = s / col[0];
    }
}

/* alpha = L^-T L_M^-T b, into out [m] (save only; updates keep b) */
static void prediction_vector(const online_output *o, const online_copy *c, double *out) {
    memcpy(out, c->b, o->m * sizeof(double));
    back_solve_transposed(c->chol_m, o->m, out);
    back_solve_transposed(o->chol_act, o->m, out);
}

/* x <- L^-1 x and y <- L^-1 y in one pass over L */
ONLINE_HOT
static void forward_solve2(const double *L, size_t m, double *x, double *y) {
    for (size_t j = 0; j < m; j++) {
        const double *col = L + col_start(m, j);
        double xj = x[j] / col[0], yj = y[j] / col[0];
        x[j] = xj;
        y[j] = yj;
        for (size_t i = 1; i < m - j; i++) {
            x[j + i] -= col[i] * xj;
            y[j + i] -= col[i] * yj;
        }
    }
}

static double sum_squares(const double *x, size_t m) {
    double s = 0.0;
    for (size_t i = 0; i < m; i++) s += x[i] * x[i];
    return s;
}

/* A (packed by columns) <- chol(A) in place; 0 on success */
ONLINE_HOT
static int cholesky_in_place(double *A, size_t m) {
    for (size_t j = 0; j < m; j++) {
        double *col = A + col_start(m, j);
        if (!(col[0] > 0.0) || !isfinite(col[0])) return -1;
        double ljj = sqrt(col[0]);
        col[0] = ljj;
        for (size_t i = 1; i < m - j; i++) col[i] /= ljj;
        for (size_t kk = j + 1; kk < m; kk++) {
            double *target = A + col_start(m, kk);
            double f = col[kk - j];
            for (size_t i = 0; i < m - kk; i++) target[i] -= f * col[kk - j + i];
        }
    }
    return 0;
}

/* k_i = sf2 exp(-0.5 ||z/ell - a_i/ell||^2) for standardised z */
ONLINE_HOT
static void kernel_vector(const online_output *o, size_t d, const double *z, double *kvec) {
    for (size_t i = 0; i < o->m; i++) {
        const double *a = o->scaled_act + i * d;
        double s = 0.0;
        for (size_t c = 0; c < d; c++) {
            double t = z[c] * o->inv_ell[c] - a[c];
            s += t * t;
        }
        kvec[i] = o->sf2 * exp(-0.5 * s);
    }
}

/* ------------------------------------------------------------ publication */
static size_t pin_copy(online_output *o) {
    for (;;) {
        size_t i = atomic_load(&o->current);
        atomic_fetch_add(&o->pins[i], 1u);
        if (atomic_load(&o->current) == i) return i;
        atomic_fetch_sub(&o->pins[i], 1u);
    }
}

static void unpin_copy(online_output *o, size_t i) { atomic_fetch_sub(&o->pins[i], 1u); }

/* a copy that is neither current nor pinned, or n_copies if none */
static size_t free_copy(online_output *o) {
    size_t cur = atomic_load(&o->current);
    for (size_t i = 0; i < o->n_copies; i++)
        if (i != cur && atomic_load(&o->pins[i]) == 0u) return i;
    return o->n_copies;
}

/* ------------------------------------------------------------------ update */
/*
 * One row (z, y) into output o, standardised. v: [m] workspace. When w is not NULL
 * it holds L^-1 k(x_predict) on entry and the prediction is made from the new state
 * (fused into the Givens sweep for forgetting = 1): *mean, *latent get the
 * standardised mean and latent variance.
 */
ONLINE_HOT
static int update_standardised(ggrt_online *model, online_output *o, const double *z, double y,
                               double *v, double *w, double *mean, double *latent) {
    const size_t m = o->m;
    if (model->forgetting < 1.0) {
        size_t src = atomic_load(&o->s_current), pinned = atomic_load(&o->s_pinned), dst = 0;
        while (dst == src || dst == pinned) dst++;
        const double lam = model->forgetting;
        const double *S0 = o->S[src], *r0 = o->r[src];
        double *S1 = o->S[dst], *r1 = o->r[dst];
        for (size_t c = 0; c < m; c++) {
            size_t start = col_start(m, c);
            double vc = v[c];
            for (size_t i = 0; i < m - c; i++)
                S1[start + i] = lam * S0[start + i] + v[c + i] * vc;
            r1[c] = lam * r0[c] + vc * y;
        }
        atomic_store(&o->s_current, dst);
        if (w) {
            /* predict from the latest refreshed state */
            double wsq = sum_squares(w, m);
            size_t i = pin_copy(o);
            const online_copy *cp = &o->copies[i];
            forward_solve(cp->chol_m, m, w);
            double mu = 0.0;
            for (size_t a = 0; a < m; a++) mu += w[a] * cp->b[a];
            unpin_copy(o, i);
            *mean = mu;
            *latent = o->sf2 - wsq + o->sn2 * sum_squares(w, m);
        }
        (void)z;
        return GGRT_OK;
    }
    size_t dst = free_copy(o);
    if (dst == o->n_copies) return GGRT_E_BUSY;
    const online_copy *from = &o->copies[atomic_load(&o->current)];
    online_copy *to = &o->copies[dst];
    double eta = y, mu = 0.0, usq = 0.0, wsq = w ? sum_squares(w, m) : 0.0;
    for (size_t c = 0; c < m; c++) {
        size_t start = col_start(m, c);
        const double *col0 = from->chol_m + start;
        double *col1 = to->chol_m + start;
        double lcc = col0[0], vc = v[c], bc = from->b[c], cs = 1.0, sn = 0.0;
        if (vc != 0.0) {
            double rho = hypot(lcc, vc);
            cs = lcc / rho;
            sn = vc / rho;
            col1[0] = rho;
            to->b[c] = cs * bc + sn * eta;
            eta = cs * eta - sn * bc;
            if (w) {
                double uc = w[c] / rho;
                w[c] = uc;
                mu += uc * to->b[c];
                usq += uc * uc;
                for (size_t i = 1; i < m - c; i++) {
                    double l = col0[i], t = v[c + i];
                    double nl = cs * l + sn * t;
                    col1[i] = nl;
                    v[c + i] = cs * t - sn * l;
                    w[c + i] -= nl * uc;
                }
            } else {
                for (size_t i = 1; i < m - c; i++) {
                    double l = col0[i], t = v[c + i];
                    col1[i] = cs * l + sn * t;
                    v[c + i] = cs * t - sn * l;
                }
            }
        } else {
            memcpy(col1, col0, (m - c) * sizeof(double));
            to->b[c] = bc;
            if (w) {
                double uc = w[c] / lcc;
                w[c] = uc;
                mu += uc * bc;
                usq += uc * uc;
                for (size_t i = 1; i < m - c; i++) w[c + i] -= col0[i] * uc;
            }
        }
    }
    atomic_store(&o->current, dst);
    if (w) {
        *mean = mu;
        *latent = o->sf2 - wsq + o->sn2 * usq;
    }
    (void)z;
    return GGRT_OK;
}

static int standardise(const ggrt_online *model, const double *x, double *z) {
    for (size_t c = 0; c < model->d; c++) {
        if (!isfinite(x[c])) return GGRT_E_INPUT;
        z[c] = (x[c] - model->x_mean[c]) / model->x_scale[c];
    }
    return GGRT_OK;
}

static int step_output(ggrt_online *model, size_t j, const double *x, double y,
                       const double *x_predict, double *mean, double *latent_var) {
    if (!model || !x || j >= model->k) return GGRT_E_ARGUMENT;
    if (!isfinite(y)) return GGRT_E_INPUT;
    online_output *o = &model->out[j];
    double z[STACK_D], zp[STACK_D];
    int st = standardise(model, x, z);
    if (st == GGRT_OK && x_predict) st = standardise(model, x_predict, zp);
    if (st != GGRT_OK) return st;
    double *v = o->writer_work, *w = x_predict ? o->writer_work + o->m : NULL;
    kernel_vector(o, model->d, z, v);
    if (w) {
        kernel_vector(o, model->d, zp, w);
        forward_solve2(o->chol_act, o->m, v, w);
    } else {
        forward_solve(o->chol_act, o->m, v);
    }
    double mu = 0.0, var = 0.0;
    st = update_standardised(model, o, z, (y - o->y_mean) / o->y_scale, v, w, &mu, &var);
    if (st == GGRT_OK && w) {
        *mean = o->y_mean + o->y_scale * mu;
        if (latent_var) *latent_var = o->y_scale * o->y_scale * (var > 0.0 ? var : 0.0);
    }
    return st;
}

int ggrt_online_update_output(ggrt_online *model, size_t j, const double *x, double y) {
    return step_output(model, j, x, y, NULL, NULL, NULL);
}

int ggrt_online_step_output(ggrt_online *model, size_t j, const double *x, double y,
                            const double *x_predict, double *mean, double *latent_var) {
    if (!x_predict || !mean) return GGRT_E_ARGUMENT;
    return step_output(model, j, x, y, x_predict, mean, latent_var);
}

static int check_row(const ggrt_online *model, const double *x, const double *y) {
    if (!model || !x || !y) return GGRT_E_ARGUMENT;
    for (size_t j = 0; j < model->k; j++)
        if (!isfinite(y[j])) return GGRT_E_INPUT;
    for (size_t c = 0; c < model->d; c++)
        if (!isfinite(x[c])) return GGRT_E_INPUT;
    return GGRT_OK;
}

int ggrt_online_update(ggrt_online *model, const double *x, const double *y) {
    int st = check_row(model, x, y);
    for (size_t j = 0; st == GGRT_OK && j < model->k; j++)
        st = step_output(model, j, x, y[j], NULL, NULL, NULL);
    return st;
}

int ggrt_online_step(ggrt_online *model, const double *x, const double *y,
                     const double *x_predict, double *mean, double *latent_var) {
    int st = check_row(model, x, y);
    if (st == GGRT_OK && (!x_predict || !mean)) st = GGRT_E_ARGUMENT;
    for (size_t c = 0; st == GGRT_OK && c < model->d; c++)
        if (!isfinite(x_predict[c])) st = GGRT_E_INPUT;
    for (size_t j = 0; st == GGRT_OK && j < model->k; j++)
        st = step_output(model, j, x, y[j], x_predict, mean + j, latent_var ? latent_var + j : NULL);
    return st;
}

int ggrt_online_refresh(ggrt_online *model) {
    if (!model) return GGRT_E_ARGUMENT;
    if (model->forgetting >= 1.0) return GGRT_OK;
    int status = GGRT_OK;
    for (size_t j = 0; j < model->k; j++) {
        online_output *o = &model->out[j];
        const size_t m = o->m;
        size_t s;
        for (;;) {
            s = atomic_load(&o->s_current);
            atomic_store(&o->s_pinned, s);
            if (atomic_load(&o->s_current) == s) break;
        }
        size_t dst = free_copy(o);
        if (dst == o->n_copies) {
            atomic_store(&o->s_pinned, NO_PIN);
            status = GGRT_E_BUSY;
            continue;
        }
        online_copy *to = &o->copies[dst];
        memcpy(to->chol_m, o->S[s], col_start(m, m) * sizeof(double));
        for (size_t c = 0; c < m; c++) to->chol_m[col_start(m, c)] += o->sn2;
        memcpy(to->b, o->r[s], m * sizeof(double));
        atomic_store(&o->s_pinned, NO_PIN);
        if (cholesky_in_place(to->chol_m, m) != 0) {
            status = GGRT_E_INVALID;
            continue;
        }
        forward_solve(to->chol_m, m, to->b);
        atomic_store(&o->current, dst);
    }
    return status;
}

/* ----------------------------------------------------------------- predict */
int ggrt_online_predict(const ggrt_online *cmodel, const double *x, double *mean,
                        double *latent_var, double *work, size_t work_len) {
    if (!cmodel || !x || !mean) return GGRT_E_ARGUMENT;
    if (!work || work_len < cmodel->max_m) return GGRT_E_WORKSPACE;
    /* the pins are the only state a reader writes, and they are atomics */
    ggrt_online *model = (ggrt_online *)(uintptr_t)cmodel;
    double z[STACK_D];
    int st = standardise(model, x, z);
    if (st != GGRT_OK) return st;
    for (size_t j = 0; j < model->k; j++) {
        online_output *o = &model->out[j];
        const size_t m = o->m;
        kernel_vector(o, model->d, z, work);
        forward_solve(o->chol_act, m, work);
        double wsq = sum_squares(work, m);
        size_t i = pin_copy(o);
        const online_copy *c = &o->copies[i];
        forward_solve(c->chol_m, m, work);
        double mu = 0.0;
        for (size_t a = 0; a < m; a++) mu += work[a] * c->b[a];
        unpin_copy(o, i);
        mean[j] = o->y_mean + o->y_scale * mu;
        if (latent_var) {
            double var = o->sf2 - wsq + o->sn2 * sum_squares(work, m);
            latent_var[j] = o->y_scale * o->y_scale * (var > 0.0 ? var : 0.0);
        }
    }
    return GGRT_OK;
}

/* -------------------------------------------------------------------- load */
void ggrt_online_free(ggrt_online *model) {
    if (!model) return;
    if (model->out) {
        for (size_t j = 0; j < model->k; j++) {
            online_output *o = &model->out[j];
            free(o->inv_ell);
            free(o->scaled_act);
            free(o->chol_act);
            if (o->copies)
                for (size_t i = 0; i < o->n_copies; i++) {
                    free(o->copies[i].chol_m);
                    free(o->copies[i].b);
                }
            free(o->copies);
            free((void *)o->pins);
            for (int i = 0; i < 3; i++) {
                free(o->S[i]);
                free(o->r[i]);
            }
            free(o->writer_work);
            free(o->refresh_work);
        }
    }
    free(model->out);
    free(model->x_mean);
    free(model->x_scale);
    free(model->file);
    free(model);
}

static double *alloc_doubles(size_t n) { return (double *)malloc((n ? n : 1) * sizeof(double)); }

/* bytes left from offset `at` in a file of `size`, or 0 */
static int fits(size_t at, size_t need, size_t size) { return at <= size && need <= size - at; }

int ggrt_online_load_memory(const void *data, size_t size, double forgetting, size_t n_readers,
                            ggrt_online **out, char *err, size_t err_len) {
    if (out) *out = NULL;
    if (!data || !out) return fail(GGRT_E_ARGUMENT, err, err_len, "NULL argument");
    if (!(forgetting > 0.0 && forgetting <= 1.0))
        return fail(GGRT_E_ARGUMENT, err, err_len, "forgetting must be in (0, 1]");
    if (n_readers < 1 || n_readers > 1000)
        return fail(GGRT_E_ARGUMENT, err, err_len, "n_readers must be in [1, 1000]");
    {
        const uint16_t probe = 1;
        unsigned char first;
        memcpy(&first, &probe, 1);
        if (first != 1)
            return fail(GGRT_E_ARGUMENT, err, err_len, "big-endian hosts are not supported");
    }
    const unsigned char *p = (const unsigned char *)data;
    if (size < 72) return fail(GGRT_E_SIZE, err, err_len, "file shorter than header + trailer");
    if (memcmp(p, "GREEDYGP", 8) != 0)
        return fail(GGRT_E_NOT_MODEL, err, err_len, "bad magic: not a greedygp model file");
    if (read_u32(p + 8) != GGRT_FORMAT_VERSION)
        return fail(GGRT_E_VERSION, err, err_len, "unsupported format version");
    uint32_t flags = read_u32(p + 12);
    if (read_u64(p + 16) != size) return fail(GGRT_E_SIZE, err, err_len, "total_size != size");
    if (ggrt_crc32(p, size - 8) != read_u32(p + size - 8))
        return fail(GGRT_E_CHECKSUM, err, err_len, "CRC-32 mismatch: the file is corrupted");
    if (flags & ~1u) return fail(GGRT_E_INVALID, err, err_len, "unknown flag bits");
    if (!(flags & 1u))
        return fail(GGRT_E_NO_VARIANCE, err, err_len,
                    "online updates need the Cholesky factors (save with include_variance)");
    if (read_u32(p + 24) != 1u) return fail(GGRT_E_INVALID, err, err_len, "unknown kernel");
    size_t d = read_u32(p + 28), k = read_u32(p + 32);
    uint64_t meta = read_u64(p + 40);
    if (d < 1 || k < 1) return fail(GGRT_E_INVALID, err, err_len, "n_features, n_outputs >= 1");
    if (d > STACK_D)
        return fail(GGRT_E_INVALID, err, err_len, "online updates support at most 64 features");
    if (meta > size) return fail(GGRT_E_SIZE, err, err_len, "metadata larger than the file");
    size_t at = 64 + (size_t)meta;
    at += (8 - at % 8) % 8;
    const size_t end = size - 8;
    if (!fits(at, 16 * d, end)) return fail(GGRT_E_SIZE, err, err_len, "truncated x_mean");

    ggrt_online *model = (ggrt_online *)calloc(1, sizeof *model);
    if (!model) return fail(GGRT_E_NOMEM, err, err_len, "out of memory");
    model->d = d;
    model->k = k;
    model->forgetting = forgetting;
    model->x_mean = alloc_doubles(d);
    model->x_scale = alloc_doubles(d);
    model->out = (online_output *)calloc(k, sizeof(online_output));
    model->file = (unsigned char *)malloc(size);
    int status = GGRT_OK;
    const char *msg = "";
    if (!model->x_mean || !model->x_scale || !model->out || !model->file) {
        status = GGRT_E_NOMEM;
        msg = "out of memory";
        goto done;
    }
    memcpy(model->file, p, size);
    model->file_size = size;
    for (size_t c = 0; c < d; c++) {
        model->x_mean[c] = read_f64(p + at + 8 * c);
        model->x_scale[c] = read_f64(p + at + 8 * (d + c));
        if (!isfinite(model->x_mean[c]) || !(model->x_scale[c] > 0.0) ||
            !isfinite(model->x_scale[c])) {
            status = GGRT_E_INVALID;
            msg = "x_mean/x_scale not finite or x_scale <= 0";
            goto done;
        }
    }
    at += 16 * d;
    for (size_t j = 0; j < k; j++) {
        online_output *o = &model->out[j];
        if (!fits(at, 8 * (4 + d), end)) {
            status = GGRT_E_SIZE;
            msg = "truncated output block";
            goto done;
        }
        uint64_t m64 = read_u64(p + at);
        if (m64 < 1 || m64 > 100000) {
            status = GGRT_E_INVALID;
            msg = "n_active must be in [1, 100000]";
            goto done;
        }
        size_t m = (size_t)m64, tri = m * (m + 1) / 2;
        o->m = m;
        if (m > model->max_m) model->max_m = m;
        o->y_mean = read_f64(p + at + 8);
        o->y_scale = read_f64(p + at + 16);
        size_t need = 8 * (3 + d + 2 + m * d + m + 2 * tri);
        if (!fits(at, need, end)) {
            status = GGRT_E_SIZE;
            msg = "truncated output block";
            goto done;
        }
        o->inv_ell = alloc_doubles(d);
        o->scaled_act = alloc_doubles(m * d);
        o->chol_act = alloc_doubles(tri);
        o->n_copies = n_readers + 2;
        o->copies = (online_copy *)calloc(o->n_copies, sizeof(online_copy));
        o->pins = (_Atomic unsigned *)calloc(o->n_copies, sizeof(_Atomic unsigned));
        o->writer_work = alloc_doubles(2 * m);
        o->refresh_work = alloc_doubles(2 * m);
        if (!o->inv_ell || !o->scaled_act || !o->chol_act || !o->copies || !o->pins ||
            !o->writer_work || !o->refresh_work) {
            status = GGRT_E_NOMEM;
            msg = "out of memory";
            goto done;
        }
        for (size_t i = 0; i < o->n_copies; i++) {
            o->copies[i].chol_m = alloc_doubles(tri);
            o->copies[i].b = alloc_doubles(m);
            atomic_init(&o->pins[i], 0u);
            if (!o->copies[i].chol_m || !o->copies[i].b) {
                status = GGRT_E_NOMEM;
                msg = "out of memory";
                goto done;
            }
        }
        const unsigned char *q = p + at + 24;
        for (size_t c = 0; c < d; c++) o->inv_ell[c] = exp(-read_f64(q + 8 * c));
        q += 8 * d;
        o->sf2 = exp(read_f64(q));
        o->sn2 = exp(read_f64(q + 8));
        q += 16;
        for (size_t a = 0; a < m; a++)
            for (size_t c = 0; c < d; c++)
                o->scaled_act[a * d + c] = read_f64(q + 8 * (a * d + c)) * o->inv_ell[c];
        q += 8 * m * d;
        o->off_alpha = (size_t)(q - p);
        online_copy *c0 = &o->copies[0];
        double *alpha = o->refresh_work + m; /* load-time scratch */
        for (size_t a = 0; a < m; a++) alpha[a] = read_f64(q + 8 * a);
        q += 8 * m;
        for (size_t i = 0; i < m; i++)
            for (size_t c = 0; c <= i; c++)
                o->chol_act[col_start(m, c) + (i - c)] = read_f64(q + 8 * (i * (i + 1) / 2 + c));
        q += 8 * tri;
        o->off_chol_m = (size_t)(q - p);
        for (size_t i = 0; i < m; i++)
            for (size_t c = 0; c <= i; c++)
                c0->chol_m[col_start(m, c) + (i - c)] = read_f64(q + 8 * (i * (i + 1) / 2 + c));
        q += 8 * tri;
        at = (size_t)(q - p);
        if (!(o->y_scale > 0.0) || !isfinite(o->y_scale) || !isfinite(o->y_mean) ||
            !(o->sf2 > 0.0) || !isfinite(o->sf2) || !(o->sn2 > 0.0) || !isfinite(o->sn2)) {
            status = GGRT_E_INVALID;
            msg = "invalid scale or hyperparameter";
            goto done;
        }
        for (size_t i = 0; i < m; i++) {
            if (!(o->chol_act[col_start(m, i)] > 0.0) || !(c0->chol_m[col_start(m, i)] > 0.0)) {
                status = GGRT_E_INVALID;
                msg = "a Cholesky diagonal is not > 0";
                goto done;
            }
        }
        for (size_t i = 0; i < tri; i++)
            if (!isfinite(o->chol_act[i]) || !isfinite(c0->chol_m[i])) {
                status = GGRT_E_INVALID;
                msg = "non-finite Cholesky entry";
                goto done;
            }
        /* b = L_M^T L^T alpha, as greedygp.online.OnlineDTC.from_predictor */
        for (size_t i = 0; i < m; i++) {
            const double *col = o->chol_act + col_start(m, i);
            double s = 0.0;
            for (size_t r = 0; r < m - i; r++) s += col[r] * alpha[i + r];
            o->refresh_work[i] = s;
        }
        for (size_t i = 0; i < m; i++) {
            const double *col = c0->chol_m + col_start(m, i);
            double s = 0.0;
            for (size_t r = 0; r < m - i; r++) s += col[r] * o->refresh_work[i + r];
            c0->b[i] = s;
        }
        atomic_init(&o->current, 0);
        atomic_init(&o->s_current, 0);
        atomic_init(&o->s_pinned, NO_PIN);
        if (forgetting < 1.0) {
            /* S = L_M L_M^T - sn2 I and r = L_M b */
            for (int i = 0; i < 3; i++) {
                o->S[i] = alloc_doubles(tri);
                o->r[i] = alloc_doubles(m);
                if (!o->S[i] || !o->r[i]) {
                    status = GGRT_E_NOMEM;
                    msg = "out of memory";
                    goto done;
                }
            }
            for (size_t c = 0; c < m; c++) {
                for (size_t i = c; i < m; i++) {
                    double s = 0.0;
                    for (size_t t = 0; t <= c; t++)
                        s += c0->chol_m[col_start(m, t) + (i - t)] *
                             c0->chol_m[col_start(m, t) + (c - t)];
                    o->S[0][col_start(m, c) + (i - c)] = s - (i == c ? o->sn2 : 0.0);
                }
                double s = 0.0;
                for (size_t t = 0; t <= c; t++) s += c0->chol_m[col_start(m, t) + (c - t)] * c0->b[t];
                o->r[0][c] = s;
            }
        }
    }
    if (at != end) {
        status = GGRT_E_SIZE;
        msg = "the last output block does not end at the trailer";
        goto done;
    }
done:
    if (status != GGRT_OK) {
        ggrt_online_free(model);
        return fail(status, err, err_len, msg);
    }
    *out = model;
    return GGRT_OK;
}

int ggrt_online_load_file(const char *path, double forgetting, size_t n_readers,
                          ggrt_online **out, char *err, size_t err_len) {
    if (out) *out = NULL;
    if (!path || !out) return fail(GGRT_E_ARGUMENT, err, err_len, "NULL argument");
    FILE *f = fopen(path, "rb");
    if (!f) return fail(GGRT_E_IO, err, err_len, "cannot open the model file");
    unsigned char *buf = NULL;
    size_t len = 0, cap = 0;
    for (;;) {
        if (len == cap) {
            size_t ncap = cap ? 2 * cap : (size_t)1 << 16;
            unsigned char *nb = (unsigned char *)realloc(buf, ncap);
            if (!nb) {
                free(buf);
                fclose(f);
                return fail(GGRT_E_NOMEM, err, err_len, "out of memory");
            }
            buf = nb;
            cap = ncap;
        }
        size_t got = fread(buf + len, 1, cap - len, f);
        len += got;
        if (got == 0) break;
    }
    int read_error = ferror(f);
    fclose(f);
    if (read_error) {
        free(buf);
        return fail(GGRT_E_IO, err, err_len, "error reading the model file");
    }
    int st = ggrt_online_load_memory(buf, len, forgetting, n_readers, out, err, err_len);
    free(buf);
    return st;
}

/* -------------------------------------------------------------- accessors */
size_t ggrt_online_n_features(const ggrt_online *model) { return model ? model->d : 0; }
size_t ggrt_online_n_outputs(const ggrt_online *model) { return model ? model->k : 0; }
size_t ggrt_online_n_active(const ggrt_online *model, size_t j) {
    return model && j < model->k ? model->out[j].m : 0;
}
size_t ggrt_online_workspace_size(const ggrt_online *model) {
    return model ? model->max_m : 0;
}

/* -------------------------------------------------------------------- save */
int ggrt_online_save(const ggrt_online *cmodel, const char *path) {
    if (!cmodel || !path) return GGRT_E_ARGUMENT;
    ggrt_online *model = (ggrt_online *)(uintptr_t)cmodel;
    unsigned char *buf = (unsigned char *)malloc(model->file_size);
    double *alpha = alloc_doubles(model->max_m);
    if (!buf || !alpha) {
        free(buf);
        free(alpha);
        return GGRT_E_NOMEM;
    }
    memcpy(buf, model->file, model->file_size);
    for (size_t j = 0; j < model->k; j++) {
        online_output *o = &model->out[j];
        const size_t m = o->m;
        size_t i = pin_copy(o);
        const online_copy *c = &o->copies[i];
        prediction_vector(o, c, alpha);
        memcpy(buf + o->off_alpha, alpha, m * sizeof(double));
        for (size_t r = 0; r < m; r++)
            for (size_t q = 0; q <= r; q++)
                memcpy(buf + o->off_chol_m + 8 * (r * (r + 1) / 2 + q),
                       &c->chol_m[col_start(m, q) + (r - q)], 8);
        unpin_copy(o, i);
    }
    free(alpha);
    uint32_t crc = ggrt_crc32(buf, model->file_size - 8);
    memcpy(buf + model->file_size - 8, &crc, 4);
    size_t plen = strlen(path);
    char *tmp = (char *)malloc(plen + 5);
    if (!tmp) {
        free(buf);
        return GGRT_E_NOMEM;
    }
    memcpy(tmp, path, plen);
    memcpy(tmp + plen, ".tmp", 5);
    FILE *f = fopen(tmp, "wb");
    int status = GGRT_OK;
    if (!f) {
        status = GGRT_E_IO;
    } else {
        if (fwrite(buf, 1, model->file_size, f) != model->file_size) status = GGRT_E_IO;
        if (fclose(f) != 0) status = GGRT_E_IO;
        if (status == GGRT_OK && rename(tmp, path) != 0) status = GGRT_E_IO;
        if (status != GGRT_OK) remove(tmp);
    }
    free(tmp);
    free(buf);
    return status;
}
