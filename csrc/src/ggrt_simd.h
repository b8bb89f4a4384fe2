/*
 * Internal to the greedygp_rt library (not installed): the vectorisation macros that
 * every source file of the library uses.
 *
 * GGRT_HOT: function multi-versioning (GCC >= 11 on x86-64 glibc: ifunc, resolved once
 * when the library loads): a hot loop gets x86-64-v4 (AVX-512) and x86-64-v3 (AVX2 +
 * FMA) versions next to the baseline one. -DGGRT_NO_MULTIVERSION turns it off.
 *
 * GGRT_SIMD, GGRT_SIMD_SUM(a), GGRT_SIMD_SUM2(a, b), GGRT_SIMD_SUM4(a, b, c, d):
 * `omp simd` (with `reduction(+ : ...)`) where OpenMP or -fopenmp-simd is on
 * (GGRT_HAVE_OMP_SIMD, set by the build when the compiler accepts -fopenmp-simd);
 * nothing otherwise.
 */
#ifndef GGRT_SIMD_H
#define GGRT_SIMD_H

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && __GNUC__ >= 11 && \
    defined(__linux__) && defined(__GLIBC__) && !defined(GGRT_NO_MULTIVERSION)
#define GGRT_HOT __attribute__((target_clones("arch=x86-64-v4", "arch=x86-64-v3", "default")))
#else
#define GGRT_HOT
#endif

#if defined(_OPENMP) || defined(GGRT_HAVE_OMP_SIMD)
#define GGRT_PRAGMA(...) _Pragma(#__VA_ARGS__)
#define GGRT_SIMD GGRT_PRAGMA(omp simd)
#define GGRT_SIMD_SUM(v) GGRT_PRAGMA(omp simd reduction(+ : v))
#define GGRT_SIMD_SUM2(a, b) GGRT_PRAGMA(omp simd reduction(+ : a, b))
#define GGRT_SIMD_SUM4(a, b, c, d) GGRT_PRAGMA(omp simd reduction(+ : a, b, c, d))
#else
#define GGRT_SIMD
#define GGRT_SIMD_SUM(v)
#define GGRT_SIMD_SUM2(a, b)
#define GGRT_SIMD_SUM4(a, b, c, d)
#endif

#endif /* GGRT_SIMD_H */
