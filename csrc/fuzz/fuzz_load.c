/*
 * libFuzzer harness for the greedygp_rt loaders: the predictor's (ggrt_load_memory),
 * the online model's (ggrt_online_load_memory, greedygp_rt_online.h) and the
 * shared-kernel model's (ggrt_shared_load_memory, greedygp_rt_shared.h). Every input
 * goes to all three (a version-1 file reaches the first two, a version-2 file the
 * third; each refuses the other's version at once), and whatever loads is used.
 *
 * Each input is loaded twice: as is (exercising the size/CRC checks), and with its
 * total_size and CRC-32 fixed up, so that mutations reach the parser behind the
 * checksum. Any crash, sanitizer report, or a failure without a message is a bug, and
 * so is a model that loads and then predicts anything but finite means and
 * non-negative variances with GGRT_OK, or GGRT_E_NUMERIC with a NaN marking the broken
 * value. The online model must accept exactly the files the predictor accepts with
 * variance factors and at most 64 features (it shares the reader; the one refusal of
 * its own is GGRT_E_INVALID for R = L L_M overflowing), and then update, step,
 * refresh, clone (the clone saving the same bytes) and save without a broken
 * invariant, in three modes: forgetting 1 with a reader, 1 exclusive, 0.9 with a
 * reader (whole rows, one output, and rows through a pool of two threads).
 * Build and run: see csrc/README.md ("Fuzzing"); with libFuzzer (clang) or with the
 * standalone mutation loop of fuzz_main.c (any compiler).
 */
#include <stddef.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "greedygp_rt.h"
#include "greedygp_rt_online.h"
#include "greedygp_rt_shared.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

static double x[4096], y[4096], mean[4096], lat[4096], noisy[4096], work[1u << 18];

static uint32_t crc32_bitwise(const uint8_t *p, size_t n) {
    uint32_t crc = 0xFFFFFFFFu;
    for (size_t i = 0; i < n; i++) {
        crc ^= p[i];
        for (int j = 0; j < 8; j++) crc = (crc & 1u) ? 0xEDB88320u ^ (crc >> 1) : crc >> 1;
    }
    return ~crc;
}

/* a refusal: no model, and a message */
static void check_refusal(const void *model, const char *err, size_t err_len) {
    if (model != NULL || err[0] == '\0' || memchr(err, 0, err_len) == NULL) __builtin_trap();
}

/* the rule of ggrt_predict for k results: finite means and variances >= 0 (noisy >=
 * latent) with GGRT_OK; NaN exactly where a value is broken, and then GGRT_E_NUMERIC */
static void check_results(int rc, size_t k, const double *mu, const double *latent,
                          const double *noise) {
    if (rc != GGRT_OK && rc != GGRT_E_NUMERIC) __builtin_trap();
    int n_nan = 0;
    for (size_t j = 0; j < k; j++) {
        if (isnan(mu[j])) n_nan++;
        else if (!isfinite(mu[j])) __builtin_trap();
        if (!latent) continue;
        if (noise && isnan(latent[j]) != isnan(noise[j])) __builtin_trap();
        if (isnan(latent[j])) n_nan++;
        else if (!(latent[j] >= 0.0 && isfinite(latent[j]))) __builtin_trap();
        else if (noise && !(noise[j] >= latent[j] && isfinite(noise[j]))) __builtin_trap();
    }
    /* NaN exactly when GGRT_E_NUMERIC: a broken value never hides behind GGRT_OK */
    if ((rc == GGRT_E_NUMERIC) != (n_nan > 0)) __builtin_trap();
}

static void fill_input(size_t d, double shift) {
    for (size_t i = 0; i < d; i++) x[i] = (double)(i % 7) - 3.0 + shift;
}

/* The predictor; returns 1 when the file loads, *d the features, *var its factors. */
static int load_and_predict(const uint8_t *data, size_t size, size_t *d_out, int *var_out) {
    char err[256];
    err[0] = 'x';
    ggrt_model *model = NULL;
    int rc = ggrt_load_memory(data, size, &model, err, sizeof err);
    if (rc != GGRT_OK) {
        check_refusal(model, err, sizeof err);
        return 0;
    }
    /* a file that loads must predict without crashing */
    size_t d = ggrt_n_features(model), k = ggrt_n_outputs(model);
    size_t wl = ggrt_workspace_size(model);
    int var = ggrt_has_variance(model);
    *d_out = d;
    *var_out = var;
    if (d <= 4096 && k <= 4096 && wl <= sizeof work / sizeof work[0]) {
        fill_input(d, 0.0);
        rc = ggrt_predict(model, x, mean, var ? lat : NULL, var ? noisy : NULL, work, wl);
        check_results(rc, k, mean, var ? lat : NULL, var ? noisy : NULL);
    }
    ggrt_free(model);
    return 1;
}

static ggrt_pool *fuzz_pool(void) {
    static ggrt_pool *pool = NULL;
    static int tried = 0;
    if (!tried) {
        tried = 1;
        if (ggrt_pool_create(2, 0, NULL, &pool) != GGRT_OK) pool = NULL;
    }
    return pool;
}

/* One online mode: load, predict, update, step, refresh, clone, save, reload. */
static void online_mode(const uint8_t *data, size_t size, double forgetting, size_t readers,
                        int loaded, size_t d_loaded, int var_loaded) {
    char err[256];
    err[0] = 'x';
    ggrt_online *model = NULL;
    int rc = ggrt_online_load_memory(data, size, forgetting, readers, &model, err, sizeof err);
    /* the same reader as ggrt_load_memory: the same files, except for the refusals of
     * its own (no factors, more than 64 features, R = L L_M overflows) */
    const int eligible = loaded && var_loaded && d_loaded <= 64;
    if (rc != GGRT_OK) {
        check_refusal(model, err, sizeof err);
        if (eligible && rc != GGRT_E_INVALID) __builtin_trap();
        return;
    }
    if (!eligible) __builtin_trap();
    const size_t d = ggrt_online_n_features(model), k = ggrt_online_n_outputs(model);
    const size_t wl = ggrt_online_workspace_size(model);
    if (d != d_loaded || k > 4096 || wl > sizeof work / sizeof work[0]) {
        if (d != d_loaded) __builtin_trap();
        ggrt_online_free(model);
        return;
    }
    fill_input(d, 0.0);
    rc = ggrt_online_predict(model, x, mean, lat, work, wl);
    check_results(rc, k, mean, lat, NULL);
    for (size_t j = 0; j < k; j++) y[j] = 0.25 * (double)j - 0.5;
    rc = ggrt_online_update(model, x, y);
    if (rc != GGRT_OK && rc != GGRT_E_INPUT) __builtin_trap();
    ggrt_pool *pool = fuzz_pool();
    if (pool) {
        rc = ggrt_online_update_pool(model, pool, x, y);
        if (rc != GGRT_OK && rc != GGRT_E_INPUT) __builtin_trap();
    }
    rc = ggrt_online_update_output(model, 0, x, y[0]);
    if (rc != GGRT_OK && rc != GGRT_E_INPUT) __builtin_trap();
    double xp[64];
    for (size_t i = 0; i < d; i++) xp[i] = x[i] + 0.5;
    rc = ggrt_online_step(model, x, y, xp, mean, lat);
    if (rc != GGRT_E_INPUT) check_results(rc, k, mean, lat, NULL);
    if (pool) {
        rc = ggrt_online_step_pool(model, pool, xp, y, x, mean, lat);
        if (rc != GGRT_E_INPUT) check_results(rc, k, mean, lat, NULL);
    }
    rc = ggrt_online_step_output(model, k - 1, xp, y[k - 1], x, mean, NULL);
    if (rc != GGRT_E_INPUT) check_results(rc, 1, mean, NULL, NULL);
    rc = ggrt_online_refresh(model);
    if (rc != GGRT_OK && !(forgetting < 1.0 && rc == GGRT_E_INVALID)) __builtin_trap();
    rc = ggrt_online_predict(model, xp, mean, lat, work, wl);
    check_results(rc, k, mean, lat, NULL);
    /* the clone holds the same state: it saves the same bytes */
    ggrt_online *twin = NULL;
    if (ggrt_online_clone(model, readers, &twin) != GGRT_OK || !twin) __builtin_trap();
    const size_t fs = ggrt_online_file_size(model);
    if (ggrt_online_file_size(twin) != fs) __builtin_trap();
    unsigned char *a = malloc(fs), *b = malloc(fs);
    if (a && b) {
        if (ggrt_online_save_memory(model, a, fs) != GGRT_OK) __builtin_trap();
        if (ggrt_online_save_memory(twin, b, fs) != GGRT_OK) __builtin_trap();
        if (memcmp(a, b, fs) != 0) __builtin_trap();
        if (ggrt_online_save_memory(model, a, fs - 1) != GGRT_E_SIZE) __builtin_trap();
        /* the saved state loads again or is refused with a message (an update can
         * leave a factor that no longer validates, e.g. overflowing) */
        ggrt_online *again = NULL;
        err[0] = 'x';
        rc = ggrt_online_load_memory(a, fs, forgetting, readers, &again, err, sizeof err);
        if (rc != GGRT_OK) check_refusal(again, err, sizeof err);
        ggrt_online_free(again);
    }
    free(a);
    free(b);
    ggrt_online_free(twin);
    ggrt_online_free(model);
}

/* The shared-kernel model, with G in double and in float32. */
static void shared_load_and_predict(const uint8_t *data, size_t size) {
    for (unsigned flags = 0; flags <= GGRT_SHARED_LOAD_FLOAT32; flags++) {
        char err[256];
        err[0] = 'x';
        ggrt_shared_model *model = NULL;
        int rc = ggrt_shared_load_memory(data, size, flags, &model, err, sizeof err);
        if (rc != GGRT_OK) {
            check_refusal(model, err, sizeof err);
            continue;
        }
        const size_t d = ggrt_shared_n_features(model), k = ggrt_shared_n_outputs(model);
        const size_t wl = ggrt_shared_workspace_size(model);
        const int var = ggrt_shared_has_variance(model);
        if (d <= 4096 && k <= 4096 && wl <= sizeof work / sizeof work[0]) {
            fill_input(d, 0.0);
            rc = ggrt_shared_predict(model, x, mean, var ? lat : NULL, var ? noisy : NULL, work,
                                     wl);
            check_results(rc, k, mean, var ? lat : NULL, var ? noisy : NULL);
            if (!var && ggrt_shared_predict(model, x, mean, lat, NULL, work, wl) !=
                            GGRT_E_NO_VARIANCE)
                __builtin_trap();
        }
        ggrt_shared_free(model);
    }
}

static void exercise(const uint8_t *data, size_t size) {
    size_t d = 0;
    int var = 0;
    const int loaded = load_and_predict(data, size, &d, &var);
    online_mode(data, size, 1.0, 1, loaded, d, var);
    if (loaded && var) { /* the other modes only where there is a model to update */
        online_mode(data, size, 1.0, 0, loaded, d, var);
        online_mode(data, size, 0.9, 1, loaded, d, var);
    }
    shared_load_and_predict(data, size);
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
    exercise(data, size);
    if (size >= 72) {
        uint8_t *copy = malloc(size);
        if (!copy) return 0;
        memcpy(copy, data, size);
        for (int i = 0; i < 8; i++) copy[16 + i] = (uint8_t)((uint64_t)size >> (8 * i));
        uint32_t crc = crc32_bitwise(copy, size - 8);
        for (int i = 0; i < 4; i++) copy[size - 8 + i] = (uint8_t)(crc >> (8 * i));
        exercise(copy, size);
        free(copy);
    }
    return 0;
}
