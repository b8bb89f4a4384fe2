/*
 * A standalone driver for the fuzz_load.c harness, for compilers without libFuzzer
 * (gcc): a seeded mutation loop over a corpus, built under ASan + UBSan when the
 * compiler has them (CMakeLists.txt). The same harness links with clang's
 * -fsanitize=fuzzer instead; this file is then not used.
 *
 *   fuzz_load_standalone [-seed=N] [-runs=N] [-max_total_time=SECONDS] [-crash=FILE]
 *                        [DIR_OR_FILE...]
 *
 * (-max_total_time is wall-clock seconds, default 20; -runs has no default bound.) An
 * input that fails is written to FILE (default fuzz-crash.ggp in the working folder);
 * `-runs=0 FILE` runs it again, as every corpus entry is run once before mutating.
 *
 * The corpus is every regular file under the given directories (or the given files)
 * plus built-in seeds: valid model files of a few shapes, with and without variance,
 * encoded by the test utilities, version 1 (the predictor's and the online model's)
 * and version 2 (the shared-kernel model's). Each run picks a corpus entry, applies
 * 1 to 8 mutations (bit flips, random bytes, "interesting" 32/64-bit integers and
 * doubles at aligned offsets, insertions, deletions, truncation, splicing with another
 * entry) and calls LLVMFuzzerTestOneInput, which gives the result to the three loaders
 * as is and with its size and CRC fixed up. A mutant that loads is added to the
 * corpus, so that later mutations start from deeper inside the parser. Exit status 0:
 * no crash, sanitizer report or harness failure (the harness traps on a violated
 * invariant).
 */
#if !defined(_WIN32) && !defined(_POSIX_C_SOURCE)
#define _POSIX_C_SOURCE 200809L /* opendir, stat, clock_gettime */
#endif
#include <dirent.h>
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/stat.h>
#include <time.h>
#include <fcntl.h>
#include <signal.h>
#include <unistd.h>
#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_UNDEFINED__)
#define GGRT_FUZZ_DEATH_CALLBACK 1
#elif defined(__has_feature)
#if __has_feature(address_sanitizer) || __has_feature(undefined_behavior_sanitizer)
#define GGRT_FUZZ_DEATH_CALLBACK 1
#endif
#endif
#ifdef GGRT_FUZZ_DEATH_CALLBACK
#include <sanitizer/common_interface_defs.h>
#endif

#include "greedygp_rt.h"
#include "greedygp_rt_shared.h"
#include "test_util.h"

int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);

#define MAX_LEN 16384u
#define MAX_CORPUS 4096u

typedef struct {
    unsigned char *p;
    size_t len;
} entry;

static entry corpus[MAX_CORPUS];
static size_t n_corpus = 0;

static uint64_t rng_state;
static uint64_t rnd(void) { /* splitmix64 */
    uint64_t z = (rng_state += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}
static size_t below(size_t n) { return n ? (size_t)(rnd() % n) : 0; }

static void add_entry(const unsigned char *p, size_t len) {
    if (n_corpus >= MAX_CORPUS || len > MAX_LEN) return;
    unsigned char *copy = malloc(len ? len : 1);
    if (!copy) return;
    if (len) memcpy(copy, p, len);
    corpus[n_corpus].p = copy;
    corpus[n_corpus].len = len;
    n_corpus++;
}

static void add_file(const char *path) {
    FILE *f = fopen(path, "rb");
    if (!f) return;
    unsigned char *buf = malloc(MAX_LEN);
    if (buf) {
        size_t len = fread(buf, 1, MAX_LEN, f);
        add_entry(buf, len);
        free(buf);
    }
    fclose(f);
}

static void add_path(const char *path) {
    struct stat st;
    if (stat(path, &st) != 0) return;
    if (S_ISREG(st.st_mode)) {
        add_file(path);
        return;
    }
    if (!S_ISDIR(st.st_mode)) return;
    DIR *dir = opendir(path);
    if (!dir) return;
    struct dirent *de;
    while ((de = readdir(dir)) != NULL) {
        if (de->d_name[0] == '.') continue;
        char full[4096];
        snprintf(full, sizeof full, "%s/%s", path, de->d_name);
        if (stat(full, &st) == 0 && S_ISREG(st.st_mode)) add_file(full);
    }
    closedir(dir);
}

static void add_builtin_seeds(void) {
    const size_t shapes[][3] = {{1, 1, 1}, {2, 1, 3}, {3, 2, 4}, {5, 3, 8}, {21, 1, 6}};
    for (size_t s = 0; s < sizeof shapes / sizeof shapes[0]; s++) {
        size_t ms[3] = {shapes[s][2], shapes[s][2] + 1, 2};
        for (int var = 0; var < 2; var++) {
            tu_model mod = tu_random_model(shapes[s][0], shapes[s][1], ms, var);
            tu_buf b = tu_encode(&mod);
            add_entry(b.p, b.len);
            free(b.p);
            tu_free_model(&mod);
        }
    }
    /* version 2 (shared-kernel) files: d, k, m; with and without the shared section */
    const size_t shared[][3] = {{1, 1, 1}, {2, 2, 3}, {3, 3, 5}};
    for (size_t s = 0; s < sizeof shared / sizeof shared[0]; s++)
        for (int var = 0; var < 2; var++) {
            tu_buf b = tu_encode_shared(shared[s][0], shared[s][1], shared[s][2], var);
            add_entry(b.p, b.len);
            free(b.p);
        }
}

static const uint64_t interesting_u64[] = {
    0, 1, 2, 7, 8, 63, 64, 72, 255, 256, 0x7FFFFFFFull, 0x80000000ull, 0xFFFFFFFFull,
    0x100000000ull, 0x100000006ull, 1ull << 61, 1ull << 62, 1ull << 63, UINT64_MAX,
    UINT64_MAX - 7, UINT64_MAX / 8,
};

static const double interesting_f64[] = {
    0.0, -0.0, 1.0, -1.0, 1e-300, 5e-324, 1e300, -1e300, 1e154, 1e200, 709.0, 710.0,
    -745.0, 2.2e-16, 1e16, 0.5,
};

static double special_f64(void) {
    switch (below(4)) {
    case 0: return (double)NAN;
    case 1: return (double)INFINITY;
    case 2: return -(double)INFINITY;
    default: return interesting_f64[below(sizeof interesting_f64 / sizeof interesting_f64[0])];
    }
}

/* One mutation of buf[0..*len) in place (capacity MAX_LEN). */
static void mutate_once(unsigned char *buf, size_t *len) {
    size_t n = *len;
    switch (below(9)) {
    case 0: /* bit flip */
        if (n) buf[below(n)] ^= (unsigned char)(1u << below(8));
        break;
    case 1: /* random byte */
        if (n) buf[below(n)] = (unsigned char)rnd();
        break;
    case 2: /* interesting 64-bit integer, 8-aligned (header and section fields) */
        if (n >= 8) {
            size_t at = below(n / 8) * 8;
            uint64_t v = interesting_u64[below(sizeof interesting_u64 / sizeof(uint64_t))];
            if (below(2)) v += (uint64_t)n;
            tu_set_u64(buf + at, v);
        }
        break;
    case 3: /* interesting 32-bit integer, 4-aligned within the header */
        if (n >= 64) tu_set_u32(buf + 4 * below(16), (uint32_t)interesting_u64[below(13)]);
        break;
    case 4: /* special double, 8-aligned (every section after the header is doubles) */
        if (n >= 8) {
            double v = special_f64();
            uint64_t u;
            memcpy(&u, &v, sizeof u);
            tu_set_u64(buf + below(n / 8) * 8, u);
        }
        break;
    case 5: /* insert bytes */
        if (n < MAX_LEN) {
            size_t at = below(n + 1), k = 1 + below(16);
            if (k > MAX_LEN - n) k = MAX_LEN - n;
            memmove(buf + at + k, buf + at, n - at);
            for (size_t i = 0; i < k; i++) buf[at + i] = below(2) ? 0 : (unsigned char)rnd();
            *len = n + k;
        }
        break;
    case 6: /* delete bytes */
        if (n) {
            size_t at = below(n), k = 1 + below(16);
            if (k > n - at) k = n - at;
            memmove(buf + at, buf + at + k, n - at - k);
            *len = n - k;
        }
        break;
    case 7: /* truncate */
        *len = below(n + 1);
        break;
    default: /* splice: the tail of another entry */
        if (n_corpus) {
            const entry *o = &corpus[below(n_corpus)];
            size_t at = below(n + 1), from = below(o->len + 1), k = o->len - from;
            if (k > MAX_LEN - at) k = MAX_LEN - at;
            memcpy(buf + at, o->p + from, k);
            *len = at + k;
        }
        break;
    }
}

static double now_seconds(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

/* Whether p loads (as a version-1 or a version-2 file) once its total_size and CRC are
 * fixed up (as the harness does); when it does, p is left fixed up. The online loader
 * reads the version-1 files the predictor reads. */
static int loads_fixed(unsigned char *p, size_t len) {
    if (len < 72) return 0;
    tu_refresh(p, len);
    ggrt_model *model = NULL;
    char err[64];
    if (ggrt_load_memory(p, len, &model, err, sizeof err) == GGRT_OK) {
        ggrt_free(model);
        return 1;
    }
    ggrt_shared_model *shared = NULL;
    if (ggrt_shared_load_memory(p, len, 0, &shared, err, sizeof err) == GGRT_OK) {
        ggrt_shared_free(shared);
        return 1;
    }
    return 0;
}

/* The input being run, written to crash_path when the run dies (a sanitizer report,
 * or a signal: the harness's trap is SIGILL), so that `fuzz_load_standalone -runs=0
 * FILE` replays it. Only async-signal-safe calls. */
static const unsigned char *current_p = NULL;
static size_t current_len = 0;
static char crash_path[4096] = "fuzz-crash.ggp";

static void save_current_input(void) {
    if (!current_p) return;
    int fd = open(crash_path, O_WRONLY | O_CREAT | O_TRUNC, 0644);
    if (fd < 0) return;
    size_t done = 0;
    while (done < current_len) {
        ssize_t n = write(fd, current_p + done, current_len - done);
        if (n <= 0) break;
        done += (size_t)n;
    }
    close(fd);
    static const char msg[] = "fuzz_load_standalone: the failing input is saved (-crash=)\n";
    ssize_t ignored = write(2, msg, sizeof msg - 1);
    (void)ignored;
    current_p = NULL;
}

static void on_signal(int sig) {
    save_current_input();
    signal(sig, SIG_DFL);
    raise(sig);
}

static void run_one(const unsigned char *p, size_t len) {
    current_p = p;
    current_len = len;
    LLVMFuzzerTestOneInput(p, len);
    current_p = NULL;
}

int main(int argc, char **argv) {
    uint64_t seed = 1, runs = UINT64_MAX;
    double max_time = 20.0;
    for (int i = 1; i < argc; i++) {
        if (strncmp(argv[i], "-seed=", 6) == 0) {
            seed = strtoull(argv[i] + 6, NULL, 10);
        } else if (strncmp(argv[i], "-runs=", 6) == 0) {
            runs = strtoull(argv[i] + 6, NULL, 10);
        } else if (strncmp(argv[i], "-crash=", 7) == 0) {
            snprintf(crash_path, sizeof crash_path, "%s", argv[i] + 7);
        } else if (strncmp(argv[i], "-max_total_time=", 16) == 0) {
            max_time = strtod(argv[i] + 16, NULL);
        } else if (argv[i][0] == '-') {
            fprintf(stderr, "usage: %s [-seed=N] [-runs=N] [-max_total_time=S] [-crash=FILE] "
                    "[DIR...]\n",
                    argv[0]);
            return 2;
        } else {
            add_path(argv[i]);
        }
    }
    rng_state = seed;
    add_builtin_seeds();
#ifdef GGRT_FUZZ_DEATH_CALLBACK
    __sanitizer_set_death_callback(save_current_input);
#endif
    const int sigs[] = {SIGILL, SIGSEGV, SIGBUS, SIGFPE, SIGABRT};
    for (size_t i = 0; i < sizeof sigs / sizeof sigs[0]; i++) signal(sigs[i], on_signal);
    for (size_t i = 0; i < n_corpus; i++) run_one(corpus[i].p, corpus[i].len);
    unsigned char *buf = malloc(MAX_LEN);
    if (!buf) return 1;
    const double start = now_seconds();
    uint64_t done = 0, kept = 0;
    for (; done < runs; done++) {
        if ((done & 255u) == 0 && now_seconds() - start >= max_time) break;
        const entry *base = &corpus[below(n_corpus)];
        size_t len = base->len;
        memcpy(buf, base->p, len);
        for (size_t k = 1 + below(8); k > 0; k--) mutate_once(buf, &len);
        run_one(buf, len);
        if (n_corpus < MAX_CORPUS && below(8) == 0 && loads_fixed(buf, len)) {
            add_entry(buf, len);
            kept++;
        }
    }
    (void)tu_failures; /* test_util.h's CHECK counter: this driver traps instead */
    printf("fuzz_load_standalone: seed %llu, %llu runs in %.1f s, corpus %zu "
           "(%llu mutants that load kept), no failure\n",
           (unsigned long long)seed, (unsigned long long)done,
           now_seconds() - start, n_corpus, (unsigned long long)kept);
    free(buf);
    for (size_t i = 0; i < n_corpus; i++) free(corpus[i].p);
    return 0;
}
