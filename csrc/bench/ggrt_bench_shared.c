/*
 * Latency of one prediction (every output, mean + latent and noisy variance) for a
 * shared-kernel model (greedygp_rt_shared) against the same model as independent
 * outputs in the main predictor (ggrt_predict), timed in the same run.
 *
 * usage: ggrt_bench_shared SHARED.ggp INDEPENDENT.ggp INPUTS.f64 N_INPUTS D N_CALLS [THREADS]
 * With THREADS >= 2 the mean+var rows are also timed through a pool of THREADS threads
 * (ggrt_shared_predict_pool / ggrt_predict_pool; blocking and spinning hand-off), whose
 * results are checked bit for bit against the one-thread call's.
 * INPUTS.f64 holds N_INPUTS x D raw doubles; calls cycle through them. Prints one line
 * per configuration: name, calls, min, p50, p99, max in microseconds.
 */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "greedygp_rt.h"
#include "greedygp_rt_shared.h"
#include "greedygp_rt_pool.h"

static double now_us(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return 1e6 * (double)t.tv_sec + 1e-3 * (double)t.tv_nsec;
}

static int cmp(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static void report(const char *name, double *t, size_t n) {
    qsort(t, n, sizeof *t, cmp);
    printf("%-40s %8zu %9.1f %9.1f %9.1f %9.1f\n", name, n, t[0], t[n / 2],
           t[(size_t)(0.99 * (double)(n - 1))], t[n - 1]);
}

int main(int argc, char **argv) {
    if (argc != 7 && argc != 8) {
        fprintf(stderr, "usage: %s SHARED INDEPENDENT INPUTS N D CALLS [THREADS]\n", argv[0]);
        return 2;
    }
    size_t n_in = strtoul(argv[4], NULL, 10), d = strtoul(argv[5], NULL, 10);
    size_t calls = strtoul(argv[6], NULL, 10);
    size_t n_threads = argc > 7 ? strtoul(argv[7], NULL, 10) : 1;
    ggrt_pool *pools[2] = {NULL, NULL}; /* blocking, spinning */
    for (unsigned h = 0; n_threads >= 2 && h < 2; h++)
        if (ggrt_pool_create(n_threads, h ? GGRT_POOL_SPIN : 0u, NULL, &pools[h])) return 8;
    static const char *hand_off[2] = {"block", "spin"};
    char name[96];
    double *X = malloc(sizeof(double) * n_in * d);
    FILE *f = fopen(argv[3], "rb");
    if (!X || !f || fread(X, sizeof(double), n_in * d, f) != n_in * d) return 3;
    fclose(f);
    char err[256];
    double *t = malloc(sizeof(double) * calls);
    double mean[64], latent[64], noisy[64], sink = 0.0;
    for (unsigned flags = 0; flags <= GGRT_SHARED_LOAD_FLOAT32; flags++) {
        ggrt_shared_model *sm = NULL;
        if (ggrt_shared_load_file(argv[1], flags, &sm, err, sizeof err)) {
            fprintf(stderr, "%s\n", err);
            return 4;
        }
        size_t wl = ggrt_shared_workspace_size(sm);
        double *work = malloc(sizeof(double) * wl);
        for (int pass = 0; pass < 2; pass++) { /* pass 0: mean only, 1: mean + variance */
            for (size_t i = 0; i < calls; i++) {
                const double *x = X + (i % n_in) * d;
                double t0 = now_us();
                int rc = ggrt_shared_predict(sm, x, mean, pass ? latent : NULL,
                                             pass ? noisy : NULL, work, wl);
                t[i] = now_us() - t0;
                if (rc) return 5;
                sink += mean[0];
            }
            report(pass ? (flags ? "shared mean+var (G float32)" : "shared mean+var")
                        : (flags ? "shared mean (G float32)" : "shared mean"),
                   t, calls);
        }
        for (unsigned h = 0; pools[0] && h < 2; h++) {
            double m1[64], l1[64], n1[64];
            ggrt_shared_predict(sm, X, mean, latent, noisy, work, wl);
            ggrt_shared_predict_pool(sm, pools[h], X, m1, l1, n1, work, wl);
            size_t k = ggrt_shared_n_outputs(sm);
            if (memcmp(mean, m1, 8 * k) || memcmp(latent, l1, 8 * k) || memcmp(noisy, n1, 8 * k)) {
                fprintf(stderr, "pooled shared results differ\n");
                return 9;
            }
            for (size_t i = 0; i < calls; i++) {
                const double *x = X + (i % n_in) * d;
                double t0 = now_us();
                int rc = ggrt_shared_predict_pool(sm, pools[h], x, mean, latent, noisy, work, wl);
                t[i] = now_us() - t0;
                if (rc) return 5;
                sink += mean[0];
            }
            snprintf(name, sizeof name, "shared mean+var%s, %zu thr %s",
                     flags ? " (G f32)" : "", n_threads, hand_off[h]);
            report(name, t, calls);
        }
        free(work);
        ggrt_shared_free(sm);
    }
    ggrt_model *im = NULL;
    if (ggrt_load_file(argv[2], &im, err, sizeof err)) {
        fprintf(stderr, "%s\n", err);
        return 6;
    }
    size_t wl = ggrt_workspace_size(im);
    double *work = malloc(sizeof(double) * wl);
    for (int pass = 0; pass < 2; pass++) {
        for (size_t i = 0; i < calls; i++) {
            const double *x = X + (i % n_in) * d;
            double t0 = now_us();
            int rc = ggrt_predict(im, x, mean, pass ? latent : NULL, pass ? noisy : NULL, work,
                                  wl);
            t[i] = now_us() - t0;
            if (rc) return 7;
            sink += mean[0];
        }
        report(pass ? "independent mean+var" : "independent mean", t, calls);
    }
    for (unsigned h = 0; pools[0] && h < 2; h++) {
        size_t pwl = ggrt_pool_workspace_size(im, pools[h]);
        double *pwork = malloc(sizeof(double) * pwl);
        if (!pwork) return 3;
        for (size_t i = 0; i < calls; i++) {
            const double *x = X + (i % n_in) * d;
            double t0 = now_us();
            int rc = ggrt_predict_pool(im, pools[h], x, mean, latent, noisy, pwork, pwl);
            t[i] = now_us() - t0;
            if (rc) return 7;
            sink += mean[0];
        }
        snprintf(name, sizeof name, "independent mean+var, %zu thr %s", n_threads, hand_off[h]);
        report(name, t, calls);
        free(pwork);
    }
    ggrt_pool_free(pools[0]);
    ggrt_pool_free(pools[1]);
    fprintf(stderr, "checksum %g\n", sink);
    free(work);
    ggrt_free(im);
    free(t);
    free(X);
    return 0;
}
