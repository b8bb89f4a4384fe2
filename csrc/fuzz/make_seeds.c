/* Writes a few valid model files into DIR as the fuzzer's seed corpus:
 *   make_seeds DIR */
#include <stdio.h>

#include "test_util.h"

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
            char path[4096];
            snprintf(path, sizeof path, "%s/seed_%zu_%d.ggp", argv[1], s, var);
            FILE *f = fopen(path, "wb");
            if (!f || fwrite(b.p, 1, b.len, f) != b.len) {
                fprintf(stderr, "cannot write %s\n", path);
                return 1;
            }
            fclose(f);
            free(b.p);
            tu_free_model(&mod);
        }
    }
    return 0;
}
