/*
 * Driver for the greedygp_rt_online checks (run by tests/test_online_c.py and
 * benchmarks/bench_online.py, which build it with the system C compiler):
 *
 *   replay MODEL ROWS OUT LAMBDA [READERS]
 *                                  apply every row of ROWS (u64 n, then n rows of
 *                                  d inputs and k targets, doubles), refresh, save OUT;
 *                                  READERS (default 1) as in ggrt_online_load_file,
 *                                  0 = exclusive (updated in place)
 *   guarantees MODEL LAMBDA [READERS]
 *                                  no allocation (malloc wrapped) and no system call
 *                                  (seccomp strict child) in update/refresh/predict
 *   concurrent MODEL LAMBDA N      a writer (and a refresher when LAMBDA < 1) against
 *                                  two readers; every mean a reader sees must be one a
 *                                  sequential run published (no torn reads)
 *   synth OUT M D K                a random model file with the structure of a fitted
 *                                  one (for timing on a machine without Python)
 *   concurrent MODEL LAMBDA N POOL the same with the writer's updates spread over a
 *                                  pool of POOL threads (ggrt_online_update_pool)
 *   pool MODEL LAMBDA READERS      ggrt_online_update_pool / ggrt_online_step_pool
 *                                  against the one-thread calls, bit for bit (states,
 *                                  predictions, saved bytes), pools of 1..4 threads,
 *                                  both hand-offs; with WRAP_MALLOC no allocation
 *   bench MODEL LAMBDA N [THREADS [READERS [POOL [spin]]]]
 *                                  p50/p99/max of one control step, update + predict
 *                                  (ggrt_online_step), in microseconds; THREADS = k
 *                                  runs one thread per output (step_output); READERS
 *                                  as for replay (default 1); POOL >= 1 runs
 *                                  ggrt_online_step_pool on a pool of POOL threads
 *                                  (blocking hand-off, or spinning with "spin")
 */
#define _GNU_SOURCE
#include <linux/seccomp.h>
#include <math.h>
#include <pthread.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/prctl.h>
#include <sys/syscall.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

#include "greedygp_rt_online.h"

#ifdef WRAP_MALLOC
static long n_alloc = 0;
void *__real_malloc(size_t n);
void *__real_calloc(size_t a, size_t b);
void *__real_realloc(void *p, size_t n);
void __real_free(void *p);
void *__wrap_malloc(size_t n) { n_alloc++; return __real_malloc(n); }
void *__wrap_calloc(size_t a, size_t b) { n_alloc++; return __real_calloc(a, b); }
void *__wrap_realloc(void *p, size_t n) { n_alloc++; return __real_realloc(p, n); }
void __wrap_free(void *p) { if (p) n_alloc++; __real_free(p); }
#endif

static void die(const char *what, int status) {
    fprintf(stderr, "%s: status %d\n", what, status);
    exit(1);
}

static ggrt_online *load(const char *path, double lam, size_t readers) {
    ggrt_online *model = NULL;
    char err[256];
    int st = ggrt_online_load_file(path, lam, readers, &model, err, sizeof err);
    if (st != GGRT_OK) {
        fprintf(stderr, "load %s: %s\n", path, err);
        exit(1);
    }
    return model;
}

static uint64_t rng_state = 88172645463325252ull;
static double uniform(void) {
    rng_state ^= rng_state << 13;
    rng_state ^= rng_state >> 7;
    rng_state ^= rng_state << 17;
    return (double)(rng_state >> 11) * (1.0 / 9007199254740992.0);
}
static double normal(void) {
    double u = uniform() + 1e-300, v = uniform();
    return sqrt(-2.0 * log(u)) * cos(6.283185307179586 * v);
}

static double *random_rows(size_t n, size_t width) {
    double *rows = malloc(n * width * sizeof(double));
    for (size_t i = 0; i < n * width; i++) rows[i] = normal();
    return rows;
}

static int replay(const char *model_path, const char *rows_path, const char *out, double lam,
                  size_t readers) {
    ggrt_online *model = load(model_path, lam, readers);
    size_t d = ggrt_online_n_features(model), k = ggrt_online_n_outputs(model);
    FILE *f = fopen(rows_path, "rb");
    uint64_t n = 0;
    if (!f || fread(&n, 8, 1, f) != 1) die("rows file", 0);
    double *row = malloc((d + k) * sizeof(double));
    double *mean = malloc(k * sizeof(double)), *var = malloc(k * sizeof(double));
    double *work = malloc(ggrt_online_workspace_size(model) * sizeof(double));
    for (uint64_t i = 0; i < n; i++) {
        if (fread(row, sizeof(double), d + k, f) != d + k) die("rows file short", 0);
        /* odd rows by the fused step (predicting at the row itself), even by update */
        int st = i % 2 ? ggrt_online_step(model, row, row + d, row, mean, var)
                       : ggrt_online_update(model, row, row + d);
        if (st != GGRT_OK) die("update", st);
    }
    fclose(f);
    if (n % 2 == 0) /* the last row went through the step: print what it predicted */
        for (size_t j = 0; j < k; j++) printf("step %.17g %.17g\n", mean[j], var[j]);
    int st = ggrt_online_refresh(model);
    if (st != GGRT_OK) die("refresh", st);
    ggrt_online_predict(model, row, mean, var, work, ggrt_online_workspace_size(model));
    for (size_t j = 0; j < k; j++) printf("predict %.17g %.17g\n", mean[j], var[j]);
    free(mean);
    free(var);
    free(work);
    st = ggrt_online_save(model, out);
    if (st != GGRT_OK) die("save", st);
    free(row);
    ggrt_online_free(model);
    return 0;
}

static void exercise(ggrt_online *model, const double *rows, size_t n, double *mean,
                     double *var, double *work, size_t wl) {
    size_t d = ggrt_online_n_features(model), k = ggrt_online_n_outputs(model);
    for (size_t i = 0; i < n; i++) {
        const double *r = rows + i * (d + k);
        if (ggrt_online_update(model, r, r + d) != GGRT_OK) exit(5);
        if (i % 4 == 3 && ggrt_online_refresh(model) != GGRT_OK) exit(6);
        if (ggrt_online_predict(model, r, mean, var, work, wl) != GGRT_OK) exit(7);
        if (ggrt_online_predict(model, r, mean, NULL, work, wl) != GGRT_OK) exit(8);
        if (ggrt_online_step(model, r, r + d, r, mean, var) != GGRT_OK) exit(9);
    }
}

static int guarantees(const char *path, double lam, size_t readers) {
    ggrt_online *model = load(path, lam, readers);
    size_t d = ggrt_online_n_features(model), k = ggrt_online_n_outputs(model);
    size_t wl = ggrt_online_workspace_size(model);
    double *rows = random_rows(64, d + k), *work = malloc(wl * sizeof(double));
    double *mean = malloc(k * sizeof(double)), *var = malloc(k * sizeof(double));
#ifdef WRAP_MALLOC
    long before = n_alloc;
    exercise(model, rows, 32, mean, var, work, wl);
    if (n_alloc != before) {
        fprintf(stderr, "%ld allocations during update/refresh/predict\n", n_alloc - before);
        return 1;
    }
#endif
    pid_t child = fork();
    if (child == 0) {
        if (prctl(PR_SET_SECCOMP, SECCOMP_MODE_STRICT) != 0) syscall(SYS_exit, 3);
        exercise(model, rows + 32 * (d + k), 32, mean, var, work, wl);
        syscall(SYS_exit, 0);
    }
    int status = 0;
    waitpid(child, &status, 0);
    if (!WIFEXITED(status) || WEXITSTATUS(status) != 0) {
        fprintf(stderr, "child under seccomp strict mode failed (status %d): a system call "
                        "or an error in update/refresh/predict\n", status);
        return 1;
    }
    printf("ok\n");
    ggrt_online_free(model);
    free(rows);
    free(work);
    free(mean);
    free(var);
    return 0;
}

/* ---------------------------------------------------------------- concurrent */
typedef struct {
    ggrt_online *model;
    const double *x0;
    const double *expected; /* [(n + 1) * k] */
    size_t n, k;
    atomic_int *stop;
    long reads, bad;
} reader_arg;

static void *reader(void *p) {
    reader_arg *a = p;
    double mean[64];
    size_t last[64] = {0};
    size_t wl = ggrt_online_workspace_size(a->model);
    double *work = malloc(wl * sizeof(double));
    while (!atomic_load(a->stop)) {
        if (ggrt_online_predict(a->model, a->x0, mean, NULL, work, wl) != GGRT_OK) a->bad++;
        for (size_t j = 0; j < a->k; j++) {
            size_t t = last[j];
            while (t <= a->n && memcmp(&a->expected[t * a->k + j], &mean[j], 8) != 0) t++;
            if (t > a->n) a->bad++; /* not a published state, or an older one */
            else last[j] = t;
        }
        a->reads++;
    }
    free(work);
    return NULL;
}

typedef struct {
    ggrt_online *model;
    atomic_int *stop;
    long refreshes;
} refresher_arg;

static void *refresher(void *p) {
    refresher_arg *a = p;
    while (!atomic_load(a->stop)) {
        if (ggrt_online_refresh(a->model) == GGRT_OK) a->refreshes++;
    }
    return NULL;
}

static int concurrent(const char *path, double lam, size_t n, size_t pool_threads) {
    ggrt_online *seq = load(path, lam, 2);
    size_t d = ggrt_online_n_features(seq), k = ggrt_online_n_outputs(seq);
    if (k > 64) die("k > 64", 0);
    double *rows = random_rows(n, d + k), *x0 = random_rows(1, d);
    double *expected = malloc((n + 1) * k * sizeof(double));
    size_t wl = ggrt_online_workspace_size(seq);
    double *work = malloc(wl * sizeof(double));
    /* the sequence of published states: after each update (and refresh); both
     * models start refreshed, so the loaded file's own alpha is never published */
    if (ggrt_online_refresh(seq) != GGRT_OK) die("refresh", 0);
    ggrt_online_predict(seq, x0, expected, NULL, work, wl);
    for (size_t i = 0; i < n; i++) {
        const double *r = rows + i * (d + k);
        if (ggrt_online_update(seq, r, r + d) != GGRT_OK) die("update", 0);
        if (ggrt_online_refresh(seq) != GGRT_OK) die("refresh", 0);
        ggrt_online_predict(seq, x0, expected + (i + 1) * k, NULL, work, wl);
    }
    ggrt_online *model = load(path, lam, 2);
    if (ggrt_online_refresh(model) != GGRT_OK) die("refresh", 0);
    atomic_int stop;
    atomic_init(&stop, 0);
    reader_arg ra[2];
    pthread_t rt[2], ft;
    for (int t = 0; t < 2; t++) {
        ra[t] = (reader_arg){model, x0, expected, n, k, &stop, 0, 0};
        pthread_create(&rt[t], NULL, reader, &ra[t]);
    }
    refresher_arg fa = {model, &stop, 0};
    if (lam < 1.0) pthread_create(&ft, NULL, refresher, &fa);
    long busy = 0;
    ggrt_pool *pool = NULL;
    if (pool_threads > 0 && ggrt_pool_create(pool_threads, 0u, NULL, &pool) != GGRT_OK)
        die("pool_create", 0);
    for (size_t i = 0; i < n; i++) {
        const double *r = rows + i * (d + k);
        int st;
        /* with no more readers than declared an update never meets GGRT_E_BUSY; the
         * pooled one is not retried (it would apply the row twice to the outputs that
         * took it) */
        if (pool)
            st = ggrt_online_update_pool(model, pool, r, r + d);
        else
            while ((st = ggrt_online_update(model, r, r + d)) == GGRT_E_BUSY) busy++;
        if (st != GGRT_OK) die("concurrent update", st);
    }
    ggrt_pool_free(pool);
    if (lam < 1.0) {
        atomic_store(&stop, 1);
        pthread_join(ft, NULL);
        atomic_store(&stop, 0);
        if (ggrt_online_refresh(model) != GGRT_OK) die("final refresh", 0);
    }
    atomic_store(&stop, 1);
    for (int t = 0; t < 2; t++) pthread_join(rt[t], NULL);
    double last[64];
    ggrt_online_predict(model, x0, last, NULL, work, wl);
    long bad = ra[0].bad + ra[1].bad;
    if (memcmp(last, expected + n * k, k * 8) != 0) bad++;
    printf("reads %ld bad %ld busy %ld refreshes %ld\n", ra[0].reads + ra[1].reads, bad, busy,
           fa.refreshes);
    ggrt_online_free(model);
    ggrt_online_free(seq);
    free(rows);
    free(x0);
    free(expected);
    free(work);
    return bad == 0 ? 0 : 1;
}

/* ----------------------------------------------------------------------- pool */
/* one model updated by the one-thread calls, one by the pooled calls: every
 * prediction and the saved bytes must be the same bits */
static int pool_equal(const char *path, double lam, size_t readers) {
    int bad = 0;
    for (size_t threads = 1; threads <= 4; threads++)
        for (unsigned flags = 0; flags <= GGRT_POOL_SPIN; flags++) {
            ggrt_online *seq = load(path, lam, readers), *par = load(path, lam, readers);
            size_t d = ggrt_online_n_features(seq), k = ggrt_online_n_outputs(seq);
            if (k > 64 || d + k > 128) die("k > 64 or d + k > 128", 0);
            ggrt_pool *pool = NULL;
            if (ggrt_pool_create(threads, flags, NULL, &pool) != GGRT_OK) die("pool_create", 0);
            const size_t n = 24;
            double *rows = random_rows(n + 1, d + k);
            double ms[64], vs[64], mp[64], vp[64], nan_row[128];
            size_t size = ggrt_online_file_size(seq);
            unsigned char *fs = malloc(size), *fp = malloc(size);
#ifdef WRAP_MALLOC
            long before = n_alloc;
#endif
            for (size_t i = 0; i < n; i++) {
                const double *r = rows + i * (d + k), *next = r + d + k;
                int a, b;
                if (i % 3 == 0) {
                    a = ggrt_online_update(seq, r, r + d);
                    b = ggrt_online_update_pool(par, pool, r, r + d);
                } else {
                    const int var = i % 3 == 1;
                    memset(mp, 0xff, sizeof mp);
                    memset(vp, 0xff, sizeof vp);
                    a = ggrt_online_step(seq, r, r + d, next, ms, var ? vs : NULL);
                    b = ggrt_online_step_pool(par, pool, r, r + d, next, mp, var ? vp : NULL);
                    if (memcmp(ms, mp, k * 8) != 0) bad++;
                    if (var && memcmp(vs, vp, k * 8) != 0) bad++;
                }
                if (a != GGRT_OK || b != GGRT_OK) die("update/step", a ? a : b);
                if (lam < 1.0 && i % 5 == 4 &&
                    (ggrt_online_refresh(seq) != GGRT_OK || ggrt_online_refresh(par) != GGRT_OK))
                    die("refresh", 0);
            }
            /* a non-finite value is refused before any thread runs */
            memcpy(nan_row, rows, (d + k) * 8);
            nan_row[d] = NAN;
            if (ggrt_online_update_pool(par, pool, nan_row, nan_row + d) != GGRT_E_INPUT) bad++;
            nan_row[d] = 0.0;
            nan_row[0] = INFINITY;
            if (ggrt_online_step_pool(par, pool, rows, rows + d, nan_row, mp, NULL) !=
                GGRT_E_INPUT)
                bad++;
            if (ggrt_online_step_pool(par, pool, rows, rows + d, rows, NULL, NULL) !=
                GGRT_E_ARGUMENT)
                bad++;
#ifdef WRAP_MALLOC
            if (n_alloc != before) {
                fprintf(stderr, "%ld allocations in pooled updates\n", n_alloc - before);
                bad++;
            }
#endif
            if (ggrt_online_save_memory(seq, fs, size) != GGRT_OK ||
                ggrt_online_save_memory(par, fp, size) != GGRT_OK)
                die("save_memory", 0);
            if (memcmp(fs, fp, size) != 0) bad++;
            if (bad) fprintf(stderr, "threads %zu flags %u: %d differences\n", threads, flags, bad);
            free(fs);
            free(fp);
            free(rows);
            ggrt_pool_free(pool);
            ggrt_online_free(seq);
            ggrt_online_free(par);
        }
    printf("%s\n", bad ? "different" : "ok");
    return bad != 0;
}

/* ---------------------------------------------------------------------- synth */
/* full lower Cholesky in place (row-major m x m); exits on failure */
static void chol_full(double *A, size_t m) {
    for (size_t j = 0; j < m; j++) {
        double s = A[j * m + j];
        for (size_t t = 0; t < j; t++) s -= A[j * m + t] * A[j * m + t];
        if (!(s > 0.0)) die("synth: not positive definite", 0);
        double ljj = sqrt(s);
        A[j * m + j] = ljj;
        for (size_t i = j + 1; i < m; i++) {
            double q = A[i * m + j];
            for (size_t t = 0; t < j; t++) q -= A[i * m + t] * A[j * m + t];
            A[i * m + j] = q / ljj;
        }
        for (size_t t = j + 1; t < m; t++) A[j * m + t] = 0.0;
    }
}

static void lower_solve(const double *L, size_t m, double *x) {
    for (size_t i = 0; i < m; i++) {
        double s = x[i];
        for (size_t t = 0; t < i; t++) s -= L[i * m + t] * x[t];
        x[i] = s / L[i * m + i];
    }
}

static void lower_solve_t(const double *L, size_t m, double *x) {
    for (size_t i = m; i-- > 0;) {
        double s = x[i];
        for (size_t t = i + 1; t < m; t++) s -= L[t * m + i] * x[t];
        x[i] = s / L[i * m + i];
    }
}

static uint32_t crc32_of(const unsigned char *p, size_t n) {
    uint32_t crc = 0xFFFFFFFFu;
    for (size_t i = 0; i < n; i++) {
        crc ^= p[i];
        for (int b = 0; b < 8; b++) crc = (crc & 1u) ? 0xEDB88320u ^ (crc >> 1) : crc >> 1;
    }
    return crc ^ 0xFFFFFFFFu;
}

static void put(unsigned char **at, const void *src, size_t n) {
    memcpy(*at, src, n);
    *at += n;
}

/* a version-1 model file with the structure of a fitted one: L = chol(K_I) of m
 * random active points, L_M = chol(sn2 I + V V^T) over m random rows, a from
 * random targets (SE-ARD, ell = 0.8 sqrt(d), sf2 = 1, sn2 = 0.01) */
static int synth(const char *path, size_t m, size_t d, size_t k) {
    size_t tri = m * (m + 1) / 2;
    size_t size = 64 + 8 + 16 * d + k * (8 * (5 + d + m * d + m + 2 * tri)) + 8;
    unsigned char *buf = calloc(1, size), *at = buf;
    uint32_t u32;
    uint64_t u64;
    put(&at, "GREEDYGP", 8);
    u32 = 1; put(&at, &u32, 4);
    u32 = 1; put(&at, &u32, 4);
    u64 = size; put(&at, &u64, 8);
    u32 = 1; put(&at, &u32, 4);
    u32 = (uint32_t)d; put(&at, &u32, 4);
    u32 = (uint32_t)k; put(&at, &u32, 4);
    u32 = 0; put(&at, &u32, 4);
    u64 = 2; put(&at, &u64, 8);
    u64 = 0; put(&at, &u64, 8);
    put(&at, &u64, 8);
    put(&at, "{}\0\0\0\0\0\0", 8);
    for (size_t c = 0; c < d; c++) { double z0 = 0.0; put(&at, &z0, 8); }
    for (size_t c = 0; c < d; c++) { double one = 1.0; put(&at, &one, 8); }
    double *X = malloc(m * d * sizeof(double)), *L = malloc(m * m * sizeof(double));
    double *M = malloc(m * m * sizeof(double)), *v = malloc(m * sizeof(double));
    double *r = malloc(m * sizeof(double)), *x = malloc(d * sizeof(double));
    const double ell = 0.8 * sqrt((double)d), sf2 = 1.0, sn2 = 0.01;
    for (size_t j = 0; j < k; j++) {
        for (size_t i = 0; i < m * d; i++) X[i] = normal();
        for (size_t i = 0; i < m; i++)
            for (size_t t = 0; t <= i; t++) {
                double s2 = 0.0;
                for (size_t c = 0; c < d; c++) {
                    double q = (X[i * d + c] - X[t * d + c]) / ell;
                    s2 += q * q;
                }
                L[i * m + t] = L[t * m + i] = sf2 * exp(-0.5 * s2) + (i == t ? 1e-8 : 0.0);
            }
        chol_full(L, m);
        memset(M, 0, m * m * sizeof(double));
        memset(r, 0, m * sizeof(double));
        for (size_t row = 0; row < m; row++) {
            for (size_t c = 0; c < d; c++) x[c] = normal();
            for (size_t i = 0; i < m; i++) {
                double s2 = 0.0;
                for (size_t c = 0; c < d; c++) {
                    double q = (X[i * d + c] - x[c]) / ell;
                    s2 += q * q;
                }
                v[i] = sf2 * exp(-0.5 * s2);
            }
            lower_solve(L, m, v);
            double y = normal();
            for (size_t i = 0; i < m; i++) {
                for (size_t t = 0; t <= i; t++) M[i * m + t] += v[i] * v[t];
                r[i] += v[i] * y;
            }
        }
        for (size_t i = 0; i < m; i++) {
            M[i * m + i] += sn2;
            for (size_t t = 0; t < i; t++) M[t * m + i] = M[i * m + t];
        }
        chol_full(M, m);
        lower_solve(M, m, r);    /* b */
        lower_solve_t(M, m, r);  /* L_M^-T b */
        lower_solve_t(L, m, r);  /* a */
        u64 = m; put(&at, &u64, 8);
        double head[2] = {0.0, 1.0};
        put(&at, head, 16);
        for (size_t c = 0; c < d; c++) { double le = log(ell); put(&at, &le, 8); }
        double lsf = log(sf2), lsn = log(sn2);
        put(&at, &lsf, 8);
        put(&at, &lsn, 8);
        put(&at, X, m * d * 8);
        put(&at, r, m * 8);
        for (size_t i = 0; i < m; i++) put(&at, L + i * m, (i + 1) * 8);
        for (size_t i = 0; i < m; i++) put(&at, M + i * m, (i + 1) * 8);
    }
    u32 = crc32_of(buf, size - 8);
    put(&at, &u32, 4);
    if ((size_t)(at - buf) + 4 != size) die("synth: size mismatch", 0);
    FILE *f = fopen(path, "wb");
    if (!f || fwrite(buf, 1, size, f) != size || fclose(f) != 0) die("synth: write", 0);
    free(buf); free(X); free(L); free(M); free(v); free(r); free(x);
    return 0;
}

/* ---------------------------------------------------------------------- bench */
static double now_us(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e6 + (double)ts.tv_nsec * 1e-3;
}

/* CPU time of this thread: the step's cost without the time it was descheduled */
static double thread_cpu_us(void) {
    struct timespec ts;
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
    return (double)ts.tv_sec * 1e6 + (double)ts.tv_nsec * 1e-3;
}

static int cmp_double(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

typedef struct {
    ggrt_online *model;
    size_t j, n, d, k;
    const double *rows;
    atomic_size_t *go, *done;
    double *mean;
} worker_arg;

/* output j of every step, released by the timing thread through *go */
static void *bench_worker(void *p) {
    worker_arg *a = p;
    for (size_t i = 0; i < a->n; i++) {
        while (atomic_load_explicit(a->go, memory_order_acquire) <= i) {
        }
        const double *r = a->rows + i * (a->d + a->k), *next = r + a->d + a->k;
        if (ggrt_online_step_output(a->model, a->j, r, r[a->d + a->j], next, &a->mean[a->j],
                                    NULL) != GGRT_OK)
            die("step_output", 0);
        atomic_fetch_add_explicit(a->done, 1, memory_order_acq_rel);
    }
    return NULL;
}

/* threads = 0: ggrt_online_step() for all outputs on this thread; threads = k: one
 * thread per output (spinning between steps), the step timed until all are done */
static int bench(const char *path, double lam, size_t n, size_t threads, size_t readers,
                 size_t pool_threads, int spin) {
    ggrt_online *model = load(path, lam, readers);
    size_t d = ggrt_online_n_features(model), k = ggrt_online_n_outputs(model);
    const size_t warm = 10, total = n + warm;
    double *rows = random_rows(total + 1, d + k), *t = malloc(n * sizeof(double));
    double *cpu = calloc(n, sizeof(double));
    double mean[64];
    ggrt_pool *pool = NULL; /* pool_threads >= 1: ggrt_online_step_pool */
    if (pool_threads >= 1 &&
        ggrt_pool_create(pool_threads, spin ? GGRT_POOL_SPIN : 0u, NULL, &pool) != GGRT_OK)
        die("pool_create", 0);
    if (threads == 0) {
        for (size_t i = 0; i < total; i++) {
            const double *r = rows + i * (d + k);
            double c0 = thread_cpu_us(), t0 = now_us();
            if (ggrt_online_step_pool(model, pool, r, r + d, r + d + k, mean, NULL) != GGRT_OK)
                die("step", 0);
            double t1 = now_us(), c1 = thread_cpu_us();
            if (i >= warm) {
                t[i - warm] = t1 - t0;
                cpu[i - warm] = c1 - c0;
            }
        }
    } else {
        if (threads != k) die("threads must be 0 or n_outputs", 0);
        atomic_size_t go, done;
        atomic_init(&go, 0);
        atomic_init(&done, 0);
        pthread_t *tid = malloc(k * sizeof(pthread_t));
        worker_arg *args = malloc(k * sizeof(worker_arg));
        for (size_t j = 0; j < k; j++) {
            args[j] = (worker_arg){model, j, total, d, k, rows, &go, &done, mean};
            pthread_create(&tid[j], NULL, bench_worker, &args[j]);
        }
        for (size_t i = 0; i < total; i++) {
            double t0 = now_us();
            atomic_store_explicit(&go, i + 1, memory_order_release);
            while (atomic_load_explicit(&done, memory_order_acquire) < k * (i + 1)) {
            }
            if (i >= warm) t[i - warm] = now_us() - t0;
        }
        for (size_t j = 0; j < k; j++) pthread_join(tid[j], NULL);
        free(tid);
        free(args);
    }
    qsort(t, n, sizeof(double), cmp_double);
    qsort(cpu, n, sizeof(double), cmp_double);
    double t_refresh = now_us();
    ggrt_online_refresh(model);
    t_refresh = now_us() - t_refresh;
    size_t p99 = (size_t)ceil(0.99 * (double)n) - 1;
    /* cpu: the calling thread's CPU time (with a pool, the workers' is not in it) */
    printf("m %zu k %zu lambda %g threads %zu readers %zu pool %zu%s n %zu p50_us %.1f "
           "p99_us %.1f max_us %.1f cpu_p50_us %.1f cpu_p99_us %.1f refresh_us %.1f\n",
           ggrt_online_n_active(model, 0), k, lam, threads, readers, pool_threads,
           pool && spin ? "_spin" : "", n, t[n / 2], t[p99], t[n - 1], cpu[n / 2], cpu[p99],
           t_refresh);
    ggrt_pool_free(pool);
    ggrt_online_free(model);
    free(rows);
    free(t);
    free(cpu);
    return 0;
}

int main(int argc, char **argv) {
    if (argc >= 6 && !strcmp(argv[1], "replay"))
        return replay(argv[2], argv[3], argv[4], atof(argv[5]),
                      argc >= 7 ? (size_t)atol(argv[6]) : 1);
    if (argc >= 4 && !strcmp(argv[1], "guarantees"))
        return guarantees(argv[2], atof(argv[3]), argc >= 5 ? (size_t)atol(argv[4]) : 2);
    if (argc >= 5 && !strcmp(argv[1], "concurrent"))
        return concurrent(argv[2], atof(argv[3]), (size_t)atol(argv[4]),
                          argc >= 6 ? (size_t)atol(argv[5]) : 0);
    if (argc >= 5 && !strcmp(argv[1], "pool"))
        return pool_equal(argv[2], atof(argv[3]), (size_t)atol(argv[4]));
    if (argc >= 6 && !strcmp(argv[1], "synth"))
        return synth(argv[2], (size_t)atol(argv[3]), (size_t)atol(argv[4]),
                     (size_t)atol(argv[5]));
    if (argc >= 5 && !strcmp(argv[1], "bench"))
        return bench(argv[2], atof(argv[3]), (size_t)atol(argv[4]),
                     argc >= 6 ? (size_t)atol(argv[5]) : 0, argc >= 7 ? (size_t)atol(argv[6]) : 1,
                     argc >= 8 ? (size_t)atol(argv[7]) : 0, argc >= 9 && !strcmp(argv[8], "spin"));
    fprintf(stderr, "usage: see the comment at the top of test_online_driver.c\n");
    return 2;
}
