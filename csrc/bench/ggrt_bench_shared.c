/*
 * Latency of one prediction (every output, mean + latent and noisy variance) for a
 * shared-kernel model (greedygp_rt_shared) against the same model as independent
 * outputs in the main predictor (ggrt_predict), timed in the same run.
 *
 * usage: ggrt_bench_shared SHARED.ggp INDEPENDENT.ggp INPUTS.f64 N_INPUTS D N_CALLS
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
    printf("%-28s %8zu %9.1f %9.1f %9.1f %9.1f\n", name, n, t[0], t[n / 2],
           t[(size_t)(0.99 * (double)(n - 1))], t[n - 1]);
}

int main(int argc, char **argv) {
    if (argc != 7) {
        fprintf(stderr, "usage: %s SHARED INDEPENDENT INPUTS N D CALLS\n", argv[0]);
        return 2;
    }
    size_t n_in = strtoul(argv[4], NULL, 10), d = strtoul(argv[5], NULL, 10);
    size_t calls = strtoul(argv[6], NULL, 10);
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
    fprintf(stderr, "checksum %g\n", sink);
    free(work);
    ggrt_free(im);
    free(t);
    free(X);
    return 0;
}
