/*
 * greedygp_rt_online: online updates of a greedygp model in real time (DESIGN §8).
 *
 * With the active set and hyperparameters fixed, the DTC posterior of each output
 * depends on the data only through S = V V^T [m, m] and r = V y [m], V = L^-1 K_I,.
 * The library keeps R = L L_M, the Cholesky factor of sn2 K_I + K_I,X K_X,I, and
 * b = L_M^-1 r = R^-1 K_I,X y. A new row (x, y) with k = k_I(x) gives
 *
 *   forgetting = 1 (exact):  R <- chol(R R^T + k k^T),  b <- R'^-1 (R b + k y)
 *                            by one sweep of Givens rotations over [R, k] (O(m^2) per
 *                            output, no solve with L), republished after every
 *                            update (in place when n_readers = 0, below);
 *   forgetting = lambda < 1: S <- lambda S + v v^T, r <- lambda r + v y with
 *                            v = L^-1 k (O(m^2)); only the data terms decay, never
 *                            the prior sn2 I.
 *                            ggrt_online_refresh() refactors M = sn2 I + S (O(m^3))
 *                            and republishes; it may run on another thread while
 *                            updates go on, so the update path never waits for it.
 *
 * Prediction uses (R, b) directly: u = R^-1 k*, mean = u . b, one triangular solve
 * (O(m^2)); the latent variance sf2 - ||L^-1 k*||^2 + sn2 ||u||^2 costs a second
 * solve, with L, only when asked for. An update never spends solves on the
 * prediction vector alpha = R^-T b. A control loop that updates and predicts in the
 * same thread calls ggrt_online_step(): the solve with the new R runs inside the
 * Givens sweep, so a mean-only step reads R once and writes it once per output
 * (m^2 doubles of traffic). ggrt_online_save() computes alpha and L_M = L^-1 R for
 * the file.
 *
 * This is the same arithmetic as greedygp.online (Python); the C result agrees with
 * it to 1e-10 relative on well-conditioned models (tests/test_online_c.py), and to
 * 1e-10 of the size of the terms the mean sums on ill-conditioned ones (docs/online.md).
 *
 * Threads, n_readers >= 1. One writer per output (the thread that calls
 * ggrt_online_update or ggrt_online_update_output for it), one refresher
 * (ggrt_online_refresh, forgetting < 1 only), and up to n_readers threads that call
 * ggrt_online_predict / ggrt_online_save at the same time. What a reader uses is
 * published by multiple buffering: each output keeps n_readers + 2 copies of
 * (R, b); a writer fills
 * a copy no reader holds and then switches an atomic index to it, and a reader
 * pins the copy it reads with an atomic count. Nothing blocks and no read is torn.
 * When more readers than declared hold copies, an update returns GGRT_E_BUSY and
 * changes nothing: a call on a whole row (ggrt_online_update, _step and their pooled
 * forms) reserves a copy for every output before it writes any, so that every output
 * takes the row or none does (forgetting < 1: an update writes S and r, which always
 * have a spare copy, and is never busy; a refresh can be, for one output). Each update
 * writes a different copy than it reads, so the working set is two copies of every R.
 *
 * Threads, n_readers = 0 (exclusive). One copy per output, updated in place: half
 * the working set and no write-allocate traffic, the fast mode for a control loop
 * that updates and predicts on one thread. Every call on the model must then come
 * from one thread at a time (the caller serialises; ggrt_online_refresh too).
 *
 * After loading, update, refresh and predict perform no allocation and no system
 * call. Load and save allocate and do I/O.
 */
#ifndef GREEDYGP_RT_ONLINE_H
#define GREEDYGP_RT_ONLINE_H

#include <stddef.h>

#include "greedygp_rt.h"
#include "greedygp_rt_pool.h"

#ifdef __cplusplus
extern "C" {
#endif

/* GGRT_E_BUSY (greedygp_rt_pool.h) is returned by an update when every spare buffer
 * of an output is held by a reader, and by a pooled call whose pool serves another
 * call; in both cases nothing changed. */

typedef struct ggrt_online ggrt_online;

/*
 * Load a model file (format version 1, saved with the variance factors) for online
 * updates. forgetting in (0, 1]; n_readers in [1, 1000] is the largest number of
 * threads that predict or save while another updates; 0 selects the exclusive mode
 * (above). Errors as in ggrt_load_file().
 */
GGRT_API int ggrt_online_load_file(const char *path, double forgetting, size_t n_readers,
                                   ggrt_online **out, char *err, size_t err_len);
GGRT_API int ggrt_online_load_memory(const void *data, size_t size, double forgetting,
                                     size_t n_readers, ggrt_online **out, char *err,
                                     size_t err_len);
/*
 * An independent copy of model's latest state, bit for bit: the same file, forgetting
 * and constants, each output's latest published (R, b) and, with forgetting < 1, its
 * latest S and r (not only the refreshed state). The same updates then give the same
 * predictions bit for bit; ggrt_online_save() of the copy writes the bytes the model's
 * would. n_readers as for the loaders (the copy's own mode). Unlike a save and load,
 * nothing is rounded (save solves L_M = L^-1 R and alpha = R^-T b). No update or
 * refresh of model may run at the same time (S and r are read as they are); readers
 * may, and a model whose spare copies are all held by readers can still be cloned
 * (the clone reads the current copy and needs no spare one: never GGRT_E_BUSY).
 * Allocates (as load); GGRT_E_ARGUMENT (*out NULL) for NULL or n_readers > 1000.
 */
GGRT_API int ggrt_online_clone(const ggrt_online *model, size_t n_readers, ggrt_online **out);
/* Release (NULL is allowed). No other call may be running on it. */
GGRT_API void ggrt_online_free(ggrt_online *model);

GGRT_API size_t ggrt_online_n_features(const ggrt_online *model);
GGRT_API size_t ggrt_online_n_outputs(const ggrt_online *model);
GGRT_API size_t ggrt_online_n_active(const ggrt_online *model, size_t j);
/* Doubles of workspace ggrt_online_predict() needs (twice the largest active set). */
GGRT_API size_t ggrt_online_workspace_size(const ggrt_online *model);

/*
 * Add one row: raw input x [n_features], raw targets y [n_outputs]. Every output takes
 * the row, or none does: GGRT_E_INPUT for a non-finite x or y, or a finite y whose
 * standardised value (y - y_mean) / y_scale overflows, and GGRT_E_BUSY (an output
 * whose spare copies readers all hold; the copies are reserved before any output is
 * written) change nothing.
 */
GGRT_API int ggrt_online_update(ggrt_online *model, const double *x, const double *y);
/* The same for output j alone, with y its raw target: lets k threads share the work. */
GGRT_API int ggrt_online_update_output(ggrt_online *model, size_t j, const double *x,
                                       double y);
/*
 * The control-loop call: add the row (x, y) as ggrt_online_update() and predict at
 * x_predict [n_features] from the updated state (mean [n_outputs] required,
 * latent_var optional). No workspace needed. With forgetting < 1 the prediction is
 * from the latest refreshed state. GGRT_E_NUMERIC: every output took the row, but a
 * prediction is broken (non-finite, or a latent variance below
 * -GGRT_VARIANCE_RTOL * sf2; round-off above that is 0, as in ggrt_predict): NaN is
 * written in place of each broken value, never a variance of 0. Any other error
 * (GGRT_E_ARGUMENT, GGRT_E_INPUT, GGRT_E_BUSY) changes nothing and writes nothing.
 */
GGRT_API int ggrt_online_step(ggrt_online *model, const double *x, const double *y,
                              const double *x_predict, double *mean, double *latent_var);
/* The same for output j alone (y, mean, latent_var: one double each). */
GGRT_API int ggrt_online_step_output(ggrt_online *model, size_t j, const double *x, double y,
                                     const double *x_predict, double *mean,
                                     double *latent_var);
/*
 * ggrt_online_update() and ggrt_online_step() with the outputs spread over a pool's
 * threads (greedygp_rt_pool.h): each output is updated (and predicted) by one thread
 * with the code of ggrt_online_update_output / ggrt_online_step_output, so the state
 * and the results are bit for bit those of the one-thread calls. The thread that runs
 * output j is its writer for the call; the pool's hand-off orders consecutive calls,
 * so the one-writer-per-output rule holds across calls. Input is checked and every
 * output's copy reserved first, on the calling thread, so that, as with the
 * one-thread calls, the row is taken by every output or by none (GGRT_E_INPUT,
 * GGRT_E_BUSY: nothing changed); the step's GGRT_E_NUMERIC is as in
 * ggrt_online_step(). The pool must not be serving another call (GGRT_E_BUSY,
 * nothing changed). pool == NULL is the one-thread call. No allocation; no system
 * call with a GGRT_POOL_SPIN pool.
 */
GGRT_API int ggrt_online_update_pool(ggrt_online *model, ggrt_pool *pool, const double *x,
                                     const double *y);
GGRT_API int ggrt_online_step_pool(ggrt_online *model, ggrt_pool *pool, const double *x,
                                   const double *y, const double *x_predict, double *mean,
                                   double *latent_var);

/*
 * forgetting < 1: refactor every output from its latest S, r and publish (O(m^3)).
 * At most one thread may refresh at a time; it runs alongside the writers and
 * readers. forgetting = 1: nothing to do, returns GGRT_OK. Returns GGRT_E_INVALID if
 * M is not numerically positive definite (nothing published for that output).
 */
GGRT_API int ggrt_online_refresh(ggrt_online *model);

/*
 * Predict from the latest published state, as ggrt_predict(): mean [n_outputs]
 * required, latent_var [n_outputs] optional; work: ggrt_online_workspace_size()
 * doubles owned by the calling thread (required, also for the mean). Safe alongside
 * updates and refreshes. O(m^2) per output. GGRT_E_NUMERIC as in ggrt_predict(): every
 * output is written, NaN in place of a non-finite mean or a latent variance that is NaN,
 * infinite or below -GGRT_VARIANCE_RTOL * sf2 (never clamped to 0).
 */
GGRT_API int ggrt_online_predict(const ggrt_online *model, const double *x, double *mean,
                                 double *latent_var, double *work, size_t work_len);

/*
 * Write the latest published state as a version-1 model file, readable by
 * greedygp.load() and ggrt_load_file(): the loaded file with each output's alpha
 * and chol_m replaced (metadata unchanged). Written to path + ".tmp" and renamed;
 * a path that exists and is not a regular file (a folder, a pipe, /dev/null) is
 * left alone: GGRT_E_IO. Counts as a reader while it copies.
 */
GGRT_API int ggrt_online_save(const ggrt_online *model, const char *path);
/* Bytes of the model file ggrt_online_save() writes (the size of the loaded file). */
GGRT_API size_t ggrt_online_file_size(const ggrt_online *model);
/* The same file into buf [buf_len >= ggrt_online_file_size()]; GGRT_E_SIZE if shorter.
 * Allocates scratch (as save). */
GGRT_API int ggrt_online_save_memory(const ggrt_online *model, void *buf, size_t buf_len);

#ifdef __cplusplus
}
#endif

#endif /* GREEDYGP_RT_ONLINE_H */
