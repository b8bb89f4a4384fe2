/*
 * greedygp_rt_online: online DTC updates with a fixed active set (see the header).
 *
 * State. Per output the update keeps R = L L_M (lower, the Cholesky factor of
 * sn2 K_I + K_I,X K_X,I) and b = L_M^-1 V y = R^-1 K_I,X y instead of L_M: a new row
 * then rotates k_I(x) into R directly, with no solve with L, and the predictive mean
 * needs one solve, u = R^-1 k*, mean = u . b. L is read only for the variance's
 * prior term ||L^-1 k*||^2. The file keeps L_M and alpha = R^-T b: load forms
 * R = L L_M, save solves L_M = L^-1 R (both O(m^3), outside the control path).
 *
 * Storage. Every triangular matrix here is lower triangular, packed by columns:
 * column j (entries j..m-1) starts at col_start(m, j) = j (2m - j + 1) / 2, so the
 * forward solves, the Givens sweep and the back solves all run down contiguous
 * columns. The model file packs by rows; load and save convert.
 *
 * Publication (per output). copies[0 .. n_copies-1] each hold (R, b); `current`
 * names the one readers use. A reader pins copy i (pins[i] += 1) and keeps it only
 * if `current` is still i afterwards; a writer fills a copy that is neither current
 * nor pinned and then stores `current`. All these atomics are sequentially
 * consistent, which makes the pin check and the writer's choice exclusive.
 * Forgetting < 1 keeps S = V Lambda V^T and r = V Lambda y (the V form of
 * greedygp.online, so that the refresh factors sn2 I + S as Python does) in three
 * copies the same way: the writer writes a copy that is neither `s_current` nor
 * `s_pinned` (the one the refresher reads); the refresh publishes R = L L_M.
 *
 * All or nothing. A row changes either every output or none: the calls that update
 * several outputs (ggrt_online_update, _step, _update_pool, _step_pool) reserve the
 * copy each output will write (reserve_copy) before any output is written, and return
 * GGRT_E_BUSY with nothing changed when one has none. Once reserved, an update
 * cannot fail. (Updating output by output, the first busy output used to stop the
 * loop after the outputs before it had taken the row, and the pooled call updated
 * all the others: a retry then gave those outputs the row twice.)
 */
#if !defined(_WIN32) && !defined(_POSIX_C_SOURCE)
#define _POSIX_C_SOURCE 200809L /* stat (the file writer only) */
#endif
#include "greedygp_rt_online.h"
#include "ggrt_crc32.h"
#include "ggrt_exp.h"
#include "ggrt_layout.h"
#include "ggrt_pool_internal.h"
#include "ggrt_simd.h"

#include <math.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#if defined(_WIN32)
#define IS_REGULAR_FILE(mode) (((mode) & _S_IFMT) == _S_IFREG)
#else
#define IS_REGULAR_FILE(mode) S_ISREG(mode)
#endif

/* `omp simd` on the loops that may run in place (source and destination the same
 * copy when n_readers = 0): element i is read before it is written, so there is no
 * dependence between iterations, but the compiler cannot know that the two pointers
 * are either equal or disjoint; GGRT_SIMD (ggrt_simd.h) says so */

#define NO_PIN ((size_t)3)
/* inputs are standardised into a stack buffer of this many doubles (load checks d) */
#define STACK_D 64

typedef struct {
    double *chol; /* R = L L_M, packed by columns */
    double *b;    /* [m], R^-1 K_I,X y = L_M^-1 V y */
} online_copy;

typedef struct {
    size_t m;
    int kernel; /* ggrt_kernel_id: SE-ARD, Matern-5/2-ARD or Matern-3/2-ARD */
    double y_mean, y_scale, sf2, sn2;
    double *inv_ell;    /* [d] */
    double *act_by_feature; /* [d][m] active inputs / ell, one feature after another */
    double *chol_act;       /* L, packed by columns */
    size_t n_copies;
    online_copy *copies;
    _Atomic size_t current;
    _Atomic unsigned *pins;
    double *S[3], *r[3]; /* forgetting < 1: S = V Lambda V^T packed by columns, r [m] */
    double *refresh_work; /* [m] */
    _Atomic size_t s_current, s_pinned;
    double *writer_work;  /* [3m]: the update's k, the step's k* and L^-1 k* */
    size_t next;          /* forgetting = 1: the copy the next update writes (reserve_copy) */
    size_t off_alpha, off_chol_m; /* byte offsets in the loaded file */
} online_output;

struct ggrt_online {
    size_t d, k, max_m;
    double forgetting;
    int exclusive; /* n_readers = 0: one copy, updated in place, calls serialised */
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
static double read_f64(const unsigned char *p) {
    double v;
    memcpy(&v, p, 8);
    return v;
}

/* ------------------------------------------------------------ linear algebra */
/* x <- A22^-1 x for the trailing block A22 = A[j0:, j0:] of A (lower, packed by
 * columns); x [m - j0] holds rows j0..m-1 */
GGRT_HOT
static void forward_solve_from(const double *restrict A, size_t m, size_t j0,
                               double *restrict x) {
    for (size_t j = j0; j < m; j++) {
        const double *restrict col = A + col_start(m, j);
        double *restrict xs = x + (j - j0);
        const double xj = xs[0] / col[0];
        xs[0] = xj;
        for (size_t i = 1; i < m - j; i++) xs[i] -= col[i] * xj;
    }
}

/* x <- A^-1 x */
static void forward_solve(const double *A, size_t m, double *x) { forward_solve_from(A, m, 0, x); }

/* x <- A^-1 x and y <- A^-1 y in one pass over A */
GGRT_HOT
static void forward_solve2(const double *restrict A, size_t m, double *restrict x,
                           double *restrict y) {
    for (size_t j = 0; j < m; j++) {
        const double *restrict col = A + col_start(m, j);
        const double xj = x[j] / col[0], yj = y[j] / col[0];
        x[j] = xj;
        y[j] = yj;
        for (size_t i = 1; i < m - j; i++) {
            x[j + i] -= col[i] * xj;
            y[j + i] -= col[i] * yj;
        }
    }
}

/* x <- A^-T x */
GGRT_HOT
static void back_solve_transposed(const double *restrict A, size_t m, double *restrict x) {
    for (size_t jj = m; jj-- > 0;) {
        const double *restrict col = A + col_start(m, jj);
        double s = x[jj];
        for (size_t i = 1; i < m - jj; i++) s -= col[i] * x[jj + i];
        x[jj] = s / col[0];
    }
}

static double sum_squares(const double *x, size_t m) {
    double s = 0.0;
    for (size_t i = 0; i < m; i++) s += x[i] * x[i];
    return s;
}

static double dot(const double *x, const double *y, size_t m) {
    double s = 0.0;
    for (size_t i = 0; i < m; i++) s += x[i] * y[i];
    return s;
}

/* A (packed by columns) <- chol(A) in place; 0 on success */
GGRT_HOT
static int cholesky_in_place(double *A, size_t m) {
    for (size_t j = 0; j < m; j++) {
        double *col = A + col_start(m, j);
        if (!(col[0] > 0.0) || !isfinite(col[0])) return -1;
        double ljj = sqrt(col[0]);
        col[0] = ljj;
        for (size_t i = 1; i < m - j; i++) col[i] /= ljj;
        for (size_t kk = j + 1; kk < m; kk++) {
            double *restrict target = A + col_start(m, kk);
            const double *restrict src = col + (kk - j);
            double f = src[0];
            for (size_t i = 0; i < m - kk; i++) target[i] -= f * src[i];
        }
    }
    return 0;
}

/* out <- A A^T (lower part, packed by columns), A lower; load time only */
GGRT_HOT
static void lower_gram(const double *restrict A, size_t m, double *restrict out) {
    memset(out, 0, col_start(m, m) * sizeof(double));
    for (size_t t = 0; t < m; t++) {
        const double *restrict at = A + col_start(m, t); /* rows t..m-1 of column t */
        for (size_t c = t; c < m; c++) {
            const double f = at[c - t];
            double *restrict oc = out + col_start(m, c);
            for (size_t i = 0; i < m - c; i++) oc[i] += f * at[c - t + i];
        }
    }
}

/* B <- A B in place, both lower and packed by columns; column j of the product
 * needs column j of B only, copied to scratch [m] first. O(m^3 / 6), off the
 * update path (load and refresh). */
GGRT_HOT
static void lower_product_in_place(const double *restrict A, double *restrict B, size_t m,
                                   double *restrict scratch) {
    for (size_t j = 0; j < m; j++) {
        double *restrict bc = B + col_start(m, j);
        memcpy(scratch, bc, (m - j) * sizeof(double));
        memset(bc, 0, (m - j) * sizeof(double));
        for (size_t t = j; t < m; t++) {
            const double f = scratch[t - j];
            const double *restrict ac = A + col_start(m, t);
            for (size_t i = 0; i < m - t; i++) bc[t - j + i] += f * ac[i];
        }
    }
}

/* y <- A x, A lower packed by columns */
static void lower_matvec(const double *restrict A, size_t m, const double *restrict x,
                         double *restrict y) {
    memset(y, 0, m * sizeof(double));
    for (size_t t = 0; t < m; t++) {
        const double *restrict col = A + col_start(m, t);
        for (size_t i = 0; i < m - t; i++) y[t + i] += col[i] * x[t];
    }
}

/* k_i = sf2 g(||z/ell - a_i/ell||^2) for standardised z [d], into kvec [m];
 * the active inputs are stored by feature so the loop runs along the active set */
GGRT_HOT
static void kernel_vector(const online_output *o, size_t d, const double *z,
                          double *restrict kvec) {
    const size_t m = o->m;
    for (size_t i = 0; i < m; i++) kvec[i] = 0.0;
    for (size_t c = 0; c < d; c++) {
        const double zc = z[c] * o->inv_ell[c];
        const double *restrict a = o->act_by_feature + c * m;
        for (size_t i = 0; i < m; i++) {
            const double t = zc - a[i];
            kvec[i] += t * t;
        }
    }
    /* profiles in r^2 as greedygp.kernels: SE exp(-r^2 / 2); Matern-5/2
     * (1 + s + s^2 / 3) exp(-s), s = sqrt(5) r; Matern-3/2 (1 + s) exp(-s), s = sqrt(3) r.
     * ggrt_exp_neg (about 1 ulp) instead of libm's exp: the loops vectorise. r^2 is
     * clamped at GGRT_FAR_SQUARED_DISTANCE (k = 0 from there), so that an r^2 that
     * overflowed to inf gives k = 0, not inf * 0 = NaN */
    const double far = GGRT_FAR_SQUARED_DISTANCE;
    if (o->kernel == GGRT_KERNEL_MATERN52_ARD) {
        GGRT_SIMD
        for (size_t i = 0; i < m; i++) {
            const double s = sqrt(5.0 * (kvec[i] < far ? kvec[i] : far));
            kvec[i] = o->sf2 * (1.0 + s + s * s / 3.0) * ggrt_exp_neg(-s);
        }
    } else if (o->kernel == GGRT_KERNEL_MATERN32_ARD) {
        GGRT_SIMD
        for (size_t i = 0; i < m; i++) {
            const double s = sqrt(3.0 * (kvec[i] < far ? kvec[i] : far));
            kvec[i] = o->sf2 * (1.0 + s) * ggrt_exp_neg(-s);
        }
    } else {
        GGRT_SIMD
        for (size_t i = 0; i < m; i++) kvec[i] = o->sf2 * ggrt_exp_neg(-0.5 * kvec[i]);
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

/*
 * Reserve the copy output o's next update writes (o->next): the current one when
 * exclusive, else one that is neither current nor pinned; GGRT_E_BUSY, and nothing
 * changed, when every other copy is held by a reader. The choice stays good until the
 * writer publishes: only the writer moves `current` (a refresh does nothing at
 * forgetting = 1), and a reader pins only a copy it read as current, so a reader that
 * pins o->next meanwhile (one that read `current` before the last publication) finds
 * it is no longer current and lets it go unread, as with a copy chosen just before
 * the write. forgetting < 1: an update writes S and r, of which a spare copy always
 * exists (three: the writer's, the refresher's, one more), so there is nothing to
 * reserve.
 */
static int reserve_copy(const ggrt_online *model, online_output *o) {
    if (model->forgetting < 1.0) return GGRT_OK;
    const size_t dst = model->exclusive ? atomic_load(&o->current) : free_copy(o);
    if (dst == o->n_copies) return GGRT_E_BUSY;
    o->next = dst;
    return GGRT_OK;
}

#ifdef GGRT_TEST_HOOKS
/*
 * Tests only (a build with -DGGRT_TEST_HOOKS; the library never has it): delta = +1
 * pins every copy of output j, as n_copies readers would that each pinned a
 * different copy (one per publication) and have not finished; delta = -1 lets go of
 * them. While held, an update of output j finds no spare copy (GGRT_E_BUSY).
 */
GGRT_API int ggrt_online_test_hold(ggrt_online *model, size_t j, int delta);
int ggrt_online_test_hold(ggrt_online *model, size_t j, int delta) {
    if (!model || j >= model->k || (delta != 1 && delta != -1)) return GGRT_E_ARGUMENT;
    online_output *o = &model->out[j];
    for (size_t i = 0; i < o->n_copies; i++) {
        if (delta > 0) atomic_fetch_add(&o->pins[i], 1u);
        else atomic_fetch_sub(&o->pins[i], 1u);
    }
    return GGRT_OK;
}
#endif

/* every output's copy, before any output is written (the calls on whole rows) */
static int reserve_all(ggrt_online *model) {
    for (size_t j = 0; j < model->k; j++)
        if (reserve_copy(model, &model->out[j]) != GGRT_OK) return GGRT_E_BUSY;
    return GGRT_OK;
}

/* ------------------------------------------------------------------ update */
/*
 * One standardised row into output o, y the standardised target. forgetting = 1: k
 * [m] holds k_I(x) on entry (overwritten) and u, when not NULL, k_I(x_predict), on
 * exit R'^-1 k_I(x_predict), solved with the new R' inside the Givens sweep.
 * forgetting < 1: k holds v = L^-1 k_I(x) (S and r are in the V form of
 * greedygp.online, so that the refresh factors sn2 I + S exactly as Python does) and
 * u is solved with the latest refreshed R. Then *mean = u . b and *usq = ||u||^2.
 * forgetting = 1 writes the copy reserve_copy() reserved; nothing here can fail.
 */
GGRT_HOT
static void update_standardised(ggrt_online *model, online_output *o, double y,
                                double *restrict k, double *restrict u, double *mean,
                                double *usq) {
    const size_t m = o->m;
    if (model->forgetting < 1.0) {
        /* S <- lambda S + v v^T, r <- lambda r + v y, into a copy no one reads (in
         * place when exclusive) */
        size_t src = atomic_load(&o->s_current), pinned = atomic_load(&o->s_pinned), dst = 0;
        if (model->exclusive)
            dst = src;
        else
            while (dst == src || dst == pinned) dst++;
        const double lam = model->forgetting;
        const double *T0 = o->S[src], *r0 = o->r[src];
        double *T1 = o->S[dst], *r1 = o->r[dst];
        for (size_t c = 0; c < m; c++) {
            const size_t start = col_start(m, c);
            const double kc = k[c];
            GGRT_SIMD
            for (size_t i = 0; i < m - c; i++)
                T1[start + i] = lam * T0[start + i] + k[c + i] * kc;
            r1[c] = lam * r0[c] + kc * y;
        }
        atomic_store(&o->s_current, dst);
        if (u) {
            size_t i = pin_copy(o);
            const online_copy *cp = &o->copies[i];
            forward_solve(cp->chol, m, u);
            *mean = dot(u, cp->b, m);
            unpin_copy(o, i);
            *usq = sum_squares(u, m);
        }
        return;
    }
    /* [R, k] Q = [R', 0] by one sweep of Givens rotations, column by column; the
     * same rotations take [b; y] to [b'; .], and u = R'^-1 u runs alongside */
    const size_t cur = atomic_load(&o->current), dst = o->next; /* dst = cur when exclusive */
    const online_copy *from = &o->copies[cur];
    online_copy *to = &o->copies[dst]; /* the same copy when exclusive */
    const double *b0 = from->b;
    double *b1 = to->b;
    double eta = y, mu = 0.0, uu = 0.0;
    for (size_t c = 0; c < m; c++) {
        const size_t start = col_start(m, c);
        const double *col0 = from->chol + start;
        double *col1 = to->chol + start;
        const double rcc = col0[0], kc = k[c], bc = b0[c];
        if (kc != 0.0) {
            const double rho = sqrt(rcc * rcc + kc * kc);
            const double cs = rcc / rho, sn = kc / rho;
            col1[0] = rho;
            b1[c] = cs * bc + sn * eta;
            eta = cs * eta - sn * bc;
            double *restrict kt = k + c, *restrict ut = u ? u + c : NULL;
            if (ut) {
                const double uc = ut[0] / rho;
                ut[0] = uc;
                mu += uc * b1[c];
                uu += uc * uc;
                GGRT_SIMD
                for (size_t i = 1; i < m - c; i++) {
                    const double r = col0[i], t = kt[i];
                    const double nr = cs * r + sn * t;
                    col1[i] = nr;
                    kt[i] = cs * t - sn * r;
                    ut[i] -= nr * uc;
                }
            } else {
                GGRT_SIMD
                for (size_t i = 1; i < m - c; i++) {
                    const double r = col0[i], t = kt[i];
                    col1[i] = cs * r + sn * t;
                    kt[i] = cs * t - sn * r;
                }
            }
        } else {
            if (col1 != col0) memcpy(col1, col0, (m - c) * sizeof(double));
            b1[c] = bc;
            if (u) {
                double *restrict ut = u + c;
                const double uc = ut[0] / rcc;
                ut[0] = uc;
                mu += uc * bc;
                uu += uc * uc;
                for (size_t i = 1; i < m - c; i++) ut[i] -= col0[i] * uc;
            }
        }
    }
    atomic_store(&o->current, dst);
    if (u) {
        *mean = mu;
        *usq = uu;
    }
}

static int standardise(const ggrt_online *model, const double *x, double *z) {
    for (size_t c = 0; c < model->d; c++) {
        if (!isfinite(x[c])) return GGRT_E_INPUT;
        z[c] = (x[c] - model->x_mean[c]) / model->x_scale[c];
    }
    return GGRT_OK;
}

/*
 * Latent variance sf2 - ||L^-1 k*||^2 + sn2 ||R^-1 k*||^2 into *out in raw units, by the
 * rule of ggrt_predict (greedygp_rt.h): round-off in [-GGRT_VARIANCE_RTOL sf2, 0) is 0;
 * a NaN (e.g. inf - inf from a factor whose solves overflow), an infinity or anything
 * lower is NaN and GGRT_E_NUMERIC, never 0 ("certain"). NaN fails every comparison.
 */
static int raw_latent(const online_output *o, double wsq, double usq, double *out) {
    const double var = o->sf2 - wsq + o->sn2 * usq;
    const double scaled = o->y_scale * o->y_scale * var;
    if (var >= 0.0 && isfinite(scaled)) {
        *out = scaled;
        return GGRT_OK;
    }
    if (var < 0.0 && var >= -GGRT_VARIANCE_RTOL * o->sf2) {
        *out = 0.0;
        return GGRT_OK;
    }
    *out = NAN;
    return GGRT_E_NUMERIC;
}

/* the raw mean y_mean + y_scale mu into *out; NaN and GGRT_E_NUMERIC if not finite */
static int raw_mean(const online_output *o, double mu, double *out) {
    const double mean = o->y_mean + o->y_scale * mu;
    if (isfinite(mean)) {
        *out = mean;
        return GGRT_OK;
    }
    *out = NAN;
    return GGRT_E_NUMERIC;
}

/* Output j takes the row; reserved: its copy is already reserved (reserve_all), else
 * it is reserved here, after the input is checked. */
static int step_output(ggrt_online *model, size_t j, const double *x, double y,
                       const double *x_predict, double *mean, double *latent_var,
                       int reserved) {
    if (!model || !x || j >= model->k) return GGRT_E_ARGUMENT;
    online_output *o = &model->out[j];
    const double ys = (y - o->y_mean) / o->y_scale; /* standardised */
    if (!isfinite(ys)) return GGRT_E_INPUT;
    const size_t m = o->m;
    double z[STACK_D], zp[STACK_D];
    int st = standardise(model, x, z);
    if (st == GGRT_OK && x_predict) st = standardise(model, x_predict, zp);
    if (st == GGRT_OK && !reserved) st = reserve_copy(model, o);
    if (st != GGRT_OK) return st;
    double *k = o->writer_work, *u = x_predict ? o->writer_work + m : NULL;
    kernel_vector(o, model->d, z, k);
    double wsq = 0.0, mu = 0.0, usq = 0.0, *w = o->writer_work + 2 * m;
    if (u) {
        kernel_vector(o, model->d, zp, u);
        /* the variance's prior term needs L^-1 k*: one more pass, only when asked */
        if (latent_var) memcpy(w, u, m * sizeof(double));
    }
    if (model->forgetting < 1.0 && u && latent_var) {
        forward_solve2(o->chol_act, m, k, w);
    } else {
        if (model->forgetting < 1.0) forward_solve(o->chol_act, m, k);
        if (u && latent_var) forward_solve(o->chol_act, m, w);
    }
    if (u && latent_var) wsq = sum_squares(w, m);
    update_standardised(model, o, ys, k, u, &mu, &usq);
    if (u) {
        /* the row is applied; GGRT_E_NUMERIC now concerns the prediction alone */
        st = raw_mean(o, mu, mean);
        if (latent_var && raw_latent(o, wsq, usq, latent_var) != GGRT_OK) st = GGRT_E_NUMERIC;
    }
    return st;
}

int ggrt_online_update_output(ggrt_online *model, size_t j, const double *x, double y) {
    return step_output(model, j, x, y, NULL, NULL, NULL, 0);
}

int ggrt_online_step_output(ggrt_online *model, size_t j, const double *x, double y,
                            const double *x_predict, double *mean, double *latent_var) {
    if (!x_predict || !mean) return GGRT_E_ARGUMENT;
    return step_output(model, j, x, y, x_predict, mean, latent_var, 0);
}

/* a row every output can take: x finite, each y[j] finite once standardised (a finite
 * y that overflows (y - y_mean) / y_scale would put inf into b for good) */
static int check_row(const ggrt_online *model, const double *x, const double *y) {
    if (!model || !x || !y) return GGRT_E_ARGUMENT;
    for (size_t j = 0; j < model->k; j++) {
        const online_output *o = &model->out[j];
        if (!isfinite((y[j] - o->y_mean) / o->y_scale)) return GGRT_E_INPUT;
    }
    for (size_t c = 0; c < model->d; c++)
        if (!isfinite(x[c])) return GGRT_E_INPUT;
    return GGRT_OK;
}

int ggrt_online_update(ggrt_online *model, const double *x, const double *y) {
    int st = check_row(model, x, y);
    if (st == GGRT_OK) st = reserve_all(model); /* GGRT_E_BUSY: nothing changed */
    for (size_t j = 0; st == GGRT_OK && j < model->k; j++)
        st = step_output(model, j, x, y[j], NULL, NULL, NULL, 1);
    return st;
}

int ggrt_online_step(ggrt_online *model, const double *x, const double *y,
                     const double *x_predict, double *mean, double *latent_var) {
    int st = check_row(model, x, y);
    if (st == GGRT_OK && (!x_predict || !mean)) st = GGRT_E_ARGUMENT;
    for (size_t c = 0; st == GGRT_OK && c < model->d; c++)
        if (!isfinite(x_predict[c])) st = GGRT_E_INPUT;
    if (st == GGRT_OK) st = reserve_all(model); /* GGRT_E_BUSY: nothing changed */
    /* GGRT_E_NUMERIC (a broken prediction of an output that took the row) does not stop
     * the loop: every output takes the row, and the call reports it at the end */
    int numeric = 0;
    for (size_t j = 0; st == GGRT_OK && j < model->k; j++) {
        st = step_output(model, j, x, y[j], x_predict, mean + j,
                         latent_var ? latent_var + j : NULL, 1);
        if (st == GGRT_E_NUMERIC) {
            numeric = 1;
            st = GGRT_OK;
        }
    }
    return st == GGRT_OK && numeric ? GGRT_E_NUMERIC : st;
}

/* ------------------------------------------------------------- pooled calls */
typedef struct {
    ggrt_online *model;
    const double *x, *y, *x_predict;
    double *mean, *latent_var;
    /* (numeric << 62) | (j << 8) | status of the lowest output that failed, numeric = 1
     * for GGRT_E_NUMERIC: any other failure (the row not taken) is reported first */
    _Atomic uint64_t first_error;
} online_job;

static void online_task(void *p, size_t j, size_t thread) {
    (void)thread; /* every output has its own workspace (writer_work) */
    online_job *job = (online_job *)p;
    const int st = step_output(job->model, j, job->x, job->y[j], job->x_predict,
                               job->x_predict ? job->mean + j : NULL,
                               job->latent_var ? job->latent_var + j : NULL, 1);
    if (st != GGRT_OK) {
        const uint64_t mine = ((uint64_t)(st == GGRT_E_NUMERIC) << 62) | ((uint64_t)j << 8) |
                              (uint64_t)st;
        uint64_t cur = atomic_load(&job->first_error);
        while (mine < cur && !atomic_compare_exchange_weak(&job->first_error, &cur, mine)) {
        }
    }
}

/* every output of a checked row, on the pool's threads; each output's copy is reserved
 * here first (the pool's hand-off then orders the choice before the thread that
 * writes it), so that the row is taken by every output or, GGRT_E_BUSY, by none */
static int run_pooled(ggrt_online *model, ggrt_pool *pool, const double *x, const double *y,
                      const double *x_predict, double *mean, double *latent_var) {
    if (reserve_all(model) != GGRT_OK) return GGRT_E_BUSY;
    online_job job = {model, x, y, x_predict, mean, latent_var, UINT64_MAX};
    if (model->k > GGRT_POOL_MAX_TASKS) { /* one thread, the same results */
        for (size_t j = 0; j < model->k; j++) online_task(&job, j, 0);
    } else {
        const int rc = ggrt_internal_pool_run(pool, model->k, online_task, &job);
        if (rc != GGRT_OK) return rc;
    }
    const uint64_t failed = atomic_load(&job.first_error);
    return failed == UINT64_MAX ? GGRT_OK : (int)(failed & 0xffu);
}

int ggrt_online_update_pool(ggrt_online *model, ggrt_pool *pool, const double *x,
                            const double *y) {
    if (!pool) return ggrt_online_update(model, x, y);
    const int st = check_row(model, x, y);
    if (st != GGRT_OK) return st;
    return run_pooled(model, pool, x, y, NULL, NULL, NULL);
}

int ggrt_online_step_pool(ggrt_online *model, ggrt_pool *pool, const double *x,
                          const double *y, const double *x_predict, double *mean,
                          double *latent_var) {
    if (!pool) return ggrt_online_step(model, x, y, x_predict, mean, latent_var);
    const int st = check_row(model, x, y);
    if (st != GGRT_OK) return st;
    if (!x_predict || !mean) return GGRT_E_ARGUMENT;
    for (size_t c = 0; c < model->d; c++)
        if (!isfinite(x_predict[c])) return GGRT_E_INPUT;
    return run_pooled(model, pool, x, y, x_predict, mean, latent_var);
}

int ggrt_online_refresh(ggrt_online *model) {
    if (!model) return GGRT_E_ARGUMENT;
    if (model->forgetting >= 1.0) return GGRT_OK;
    int status = GGRT_OK;
    for (size_t j = 0; j < model->k; j++) {
        online_output *o = &model->out[j];
        const size_t m = o->m, tri = col_start(m, m);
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
        /* L_M = chol(sn2 I + S), b = L_M^-1 r, then R = L L_M */
        online_copy *to = &o->copies[dst];
        memcpy(to->chol, o->S[s], tri * sizeof(double));
        for (size_t c = 0; c < m; c++) to->chol[col_start(m, c)] += o->sn2;
        memcpy(to->b, o->r[s], m * sizeof(double));
        atomic_store(&o->s_pinned, NO_PIN);
        if (cholesky_in_place(to->chol, m) != 0) {
            status = GGRT_E_INVALID;
            continue;
        }
        forward_solve(to->chol, m, to->b);
        lower_product_in_place(o->chol_act, to->chol, m, o->refresh_work);
        atomic_store(&o->current, dst);
    }
    return status;
}

/* ----------------------------------------------------------------- predict */
int ggrt_online_predict(const ggrt_online *cmodel, const double *x, double *mean,
                        double *latent_var, double *work, size_t work_len) {
    if (!cmodel || !x || !mean) return GGRT_E_ARGUMENT;
    if (!work || work_len < 2 * cmodel->max_m) return GGRT_E_WORKSPACE;
    /* the pins are the only state a reader writes, and they are atomics */
    ggrt_online *model = (ggrt_online *)(uintptr_t)cmodel;
    double z[STACK_D];
    int st = standardise(model, x, z);
    if (st != GGRT_OK) return st;
    for (size_t j = 0; j < model->k; j++) {
        online_output *o = &model->out[j];
        const size_t m = o->m;
        double *u = work, *w = work + m;
        kernel_vector(o, model->d, z, u);
        double wsq = 0.0;
        if (latent_var) {
            memcpy(w, u, m * sizeof(double));
            forward_solve(o->chol_act, m, w);
            wsq = sum_squares(w, m);
        }
        size_t i = pin_copy(o);
        const online_copy *c = &o->copies[i];
        forward_solve(c->chol, m, u);
        const double mu = dot(u, c->b, m);
        unpin_copy(o, i);
        if (raw_mean(o, mu, mean + j) != GGRT_OK) st = GGRT_E_NUMERIC;
        if (latent_var && raw_latent(o, wsq, sum_squares(u, m), latent_var + j) != GGRT_OK)
            st = GGRT_E_NUMERIC;
    }
    return st;
}

/* -------------------------------------------------------------------- load */
void ggrt_online_free(ggrt_online *model) {
    if (!model) return;
    if (model->out) {
        for (size_t j = 0; j < model->k; j++) {
            online_output *o = &model->out[j];
            free(o->inv_ell);
            free(o->act_by_feature);
            free(o->chol_act);
            if (o->copies)
                for (size_t i = 0; i < o->n_copies; i++) {
                    free(o->copies[i].chol);
                    free(o->copies[i].b);
                }
            free(o->copies);
            free((void *)o->pins);
            for (int i = 0; i < 3; i++) {
                free(o->S[i]);
                free(o->r[i]);
            }
            free(o->refresh_work);
            free(o->writer_work);
        }
    }
    free(model->out);
    free(model->x_mean);
    free(model->x_scale);
    free(model->file);
    free(model);
}

static double *alloc_doubles(size_t n) { return (double *)malloc((n ? n : 1) * sizeof(double)); }

int ggrt_online_load_memory(const void *data, size_t size, double forgetting, size_t n_readers,
                            ggrt_online **out, char *err, size_t err_len) {
    if (out) *out = NULL;
    if (!data || !out) return fail(GGRT_E_ARGUMENT, err, err_len, "NULL argument");
    if (!(forgetting > 0.0 && forgetting <= 1.0))
        return fail(GGRT_E_ARGUMENT, err, err_len, "forgetting must be in (0, 1]");
    if (n_readers > 1000)
        return fail(GGRT_E_ARGUMENT, err, err_len, "n_readers must be in [0, 1000]");
    {
        const uint16_t probe = 1;
        unsigned char first;
        memcpy(&first, &probe, 1);
        if (first != 1)
            return fail(GGRT_E_ARGUMENT, err, err_len, "big-endian hosts are not supported");
    }
    /* the one model-file reader (greedygp_rt.c) validates the file and says where its
     * numbers lie: a first call for the counts, a second for the output offsets */
    ggrt_layout lay;
    memset(&lay, 0, sizeof lay);
    int st = ggrt_internal_read_layout(data, size, &lay, err, err_len);
    if (st != GGRT_OK) return st;
    if (!lay.has_var)
        return fail(GGRT_E_NO_VARIANCE, err, err_len,
                    "online updates need the Cholesky factors (save with include_variance)");
    if (lay.kernel != GGRT_KERNEL_SE_ARD && lay.kernel != GGRT_KERNEL_MATERN52_ARD &&
        lay.kernel != GGRT_KERNEL_MATERN32_ARD)
        return fail(GGRT_E_INVALID, err, err_len, "unknown kernel");
    if (lay.d > STACK_D)
        return fail(GGRT_E_INVALID, err, err_len, "online updates support at most 64 features");
    const unsigned char *p = (const unsigned char *)data;
    const size_t d = (size_t)lay.d, k = (size_t)lay.k;

    ggrt_online *model = (ggrt_online *)calloc(1, sizeof *model);
    if (!model) return fail(GGRT_E_NOMEM, err, err_len, "out of memory");
    model->d = d;
    model->k = k;
    model->forgetting = forgetting;
    model->exclusive = n_readers == 0;
    model->x_mean = alloc_doubles(d);
    model->x_scale = alloc_doubles(d);
    model->out = (online_output *)calloc(k, sizeof(online_output));
    model->file = (unsigned char *)malloc(size);
    ggrt_layout_output *where = (ggrt_layout_output *)calloc(k, sizeof(ggrt_layout_output));
    int status = GGRT_OK;
    const char *msg = "";
    double *chol_m = NULL; /* load-time scratch */
    if (!model->x_mean || !model->x_scale || !model->out || !model->file || !where) {
        status = GGRT_E_NOMEM;
        msg = "out of memory";
        goto done;
    }
    lay.out = where;
    st = ggrt_internal_read_layout(data, size, &lay, err, err_len);
    if (st != GGRT_OK) { /* the same bytes passed a moment ago */
        status = st;
        msg = err && err_len ? err : "";
        goto done;
    }
    memcpy(model->file, p, size);
    model->file_size = size;
    for (size_t c = 0; c < d; c++) {
        model->x_mean[c] = read_f64(p + lay.xm_at + 8 * c);
        model->x_scale[c] = read_f64(p + lay.xs_at + 8 * c);
    }
    for (size_t j = 0; j < k; j++) {
        online_output *o = &model->out[j];
        const size_t m = (size_t)where[j].m, tri = m * (m + 1) / 2;
        o->m = m;
        o->kernel = (int)lay.kernel;
        if (m > model->max_m) model->max_m = m;
        const unsigned char *head = p + where[j].head_at;
        o->y_mean = read_f64(head);
        o->y_scale = read_f64(head + 8);
        o->inv_ell = alloc_doubles(d);
        o->act_by_feature = alloc_doubles(m * d);
        o->chol_act = alloc_doubles(tri);
        /* exclusive: one copy, or two with forgetting so that a failed refresh
         * publishes nothing */
        o->n_copies = n_readers ? n_readers + 2 : (forgetting < 1.0 ? 2 : 1);
        o->copies = (online_copy *)calloc(o->n_copies, sizeof(online_copy));
        o->pins = (_Atomic unsigned *)calloc(o->n_copies, sizeof(_Atomic unsigned));
        o->writer_work = alloc_doubles(3 * m);
        o->refresh_work = alloc_doubles(m);
        free(chol_m);
        chol_m = alloc_doubles(tri);
        if (!o->inv_ell || !o->act_by_feature || !o->chol_act || !o->copies || !o->pins ||
            !o->writer_work || !o->refresh_work || !chol_m) {
            status = GGRT_E_NOMEM;
            msg = "out of memory";
            goto done;
        }
        for (size_t i = 0; i < o->n_copies; i++) {
            o->copies[i].chol = alloc_doubles(tri);
            o->copies[i].b = alloc_doubles(m);
            atomic_init(&o->pins[i], 0u);
            if (!o->copies[i].chol || !o->copies[i].b) {
                status = GGRT_E_NOMEM;
                msg = "out of memory";
                goto done;
            }
        }
        for (size_t c = 0; c < d; c++) o->inv_ell[c] = exp(-read_f64(head + 16 + 8 * c));
        o->sf2 = exp(read_f64(head + 16 + 8 * d));
        o->sn2 = exp(read_f64(head + 24 + 8 * d));
        const unsigned char *act = p + where[j].act_at;
        for (size_t a = 0; a < m; a++)
            for (size_t c = 0; c < d; c++)
                o->act_by_feature[c * m + a] = read_f64(act + 8 * (a * d + c)) * o->inv_ell[c];
        o->off_alpha = (size_t)where[j].alpha_at;
        o->off_chol_m = (size_t)where[j].lm_at;
        /* load-time scratch: chol_m holds L_M, writer_work alpha */
        online_copy *c0 = &o->copies[0];
        double *alpha = o->writer_work;
        for (size_t a = 0; a < m; a++) alpha[a] = read_f64(p + o->off_alpha + 8 * a);
        const unsigned char *l_rows = p + where[j].l_at, *lm_rows = p + where[j].lm_at;
        for (size_t i = 0; i < m; i++)
            for (size_t c = 0; c <= i; c++) {
                o->chol_act[col_start(m, c) + (i - c)] = read_f64(l_rows + 8 * (i * (i + 1) / 2 + c));
                chol_m[col_start(m, c) + (i - c)] = read_f64(lm_rows + 8 * (i * (i + 1) / 2 + c));
            }
        /* R = L L_M and b = R^T alpha (= L_M^T L^T alpha, as OnlineDTC.from_predictor) */
        memcpy(c0->chol, chol_m, tri * sizeof(double));
        lower_product_in_place(o->chol_act, c0->chol, m, o->refresh_work);
        for (size_t i = 0; i < m; i++) c0->b[i] = dot(c0->chol + col_start(m, i), alpha + i, m - i);
        for (size_t i = 0; i < tri; i++)
            if (!isfinite(c0->chol[i])) {
                status = GGRT_E_INVALID;
                msg = "L L_M overflows";
                goto done;
            }
        atomic_init(&o->current, 0);
        atomic_init(&o->s_current, 0);
        atomic_init(&o->s_pinned, NO_PIN);
        if (forgetting < 1.0) {
            /* S = L_M L_M^T - sn2 I and r = L_M b */
            for (int i = 0; i < 3; i++) {
                o->S[i] = alloc_doubles(tri);
                o->r[i] = alloc_doubles(m);
            }
            if (!o->S[0] || !o->S[1] || !o->S[2] || !o->r[0] || !o->r[1] || !o->r[2]) {
                status = GGRT_E_NOMEM;
                msg = "out of memory";
                goto done;
            }
            lower_gram(chol_m, m, o->S[0]);
            for (size_t c = 0; c < m; c++) o->S[0][col_start(m, c)] -= o->sn2;
            lower_matvec(chol_m, m, c0->b, o->r[0]);
        }
    }
done:
    free(chol_m);
    free(where);
    if (status != GGRT_OK) {
        ggrt_online_free(model);
        if (msg == err) return status; /* the reader's message is already in err */
        return fail(status, err, err_len, msg);
    }
    *out = model;
    return GGRT_OK;
}

int ggrt_online_load_file(const char *path, double forgetting, size_t n_readers,
                          ggrt_online **out, char *err, size_t err_len) {
    if (out) *out = NULL;
    if (!path || !out) return fail(GGRT_E_ARGUMENT, err, err_len, "NULL argument");
    unsigned char *buf = NULL;
    size_t len = 0;
    int st = ggrt_internal_read_file(path, GGRT_FORMAT_VERSION, &buf, &len, err, err_len);
    if (st != GGRT_OK) return st;
    st = ggrt_online_load_memory(buf, len, forgetting, n_readers, out, err, err_len);
    free(buf);
    return st;
}

/* ------------------------------------------------------------------ clone */
int ggrt_online_clone(const ggrt_online *cmodel, size_t n_readers, ggrt_online **out) {
    if (out) *out = NULL;
    if (!cmodel || !out) return GGRT_E_ARGUMENT;
    if (n_readers > 1000) return GGRT_E_ARGUMENT;
    /* the pins are the only state written here, and they are atomics */
    ggrt_online *model = (ggrt_online *)(uintptr_t)cmodel;
    ggrt_online *copy = NULL;
    /* the loaded file again (validated once already): the same constants, copies and
     * scratch; then the state itself, bit for bit, in place of the file's */
    int st = ggrt_online_load_memory(model->file, model->file_size, model->forgetting,
                                     n_readers, &copy, NULL, 0);
    if (st != GGRT_OK) return st;
    for (size_t j = 0; j < model->k; j++) {
        online_output *o = &model->out[j];
        online_output *c = &copy->out[j];
        const size_t m = o->m, tri = col_start(m, m);
        size_t i = pin_copy(o);
        memcpy(c->copies[0].chol, o->copies[i].chol, tri * sizeof(double));
        memcpy(c->copies[0].b, o->copies[i].b, m * sizeof(double));
        unpin_copy(o, i);
        if (model->forgetting < 1.0) {
            const size_t s = atomic_load(&o->s_current);
            memcpy(c->S[0], o->S[s], tri * sizeof(double));
            memcpy(c->r[0], o->r[s], m * sizeof(double));
        }
    }
    *out = copy;
    return GGRT_OK;
}

/* -------------------------------------------------------------- accessors */
size_t ggrt_online_n_features(const ggrt_online *model) { return model ? model->d : 0; }
size_t ggrt_online_n_outputs(const ggrt_online *model) { return model ? model->k : 0; }
size_t ggrt_online_n_active(const ggrt_online *model, size_t j) {
    return model && j < model->k ? model->out[j].m : 0;
}
size_t ggrt_online_workspace_size(const ggrt_online *model) {
    return model ? 2 * model->max_m : 0;
}

/* -------------------------------------------------------------------- save */
size_t ggrt_online_file_size(const ggrt_online *model) { return model ? model->file_size : 0; }

/* the latest published state as a model file, into buf [file_size] */
static int encode_state(ggrt_online *model, unsigned char *buf) {
    const size_t max_tri = col_start(model->max_m, model->max_m);
    double *chol = alloc_doubles(max_tri), *alpha = alloc_doubles(model->max_m);
    if (!chol || !alpha) {
        free(chol);
        free(alpha);
        return GGRT_E_NOMEM;
    }
    memcpy(buf, model->file, model->file_size);
    for (size_t j = 0; j < model->k; j++) {
        online_output *o = &model->out[j];
        const size_t m = o->m;
        size_t i = pin_copy(o);
        const online_copy *c = &o->copies[i];
        memcpy(chol, c->chol, col_start(m, m) * sizeof(double));
        memcpy(alpha, c->b, m * sizeof(double));
        unpin_copy(o, i);
        /* alpha = R^-T b; L_M = L^-1 R column by column (column j has rows j..m-1) */
        back_solve_transposed(chol, m, alpha);
        for (size_t col = 0; col < m; col++)
            forward_solve_from(o->chol_act, m, col, chol + col_start(m, col));
        memcpy(buf + o->off_alpha, alpha, m * sizeof(double));
        for (size_t r = 0; r < m; r++)
            for (size_t q = 0; q <= r; q++)
                memcpy(buf + o->off_chol_m + 8 * (r * (r + 1) / 2 + q),
                       &chol[col_start(m, q) + (r - q)], 8);
    }
    free(chol);
    free(alpha);
    uint32_t crc = ggrt_crc32(buf, model->file_size - 8);
    memcpy(buf + model->file_size - 8, &crc, 4);
    return GGRT_OK;
}

int ggrt_online_save_memory(const ggrt_online *cmodel, void *buf, size_t buf_len) {
    if (!cmodel || !buf) return GGRT_E_ARGUMENT;
    if (buf_len < cmodel->file_size) return GGRT_E_SIZE;
    return encode_state((ggrt_online *)(uintptr_t)cmodel, (unsigned char *)buf);
}

int ggrt_online_save(const ggrt_online *cmodel, const char *path) {
    if (!cmodel || !path) return GGRT_E_ARGUMENT;
    struct stat target;
    /* the rename would put a regular file in place of a folder, a pipe or /dev/null */
    if (stat(path, &target) == 0 && !IS_REGULAR_FILE(target.st_mode)) return GGRT_E_IO;
    ggrt_online *model = (ggrt_online *)(uintptr_t)cmodel;
    unsigned char *buf = (unsigned char *)malloc(model->file_size);
    if (!buf) return GGRT_E_NOMEM;
    int st = encode_state(model, buf);
    if (st != GGRT_OK) {
        free(buf);
        return st;
    }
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
