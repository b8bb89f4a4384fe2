/*
 * greedygp_rt_pool: a persistent worker pool that spreads one real-time call over
 * several cores (pthreads).
 *
 * The variance of ggrt_predict and the online update are bound by the memory
 * bandwidth of one core (each output streams its own m x m triangle), and both loops
 * are independent per output. A pool made once, outside the control loop, lets one
 * call hand outputs (or, for the shared-kernel model, row blocks of G) to worker
 * threads that are already running:
 *
 *   ggrt_pool *pool;
 *   ggrt_pool_create(2, GGRT_POOL_SPIN, NULL, &pool);        // before the loop
 *   ggrt_predict_pool(model, pool, x, mean, lat, noisy, work, work_len);   // in it
 *   ggrt_pool_free(pool);                                    // after it
 *
 * Each output (or row block) is computed by exactly one thread with the same code as
 * the one-thread call, so the results are bit for bit those of ggrt_predict,
 * ggrt_online_update / ggrt_online_step and ggrt_shared_predict. Without a pool
 * nothing changes: the plain calls stay single-threaded.
 *
 * n_threads counts the calling thread: a pool of 2 starts one worker, and the caller
 * works too. Tasks are claimed from one atomic counter, so a worker that is late
 * (descheduled) leaves its share to the others; more threads than outputs is fine.
 *
 * Hand-off (flags):
 *   GGRT_POOL_SPIN   workers spin (x86 `pause`) waiting for work: the lowest latency
 *                    (~0.1-1 us to start), no system call anywhere on the call path
 *                    (the caller also spins until the last task is done, however
 *                    long a descheduled worker takes), but every worker keeps a core
 *                    at 100 % between calls. For dedicated (isolated, pinned) cores.
 *   0 (blocking)     workers sleep on a condition variable between calls: the call
 *                    wakes them (one futex system call by the caller when workers
 *                    sleep) and they start after the kernel's wake-up latency
 *                    (typically 5-50 us, more on a loaded machine); after a call a
 *                    worker spins ~512 `pause`s (tens of us) before it sleeps, and
 *                    otherwise burns no CPU between calls. The caller waits for the
 *                    last task by spinning, then, after ~50 us, on a condition
 *                    variable (a descheduled worker cannot hold it spinning).
 * Worker threads inherit the creating thread's scheduling policy and priority
 * (create the pool from a SCHED_FIFO thread to get SCHED_FIFO workers). cpus, when
 * not NULL, pins worker w (1 <= w < n_threads) to CPU cpus[w - 1] (Linux; a negative
 * entry leaves that worker unpinned); the caller's own affinity is the caller's.
 *
 * After ggrt_pool_create the pooled calls allocate nothing. One pool serves one call
 * at a time: a second thread calling with a pool that is in use gets GGRT_E_BUSY and
 * nothing is computed (give each control thread its own pool). Any number of pools
 * may serve the same model (models are read-only; the online model keeps its own
 * thread rules, greedygp_rt_online.h).
 */
#ifndef GREEDYGP_RT_POOL_H
#define GREEDYGP_RT_POOL_H

#include <stddef.h>

#include "greedygp_rt.h"

#ifdef __cplusplus
extern "C" {
#endif

/* A pooled call found the pool serving another call (or, online, every spare buffer
 * held by readers: greedygp_rt_online.h); nothing was computed or changed. */
#ifndef GGRT_E_BUSY
#define GGRT_E_BUSY 20
#endif

/* ggrt_pool_create flags */
#define GGRT_POOL_SPIN 1u /* workers spin between calls (dedicated cores) */

/* The largest pool (threads, the caller included). */
#define GGRT_POOL_MAX_THREADS 256u

typedef struct ggrt_pool ggrt_pool;

/*
 * Start a pool of n_threads (1..GGRT_POOL_MAX_THREADS, the caller included: n_threads
 * - 1 workers). flags: 0 (blocking hand-off) or GGRT_POOL_SPIN. cpus: NULL, or
 * [n_threads - 1] CPU numbers for the workers (negative: not pinned). Returns GGRT_OK
 * and *out, or GGRT_E_ARGUMENT (bad n_threads, flags or CPU number), GGRT_E_NOMEM, or
 * GGRT_E_THREAD (a thread or its affinity could not be set up; every thread already
 * started is stopped again and *out is NULL). Never aborts.
 */
GGRT_API int ggrt_pool_create(size_t n_threads, unsigned flags, const int *cpus,
                              ggrt_pool **out);
/* Stop and join the workers, release the pool (NULL is allowed). No call may be
 * running on it. */
GGRT_API void ggrt_pool_free(ggrt_pool *pool);
/* Threads of the pool, the caller included (0 for NULL). */
GGRT_API size_t ggrt_pool_n_threads(const ggrt_pool *pool);

/*
 * Doubles of workspace ggrt_predict_pool() needs for a variance: one
 * ggrt_workspace_size(model) slice per thread of the pool.
 */
GGRT_API size_t ggrt_pool_workspace_size(const ggrt_model *model, const ggrt_pool *pool);

/*
 * ggrt_predict() with the outputs spread over the pool's threads: the same arguments,
 * checks, status codes and results (bit for bit); work_len >=
 * ggrt_pool_workspace_size(model, pool) when a variance is requested. pool == NULL is
 * ggrt_predict(). GGRT_E_BUSY when the pool is serving another call.
 */
GGRT_API int ggrt_predict_pool(const ggrt_model *model, ggrt_pool *pool, const double *x,
                               double *mean, double *latent_var, double *noisy_var,
                               double *work, size_t work_len);

#ifdef __cplusplus
}
#endif

#endif /* GREEDYGP_RT_POOL_H */
