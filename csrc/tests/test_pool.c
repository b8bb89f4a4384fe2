/* The worker pool (greedygp_rt_pool.h): ggrt_predict_pool equals ggrt_predict bit for
 * bit for k = 1..7 outputs, pools of 1..4 threads (more threads than outputs too),
 * both hand-offs and every variance layout, m from 1 to 300; the argument checks and
 * status codes equal the one-thread call's; no allocation after the pool is created;
 * a busy pool refuses a second call; create reports bad arguments and unusable CPUs.
 * Built with the library (Linux: malloc wrapped, -Wl,--wrap=...). */
#define _GNU_SOURCE
#include <pthread.h>
#include <stdatomic.h>
#include <string.h>

#include "greedygp_rt.h"
#include "greedygp_rt_pool.h"
#include "../src/ggrt_pool_internal.h"
#ifdef GGRT_TEST_WRAP_MALLOC
#define TU_WRAP_MALLOC
#endif
#include "test_util.h"

#define N_IN 12

static void random_x(const tu_model *mod, double *x) {
    for (size_t q = 0; q < mod->d; q++)
        x[q] = mod->x_mean[q] + mod->x_scale[q] * (tu_next() % 4 == 0 ? 3.0 : 1.0) * tu_normal();
}

/* pooled against one-thread results, bit for bit, on one loaded model */
static void check_equal(const tu_model *mod, const ggrt_model *model, ggrt_pool *pool,
                        const char *what) {
    const size_t k = mod->k, d = mod->d, wl = ggrt_workspace_size(model);
    const size_t pwl = ggrt_pool_workspace_size(model, pool);
    CHECK(pwl == wl * ggrt_pool_n_threads(pool), "%s: pool workspace %zu", what, pwl);
    double *work = tu_xmalloc((wl ? wl : 1) * sizeof(double));
    double *pwork = tu_xmalloc((pwl ? pwl : 1) * sizeof(double));
    double *x = tu_xmalloc(d * sizeof(double));
    double e[3 * 8], g[3 * 8];
    for (int r = 0; r < N_IN; r++) {
        random_x(mod, x);
        memset(e, 0, sizeof e);
        memset(g, 0xff, sizeof g);
        int want = ggrt_predict(model, x, e, NULL, NULL, NULL, 0);
        int got = ggrt_predict_pool(model, pool, x, g, NULL, NULL, NULL, 0);
        CHECK(want == got && memcmp(e, g, k * sizeof(double)) == 0,
              "%s: pooled mean differs (status %d vs %d)", what, got, want);
        if (!mod->has_var) continue;
        memset(g, 0xff, sizeof g);
        want = ggrt_predict(model, x, e, e + k, e + 2 * k, work, wl);
        got = ggrt_predict_pool(model, pool, x, g, g + k, g + 2 * k, pwork, pwl);
        CHECK(want == got && memcmp(e, g, 3 * k * sizeof(double)) == 0,
              "%s: pooled mean/variance differ (status %d vs %d)", what, got, want);
        got = ggrt_predict_pool(model, pool, x, g, NULL, g + 2 * k, pwork, pwl);
        CHECK(got == want && memcmp(e + 2 * k, g + 2 * k, k * sizeof(double)) == 0,
              "%s: pooled noisy variance alone differs", what);
    }
    free(work);
    free(pwork);
    free(x);
}

static void check_sizes(size_t k, const size_t *ms, int has_var) {
    tu_model mod = tu_random_model(5, k, ms, has_var);
    tu_buf file = tu_encode(&mod);
    const unsigned layouts[3] = {0u, GGRT_LOAD_SOLVE_VARIANCE, GGRT_LOAD_COMPACT_VARIANCE};
    for (int li = 0; li < (has_var ? 3 : 1); li++) {
        ggrt_model *model = NULL;
        char err[256];
        int rc = ggrt_load_memory_ex(file.p, file.len, layouts[li], &model, err, sizeof err);
        CHECK(rc == GGRT_OK, "load: %s", err);
        if (rc != GGRT_OK) continue;
        for (size_t n = 1; n <= 4; n++)
            for (unsigned flags = 0; flags <= GGRT_POOL_SPIN; flags++) {
                ggrt_pool *pool = NULL;
                rc = ggrt_pool_create(n, flags, NULL, &pool);
                CHECK(rc == GGRT_OK && pool != NULL, "pool_create(%zu, %u): %d", n, flags, rc);
                if (rc != GGRT_OK) continue;
                char what[96];
                snprintf(what, sizeof what, "k=%zu m0=%zu layout=%u threads=%zu flags=%u", k,
                         ms[0], layouts[li], n, flags);
                check_equal(&mod, model, pool, what);
                ggrt_pool_free(pool);
            }
        ggrt_free(model);
    }
    free(file.p);
    tu_free_model(&mod);
}

/* the argument checks of ggrt_predict, in its order, and a pool that is in use */
typedef struct {
    const ggrt_model *model;
    ggrt_pool *pool;
    const double *x;
    double *mean;
    _Atomic int busy_seen;
} nested_job;

static void nested_task(void *p, size_t task, size_t thread) {
    (void)task;
    (void)thread;
    nested_job *job = (nested_job *)p;
    if (ggrt_predict_pool(job->model, job->pool, job->x, job->mean + task, NULL, NULL, NULL,
                          0) == GGRT_E_BUSY)
        atomic_fetch_add(&job->busy_seen, 1);
}

static void check_errors(void) {
    size_t ms[3] = {9, 17, 4};
    tu_model mod = tu_random_model(3, 3, ms, 1);
    tu_buf file = tu_encode(&mod);
    ggrt_model *model = NULL;
    char err[256];
    CHECK(ggrt_load_memory(file.p, file.len, &model, err, sizeof err) == GGRT_OK, "%s", err);
    ggrt_pool *pool = NULL;
    CHECK(ggrt_pool_create(2, 0u, NULL, &pool) == GGRT_OK, "create");
    const size_t pwl = ggrt_pool_workspace_size(model, pool);
    double *work = tu_xmalloc(pwl * sizeof(double));
    double x[3] = {0.1, -0.2, 0.3}, bad[3] = {0.0, NAN, 1.0}, m3[3], v3[3];
    CHECK(ggrt_predict_pool(NULL, pool, x, m3, NULL, NULL, NULL, 0) == GGRT_E_ARGUMENT, "NULL");
    CHECK(ggrt_predict_pool(model, pool, NULL, m3, NULL, NULL, NULL, 0) == GGRT_E_ARGUMENT, "x");
    CHECK(ggrt_predict_pool(model, pool, x, m3, v3, NULL, work, pwl - 1) == GGRT_E_WORKSPACE,
          "a one-thread workspace is too small for a pool of 2");
    CHECK(ggrt_predict_pool(model, pool, bad, m3, NULL, NULL, NULL, 0) == GGRT_E_INPUT, "NaN");
    CHECK(ggrt_predict_pool(model, NULL, x, m3, v3, NULL, work, pwl / 2) == GGRT_OK,
          "pool NULL is ggrt_predict");
    /* a call made while the pool serves another call is refused */
    double means[4];
    nested_job job = {model, pool, x, means, 0};
    CHECK(ggrt_internal_pool_run(pool, 4, nested_task, &job) == GGRT_OK, "run");
    CHECK(atomic_load(&job.busy_seen) == 4, "busy pool not refused (%d of 4)",
          atomic_load(&job.busy_seen));
    CHECK(ggrt_predict_pool(model, pool, x, m3, v3, NULL, work, pwl) == GGRT_OK,
          "the pool works again after the refusals");
    ggrt_pool_free(pool);
    ggrt_free(model);
    free(work);
    free(file.p);
    tu_free_model(&mod);

    /* create */
    ggrt_pool *p = (ggrt_pool *)&p;
    CHECK(ggrt_pool_create(0, 0u, NULL, &p) == GGRT_E_ARGUMENT && p == NULL, "0 threads");
    CHECK(ggrt_pool_create(GGRT_POOL_MAX_THREADS + 1, 0u, NULL, &p) == GGRT_E_ARGUMENT,
          "too many threads");
    CHECK(ggrt_pool_create(2, 4u, NULL, &p) == GGRT_E_ARGUMENT, "unknown flags");
    CHECK(ggrt_pool_create(2, 0u, NULL, NULL) == GGRT_E_ARGUMENT, "out NULL");
    int cpus[3] = {0, -1, 0};
    CHECK(ggrt_pool_create(4, 0u, cpus, &p) == GGRT_OK && ggrt_pool_n_threads(p) == 4,
          "pinned to CPU 0");
    ggrt_pool_free(p);
#if defined(__linux__) && defined(__GLIBC__)
    int huge[1] = {CPU_SETSIZE};
    CHECK(ggrt_pool_create(2, 0u, huge, &p) == GGRT_E_ARGUMENT && p == NULL, "cpu out of range");
    int absent[2] = {-1, CPU_SETSIZE - 1}; /* a CPU this machine does not have */
    CHECK(ggrt_pool_create(3, 0u, absent, &p) == GGRT_E_THREAD && p == NULL,
          "a CPU that does not exist gives GGRT_E_THREAD");
#endif
    ggrt_pool_free(NULL);
    CHECK(ggrt_pool_n_threads(NULL) == 0, "n_threads(NULL)");
    CHECK(strlen(ggrt_strerror(GGRT_E_THREAD)) > 0 && strcmp(ggrt_strerror(GGRT_E_THREAD),
                                                            "unknown error") != 0,
          "strerror(GGRT_E_THREAD)");
}

#ifdef GGRT_TEST_WRAP_MALLOC
static void check_no_allocation(void) {
    size_t ms[7] = {40, 50, 60, 30, 20, 10, 70};
    tu_model mod = tu_random_model(21, 7, ms, 1);
    tu_buf file = tu_encode(&mod);
    ggrt_model *model = NULL;
    char err[256];
    CHECK(ggrt_load_memory(file.p, file.len, &model, err, sizeof err) == GGRT_OK, "%s", err);
    for (unsigned flags = 0; flags <= GGRT_POOL_SPIN; flags++) {
        ggrt_pool *pool = NULL;
        CHECK(ggrt_pool_create(3, flags, NULL, &pool) == GGRT_OK, "create");
        const size_t pwl = ggrt_pool_workspace_size(model, pool);
        double *work = tu_xmalloc(pwl * sizeof(double)), x[21], m7[7], l7[7], n7[7];
        for (int q = 0; q < 21; q++) x[q] = tu_normal();
        long before = tu_n_alloc;
        for (int r = 0; r < 200; r++) {
            ggrt_predict_pool(model, pool, x, m7, l7, n7, work, pwl);
            ggrt_predict_pool(model, pool, x, m7, NULL, NULL, NULL, 0);
        }
        CHECK(tu_n_alloc == before, "%ld allocations in pooled predictions (flags %u)",
              tu_n_alloc - before, flags);
        ggrt_pool_free(pool);
        free(work);
    }
    ggrt_free(model);
    free(file.p);
    tu_free_model(&mod);
}
#endif

/* argument "quick": k in {1, 3, 7} and m <= 64 (for the ThreadSanitizer build) */
int main(int argc, char **argv) {
    const int quick = argc > 1 && strcmp(argv[1], "quick") == 0;
    const size_t bases[5] = {1, 2, 9, 64, 300};
    for (size_t k = 1; k <= 7; k++)
        for (int b = 0; b < 5; b++) {
            if (bases[b] == 300 && k != 7 && k != 2) continue; /* keep the test short */
            if (quick && (bases[b] == 300 || (k != 1 && k != 3 && k != 7))) continue;
            size_t ms[7];
            for (size_t j = 0; j < k; j++) ms[j] = bases[b] + (bases[b] > 2 ? 3 * j : 0);
            check_sizes(k, ms, 1);
            if (b == 2) check_sizes(k, ms, 0);
        }
    check_errors();
#ifdef GGRT_TEST_WRAP_MALLOC
    check_no_allocation();
#endif
    if (tu_failures) {
        fprintf(stderr, "%d check(s) failed\n", tu_failures);
        return 1;
    }
    printf("test_pool: pooled predictions equal one-thread ones bit for bit\n");
    return 0;
}
