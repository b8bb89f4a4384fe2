/*
 * ctest: regressions for what the fuzz harness (fuzz/fuzz_load.c) found once it fed
 * the shared-kernel loader (ggrt_shared_load_memory) mutated files. malloc, calloc
 * and realloc are wrapped (Linux, GNU-style linker) to record the largest request.
 *
 *   1. seed 1: a 400-byte version-2 file whose n_outputs field reads 2^31 - 1. The
 *      loader allocated 32 k bytes (64 GiB) for the outputs' constants before finding
 *      that the file cannot hold k output blocks (AddressSanitizer: out of memory;
 *      without it malloc may reserve the memory, or fail). Now GGRT_E_SIZE with no
 *      request above the file's size; likewise an n_active the file cannot hold k
 *      blocks of.
 *   2. seed 2: an alpha near DBL_MAX, so that sf2 alpha overflows: ggrt_shared_predict
 *      returned GGRT_E_NUMERIC with the mean left at inf, where ggrt_predict's rule
 *      (which the header promises) is NaN in place of each broken value. Now NaN.
 */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "greedygp_rt_shared.h"
#include "test_util.h"

static size_t largest = 0;
void *__real_malloc(size_t n);
void *__real_calloc(size_t a, size_t b);
void *__real_realloc(void *p, size_t n);
void *__wrap_malloc(size_t n);
void *__wrap_calloc(size_t a, size_t b);
void *__wrap_realloc(void *p, size_t n);
void *__wrap_malloc(size_t n) {
    if (n > largest) largest = n;
    return __real_malloc(n);
}
void *__wrap_calloc(size_t a, size_t b) {
    if (b && a > SIZE_MAX / b) largest = SIZE_MAX;
    else if (a * b > largest) largest = a * b;
    return __real_calloc(a, b);
}
void *__wrap_realloc(void *p, size_t n) {
    if (n > largest) largest = n;
    return __real_realloc(p, n);
}

/* the status of loading buf, and the largest allocation it asked for */
static int load(const tu_buf *b, size_t *asked, char *err, size_t err_len) {
    ggrt_shared_model *model = NULL;
    largest = 0;
    int st = ggrt_shared_load_memory(b->p, b->len, 0, &model, err, err_len);
    *asked = largest;
    ggrt_shared_free(model);
    return st;
}

/* the offset of output 0's n_active: after the header, the metadata and x_mean, x_scale */
static size_t first_block(const tu_buf *b, size_t d) {
    uint64_t meta;
    memcpy(&meta, b->p + 40, 8);
    return 64 + (size_t)(meta + (8 - meta % 8) % 8) + 16 * d;
}

static void test_implausible_counts(void) {
    char err[256];
    size_t asked = 0;
    tu_buf b = tu_encode_shared(1, 2, 3, 1);
    CHECK(load(&b, &asked, err, sizeof err) == GGRT_OK, "the seed loads: %s", err);
    /* n_outputs = 2^31 - 1 (the fuzzer's input), and 2^32 - 1 */
    const uint32_t ks[] = {0x7fffffffu, 0xffffffffu, 1000u};
    for (size_t t = 0; t < sizeof ks / sizeof ks[0]; t++) {
        tu_buf c = {tu_xmalloc(b.len), b.len, b.len};
        memcpy(c.p, b.p, b.len);
        tu_set_u32(c.p + 32, ks[t]);
        tu_refresh(c.p, c.len);
        int st = load(&c, &asked, err, sizeof err);
        CHECK(st == GGRT_E_SIZE, "k = %u: status %d (%s)", (unsigned)ks[t], st, err);
        CHECK(strstr(err, "output block") != NULL, "k = %u: message %s", (unsigned)ks[t], err);
        CHECK(asked <= c.len, "k = %u: asked for %zu bytes, the file has %zu",
              (unsigned)ks[t], asked, c.len);
        free(c.p);
    }
    /* n_active too large for k = 2 blocks, though below the file's size / 8 */
    const size_t at = first_block(&b, 1);
    const uint64_t ms[] = {b.len / 8, b.len / 16, UINT64_MAX};
    for (size_t t = 0; t < sizeof ms / sizeof ms[0]; t++) {
        tu_buf c = {tu_xmalloc(b.len), b.len, b.len};
        memcpy(c.p, b.p, b.len);
        tu_set_u64(c.p + at, ms[t]);
        tu_refresh(c.p, c.len);
        int st = load(&c, &asked, err, sizeof err);
        CHECK(st == GGRT_E_SIZE, "n_active = %llu: status %d (%s)", (unsigned long long)ms[t],
              st, err);
        CHECK(asked <= c.len, "n_active = %llu: asked for %zu bytes, the file has %zu",
              (unsigned long long)ms[t], asked, c.len);
        free(c.p);
    }
    free(b.p);
}

static void test_overflowing_mean_is_nan(void) {
    /* d = 1, k = 2, m = 3: output 0's alpha[0] = 1.7e308, so sf2 alpha overflows */
    tu_buf b = tu_encode_shared(1, 2, 3, 1);
    const size_t at = first_block(&b, 1);
    /* block: n_active, y_mean, y_scale, log ell [1], log sf2, log sn2, active [3], alpha */
    const size_t log_sf2 = at + 8 + 8 * 3, alpha0 = at + 8 + 8 * 5 + 8 * 3;
    double v = 1.0;
    memcpy(b.p + log_sf2, &v, 8); /* sf2 = e */
    v = 1.7e308;
    memcpy(b.p + alpha0, &v, 8);
    tu_refresh(b.p, b.len);
    ggrt_shared_model *model = NULL;
    char err[256];
    int st = ggrt_shared_load_memory(b.p, b.len, 0, &model, err, sizeof err);
    CHECK(st == GGRT_OK, "the file loads: %s", err);
    if (model) {
        /* at output 0's first active input (r_0 = 1, so the mean is inf before the
         * NaN, not inf * 0): x = x_mean + x_scale * active[0] */
        double x[1], mean[2], lat[2], noisy[2], work[16], x_mean, x_scale, active0;
        memcpy(&x_mean, b.p + at - 16, 8);
        memcpy(&x_scale, b.p + at - 8, 8);
        memcpy(&active0, b.p + at + 8 + 8 * 5, 8);
        x[0] = x_mean + x_scale * active0;
        CHECK(ggrt_shared_workspace_size(model) <= 16, "workspace");
        for (unsigned var = 0; var < 2; var++) {
            mean[0] = mean[1] = 0.0;
            st = ggrt_shared_predict(model, x, mean, var ? lat : NULL, var ? noisy : NULL,
                                     work, 16);
            CHECK(st == GGRT_E_NUMERIC, "predict: status %d", st);
            CHECK(isnan(mean[0]), "a broken mean is NaN, not %g", mean[0]);
            CHECK(isfinite(mean[1]), "output 1 is not broken: %g", mean[1]);
        }
        ggrt_shared_free(model);
    }
    free(b.p);
}

int main(void) {
    test_implausible_counts();
    test_overflowing_mean_is_nan();
    if (tu_failures) {
        fprintf(stderr, "test_fuzz_findings: %d check(s) failed\n", tu_failures);
        return 1;
    }
    printf("test_fuzz_findings: all checks passed\n");
    return 0;
}
