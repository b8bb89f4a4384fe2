/* Writes a few valid model files into DIR as the fuzzer's seed corpus, version 1
 * (the predictor's and the online model's) and version 2 (the shared-kernel model's):
 *   make_seeds DIR */
#include <stdio.h>

#include "test_util.h"

static int write_seed(const char *dir, const char *name, const tu_buf *b) {
    char path[4096];
    snprintf(path, sizeof path, "%s/%s", dir, name);
    FILE *f = fopen(path, "wb");
    if (!f || fwrite(b->p, 1, b->len, f) != b->len) {
        fprintf(stderr, "cannot write %s\n", path);
        if (f) fclose(f);
        return 1;
    }
    fclose(f);
    return 0;
}

int main(int argc, char **argv) {
    if (argc != 2) {
        fprintf(stderr, "usage: %s DIR\n", argv[0]);
        return 2;
    }
    const size_t shapes[][3] = {{1, 1, 1}, {2, 1, 3}, {3, 2, 4}, {5, 3, 8}};
    for (size_t s = 0; s < 4; s++) {
        size_t ms[3] = {shapes[s][2], shapes[s][2] + 1, 2};
        for (int var = 0; var < 2; var++) {
            tu_model mod = tu_random_model(shapes[s][0], shapes[s][1], ms, var);
            tu_buf b = tu_encode(&mod);
            char name[64];
            snprintf(name, sizeof name, "seed_%zu_%d.ggp", s, var);
            if (write_seed(argv[1], name, &b)) return 1;
            free(b.p);
            tu_free_model(&mod);
        }
    }
    const size_t shared[][3] = {{1, 1, 1}, {2, 2, 3}, {3, 3, 5}}; /* d, k, m */
    for (size_t s = 0; s < 3; s++)
        for (int var = 0; var < 2; var++) {
            tu_buf b = tu_encode_shared(shared[s][0], shared[s][1], shared[s][2], var);
            char name[64];
            snprintf(name, sizeof name, "seed_shared_%zu_%d.ggp", s, var);
            if (write_seed(argv[1], name, &b)) return 1;
            free(b.p);
        }
    return 0;
}
