/*
 * The real-time guarantees of greedygp_rt, checked mechanically (Linux, GNU ld):
 *  - no allocation after load: malloc/calloc/realloc/free are wrapped
 *    (-Wl,--wrap=...) and counted around many predict calls;
 *  - no system call after load: a forked child enters seccomp strict mode (only
 *    read, write, _exit and sigreturn are allowed; anything else kills it with
 *    SIGKILL) and then predicts, mean and variance, single and batch;
 *  - thread safety is by construction (const model, caller-owned workspace); here
 *    two processes' worth of results are compared bit for bit.
 */
#define _GNU_SOURCE
#include <linux/seccomp.h>
#include <sys/prctl.h>
#include <sys/syscall.h>
#include <sys/wait.h>
#include <unistd.h>

#include "greedygp_rt.h"
#define TU_WRAP_MALLOC
#include "test_util.h"


#define N_IN 64

int main(void) {
    size_t ms[3] = {50, 120, 7};
    tu_model mod = tu_random_model(21, 3, ms, 1);
    tu_buf file = tu_encode(&mod);
    ggrt_model *model = NULL;
    char err[256];
    if (ggrt_load_memory(file.p, file.len, &model, err, sizeof err) != GGRT_OK) {
        fprintf(stderr, "load: %s\n", err);
        return 1;
    }
    ggrt_model *compact = NULL; /* the compact variance factor takes another code path */
    if (ggrt_load_memory_ex(file.p, file.len, GGRT_LOAD_COMPACT_VARIANCE, &compact, err,
                            sizeof err) != GGRT_OK) {
        fprintf(stderr, "load (compact): %s\n", err);
        return 1;
    }
    const size_t d = 21, k = 3, wl = ggrt_workspace_size(model);
    double *X = tu_xmalloc(N_IN * d * sizeof(double));
    double *work = tu_xmalloc(wl * sizeof(double));
    double *expect = tu_xmalloc(N_IN * 3 * k * sizeof(double));
    double *got = tu_xmalloc(N_IN * 3 * k * sizeof(double));
    for (size_t i = 0; i < N_IN * d; i++) X[i] = tu_normal();
    for (size_t r = 0; r < N_IN; r++)
        ggrt_predict(model, X + r * d, expect + r * 3 * k, expect + r * 3 * k + k,
                     expect + r * 3 * k + 2 * k, work, wl);

    /* 1. no allocation */
    long before = tu_n_alloc;
    for (int rep = 0; rep < 20; rep++)
        for (size_t r = 0; r < N_IN; r++) {
            ggrt_predict(model, X + r * d, got, NULL, NULL, NULL, 0);
            ggrt_predict(model, X + r * d, got, got + k, got + 2 * k, work, wl);
            ggrt_predict(compact, X + r * d, got, got + k, got + 2 * k, work, wl);
        }
    ggrt_predict_batch(model, N_IN, X, got, NULL, NULL, NULL, 0, NULL);
    double bad_x[21] = {NAN};
    ggrt_predict(model, bad_x, got, NULL, NULL, NULL, 0); /* error paths too */
    ggrt_predict(model, X, got, got, NULL, NULL, 0);
    CHECK(tu_n_alloc == before, "%ld allocations during prediction", tu_n_alloc - before);

    /* 2. no system call: predict under seccomp strict mode in a child */
    int fds[2];
    if (pipe(fds) != 0) return 1;
    fflush(stdout);
    fflush(stderr);
    pid_t pid = fork();
    if (pid == 0) {
        close(fds[0]);
        if (prctl(PR_SET_SECCOMP, SECCOMP_MODE_STRICT) != 0) syscall(SYS_exit, 3);
        int ok = 1;
        for (size_t r = 0; r < N_IN; r++) {
            double *g = got + r * 3 * k;
            if (ggrt_predict(model, X + r * d, g, g + k, g + 2 * k, work, wl) != GGRT_OK) ok = 0;
            for (size_t j = 0; j < 3 * k; j++)
                if (g[j] != expect[r * 3 * k + j]) ok = 0;
        }
        double bm[N_IN * 3], bl[N_IN * 3], bn[N_IN * 3];
        if (ggrt_predict_batch(model, N_IN, X, bm, bl, bn, work, wl, NULL) != GGRT_OK) ok = 0;
        if (ggrt_predict(model, bad_x, got, NULL, NULL, NULL, 0) != GGRT_E_INPUT) ok = 0;
        if (ggrt_predict(compact, X, got, got + k, got + 2 * k, work, wl) != GGRT_OK) ok = 0;
        char status = ok ? 'Y' : 'N';
        if (write(fds[1], &status, 1) != 1) syscall(SYS_exit, 4);
        syscall(SYS_exit, 0);
    }
    close(fds[1]);
    char status = 0;
    ssize_t nread = read(fds[0], &status, 1);
    int wstatus = 0;
    waitpid(pid, &wstatus, 0);
    CHECK(WIFEXITED(wstatus) && WEXITSTATUS(wstatus) == 0,
          "child under seccomp strict mode died (signal %d): a system call was made",
          WIFSIGNALED(wstatus) ? WTERMSIG(wstatus) : 0);
    CHECK(nread == 1 && status == 'Y', "child predictions wrong or failed");

    ggrt_free(model);
    ggrt_free(compact);
    free(X), free(work), free(expect), free(got), free(file.p);
    tu_free_model(&mod);
    if (tu_failures) {
        fprintf(stderr, "%d check(s) failed\n", tu_failures);
        return 1;
    }
    printf("test_realtime_guarantees: no allocation and no system call after load\n");
    return 0;
}
