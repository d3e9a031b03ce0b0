/*
 * The counter-based normal generator of ikf.core.counter_noise, in C99: the same
 * definition, the same operations, the same bits (tests/test_native_units.py holds them
 * equal). Integer arithmetic modulo 2^64; IEEE-754 + - * / and sqrt; frexp; a fixed
 * series for the logarithm instead of the math library's. Compile without
 * floating-point contraction (-ffp-contract=off).
 */
#ifndef IKF_NOISE_H
#define IKF_NOISE_H
#include <math.h>
#include <stdint.h>

#define IKF_GOLDEN 0x9E3779B97F4A7C15ull
#define IKF_ATTEMPTS 32
#define IKF_LOG_TERMS 12

static uint64_t ikf_mix(uint64_t z) {
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
}

static uint64_t ikf_stream_key(uint64_t seed, uint64_t run, uint64_t stream) {
    uint64_t k = ikf_mix(seed + IKF_GOLDEN);
    k = ikf_mix(k ^ (run + IKF_GOLDEN));
    return ikf_mix(k ^ (stream + 2 * IKF_GOLDEN));
}

static double ikf_log_unit(double s) {
    static const double c[IKF_LOG_TERMS] = {1.0, 0.3333333333333333, 0.2, 0.14285714285714285, 0.1111111111111111, 0.09090909090909091, 0.07692307692307693, 0.06666666666666667, 0.058823529411764705, 0.05263157894736842, 0.047619047619047616, 0.043478260869565216};
    int e, i;
    double m = frexp(s, &e), t, t2, p;
    if (m < 0.7071067811865476) { m = m * 2.0; e = e - 1; }
    t = (m - 1.0) / (m + 1.0);
    t2 = t * t;
    p = c[IKF_LOG_TERMS - 1];
    for (i = IKF_LOG_TERMS - 2; i >= 0; i--) p = p * t2 + c[i];
    return (double)e * 0.6931471805599453 + 2.0 * t * p;
}

static double ikf_uniform(uint64_t w) { return ((double)(w >> 12) + 0.5) * 0x1p-51 - 1.0; }

/* The standard normal of sample k of the stream with key `key`. */
static double ikf_normal(uint64_t key, uint64_t k) {
    uint64_t base = 64 * k, n;
    int j;
    for (j = 0; j < IKF_ATTEMPTS; j++) {
        double u, v, s;
        n = base + 2 * (uint64_t)j;
        u = ikf_uniform(ikf_mix(key + (n + 1) * IKF_GOLDEN));
        v = ikf_uniform(ikf_mix(key + (n + 2) * IKF_GOLDEN));
        s = u * u + v * v;
        if (s > 0.0 && s < 1.0) return u * sqrt(-2.0 * ikf_log_unit(s) / s);
    }
    return 0.0;
}

#endif
