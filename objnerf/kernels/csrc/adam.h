// Adam's float32 step over a block of values, as torch._fused_adam_ computes it
// (aten/src/ATen/native/cpu/FusedAdamKernel.cpp), operation for operation:
//   m <- m + (1 - beta1) (g - m)            (torch's lerp, as one fused multiply-add)
//   v <- fma((1 - beta2) g, g, beta2 v)
//   p <- p + (-lr / (1 - beta1^t)) m / (sqrt(v) / sqrt(1 - beta2^t) + eps)
// with the coefficients computed in double and rounded to float. Used by the hash encoding's
// backward (hashgrid.cpp), which steps each level's table while that level's gradient is still
// in cache. Where torch runs its AVX2 kernel (an AVX2 CPU) the two agree bit for bit on every
// value this steps; the last n % 8 values of a block are left to torch's own scalar loop
// (fused.py), which rounds otherwise. Where torch runs its AVX-512 kernel they may differ in the
// last bit (tests/test_equations.py checks both against each other and against float64).
//
// Worked example: the first step (t = 1, m = v = 0) with g = 2, lr = 0.1 and a tiny eps gives
// m = 0.1 * 2 (beta1 = 0.9), v = 0.01 * 4 (beta2 = 0.99), and p moves by
// -0.1 / 0.1 * 0.2 / (0.2 / 0.1) = -0.1: lr times the gradient's sign.
#pragma once

#include <cmath>
#include <cstdint>
#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#endif

namespace objnerf_adam {

struct Constants {
  float coeff, base_is_grad, beta2, one_minus_beta2, bias2_sqrt, eps, minus_step_size;
};

// step: the step count after this step (1 for the first), as torch's state holds it.
inline Constants constants(double lr, double beta1, double beta2, double eps, double step) {
  const double bias1 = 1 - std::pow(beta1, step), bias2 = 1 - std::pow(beta2, step);
  const float weight = static_cast<float>(1 - beta1);
  const bool small = std::abs(weight) < 0.5f;  // torch's lerp: from m with weight w, or from g with w - 1
  return {small ? weight : weight - 1.0f, small ? 0.0f : 1.0f, static_cast<float>(beta2), static_cast<float>(1 - beta2),
          static_cast<float>(std::sqrt(bias2)), static_cast<float>(eps), static_cast<float>(-(lr / bias1))};
}

// Steps values [0, n) of p, m and v with gradient g: eight at a time with AVX2, else (and for
// n % 8 values) one at a time, each exactly as a vector lane computes it.
inline void step_values(float* p, const float* g, float* m, float* v, int64_t n, const Constants& k) {
  int64_t i = 0;
#if defined(__AVX2__) && defined(__FMA__)
  const __m256 coeff = _mm256_set1_ps(k.coeff), beta2 = _mm256_set1_ps(k.beta2);
  const __m256 one_minus_beta2 = _mm256_set1_ps(k.one_minus_beta2), bias2_sqrt = _mm256_set1_ps(k.bias2_sqrt);
  const __m256 eps = _mm256_set1_ps(k.eps), minus_step_size = _mm256_set1_ps(k.minus_step_size);
  const bool base_is_grad = k.base_is_grad != 0.0f;
  for (; i + 8 <= n; i += 8) {
    const __m256 gv = _mm256_loadu_ps(g + i), mo = _mm256_loadu_ps(m + i);
    const __m256 mv = _mm256_fmadd_ps(coeff, _mm256_sub_ps(gv, mo), base_is_grad ? gv : mo);
    const __m256 vv = _mm256_fmadd_ps(_mm256_mul_ps(one_minus_beta2, gv), gv, _mm256_mul_ps(_mm256_loadu_ps(v + i), beta2));
    _mm256_storeu_ps(m + i, mv);
    _mm256_storeu_ps(v + i, vv);
    const __m256 denom = _mm256_add_ps(_mm256_div_ps(_mm256_sqrt_ps(vv), bias2_sqrt), eps);
    _mm256_storeu_ps(p + i, _mm256_add_ps(_mm256_loadu_ps(p + i), _mm256_div_ps(_mm256_mul_ps(minus_step_size, mv), denom)));
  }
#endif
  for (; i < n; ++i) {  // one value exactly as one vector lane computes it
    const float base = k.base_is_grad != 0.0f ? g[i] : m[i];
    m[i] = std::fma(k.coeff, g[i] - m[i], base);
    v[i] = std::fma(k.one_minus_beta2 * g[i], g[i], v[i] * k.beta2);
    p[i] = p[i] + k.minus_step_size * m[i] / (std::sqrt(v[i]) / k.bias2_sqrt + k.eps);
  }
}

// How many of a block's n values the hash encoding's backward steps with step_values: whole
// groups of 8, as torch's AVX2 kernel does in its vector loop; torch steps the rest.
inline int64_t vector_part(int64_t n) { return n - n % 8; }

}  // namespace objnerf_adam
