/*
 * ctest for the online model (greedygp_rt_online.h): ggrt_online_clone and the
 * all-or-nothing update. Built from the library's sources with -DGGRT_TEST_HOOKS,
 * which adds ggrt_online_test_hold(): it pins every copy of one output, as that many
 * readers would that each still read a different published copy, so that the next
 * update of that output finds no spare copy (GGRT_E_BUSY) on purpose.
 *
 *   clone: in five modes (forgetting 1 and 0.9, exclusive and with readers), after
 *     updates (with forgetting, some not yet refreshed), the clone predicts bit for
 *     bit as the original and saves the same bytes; updating the clone leaves the
 *     original exactly as it was and vice versa; the same later rows keep the two
 *     equal bit for bit; the clone outlives the original; a clone with another
 *     n_readers holds the same state; NULL arguments and n_readers > 1000 are
 *     GGRT_E_ARGUMENT with *out NULL; a model whose spare copies are all held by
 *     readers clones (a clone pins the current copy, it never needs a spare one).
 *   all or nothing: with one output busy (first, middle, last), ggrt_online_update,
 *     _step, _update_pool and _step_pool return GGRT_E_BUSY and leave every output
 *     exactly as before (predictions and saved bytes bit for bit; the step's outputs
 *     not written); once the readers let go, the row applied to the model equals the
 *     row applied once to a clone made before the busy attempts. Before the fix the
 *     outputs before the busy one (one-thread calls) or all the others (pooled calls)
 *     had taken the row, and a retry gave it to them twice.
 */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "greedygp_rt_online.h"
#include "greedygp_rt_pool.h"
#include "test_util.h"

int ggrt_online_test_hold(ggrt_online *model, size_t j, int delta);

#define D 3
#define K 3
#define NX 4

static tu_buf model_file(void) {
    const size_t ms[K] = {6, 7, 5};
    tu_model mod = tu_random_model(D, K, ms, 1);
    tu_buf b = tu_encode(&mod);
    tu_free_model(&mod);
    return b;
}

static ggrt_online *load(const tu_buf *file, double forgetting, size_t readers) {
    ggrt_online *model = NULL;
    char err[256];
    int st = ggrt_online_load_memory(file->p, file->len, forgetting, readers, &model, err,
                                     sizeof err);
    if (st != GGRT_OK) {
        fprintf(stderr, "load: %s\n", err);
        exit(2);
    }
    return model;
}

static double xs[NX][D];

/* what can be seen of a state: predictions at NX points and the saved file */
typedef struct {
    double mean[NX][K], lat[NX][K];
    unsigned char *file;
    size_t len;
} snapshot;

static snapshot take(const ggrt_online *model) {
    snapshot s;
    double work[64];
    for (size_t i = 0; i < NX; i++) {
        int st = ggrt_online_predict(model, xs[i], s.mean[i], s.lat[i], work, 64);
        CHECK(st == GGRT_OK, "predict: status %d", st);
    }
    s.len = ggrt_online_file_size(model);
    s.file = tu_xmalloc(s.len);
    CHECK(ggrt_online_save_memory(model, s.file, s.len) == GGRT_OK, "save_memory");
    return s;
}

static int same(const snapshot *a, const snapshot *b) {
    return memcmp(a->mean, b->mean, sizeof a->mean) == 0 &&
           memcmp(a->lat, b->lat, sizeof a->lat) == 0 && a->len == b->len &&
           memcmp(a->file, b->file, a->len) == 0;
}

static void drop(snapshot *s) { free(s->file); }

static void random_row(double *x, double *y) {
    for (size_t c = 0; c < D; c++) x[c] = tu_normal();
    for (size_t j = 0; j < K; j++) y[j] = tu_normal();
}

/* the same row into both models, by the step (predictions compared bit for bit) or by
 * the update; refresh both every fourth row with forgetting */
static void same_rows(ggrt_online *a, ggrt_online *b, int n, double forgetting,
                      const char *mode) {
    for (int i = 0; i < n; i++) {
        double x[D], y[K], xp[D], ma[K], la[K], mb[K], lb[K];
        random_row(x, y);
        for (size_t c = 0; c < D; c++) xp[c] = tu_normal();
        if (i % 2) {
            int sa = ggrt_online_step(a, x, y, xp, ma, la), sb = ggrt_online_step(b, x, y, xp, mb, lb);
            CHECK(sa == GGRT_OK && sb == GGRT_OK, "%s: step %d: %d %d", mode, i, sa, sb);
            CHECK(memcmp(ma, mb, sizeof ma) == 0 && memcmp(la, lb, sizeof la) == 0,
                  "%s: step %d: the twins predict differently", mode, i);
        } else {
            CHECK(ggrt_online_update(a, x, y) == GGRT_OK, "%s: update", mode);
            CHECK(ggrt_online_update(b, x, y) == GGRT_OK, "%s: update", mode);
        }
        if (forgetting < 1.0 && i % 4 == 3) {
            CHECK(ggrt_online_refresh(a) == GGRT_OK, "%s: refresh", mode);
            CHECK(ggrt_online_refresh(b) == GGRT_OK, "%s: refresh", mode);
        }
    }
}

/* forgetting < 1 predicts from the refreshed state: refresh both before comparing */
static void refresh_both(ggrt_online *a, ggrt_online *b, double forgetting) {
    if (forgetting < 1.0) {
        CHECK(ggrt_online_refresh(a) == GGRT_OK, "refresh");
        CHECK(ggrt_online_refresh(b) == GGRT_OK, "refresh");
    }
}

static void test_clone(const tu_buf *file, double forgetting, size_t readers) {
    char mode[64];
    snprintf(mode, sizeof mode, "clone, forgetting %g, readers %zu", forgetting, readers);
    ggrt_online *model = load(file, forgetting, readers);
    ggrt_online *scratch = load(file, forgetting, readers);
    /* a state away from the file's; with forgetting the last rows are not refreshed */
    same_rows(model, scratch, 10, forgetting, mode);
    for (int i = 0; i < 2; i++) {
        double x[D], y[K];
        random_row(x, y);
        CHECK(ggrt_online_update(model, x, y) == GGRT_OK, "%s: update", mode);
    }
    ggrt_online_free(scratch);

    ggrt_online *twin = NULL;
    CHECK(ggrt_online_clone(model, readers, &twin) == GGRT_OK && twin, "%s: clone", mode);
    CHECK(ggrt_online_n_features(twin) == D && ggrt_online_n_outputs(twin) == K &&
              ggrt_online_n_active(twin, 1) == 7 &&
              ggrt_online_workspace_size(twin) == ggrt_online_workspace_size(model),
          "%s: the clone's shape", mode);
    snapshot a = take(model), b = take(twin);
    CHECK(same(&a, &b), "%s: the clone predicts or saves differently", mode);
    drop(&a);
    drop(&b);
    /* the unrefreshed S and r were copied too: a refresh of each gives the same */
    refresh_both(model, twin, forgetting);
    a = take(model);
    b = take(twin);
    CHECK(same(&a, &b), "%s: after a refresh, the clone differs", mode);
    drop(&b);

    /* updating the clone leaves the original as it was, and the other way round */
    double x[D], y[K];
    random_row(x, y);
    CHECK(ggrt_online_update(twin, x, y) == GGRT_OK, "%s: update the clone", mode);
    refresh_both(twin, twin, forgetting);
    snapshot twin_after = take(twin), now = take(model);
    CHECK(same(&a, &now), "%s: updating the clone changed the original", mode);
    CHECK(!same(&twin_after, &now), "%s: the clone's update changed nothing", mode);
    drop(&now);
    random_row(x, y);
    CHECK(ggrt_online_update(model, x, y) == GGRT_OK, "%s: update the original", mode);
    refresh_both(model, model, forgetting);
    now = take(twin);
    CHECK(same(&twin_after, &now), "%s: updating the original changed the clone", mode);
    drop(&now);
    drop(&twin_after);
    drop(&a);

    /* from equal states, equal rows keep them equal bit for bit */
    ggrt_online_free(twin);
    twin = NULL;
    CHECK(ggrt_online_clone(model, readers, &twin) == GGRT_OK, "%s: clone", mode);
    same_rows(model, twin, 12, forgetting, mode);
    refresh_both(model, twin, forgetting);
    a = take(model);
    b = take(twin);
    CHECK(same(&a, &b), "%s: the same rows gave different states", mode);
    drop(&b);

    /* another mode, the same state; the clone outlives the original */
    ggrt_online *other = NULL;
    CHECK(ggrt_online_clone(model, readers ? 0 : 2, &other) == GGRT_OK, "%s: clone", mode);
    ggrt_online_free(model);
    b = take(other);
    CHECK(same(&a, &b), "%s: a clone with other n_readers differs", mode);
    drop(&b);
    same_rows(twin, other, 6, forgetting, mode);
    refresh_both(twin, other, forgetting);
    drop(&a);
    a = take(twin);
    b = take(other);
    CHECK(same(&a, &b), "%s: the clones drifted apart", mode);
    drop(&a);
    drop(&b);
    ggrt_online_free(twin);
    ggrt_online_free(other);
}

static void test_clone_errors(const tu_buf *file) {
    ggrt_online *model = load(file, 1.0, 1), *out = (ggrt_online *)file;
    CHECK(ggrt_online_clone(NULL, 1, &out) == GGRT_E_ARGUMENT && out == NULL, "clone(NULL)");
    CHECK(ggrt_online_clone(model, 1, NULL) == GGRT_E_ARGUMENT, "clone(.., NULL)");
    out = (ggrt_online *)file;
    CHECK(ggrt_online_clone(model, 1001, &out) == GGRT_E_ARGUMENT && out == NULL,
          "clone with n_readers 1001");
    CHECK(ggrt_online_clone(model, 1000, &out) == GGRT_OK && out, "clone with 1000 readers");
    ggrt_online_free(out);
    /* every spare copy of output 1 held by readers: an update is busy, a clone is not */
    double x[D], y[K];
    random_row(x, y);
    CHECK(ggrt_online_update(model, x, y) == GGRT_OK, "update");
    snapshot a = take(model);
    CHECK(ggrt_online_test_hold(model, 1, 1) == GGRT_OK, "hold");
    CHECK(ggrt_online_update(model, x, y) == GGRT_E_BUSY, "update while held");
    out = NULL;
    CHECK(ggrt_online_clone(model, 1, &out) == GGRT_OK && out, "clone while held");
    CHECK(ggrt_online_test_hold(model, 1, -1) == GGRT_OK, "let go");
    snapshot b = take(out);
    CHECK(same(&a, &b), "a clone of a busy model differs");
    drop(&a);
    drop(&b);
    ggrt_online_free(out);
    ggrt_online_free(model);
}

/* one output busy: every call on the row is refused and nothing changes */
static void test_all_or_nothing(const tu_buf *file, size_t readers, size_t busy,
                                ggrt_pool *pool) {
    char mode[96];
    snprintf(mode, sizeof mode, "all or nothing, readers %zu, output %zu busy, pool %zu",
             readers, busy, ggrt_pool_n_threads(pool));
    ggrt_online *model = load(file, 1.0, readers);
    double x[D], y[K], xp[D];
    for (int i = 0; i < 3; i++) {
        random_row(x, y);
        CHECK(ggrt_online_update(model, x, y) == GGRT_OK, "%s: update", mode);
    }
    ggrt_online *twin = NULL;
    CHECK(ggrt_online_clone(model, readers, &twin) == GGRT_OK, "%s: clone", mode);
    snapshot before = take(model);
    random_row(x, y);
    for (size_t c = 0; c < D; c++) xp[c] = tu_normal();

    CHECK(ggrt_online_test_hold(model, busy, 1) == GGRT_OK, "%s: hold", mode);
    double mean[K], lat[K];
    for (size_t j = 0; j < K; j++) mean[j] = lat[j] = -12345.0;
    int st = ggrt_online_update(model, x, y);
    CHECK(st == GGRT_E_BUSY, "%s: update: status %d", mode, st);
    st = ggrt_online_step(model, x, y, xp, mean, lat);
    CHECK(st == GGRT_E_BUSY, "%s: step: status %d", mode, st);
    if (pool) {
        st = ggrt_online_update_pool(model, pool, x, y);
        CHECK(st == GGRT_E_BUSY, "%s: update_pool: status %d", mode, st);
        st = ggrt_online_step_pool(model, pool, x, y, xp, mean, lat);
        CHECK(st == GGRT_E_BUSY, "%s: step_pool: status %d", mode, st);
    }
    st = ggrt_online_update_output(model, busy, x, y[busy]);
    CHECK(st == GGRT_E_BUSY, "%s: update_output: status %d", mode, st);
    st = ggrt_online_step_output(model, busy, x, y[busy], xp, mean + busy, lat + busy);
    CHECK(st == GGRT_E_BUSY, "%s: step_output: status %d", mode, st);
    for (size_t j = 0; j < K; j++)
        CHECK(mean[j] == -12345.0 && lat[j] == -12345.0, "%s: a busy step wrote output %zu",
              mode, j);
    CHECK(ggrt_online_test_hold(model, busy, -1) == GGRT_OK, "%s: let go", mode);
    snapshot after = take(model);
    CHECK(same(&before, &after), "%s: a busy call changed the model", mode);
    drop(&after);

    /* the retry gives the row once: the state of the clone that took it once */
    st = pool ? ggrt_online_update_pool(model, pool, x, y) : ggrt_online_update(model, x, y);
    CHECK(st == GGRT_OK, "%s: the retry: status %d", mode, st);
    CHECK(ggrt_online_update(twin, x, y) == GGRT_OK, "%s: the clone's update", mode);
    after = take(model);
    snapshot want = take(twin);
    CHECK(same(&want, &after), "%s: the retry is not the row applied once", mode);
    CHECK(!same(&before, &after), "%s: the retry changed nothing", mode);
    drop(&want);
    drop(&after);
    drop(&before);
    ggrt_online_free(twin);
    ggrt_online_free(model);
}

/* forgetting < 1 updates S and r, of which a spare copy always exists: held readers
 * never make an update busy (a refresh of the held output is, and publishes nothing
 * for it) */
static void test_forgetting_is_never_busy(const tu_buf *file) {
    ggrt_online *model = load(file, 0.9, 1);
    double x[D], y[K];
    random_row(x, y);
    CHECK(ggrt_online_test_hold(model, 1, 1) == GGRT_OK, "hold");
    CHECK(ggrt_online_update(model, x, y) == GGRT_OK, "forgetting: update while held");
    CHECK(ggrt_online_refresh(model) == GGRT_E_BUSY, "forgetting: refresh while held");
    CHECK(ggrt_online_test_hold(model, 1, -1) == GGRT_OK, "let go");
    CHECK(ggrt_online_refresh(model) == GGRT_OK, "forgetting: refresh");
    ggrt_online_free(model);
}

int main(int argc, char **argv) {
    (void)argc;
    (void)argv; /* "quick" (the sanitized build's argument): the same checks */
    for (size_t i = 0; i < NX; i++)
        for (size_t c = 0; c < D; c++) xs[i][c] = tu_normal();
    tu_buf file = model_file();
    const double forgetting[] = {1.0, 1.0, 1.0, 0.9, 0.9};
    const size_t readers[] = {1, 0, 3, 1, 0};
    for (size_t t = 0; t < 5; t++) test_clone(&file, forgetting[t], readers[t]);
    test_clone_errors(&file);
    ggrt_pool *pools[3] = {NULL, NULL, NULL};
    CHECK(ggrt_pool_create(2, 0, NULL, &pools[1]) == GGRT_OK, "pool of 2");
    CHECK(ggrt_pool_create(3, GGRT_POOL_SPIN, NULL, &pools[2]) == GGRT_OK, "pool of 3");
    for (size_t r = 1; r <= 2; r++)
        for (size_t busy = 0; busy < K; busy++)
            for (size_t p = 0; p < 3; p++) test_all_or_nothing(&file, r, busy, pools[p]);
    test_forgetting_is_never_busy(&file);
    ggrt_pool_free(pools[1]);
    ggrt_pool_free(pools[2]);
    free(file.p);
    if (tu_failures) {
        fprintf(stderr, "test_online: %d check(s) failed\n", tu_failures);
        return 1;
    }
    printf("test_online: all checks passed\n");
    return 0;
}
