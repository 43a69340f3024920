// Whether the tables' Adam step (objnerf/train/csrc/adam.h, inside the hash encoding's
// backward) is bound by its arithmetic or by memory (docs/performance.md, twentieth round):
//
//   g++ -O2 -march=native -Iobjnerf/train/csrc tools/adam_traffic.cpp -o /tmp/adam_traffic && /tmp/adam_traffic
//
// One thread steps 12.2 M values (the default tables' live values after 2000 steps of the
// bench's cup) level by level, 1 M values a level with that level's gradient in cache, as the
// backward does, three ways in turn, seven times:
// - "exact": adam.h's step_values, torch's arithmetic (a square root and two divisions a value);
// - "one division": the root times the reciprocal of sqrt(1 - beta2^t), one division (not
//   torch's roundings);
// - "traffic only": the same loads and stores with neither root nor division (not Adam).
// If "exact" takes about as long as "traffic only", the step waits on memory, and cheaper
// arithmetic cannot make it faster. Needs AVX2 and FMA.
#include <immintrin.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <vector>

#include "adam.h"

namespace {

using objnerf_adam::Constants;

// the parameter, gradient and moment loads and stores step_values makes, with the update
// computed by `update(m, v)` instead of torch's
template <typename Update>
void step_like_adam(float* p, const float* g, float* m, float* v, int64_t n, const Constants& k, Update update) {
  const __m256 coeff = _mm256_set1_ps(k.coeff), beta2 = _mm256_set1_ps(k.beta2);
  const __m256 one_minus_beta2 = _mm256_set1_ps(k.one_minus_beta2);
  for (int64_t i = 0; i + 8 <= n; i += 8) {
    const __m256 gv = _mm256_loadu_ps(g + i), mo = _mm256_loadu_ps(m + i);
    const __m256 mv = _mm256_fmadd_ps(coeff, _mm256_sub_ps(gv, mo), mo);
    const __m256 vv = _mm256_fmadd_ps(_mm256_mul_ps(one_minus_beta2, gv), gv, _mm256_mul_ps(_mm256_loadu_ps(v + i), beta2));
    _mm256_storeu_ps(m + i, mv);
    _mm256_storeu_ps(v + i, vv);
    _mm256_storeu_ps(p + i, _mm256_add_ps(_mm256_loadu_ps(p + i), update(mv, vv)));
  }
}

}  // namespace

int main() {
  const int64_t values = 12200000, level = 1 << 20;
  std::vector<float> p(values, 0.1f), m(values, 0.01f), v(values, 1e-4f), g(level, 0.02f);
  const Constants k = objnerf_adam::constants(0.01, 0.9, 0.99, 1e-15, 500);
  const __m256 eps = _mm256_set1_ps(k.eps), minus_step_size = _mm256_set1_ps(k.minus_step_size);
  const __m256 inverse_bias2_sqrt = _mm256_set1_ps(1.0f / k.bias2_sqrt);
  auto one_division = [&](__m256 mv, __m256 vv) {
    return _mm256_div_ps(_mm256_mul_ps(minus_step_size, mv), _mm256_fmadd_ps(_mm256_sqrt_ps(vv), inverse_bias2_sqrt, eps));
  };
  auto traffic_only = [&](__m256 mv, __m256 vv) { return _mm256_mul_ps(_mm256_mul_ps(minus_step_size, mv), vv); };
  for (int round = 0; round < 7; ++round) {
    double ms[3];
    for (int way = 0; way < 3; ++way) {
      const auto start = std::chrono::steady_clock::now();
      for (int64_t offset = 0; offset < values; offset += level) {
        const int64_t n = std::min(level, values - offset);
        float *pl = p.data() + offset, *ml = m.data() + offset, *vl = v.data() + offset;
        if (way == 0) objnerf_adam::step_values(pl, g.data(), ml, vl, n, k);
        if (way == 1) step_like_adam(pl, g.data(), ml, vl, n, k, one_division);
        if (way == 2) step_like_adam(pl, g.data(), ml, vl, n, k, traffic_only);
      }
      ms[way] = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count() * 1e3;
    }
    std::printf("exact %.2f ms, one division %.2f ms, traffic only %.2f ms (%.1f GB/s)\n", ms[0], ms[1], ms[2],
                24.0 * values / (ms[2] * 1e6));
  }
  return 0;
}
