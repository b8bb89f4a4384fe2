/*
 * Internal to the greedygp_rt library (not installed): the exponential of the kernel
 * profiles, shared by the predictor (greedygp_rt.c) and the online update
 * (greedygp_rt_online.c). Branch-free, so that the loops calling it vectorise.
 */
#ifndef GGRT_EXP_H
#define GGRT_EXP_H

#include <stdint.h>
#include <string.h>

/*
 * Squared scaled distances from this on give a kernel value of exactly 0 in every
 * profile (sqrt(1e6) = 1000: exp(-1000) underflows, as exp(-1e6 / 2) does), so the
 * Matern profiles clamp their argument here: a squared distance that overflowed to
 * inf (an input some 1e154 length scales from the data) then gives k = 0, the prior,
 * instead of (1 + s + ...) * 0 = inf * 0 = NaN. Below it nothing changes.
 */
#define GGRT_FAR_SQUARED_DISTANCE 1e6

/*
 * exp(x) for x <= 0, branch-free so that the loops calling it vectorise. Cody-Waite
 * reduction x = n ln2 + r, |r| <= ln2/2, Taylor polynomial of degree 13 (truncation
 * error < 5e-18 relative) by Horner, scaling by 2^n through the exponent bits.
 * Relative error about 1 ulp; exp(x) for x < -708 (below 3.3e-308) returns 0.
 */
static inline double ggrt_exp_neg(double x) {
    const double shifter = 6755399441055744.0; /* 1.5 * 2^52 */
    const double log2e = 1.4426950408889634074;
    const double ln2hi = 6.93147180369123816490e-01, ln2lo = 1.90821492927058770002e-10;
    const double xc = x < -708.0 ? -708.0 : x;
    double kd = xc * log2e + shifter;
    uint64_t ki;
    memcpy(&ki, &kd, sizeof ki);
    kd -= shifter;
    const double r = (xc - kd * ln2hi) - kd * ln2lo;
    double q = 1.0 / 6227020800.0;
    q = q * r + 1.0 / 479001600.0;
    q = q * r + 1.0 / 39916800.0;
    q = q * r + 1.0 / 3628800.0;
    q = q * r + 1.0 / 362880.0;
    q = q * r + 1.0 / 40320.0;
    q = q * r + 1.0 / 5040.0;
    q = q * r + 1.0 / 720.0;
    q = q * r + 1.0 / 120.0;
    q = q * r + 1.0 / 24.0;
    q = q * r + 1.0 / 6.0;
    q = q * r + 0.5;
    q = q * r + 1.0;
    q = q * r + 1.0;
    const uint64_t sbits = (ki + 1023u) << 52;
    double scale;
    memcpy(&scale, &sbits, sizeof scale);
    const double v = q * scale;
    return x < -708.0 ? 0.0 : v;
}

#endif /* GGRT_EXP_H */
