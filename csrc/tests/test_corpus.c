/* Every malformed file of a generated corpus (every truncation, every single-bit flip,
 * wrong versions, and field-by-field corruption with a recomputed checksum) is
 * rejected with an error code and a message; the good file still loads. */
#include "greedygp_rt.h"
#include "test_util.h"

static int n_cases = 0;

static void expect_reject(const unsigned char *p, size_t len, int expected, const char *what) {
    ggrt_model *model = (ggrt_model *)p;
    char err[256] = "";
    int rc = ggrt_load_memory(p, len, &model, err, sizeof err);
    n_cases++;
    CHECK(rc != GGRT_OK, "%s: accepted", what);
    CHECK(model == NULL, "%s: model not NULL on failure", what);
    CHECK(strncmp(err, "model: ", 7) == 0 && strlen(err) > 8, "%s: message '%s'", what, err);
    if (expected >= 0)
        CHECK(rc == expected, "%s: got %d (%s), expected %d", what, rc, err, expected);
    if (rc == GGRT_OK) ggrt_free(model);
}

static void edit_u32(const tu_buf *good, size_t off, uint32_t v, int expected, const char *what) {
    unsigned char *p = tu_xmalloc(good->len);
    memcpy(p, good->p, good->len);
    tu_set_u32(p + off, v);
    tu_refresh(p, good->len);
    expect_reject(p, good->len, expected, what);
    free(p);
}

static void edit_u64(const tu_buf *good, size_t off, uint64_t v, int expected, const char *what) {
    unsigned char *p = tu_xmalloc(good->len);
    memcpy(p, good->p, good->len);
    tu_set_u64(p + off, v);
    tu_refresh(p, good->len);
    expect_reject(p, good->len, expected, what);
    free(p);
}

static void edit_f64(const tu_buf *good, size_t off, double v, int expected, const char *what) {
    uint64_t u;
    memcpy(&u, &v, 8);
    edit_u64(good, off, u, expected, what);
}

int main(void) {
    size_t ms[2] = {4, 3};
    tu_model mod = tu_random_model(3, 2, ms, 1);
    tu_buf good = tu_encode(&mod);
    ggrt_model *model = NULL;
    char err[256];
    CHECK(ggrt_load_memory(good.p, good.len, &model, err, sizeof err) == GGRT_OK, "good: %s", err);
    ggrt_free(model);

    /* offsets (see docs/model-format.md) */
    const size_t d = 3, meta = sizeof tu_metadata - 1;
    const size_t x_mean = 64 + (meta + 7) / 8 * 8, x_scale = x_mean + 8 * d;
    const size_t out0 = x_scale + 8 * d, head = out0 + 8, y_scale = head + 8;
    const size_t log_ell = head + 16, log_sf2 = head + 16 + 8 * d, log_sn2 = log_sf2 + 8;
    const size_t active = head + 8 * (d + 4), alpha = active + 8 * 4 * d, chol = alpha + 8 * 4;
    const size_t chol_m = chol + 8 * 10, out1 = chol_m + 8 * 10;

    unsigned char *p = tu_xmalloc(good.len + 16);
    char what[96];
    /* every truncation */
    for (size_t cut = 0; cut < good.len; cut++) {
        snprintf(what, sizeof what, "truncated to %zu", cut);
        expect_reject(good.p, cut, cut < 72 ? GGRT_E_SIZE : -1, what);
    }
    /* padding */
    memcpy(p, good.p, good.len);
    memset(p + good.len, 0, 16);
    expect_reject(p, good.len + 8, GGRT_E_SIZE, "padded by 8");
    tu_refresh(p, good.len + 8);
    expect_reject(p, good.len + 8, GGRT_E_SIZE, "padded by 8, size and crc fixed");
    /* every single-bit flip */
    for (size_t pos = 0; pos < good.len; pos++) {
        for (int bit = 0; bit < 8; bit++) {
            memcpy(p, good.p, good.len);
            p[pos] ^= (unsigned char)(1u << bit);
            snprintf(what, sizeof what, "bit %d of byte %zu flipped", bit, pos);
            expect_reject(p, good.len, -1, what);
        }
    }
    /* random multi-byte garbage */
    for (int r = 0; r < 2000; r++) {
        memcpy(p, good.p, good.len);
        int nb = 1 + (int)(tu_next() % 8);
        for (int b = 0; b < nb; b++) p[tu_next() % good.len] = (unsigned char)tu_next();
        if (memcmp(p, good.p, good.len) == 0) continue;
        expect_reject(p, good.len, -1, "random bytes");
    }

    /* targeted corruption with size and CRC recomputed */
    memcpy(p, good.p, good.len);
    memcpy(p, "GREEDYGQ", 8);
    tu_refresh(p, good.len);
    expect_reject(p, good.len, GGRT_E_NOT_MODEL, "bad magic");
    const uint32_t versions[] = {0, 2, 3, 0x100, 0xFFFFFFFFu};
    for (size_t v = 0; v < 5; v++) {
        snprintf(what, sizeof what, "version %u", (unsigned)versions[v]);
        edit_u32(&good, 8, versions[v], GGRT_E_VERSION, what);
    }
    edit_u32(&good, 12, 3, GGRT_E_INVALID, "unknown flag bit");
    edit_u32(&good, 12, 0x80000001u, GGRT_E_INVALID, "high flag bit");
    edit_u32(&good, 12, 0, GGRT_E_SIZE, "variance flag cleared");
    memcpy(p, good.p, good.len);
    tu_set_u64(p + 16, good.len - 8);
    tu_set_u32(p + good.len - 8, tu_crc32(p, good.len - 8));
    expect_reject(p, good.len, GGRT_E_SIZE, "total_size short, crc fixed");
    edit_u32(&good, 24, 0, GGRT_E_INVALID, "kernel 0");
    /* 1, 2, 3 = SE, Matern-5/2, Matern-3/2 (ggrt_kernel_id); the next id is unknown */
    edit_u32(&good, 24, 4, GGRT_E_INVALID, "kernel 4");
    edit_u32(&good, 24, 0xFFFFFFFFu, GGRT_E_INVALID, "kernel 0xFFFFFFFF");
    edit_u32(&good, 28, 0, GGRT_E_INVALID, "d = 0");
    edit_u32(&good, 28, 4, -1, "d = 4");
    edit_u32(&good, 28, 0xFFFFFFFFu, GGRT_E_SIZE, "d huge");
    edit_u32(&good, 32, 0, GGRT_E_INVALID, "k = 0");
    edit_u32(&good, 32, 1, GGRT_E_SIZE, "k = 1 (trailing output)");
    edit_u32(&good, 32, 3, GGRT_E_SIZE, "k = 3 (missing output)");
    edit_u32(&good, 32, 0xFFFFFFFFu, GGRT_E_SIZE, "k huge");
    edit_u32(&good, 36, 1, GGRT_E_INVALID, "reserved0");
    edit_u64(&good, 40, UINT64_MAX, GGRT_E_SIZE, "metadata_size max");
    edit_u64(&good, 40, UINT64_MAX - 6, GGRT_E_SIZE, "metadata_size wraps when padded");
    edit_u64(&good, 40, good.len, GGRT_E_SIZE, "metadata_size past end");
    edit_u64(&good, 48, 1, GGRT_E_INVALID, "reserved1");
    edit_u64(&good, 56, 1ull << 63, GGRT_E_INVALID, "reserved2");
    edit_u32(&good, good.len - 4, 1, GGRT_E_INVALID, "reserved3");
    const uint64_t bad_m[] = {0, 1ull << 61, 1ull << 62, (1ull << 32) + 4, UINT64_MAX,
                              UINT64_MAX / 8 + 1, 3037000500ull};
    const int bad_m_code[] = {GGRT_E_INVALID, GGRT_E_SIZE, GGRT_E_SIZE, GGRT_E_SIZE, GGRT_E_SIZE,
                              GGRT_E_SIZE, GGRT_E_SIZE};
    for (size_t i = 0; i < sizeof bad_m / sizeof bad_m[0]; i++) {
        snprintf(what, sizeof what, "output 0 n_active = %llu", (unsigned long long)bad_m[i]);
        edit_u64(&good, out0, bad_m[i], bad_m_code[i], what);
        snprintf(what, sizeof what, "output 1 n_active = %llu", (unsigned long long)bad_m[i]);
        edit_u64(&good, out1, bad_m[i], bad_m_code[i], what);
    }
    edit_u64(&good, out0, 3, -1, "output 0 n_active - 1");
    edit_u64(&good, out0, 5, -1, "output 0 n_active + 1");
    edit_u64(&good, out1, 2, -1, "output 1 n_active - 1");
    edit_u64(&good, out1, 4, -1, "output 1 n_active + 1");
    const size_t fields[] = {x_mean, x_scale, head, y_scale, log_ell, log_sf2, log_sn2,
                             active, alpha, chol, chol + 8, chol_m, chol_m + 16, out1 + 8};
    const double nonfinite[] = {NAN, INFINITY, -INFINITY};
    for (size_t f = 0; f < sizeof fields / sizeof fields[0]; f++)
        for (size_t v = 0; v < 3; v++) {
            snprintf(what, sizeof what, "non-finite %g at offset %zu", nonfinite[v], fields[f]);
            edit_f64(&good, fields[f], nonfinite[v], GGRT_E_INVALID, what);
        }
    edit_f64(&good, x_scale, 0.0, GGRT_E_INVALID, "x_scale 0");
    edit_f64(&good, x_scale + 8, -1.0, GGRT_E_INVALID, "x_scale < 0");
    edit_f64(&good, y_scale, 0.0, GGRT_E_INVALID, "y_scale 0");
    edit_f64(&good, y_scale, -0.0, GGRT_E_INVALID, "y_scale -0");
    edit_f64(&good, chol, 0.0, GGRT_E_INVALID, "chol_active diagonal 0");
    edit_f64(&good, chol + 8 * 9, -1.0, GGRT_E_INVALID, "chol_active last diagonal < 0");
    edit_f64(&good, chol_m + 8 * 2, -0.0, GGRT_E_INVALID, "chol_m diagonal -0");
    edit_f64(&good, log_sf2, 800.0, GGRT_E_INVALID, "signal variance overflows");
    edit_f64(&good, log_sn2, 800.0, GGRT_E_INVALID, "noise variance overflows");
    edit_f64(&good, log_ell, -800.0, GGRT_E_INVALID, "length scale underflows");
    edit_f64(&good, y_scale, 1e300, GGRT_E_INVALID, "y_scale^2 overflows");
    memcpy(p, good.p, good.len);
    {
        double big_alpha = 1.7e308, big_sf2 = 5.0;
        memcpy(p + alpha, &big_alpha, 8);
        memcpy(p + log_sf2, &big_sf2, 8);
        tu_refresh(p, good.len);
        expect_reject(p, good.len, GGRT_E_INVALID, "alpha * sf2 * y_scale overflows");
    }
    /* non-zero metadata padding */
    memcpy(p, good.p, good.len);
    p[64 + meta] = 1;
    tu_refresh(p, good.len);
    expect_reject(p, good.len, GGRT_E_INVALID, "metadata padding");
    /* wholly foreign content */
    const char text[] = "this is a text file, not a greedygp model, but long enough to be parsed as one";
    expect_reject((const unsigned char *)text, sizeof text, GGRT_E_NOT_MODEL, "text");
    expect_reject((const unsigned char *)"", 0, GGRT_E_SIZE, "empty");

    /* an infinite length scale is accepted: the feature is ignored */
    memcpy(p, good.p, good.len);
    double big = 800.0;
    memcpy(p + log_ell, &big, 8);
    tu_refresh(p, good.len);
    CHECK(ggrt_load_memory(p, good.len, &model, err, sizeof err) == GGRT_OK, "ell=inf: %s", err);
    ggrt_free(model);

    free(p);
    free(good.p);
    tu_free_model(&mod);
    if (tu_failures) {
        fprintf(stderr, "%d check(s) failed\n", tu_failures);
        return 1;
    }
    printf("test_corpus: all %d malformed files rejected\n", n_cases);
    return 0;
}
