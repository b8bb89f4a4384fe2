/*
 * Latency of greedygp_rt predictions, one call at a time, as a controller sees it.
 *
 *   ggrt_bench MODEL INPUTS N_CALLS [N_CALLS_VARIANCE [SECONDS_VARIANCE [solves|compact]]]
 *
 * The variance mode stops after N_CALLS_VARIANCE calls or SECONDS_VARIANCE seconds
 * (default: no limit), whichever comes first. With the environment variable
 * GGRT_BENCH_PERIOD_US=P each call starts on the next multiple of P microseconds
 * (clock_nanosleep), as in a periodic control loop, instead of back to back.
 * With "solves" the model is loaded with GGRT_LOAD_SOLVE_VARIANCE (two exact triangular
 * solves per output and call instead of the precomputed factor), with "compact" with
 * GGRT_LOAD_COMPACT_VARIANCE (the factor in 5 bytes per entry).
 * With GGRT_BENCH_THREADS=N (N >= 2) every call is ggrt_predict_pool on a pool of N
 * threads made before the timing (blocking hand-off; GGRT_BENCH_SPIN=1: spinning), and
 * the first call's results are compared bit for bit with ggrt_predict's.
 * INPUTS is a file of raw little-endian doubles, [n_inputs][n_features]; the calls
 * cycle through them. Each call is timed with clock_gettime(CLOCK_MONOTONIC) (the
 * timer itself costs ~20-40 ns). Prints one JSON object per mode (mean, mean+var):
 * min, median, p99, p99.9, max and mean in microseconds.
 */
#define _POSIX_C_SOURCE 200112L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "greedygp_rt.h"
#include "greedygp_rt_pool.h"

static double now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

static int cmp_double(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static double pct(const double *sorted, size_t n, double p) {
    size_t i = (size_t)(p * (double)(n - 1) + 0.5);
    return sorted[i < n ? i : n - 1];
}

int main(int argc, char **argv) {
    if (argc < 4 || argc > 7) {
        fprintf(stderr, "usage: %s MODEL INPUTS N_CALLS [N_CALLS_VARIANCE [SECONDS_VARIANCE "
                "[solves|compact]]]\n", argv[0]);
        return 2;
    }
    double var_budget_ns = argc >= 6 ? atof(argv[5]) * 1e9 : 0.0;
    char err[512];
    ggrt_model *model = NULL;
    unsigned flags = 0u;
    if (argc == 7 && strcmp(argv[6], "solves") == 0) flags = GGRT_LOAD_SOLVE_VARIANCE;
    else if (argc == 7 && strcmp(argv[6], "compact") == 0) flags = GGRT_LOAD_COMPACT_VARIANCE;
    else if (argc == 7) {
        fprintf(stderr, "unknown variance mode %s (solves or compact)\n", argv[6]);
        return 2;
    }
    double l0 = now_ns();
    if (ggrt_load_file_ex(argv[1], flags, &model, err, sizeof err) != GGRT_OK) {
        fprintf(stderr, "%s\n", err);
        return 1;
    }
    double load_s = (now_ns() - l0) * 1e-9;
    size_t n_factor = 0;
    for (size_t j = 0; j < ggrt_n_outputs(model); j++)
        n_factor += ggrt_variance_method(model, j) == GGRT_VARIANCE_FACTOR ||
                    ggrt_variance_method(model, j) == GGRT_VARIANCE_COMPACT;
    printf("{\"load_s\": %.3f, \"outputs_with_factor\": %zu, \"outputs\": %zu}\n", load_s,
           n_factor, ggrt_n_outputs(model));
    size_t d = ggrt_n_features(model), k = ggrt_n_outputs(model);
    size_t n_calls_mean = (size_t)strtoull(argv[3], NULL, 10);
    size_t n_calls_var = argc >= 5 ? (size_t)strtoull(argv[4], NULL, 10) : n_calls_mean;
    size_t n_calls = n_calls_mean > n_calls_var ? n_calls_mean : n_calls_var;
    if (n_calls_mean == 0 || n_calls_var == 0) {
        fprintf(stderr, "N_CALLS must be >= 1\n");
        return 2;
    }
    FILE *f = fopen(argv[2], "rb");
    if (!f) {
        fprintf(stderr, "cannot open %s\n", argv[2]);
        return 1;
    }
    fseek(f, 0, SEEK_END);
    long bytes = ftell(f);
    fseek(f, 0, SEEK_SET);
    size_t n_in = (size_t)bytes / (8 * d);
    double *X = malloc((size_t)bytes > 0 ? (size_t)bytes : 1);
    if (!X || n_in == 0 || fread(X, 8 * d, n_in, f) != n_in) {
        fprintf(stderr, "cannot read inputs\n");
        return 1;
    }
    fclose(f);
    const char *threads_env = getenv("GGRT_BENCH_THREADS"), *spin_env = getenv("GGRT_BENCH_SPIN");
    const size_t n_threads = threads_env ? (size_t)strtoull(threads_env, NULL, 10) : 1;
    ggrt_pool *pool = NULL;
    if (n_threads >= 2) {
        unsigned pflags = spin_env && atoi(spin_env) ? GGRT_POOL_SPIN : 0u;
        int prc = ggrt_pool_create(n_threads, pflags, NULL, &pool);
        if (prc != GGRT_OK) {
            fprintf(stderr, "pool_create: %s\n", ggrt_strerror(prc));
            return 1;
        }
    }
    size_t wl = ggrt_pool_workspace_size(model, pool);
    double *work = malloc((wl ? wl : 1) * sizeof(double));
    double *mean = malloc(k * sizeof(double)), *lat = malloc(k * sizeof(double));
    double *noisy = malloc(k * sizeof(double));
    double *t = malloc((n_calls ? n_calls : 1) * sizeof(double));
    if (!work || !mean || !lat || !noisy || !t) return 1;
    if (pool && ggrt_has_variance(model)) { /* the pooled results are the one-thread ones */
        double *m1 = malloc(3 * k * sizeof(double)), *m2 = malloc(3 * k * sizeof(double));
        if (!m1 || !m2) return 1;
        ggrt_predict(model, X, m1, m1 + k, m1 + 2 * k, work, wl);
        ggrt_predict_pool(model, pool, X, m2, m2 + k, m2 + 2 * k, work, wl);
        if (memcmp(m1, m2, 3 * k * sizeof(double)) != 0) {
            fprintf(stderr, "pooled results differ from ggrt_predict's\n");
            return 1;
        }
        free(m1), free(m2);
    }
    volatile double sink = 0;
    const char *period_env = getenv("GGRT_BENCH_PERIOD_US");
    const long period_ns = period_env ? (long)(atof(period_env) * 1e3) : 0;
    for (int mode = 0; mode < 2; mode++) {
        if (mode == 1 && !ggrt_has_variance(model)) break;
        n_calls = mode ? n_calls_var : n_calls_mean;
        size_t warm = mode ? 20 : n_calls / 10 + 10;
        for (size_t i = 0; i < warm; i++) {
            const double *x = X + (i % n_in) * d;
            ggrt_predict_pool(model, pool, x, mean, mode ? lat : NULL, mode ? noisy : NULL, work,
                              wl);
            sink += mean[0];
        }
        double start = now_ns();
        for (size_t i = 0; i < n_calls; i++) {
            if (mode == 1 && var_budget_ns > 0 && i >= 100 && (i & 15) == 0 &&
                now_ns() - start > var_budget_ns) {
                n_calls = i;
                break;
            }
            const double *x = X + (i % n_in) * d;
            if (period_ns > 0) {
                struct timespec ts;
                clock_gettime(CLOCK_MONOTONIC, &ts);
                long long next = ((long long)ts.tv_sec * 1000000000LL + ts.tv_nsec) / period_ns + 1;
                next *= period_ns;
                ts.tv_sec = (time_t)(next / 1000000000LL);
                ts.tv_nsec = (long)(next % 1000000000LL);
                clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
            }
            double t0 = now_ns();
            int rc = ggrt_predict_pool(model, pool, x, mean, mode ? lat : NULL,
                                       mode ? noisy : NULL, work, wl);
            double t1 = now_ns();
            if (rc != GGRT_OK) {
                fprintf(stderr, "predict: %s\n", ggrt_strerror(rc));
                return 1;
            }
            sink += mean[k - 1];
            t[i] = (t1 - t0) * 1e-3;
        }
        double total = 0;
        for (size_t i = 0; i < n_calls; i++) total += t[i];
        qsort(t, n_calls, sizeof(double), cmp_double);
        printf("{\"mode\": \"%s\", \"calls\": %zu, \"min_us\": %.3f, \"median_us\": %.3f, "
               "\"p99_us\": %.3f, \"p999_us\": %.3f, \"max_us\": %.3f, \"mean_us\": %.3f}\n",
               mode ? "mean+var" : "mean", n_calls, t[0], pct(t, n_calls, 0.5), pct(t, n_calls, 0.99),
               pct(t, n_calls, 0.999), t[n_calls - 1], total / (double)n_calls);
    }
    (void)sink;
    free(X), free(work), free(mean), free(lat), free(noisy), free(t);
    ggrt_pool_free(pool);
    ggrt_free(model);
    return 0;
}
