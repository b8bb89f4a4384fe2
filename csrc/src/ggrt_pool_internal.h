/*
 * Internal to the greedygp_rt library (not installed): how a pooled call hands its
 * tasks to the pool (ggrt_pool.c). Hidden visibility in the shared library.
 */
#ifndef GGRT_POOL_INTERNAL_H
#define GGRT_POOL_INTERNAL_H

#include <stddef.h>

#include "greedygp_rt_pool.h"

/* The most tasks one call may hand out (16 bits of the pool's claim word). */
#define GGRT_POOL_MAX_TASKS 65535u

/* One task: fn(ctx, task, thread) with task < n_tasks and thread the index of the
 * thread running it (0 = the caller, 1..n_threads-1 the workers), for per-thread
 * workspace. Tasks of one call run concurrently, each exactly once. */
typedef void (*ggrt_pool_task_fn)(void *ctx, size_t task, size_t thread);

/*
 * Run fn for tasks 0..n_tasks-1 (n_tasks <= GGRT_POOL_MAX_TASKS) on the caller and the
 * pool's workers and return when all have finished (their writes are then visible to
 * the caller). GGRT_E_BUSY (nothing run) when another call holds the pool; GGRT_OK
 * otherwise. No allocation; a system call only to wake sleeping workers (blocking
 * pools) or to sleep while a descheduled worker finishes its task.
 */
int ggrt_internal_pool_run(ggrt_pool *pool, size_t n_tasks, ggrt_pool_task_fn fn, void *ctx);

#endif /* GGRT_POOL_INTERNAL_H */
