/*
 * greedygp_rt_pool: the persistent worker pool (see greedygp_rt_pool.h) and the
 * pooled ggrt_predict.
 *
 * Hand-off. One 64-bit atomic claim word holds (generation [32 bits], n_tasks [16],
 * next task [16]). A call stores the job (fn, ctx), resets `finished`, and publishes
 * (gen + 1, n_tasks, 0) with release order; every thread, the caller included, then
 * takes tasks by compare-and-swap of next -> next + 1 and counts each finished task
 * in `finished`; the call returns when finished == n_tasks. A thread reads the job
 * only after a successful claim, and the caller writes the next job only after every
 * claimed task has finished, so the job fields never race, and a worker that wakes
 * late finds every task of its generation claimed (or a new generation) and goes back
 * to waiting. Workers wait by spinning on the claim word (GGRT_POOL_SPIN) or, after a
 * short spin, on a condition variable that the call broadcasts.
 */
#if !defined(_GNU_SOURCE)
#define _GNU_SOURCE /* pthread_attr_setaffinity_np, CPU_SET (glibc) */
#endif
#include "ggrt_pool_internal.h"

#include <math.h>
#include <pthread.h>
#include <sched.h>
#include <stdatomic.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "greedygp_rt.h"

#if defined(__GNUC__) && (defined(__x86_64__) || defined(__i386__))
#define CPU_RELAX() __builtin_ia32_pause()
#elif defined(__GNUC__) && defined(__aarch64__)
#define CPU_RELAX() __asm__ __volatile__("yield" ::: "memory")
#else
#define CPU_RELAX() ((void)0)
#endif

/* pause iterations (~30-140 cycles each on x86) a blocking worker spins after a call
 * before it sleeps, so that back-to-back calls find it awake */
#define WORKER_SPIN 512
/* pause iterations the caller of a blocking pool spins waiting for the last task
 * before it sleeps (~50 us) */
#define CALLER_SPIN 1024

#define CLAIM(gen, n, next) (((uint64_t)(gen) << 32) | ((uint64_t)(n) << 16) | (uint64_t)(next))
#define CLAIM_N(c) ((size_t)(((c) >> 16) & 0xffffu))
#define CLAIM_NEXT(c) ((size_t)((c)&0xffffu))

typedef struct {
    ggrt_pool *pool;
    size_t index; /* 1..n_threads-1 */
} worker_arg;

struct ggrt_pool {
    size_t n_threads;
    unsigned flags;
    /* the job of the current generation: written by the caller before it publishes
     * the claim word, read by a thread after a successful claim */
    ggrt_pool_task_fn fn;
    void *ctx;
    uint32_t gen; /* the caller's (one call at a time: in_use) */
    char pad0[64];
    _Atomic uint64_t claim;
    char pad1[64];
    _Atomic size_t finished;
    char pad2[64];
    _Atomic int stop;
    atomic_flag in_use;
    pthread_mutex_t mutex;
    pthread_cond_t work_cv, done_cv;
    int mutex_ok, work_cv_ok, done_cv_ok;
    size_t n_started;
    pthread_t *threads;  /* [n_threads - 1] */
    worker_arg *args;    /* [n_threads - 1] */
};

/* Run one claimed task; the thread that finishes the last one wakes a sleeping caller. */
static void run_task(ggrt_pool *pool, uint64_t claimed, size_t thread) {
    pool->fn(pool->ctx, CLAIM_NEXT(claimed), thread);
    const size_t done = atomic_fetch_add_explicit(&pool->finished, 1, memory_order_acq_rel) + 1;
    if (done == CLAIM_N(claimed) && thread != 0 && !(pool->flags & GGRT_POOL_SPIN)) {
        pthread_mutex_lock(&pool->mutex);
        pthread_cond_broadcast(&pool->done_cv);
        pthread_mutex_unlock(&pool->mutex);
    }
}

/* Claim and run tasks of the published generation until none is left. */
static void take_tasks(ggrt_pool *pool, size_t thread) {
    uint64_t c = atomic_load_explicit(&pool->claim, memory_order_acquire);
    while (CLAIM_NEXT(c) < CLAIM_N(c)) {
        if (atomic_compare_exchange_weak_explicit(&pool->claim, &c, c + 1, memory_order_acq_rel,
                                                  memory_order_acquire)) {
            run_task(pool, c, thread);
            c = atomic_load_explicit(&pool->claim, memory_order_acquire);
        }
    }
}

static int no_work(ggrt_pool *pool, uint64_t seen) {
    return atomic_load_explicit(&pool->claim, memory_order_acquire) == seen &&
           !atomic_load_explicit(&pool->stop, memory_order_acquire);
}

static void *worker_main(void *p) {
    worker_arg *a = (worker_arg *)p;
    ggrt_pool *pool = a->pool;
    for (;;) {
        take_tasks(pool, a->index);
        if (atomic_load_explicit(&pool->stop, memory_order_acquire)) break;
        const uint64_t seen = atomic_load_explicit(&pool->claim, memory_order_acquire);
        if (CLAIM_NEXT(seen) < CLAIM_N(seen)) continue; /* published meanwhile */
        if (pool->flags & GGRT_POOL_SPIN) {
            while (no_work(pool, seen)) CPU_RELAX();
        } else {
            for (int i = 0; i < WORKER_SPIN && no_work(pool, seen); i++) CPU_RELAX();
            if (no_work(pool, seen)) {
                pthread_mutex_lock(&pool->mutex);
                while (no_work(pool, seen)) pthread_cond_wait(&pool->work_cv, &pool->mutex);
                pthread_mutex_unlock(&pool->mutex);
            }
        }
    }
    return NULL;
}

int ggrt_internal_pool_run(ggrt_pool *pool, size_t n_tasks, ggrt_pool_task_fn fn, void *ctx) {
    if (n_tasks == 0) return GGRT_OK;
    if (n_tasks > GGRT_POOL_MAX_TASKS) return GGRT_E_ARGUMENT;
    if (atomic_flag_test_and_set_explicit(&pool->in_use, memory_order_acquire)) return GGRT_E_BUSY;
    if (pool->n_threads == 1 || n_tasks == 1) {
        for (size_t t = 0; t < n_tasks; t++) fn(ctx, t, 0);
        atomic_flag_clear_explicit(&pool->in_use, memory_order_release);
        return GGRT_OK;
    }
    pool->fn = fn;
    pool->ctx = ctx;
    pool->gen++;
    atomic_store_explicit(&pool->finished, 0, memory_order_relaxed);
    atomic_store_explicit(&pool->claim, CLAIM(pool->gen, n_tasks, 0), memory_order_release);
    if (!(pool->flags & GGRT_POOL_SPIN)) {
        pthread_mutex_lock(&pool->mutex);
        pthread_cond_broadcast(&pool->work_cv);
        pthread_mutex_unlock(&pool->mutex);
    }
    take_tasks(pool, 0);
    /* a spinning pool never sleeps (no system call on its call path) */
    const int spin = (pool->flags & GGRT_POOL_SPIN) != 0;
    for (int i = 0; atomic_load_explicit(&pool->finished, memory_order_acquire) < n_tasks; i++) {
        if (spin || i < CALLER_SPIN) {
            CPU_RELAX();
            continue;
        }
        /* a worker holding a task was descheduled: sleep until it finishes */
        pthread_mutex_lock(&pool->mutex);
        while (atomic_load_explicit(&pool->finished, memory_order_acquire) < n_tasks)
            pthread_cond_wait(&pool->done_cv, &pool->mutex);
        pthread_mutex_unlock(&pool->mutex);
    }
    atomic_flag_clear_explicit(&pool->in_use, memory_order_release);
    return GGRT_OK;
}

/* ------------------------------------------------------------ create, free */
static void stop_workers(ggrt_pool *pool) {
    atomic_store_explicit(&pool->stop, 1, memory_order_release);
    if (pool->mutex_ok && pool->work_cv_ok) {
        pthread_mutex_lock(&pool->mutex);
        pthread_cond_broadcast(&pool->work_cv);
        pthread_mutex_unlock(&pool->mutex);
    }
    for (size_t w = 0; w < pool->n_started; w++) pthread_join(pool->threads[w], NULL);
    pool->n_started = 0;
}

void ggrt_pool_free(ggrt_pool *pool) {
    if (!pool) return;
    stop_workers(pool);
    if (pool->done_cv_ok) pthread_cond_destroy(&pool->done_cv);
    if (pool->work_cv_ok) pthread_cond_destroy(&pool->work_cv);
    if (pool->mutex_ok) pthread_mutex_destroy(&pool->mutex);
    free(pool->threads);
    free(pool->args);
    free(pool);
}

size_t ggrt_pool_n_threads(const ggrt_pool *pool) { return pool ? pool->n_threads : 0; }

/* Start worker w (1-based) pinned to cpu (negative: not pinned). */
static int start_worker(ggrt_pool *pool, size_t w, int cpu) {
    pthread_attr_t attr;
    if (pthread_attr_init(&attr) != 0) return GGRT_E_THREAD;
    int rc = GGRT_OK;
    if (cpu >= 0) {
#if defined(__linux__) && defined(__GLIBC__)
        cpu_set_t set;
        CPU_ZERO(&set);
        CPU_SET((size_t)cpu, &set);
        if (pthread_attr_setaffinity_np(&attr, sizeof set, &set) != 0) rc = GGRT_E_THREAD;
#else
        rc = GGRT_E_THREAD; /* no affinity on this platform */
#endif
    }
    pool->args[w - 1] = (worker_arg){pool, w};
    if (rc == GGRT_OK &&
        pthread_create(&pool->threads[w - 1], &attr, worker_main, &pool->args[w - 1]) != 0)
        rc = GGRT_E_THREAD;
    pthread_attr_destroy(&attr);
    return rc;
}

int ggrt_pool_create(size_t n_threads, unsigned flags, const int *cpus, ggrt_pool **out) {
    if (!out) return GGRT_E_ARGUMENT;
    *out = NULL;
    if (n_threads < 1 || n_threads > GGRT_POOL_MAX_THREADS || (flags & ~GGRT_POOL_SPIN))
        return GGRT_E_ARGUMENT;
    if (cpus) {
        for (size_t w = 0; w + 1 < n_threads; w++) {
#if defined(__linux__) && defined(__GLIBC__)
            if (cpus[w] >= CPU_SETSIZE) return GGRT_E_ARGUMENT;
#endif
        }
    }
    ggrt_pool *pool = (ggrt_pool *)calloc(1, sizeof *pool);
    if (!pool) return GGRT_E_NOMEM;
    pool->n_threads = n_threads;
    pool->flags = flags;
    atomic_init(&pool->claim, CLAIM(0, 0, 0));
    atomic_init(&pool->finished, 0);
    atomic_init(&pool->stop, 0);
    atomic_flag_clear(&pool->in_use);
    const size_t n_workers = n_threads - 1;
    pool->threads = (pthread_t *)calloc(n_workers ? n_workers : 1, sizeof(pthread_t));
    pool->args = (worker_arg *)calloc(n_workers ? n_workers : 1, sizeof(worker_arg));
    if (!pool->threads || !pool->args) {
        ggrt_pool_free(pool);
        return GGRT_E_NOMEM;
    }
    pool->mutex_ok = pthread_mutex_init(&pool->mutex, NULL) == 0;
    pool->work_cv_ok = pthread_cond_init(&pool->work_cv, NULL) == 0;
    pool->done_cv_ok = pthread_cond_init(&pool->done_cv, NULL) == 0;
    if (!pool->mutex_ok || !pool->work_cv_ok || !pool->done_cv_ok) {
        ggrt_pool_free(pool);
        return GGRT_E_THREAD;
    }
    for (size_t w = 1; w < n_threads; w++) {
        int rc = start_worker(pool, w, cpus ? cpus[w - 1] : -1);
        if (rc != GGRT_OK) {
            ggrt_pool_free(pool);
            return rc;
        }
        pool->n_started = w;
    }
    *out = pool;
    return GGRT_OK;
}

/* ---------------------------------------------------------- pooled predict */
typedef struct {
    const ggrt_model *model;
    const double *x;
    double *mean, *latent_var, *noisy_var, *work;
    size_t slice; /* doubles of workspace per thread */
    _Atomic int status;
} predict_job;

static void predict_task(void *p, size_t j, size_t thread) {
    predict_job *job = (predict_job *)p;
    double *work = job->work ? job->work + thread * job->slice : NULL;
    int rc = ggrt_predict_output(job->model, j, job->x, job->mean + j,
                                 job->latent_var ? job->latent_var + j : NULL,
                                 job->noisy_var ? job->noisy_var + j : NULL, work, job->slice);
    if (rc != GGRT_OK) {
        int expected = GGRT_OK;
        atomic_compare_exchange_strong(&job->status, &expected, rc);
    }
}

size_t ggrt_pool_workspace_size(const ggrt_model *model, const ggrt_pool *pool) {
    return ggrt_workspace_size(model) * (pool ? pool->n_threads : 1);
}

int ggrt_predict_pool(const ggrt_model *model, ggrt_pool *pool, const double *x, double *mean,
                      double *latent_var, double *noisy_var, double *work, size_t work_len) {
    if (!pool) return ggrt_predict(model, x, mean, latent_var, noisy_var, work, work_len);
    /* the checks of ggrt_predict, in its order, before any thread is involved */
    if (!model || !x || !mean) return GGRT_E_ARGUMENT;
    const int want_var = latent_var != NULL || noisy_var != NULL;
    const size_t slice = ggrt_workspace_size(model), k = ggrt_n_outputs(model);
    if (want_var) {
        if (!ggrt_has_variance(model)) return GGRT_E_NO_VARIANCE;
        if (!work || work_len < slice * pool->n_threads) return GGRT_E_WORKSPACE;
    }
    const size_t d = ggrt_n_features(model);
    for (size_t i = 0; i < d; i++)
        if (!isfinite(x[i])) return GGRT_E_INPUT;
    if (k > GGRT_POOL_MAX_TASKS) /* one thread; the same results */
        return ggrt_predict(model, x, mean, latent_var, noisy_var, work, work_len);
    predict_job job = {model, x, mean, latent_var, noisy_var, want_var ? work : NULL, slice,
                       GGRT_OK};
    int rc = ggrt_internal_pool_run(pool, k, predict_task, &job);
    if (rc != GGRT_OK) return rc;
    return atomic_load(&job.status);
}
