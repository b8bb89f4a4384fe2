/* Predictions of greedygp_rt equal the reference formulas to 1e-12 (relative to the
 * size of the summed terms) on random models of several sizes; API error handling. */
#include "greedygp_rt.h"
#include "test_util.h"

#define RTOL 1e-12

static void random_input(const tu_model *mod, double *x, int near_active) {
    double spread = (tu_next() % 3 == 0) ? 3.0 : 1.0;
    for (size_t q = 0; q < mod->d; q++) {
        double z = near_active ? mod->out[0].active[q] + 1e-3 * tu_normal() : spread * tu_normal();
        x[q] = mod->x_mean[q] + mod->x_scale[q] * z;
    }
}

static void check_loaded(const tu_model *mod, const tu_buf *file, unsigned flags, int n_inputs,
                         int expect_method);

static void check_model(size_t d, size_t k, const size_t *ms, int has_var, int n_inputs) {
    tu_model mod = tu_random_model(d, k, ms, has_var);
    tu_buf file = tu_encode(&mod);
    check_loaded(&mod, &file, 0u, n_inputs, has_var ? GGRT_VARIANCE_FACTOR : 0);
    if (has_var) {
        check_loaded(&mod, &file, GGRT_LOAD_SOLVE_VARIANCE, n_inputs, GGRT_VARIANCE_SOLVES);
        check_loaded(&mod, &file, GGRT_LOAD_COMPACT_VARIANCE, n_inputs, GGRT_VARIANCE_COMPACT);
    }
    free(file.p);
    tu_free_model(&mod);
}

/* A model whose I - sn2 M^-1 is not positive definite: the factor cannot exist and the
 * library must fall back to the exact solves (and still match the reference). */
static void check_fallback(void) {
    size_t ms[2] = {6, 30};
    tu_model mod = tu_random_model(4, 2, ms, 1);
    /* L_M = sqrt(sn2 / 4) I, so M = sn2 / 4 I and I - sn2 M^-1 = -3 I */
    for (size_t i = 0; i < 30 * 31 / 2; i++) mod.out[1].LM[i] = 0.0;
    for (size_t i = 0; i < 30; i++)
        mod.out[1].LM[i * (i + 1) / 2 + i] = sqrt(exp(mod.out[1].log_sn2) / 4.0);
    tu_buf file = tu_encode(&mod);
    ggrt_model *model = NULL;
    CHECK(ggrt_load_memory(file.p, file.len, &model, NULL, 0) == GGRT_OK, "fallback load");
    CHECK(ggrt_variance_method(model, 0) == GGRT_VARIANCE_FACTOR, "output 0 has the factor");
    CHECK(ggrt_variance_method(model, 1) == GGRT_VARIANCE_SOLVES, "output 1 falls back");
    ggrt_free(model);
    check_loaded(&mod, &file, 0u, 30, -1);
    free(file.p);
    tu_free_model(&mod);
}

static void check_loaded(const tu_model *modp, const tu_buf *filep, unsigned flags, int n_inputs,
                         int expect_method) {
    const tu_model mod = *modp;
    const tu_buf file = *filep;
    const size_t d = mod.d, k = mod.k;
    const int has_var = mod.has_var;
    size_t ms[64];
    for (size_t j = 0; j < k && j < 64; j++) ms[j] = mod.out[j].m;
    ggrt_model *model = NULL;
    char err[256];
    int rc = ggrt_load_memory_ex(file.p, file.len, flags, &model, err, sizeof err);
    CHECK(rc == GGRT_OK, "load failed: %s", err);
    if (rc != GGRT_OK) goto done;
    CHECK(ggrt_n_features(model) == d, "n_features");
    CHECK(ggrt_n_outputs(model) == k, "n_outputs");
    CHECK(ggrt_has_variance(model) == has_var, "has_variance");
    for (size_t j = 0; j < k; j++) CHECK(ggrt_n_active(model, j) == ms[j], "n_active %zu", j);
    CHECK(ggrt_n_active(model, k) == 0, "n_active out of range");
    for (size_t j = 0; j < k && expect_method >= 0; j++)
        CHECK(ggrt_variance_method(model, j) == expect_method, "method %d", expect_method);

    size_t wl = ggrt_workspace_size(model);
    double *work = tu_xmalloc(wl * sizeof(double));
    double *X = tu_xmalloc((size_t)n_inputs * d * sizeof(double));
    double *mean = tu_xmalloc(k * sizeof(double)), *lat = tu_xmalloc(k * sizeof(double));
    double *noisy = tu_xmalloc(k * sizeof(double)), *mean2 = tu_xmalloc(k * sizeof(double));
    double *bmean = tu_xmalloc((size_t)n_inputs * k * sizeof(double));
    double *blat = tu_xmalloc((size_t)n_inputs * k * sizeof(double));
    double *bnoisy = tu_xmalloc((size_t)n_inputs * k * sizeof(double));
    double worst_mean = 0, worst_var = 0;
    for (int r = 0; r < n_inputs; r++) {
        double *x = X + (size_t)r * d;
        random_input(&mod, x, r % 4 == 0);
        rc = ggrt_predict(model, x, mean2, NULL, NULL, NULL, 0);
        CHECK(rc == GGRT_OK, "mean-only predict: %s", ggrt_strerror(rc));
        if (has_var) {
            rc = ggrt_predict(model, x, mean, lat, noisy, work, wl);
            CHECK(rc == GGRT_OK, "predict: %s", ggrt_strerror(rc));
        } else {
            memcpy(mean, mean2, k * sizeof(double));
        }
        for (size_t j = 0; j < k; j++) {
            double om, ol = 0, on = 0;
            rc = ggrt_predict_output(model, j, x, &om, has_var ? &ol : NULL, has_var ? &on : NULL,
                                     work, wl);
            CHECK(rc == GGRT_OK && om == mean[j] && (!has_var || (ol == lat[j] && on == noisy[j])),
                  "ggrt_predict_output differs for output %zu", j);
            double rm, rl = 0, rn = 0, scale;
            tu_reference(&mod, j, x, &rm, &rl, &rn, &scale);
            CHECK(mean[j] == mean2[j], "mean with/without variance differ");
            double em = fabs(mean[j] - rm) / scale;
            if (em > worst_mean) worst_mean = em;
            CHECK(em <= RTOL, "d=%zu k=%zu out %zu m=%zu: mean %.17g ref %.17g (rel %.3g)", d, k,
                  j, ms[j], mean[j], rm, em);
            if (has_var) {
                double vs = tu_var_scale(&mod, j);
                double el = fabs(lat[j] - rl) / vs, en = fabs(noisy[j] - rn) / vs;
                if (el > worst_var) worst_var = el;
                /* the compact factor (6 bytes per entry): 1e-5 relative to the variance
                 * itself and 1e-9 to the prior (docs/realtime.md, "Accuracy") */
                const int compact = (flags & GGRT_LOAD_COMPACT_VARIANCE) != 0;
                const double tol = compact ? 1e-9 : RTOL;
                CHECK(el <= tol && en <= tol, "out %zu: latent %.17g ref %.17g noisy %.17g ref %.17g",
                      j, lat[j], rl, noisy[j], rn);
                if (compact)
                    CHECK(fabs(lat[j] - rl) <= 1e-5 * rl + 1e-300, "out %zu: compact latent "
                          "%.17g ref %.17g", j, lat[j], rl);
                CHECK(lat[j] >= 0 && noisy[j] > lat[j], "variance signs");
            }
        }
    }
    size_t failed = 99;
    rc = ggrt_predict_batch(model, (size_t)n_inputs, X, bmean, has_var ? blat : NULL,
                            has_var ? bnoisy : NULL, work, wl, &failed);
    CHECK(rc == GGRT_OK && failed == (size_t)n_inputs, "batch: %s", ggrt_strerror(rc));
    for (int r = 0; r < n_inputs; r++) {
        ggrt_predict(model, X + (size_t)r * d, mean, has_var ? lat : NULL, has_var ? noisy : NULL,
                     work, wl);
        for (size_t j = 0; j < k; j++) {
            CHECK(bmean[(size_t)r * k + j] == mean[j], "batch mean differs");
            if (has_var) CHECK(blat[(size_t)r * k + j] == lat[j] && bnoisy[(size_t)r * k + j] == noisy[j],
                               "batch variance differs");
        }
    }
    printf("d=%-3zu k=%zu m0=%-5zu var=%d flags=%u: worst mean error %.2e, variance error "
           "%.2e (relative to the summed terms)\n", d, k, ms[0], has_var, flags, worst_mean,
           worst_var);
    free(work), free(X), free(mean), free(lat), free(noisy), free(mean2);
    free(bmean), free(blat), free(bnoisy);
    ggrt_free(model);
done:;
}

static void check_api_errors(void) {
    size_t ms[2] = {5, 3};
    tu_model mod = tu_random_model(2, 2, ms, 1);
    tu_buf file = tu_encode(&mod);
    ggrt_model *model = (ggrt_model *)&file; /* must be overwritten with NULL */
    char err[128];
    CHECK(ggrt_load_memory(NULL, 10, &model, err, sizeof err) == GGRT_E_ARGUMENT, "NULL data");
    CHECK(model == NULL, "out not cleared");
    CHECK(ggrt_load_memory(file.p, file.len, NULL, err, sizeof err) == GGRT_E_ARGUMENT, "NULL out");
    CHECK(ggrt_load_file(NULL, &model, err, sizeof err) == GGRT_E_ARGUMENT, "NULL path");
    CHECK(ggrt_load_file("/nonexistent/model.ggp", &model, err, sizeof err) == GGRT_E_IO,
          "missing file");
    CHECK(strstr(err, "/nonexistent/model.ggp") != NULL, "message names the file: %s", err);
    CHECK(ggrt_load_file("/", &model, err, sizeof err) == GGRT_E_IO, "directory");
    CHECK(ggrt_load_memory(file.p, file.len, &model, NULL, 0) == GGRT_OK, "load without err");
    ggrt_model *other = NULL;
    CHECK(ggrt_load_memory_ex(file.p, file.len, 4u, &other, err, sizeof err) == GGRT_E_ARGUMENT,
          "unknown flag");
    CHECK(ggrt_load_memory_ex(file.p, file.len,
                              GGRT_LOAD_SOLVE_VARIANCE | GGRT_LOAD_COMPACT_VARIANCE, &other, err,
                              sizeof err) == GGRT_E_ARGUMENT && !other, "exclusive flags");
    CHECK(ggrt_load_file_ex("x", 4u, &other, err, sizeof err) == GGRT_E_ARGUMENT && !other,
          "unknown flag (file)");
    CHECK(ggrt_variance_method(model, 2) == 0 && ggrt_variance_method(NULL, 0) == 0, "method");
    /* a 1-byte message buffer is still NUL-terminated */
    ggrt_model *bad = NULL;
    char tiny[1] = {'x'};
    CHECK(ggrt_load_memory(file.p, 10, &bad, tiny, 1) == GGRT_E_SIZE && tiny[0] == 0, "tiny err");
    double x[2] = {0.1, 0.2}, mean[2], lat[2], noisy[2], work[64];
    size_t wl = ggrt_workspace_size(model);
    CHECK(wl >= 5 && wl <= 64, "workspace size %zu", wl);
    CHECK(ggrt_predict(NULL, x, mean, NULL, NULL, NULL, 0) == GGRT_E_ARGUMENT, "NULL model");
    CHECK(ggrt_predict(model, NULL, mean, NULL, NULL, NULL, 0) == GGRT_E_ARGUMENT, "NULL x");
    CHECK(ggrt_predict(model, x, NULL, NULL, NULL, NULL, 0) == GGRT_E_ARGUMENT, "NULL mean");
    CHECK(ggrt_predict(model, x, mean, lat, NULL, NULL, 0) == GGRT_E_WORKSPACE, "no work");
    CHECK(ggrt_predict(model, x, mean, NULL, noisy, work, wl - 1) == GGRT_E_WORKSPACE, "short");
    CHECK(ggrt_predict(model, x, mean, lat, noisy, work, wl) == GGRT_OK, "ok");
    CHECK(ggrt_predict_output(model, 2, x, mean, NULL, NULL, NULL, 0) == GGRT_E_ARGUMENT, "j");
    CHECK(ggrt_predict_output(model, 1, x, mean, lat, NULL, NULL, 0) == GGRT_E_WORKSPACE, "w");
    x[1] = NAN;
    CHECK(ggrt_predict(model, x, mean, NULL, NULL, NULL, 0) == GGRT_E_INPUT, "nan input");
    CHECK(ggrt_predict_output(model, 0, x, mean, NULL, NULL, NULL, 0) == GGRT_E_INPUT, "nan");
    x[1] = INFINITY;
    CHECK(ggrt_predict(model, x, mean, NULL, NULL, NULL, 0) == GGRT_E_INPUT, "inf input");
    double X[6] = {0, 0, 1, 1, 2, -INFINITY}, bm[6];
    size_t failed = 0;
    CHECK(ggrt_predict_batch(model, 3, X, bm, NULL, NULL, NULL, 0, &failed) == GGRT_E_INPUT &&
              failed == 2, "batch failed row %zu", failed);
    CHECK(ggrt_predict_batch(model, 0, NULL, NULL, NULL, NULL, NULL, 0, &failed) == GGRT_OK &&
              failed == 0, "empty batch");
    CHECK(ggrt_n_features(NULL) == 0 && ggrt_n_outputs(NULL) == 0 &&
              ggrt_workspace_size(NULL) == 0 && ggrt_has_variance(NULL) == 0, "NULL accessors");
    for (int c = 0; c <= 12; c++) CHECK(ggrt_strerror(c) != NULL, "strerror");
    ggrt_free(model);
    ggrt_free(NULL);

    /* a mean-only model refuses variance */
    mod.has_var = 0;
    free(file.p);
    file = tu_encode(&mod);
    CHECK(ggrt_load_memory(file.p, file.len, &model, err, sizeof err) == GGRT_OK, "%s", err);
    CHECK(ggrt_predict(model, X, mean, lat, NULL, work, 64) == GGRT_E_NO_VARIANCE, "no var");
    ggrt_free(model);

    /* load from a real file */
    const char *path = "test_predict_model.ggp";
    FILE *f = fopen(path, "wb");
    CHECK(f != NULL, "cannot write %s", path);
    if (f) {
        fwrite(file.p, 1, file.len, f);
        fclose(f);
        CHECK(ggrt_load_file(path, &model, err, sizeof err) == GGRT_OK, "%s", err);
        ggrt_free(model);
        remove(path);
    }
    free(file.p);
    tu_free_model(&mod);
}

static void check_extreme_inputs(void) {
    /* far-away and huge inputs: kernel underflows to 0, the mean is y_mean, nothing NaN */
    size_t ms[1] = {9};
    tu_model mod = tu_random_model(3, 1, ms, 1);
    tu_buf file = tu_encode(&mod);
    ggrt_model *model = NULL;
    char err[128];
    CHECK(ggrt_load_memory(file.p, file.len, &model, err, sizeof err) == GGRT_OK, "%s", err);
    double work[64], mean, lat, noisy;
    const size_t wl = ggrt_workspace_size(model);
    CHECK(wl >= 9 && wl <= 64, "workspace %zu for m = 9", wl);
    const double vals[] = {1e3, -1e30, 1e300, -1.7e308, 1.7e308};
    for (size_t v = 0; v < sizeof vals / sizeof vals[0]; v++) {
        double x[3] = {vals[v], 0.0, -vals[v]};
        CHECK(ggrt_predict(model, x, &mean, &lat, &noisy, work, wl) == GGRT_OK, "extreme");
        CHECK(mean == mod.out[0].y_mean, "far mean %.17g", mean);
        double prior = mod.out[0].y_scale * mod.out[0].y_scale * exp(mod.out[0].log_sf2);
        CHECK(fabs(lat - prior) <= 1e-12 * prior, "far latent %.17g prior %.17g", lat, prior);
        CHECK(isfinite(noisy), "noisy finite");
    }
    ggrt_free(model);
    free(file.p);
    tu_free_model(&mod);
}

int main(void) {
    size_t ms1[1] = {1};
    check_model(1, 1, ms1, 1, 50);
    size_t ms2[2] = {7, 7};
    check_model(3, 2, ms2, 1, 50);
    size_t ms3[3] = {1, 9, 300};
    check_model(5, 3, ms3, 1, 30);
    size_t ms7[7] = {200, 200, 200, 200, 200, 200, 200};
    check_model(21, 7, ms7, 1, 20);
    check_model(21, 7, ms7, 0, 50);
    size_t ms4[1] = {257};
    check_model(70, 1, ms4, 1, 20);
    size_t ms5[2] = {1000, 3};
    check_model(21, 2, ms5, 0, 30);
    check_fallback();
    check_api_errors();
    check_extreme_inputs();
    if (tu_failures) {
        fprintf(stderr, "%d check(s) failed\n", tu_failures);
        return 1;
    }
    printf("test_predict: all checks passed\n");
    return 0;
}
