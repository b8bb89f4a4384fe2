/*
 * libFuzzer harness for the greedygp_rt loader (and, when a file loads, prediction).
 *
 * Each input is loaded twice: as is (exercising the size/CRC checks), and with its
 * total_size and CRC-32 fixed up, so that mutations reach the parser behind the
 * checksum. Any crash, sanitizer report, or a failure without a message is a bug, and
 * so is a file that loads and then predicts anything but finite means and non-negative
 * variances with GGRT_OK, or GGRT_E_NUMERIC with a NaN marking the broken value.
 * Build and run: see csrc/README.md ("Fuzzing"); with libFuzzer (clang) or with the
 * standalone mutation loop of fuzz_main.c (any compiler).
 */
#include <stddef.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#include "greedygp_rt.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

static double x[4096], mean[4096], lat[4096], noisy[4096], work[1u << 18];

static uint32_t crc32_bitwise(const uint8_t *p, size_t n) {
    uint32_t crc = 0xFFFFFFFFu;
    for (size_t i = 0; i < n; i++) {
        crc ^= p[i];
        for (int j = 0; j < 8; j++) crc = (crc & 1u) ? 0xEDB88320u ^ (crc >> 1) : crc >> 1;
    }
    return ~crc;
}

static void load_and_predict(const uint8_t *data, size_t size) {
    char err[256];
    err[0] = 'x';
    ggrt_model *model = NULL;
    int rc = ggrt_load_memory(data, size, &model, err, sizeof err);
    if (rc != GGRT_OK) {
        if (model != NULL || err[0] == '\0' || memchr(err, 0, sizeof err) == NULL)
            __builtin_trap();
        return;
    }
    /* a file that loads must predict without crashing */
    size_t d = ggrt_n_features(model), k = ggrt_n_outputs(model);
    size_t wl = ggrt_workspace_size(model);
    if (d <= 4096 && k <= 4096 && wl <= sizeof work / sizeof work[0]) {
        for (size_t i = 0; i < d; i++) x[i] = (double)(i % 7) - 3.0;
        int var = ggrt_has_variance(model);
        rc = ggrt_predict(model, x, mean, var ? lat : NULL, var ? noisy : NULL, work, wl);
        if (rc != GGRT_OK && rc != GGRT_E_NUMERIC) __builtin_trap();
        int n_nan = 0;
        for (size_t j = 0; j < k; j++) {
            if (isnan(mean[j])) n_nan++;
            else if (!isfinite(mean[j])) __builtin_trap();
            if (!var) continue;
            if (isnan(lat[j]) != isnan(noisy[j])) __builtin_trap();
            if (isnan(lat[j])) n_nan++;
            else if (!(lat[j] >= 0.0 && noisy[j] >= lat[j] && isfinite(noisy[j])))
                __builtin_trap();
        }
        /* NaN exactly when GGRT_E_NUMERIC: a broken value never hides behind GGRT_OK */
        if ((rc == GGRT_E_NUMERIC) != (n_nan > 0)) __builtin_trap();
    }
    ggrt_free(model);
}

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) {
    load_and_predict(data, size);
    if (size >= 72) {
        uint8_t *copy = malloc(size);
        if (!copy) return 0;
        memcpy(copy, data, size);
        for (int i = 0; i < 8; i++) copy[16 + i] = (uint8_t)((uint64_t)size >> (8 * i));
        uint32_t crc = crc32_bitwise(copy, size - 8);
        for (int i = 0; i < 4; i++) copy[size - 8 + i] = (uint8_t)(crc >> (8 * i));
        load_and_predict(copy, size);
        free(copy);
    }
    return 0;
}
