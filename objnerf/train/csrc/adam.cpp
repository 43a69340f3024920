// Adam's step over the hash tables that also clears the gradient it has read
// (objnerf/train/optim.py, Adam(..., clear_gradient=...)).
//
// Why: the encoding's backward used to allocate the tables' 67 MB gradient every step and zero
// all of it before scattering a step's few hundred thousand additions into it, and Adam then
// read all of it again: two passes over memory for a tensor that is mostly zeros. Now the
// gradient is kept between steps (the backward adds into it, csrc/hashgrid.cpp), and this step,
// which streams it anyway, writes zeros back only to the 64-byte lines that held something
// (late in training about 40 % of the live lines): the memset's pass is gone.
//
// The arithmetic is torch._fused_adam_'s for float32 (aten/src/ATen/native/cpu/FusedAdamKernel.cpp),
// operation for operation:
//   m <- m + (1 - beta1) (g - m)            (lerp, as one fused multiply-add)
//   v <- fma((1 - beta2) g, g, beta2 v)
//   p <- p + (-lr / (1 - beta1^t)) m / (sqrt(v) / sqrt(1 - beta2^t) + eps)
// with the coefficients computed in double and rounded to float, and tested against it and
// against a float64 step (tests/test_equations.py). Where torch runs its AVX2 kernel, as here on
// an AVX2 CPU, the two agree bit for bit (so trained fields are what they were); where it runs
// its AVX-512 one, which rounds some values otherwise, they may differ in the last bit.
#include <torch/extension.h>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>
#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#endif

namespace {

struct AdamConstants {
  float coeff, base_is_grad, beta2, one_minus_beta2, bias2_sqrt, eps, minus_step_size;
};

// One value, exactly as one vector lane computes it.
inline void adam_value(float& p, float& m, float& v, float g, const AdamConstants& k) {
  const float base = k.base_is_grad != 0.0f ? g : m;
  m = std::fma(k.coeff, g - m, base);
  v = std::fma(k.one_minus_beta2 * g, g, v * k.beta2);
  const float denom = std::sqrt(v) / k.bias2_sqrt + k.eps;
  p = p + k.minus_step_size * m / denom;
}

// Values [begin, end) of one block (end - begin a multiple of 8), 16 at a time (a cache line)
// where they can be; a line's gradient is written back as zeros only if it held a non-zero bit.
void adam_range(float* p, float* g, float* m, float* v, int64_t begin, int64_t end, const AdamConstants& k) {
  int64_t i = begin;
#if defined(__AVX2__) && defined(__FMA__)
  const __m256 coeff = _mm256_set1_ps(k.coeff), beta2 = _mm256_set1_ps(k.beta2);
  const __m256 one_minus_beta2 = _mm256_set1_ps(k.one_minus_beta2), bias2_sqrt = _mm256_set1_ps(k.bias2_sqrt);
  const __m256 eps = _mm256_set1_ps(k.eps), minus_step_size = _mm256_set1_ps(k.minus_step_size);
  const bool base_is_grad = k.base_is_grad != 0.0f;
  for (; i + 8 <= end; i += 16) {
    const int halves = i + 16 <= end ? 2 : 1;
    const __m256 g0 = _mm256_loadu_ps(g + i), g1 = halves == 2 ? _mm256_loadu_ps(g + i + 8) : _mm256_setzero_ps();
    const __m256i bits = _mm256_or_si256(_mm256_castps_si256(g0), _mm256_castps_si256(g1));
    if (!_mm256_testz_si256(bits, bits)) {
      _mm256_storeu_ps(g + i, _mm256_setzero_ps());
      if (halves == 2) _mm256_storeu_ps(g + i + 8, _mm256_setzero_ps());
    }
    for (int half = 0; half < halves; ++half) {
      const int64_t j = i + 8 * half;
      const __m256 gv = half ? g1 : g0;
      const __m256 mo = _mm256_loadu_ps(m + j);
      const __m256 mv = _mm256_fmadd_ps(coeff, _mm256_sub_ps(gv, mo), base_is_grad ? gv : mo);
      const __m256 vv = _mm256_fmadd_ps(_mm256_mul_ps(one_minus_beta2, gv), gv, _mm256_mul_ps(_mm256_loadu_ps(v + j), beta2));
      _mm256_storeu_ps(m + j, mv);
      _mm256_storeu_ps(v + j, vv);
      const __m256 denom = _mm256_add_ps(_mm256_div_ps(_mm256_sqrt_ps(vv), bias2_sqrt), eps);
      _mm256_storeu_ps(p + j, _mm256_add_ps(_mm256_loadu_ps(p + j), _mm256_div_ps(_mm256_mul_ps(minus_step_size, mv), denom)));
    }
  }
#endif
  for (; i < end; ++i) {
    adam_value(p[i], m[i], v[i], g[i], k);
    g[i] = 0.0f;
  }
}

}  // namespace

// params, grads, exp_avgs, exp_avg_sqs: matching contiguous float32 blocks (one parameter's live
// blocks); step: the step count after this step (1 for the first), as torch's state holds it.
// Steps each block's first n - n % 8 values: torch's kernel does the last few in a scalar loop
// that rounds otherwise, and the caller hands those to it (objnerf/train/optim.py), so that on
// AVX2 the whole step is torch's bit for bit.
void adam_clearing_gradient(std::vector<torch::Tensor> params, std::vector<torch::Tensor> grads,
                            std::vector<torch::Tensor> exp_avgs, std::vector<torch::Tensor> exp_avg_sqs, double lr,
                            double beta1, double beta2, double eps, double step) {
  TORCH_CHECK(params.size() == grads.size() && params.size() == exp_avgs.size() && params.size() == exp_avg_sqs.size(),
              "one gradient and two moments for each block");
  // in double first, then rounded to float, as torch's kernel does
  const double bias1 = 1 - std::pow(beta1, step), bias2 = 1 - std::pow(beta2, step);
  const float weight = static_cast<float>(1 - beta1);
  const bool small = std::abs(weight) < 0.5f;  // torch's lerp: from m with weight w, or from g with w - 1
  const AdamConstants k{small ? weight : weight - 1.0f, small ? 0.0f : 1.0f, static_cast<float>(beta2),
                        static_cast<float>(1 - beta2), static_cast<float>(std::sqrt(bias2)), static_cast<float>(eps),
                        static_cast<float>(-(lr / bias1))};
  for (size_t b = 0; b < params.size(); ++b) {
    for (const auto* t : {&params[b], &grads[b], &exp_avgs[b], &exp_avg_sqs[b]}) {
      TORCH_CHECK(t->is_contiguous() && t->scalar_type() == torch::kFloat32 && t->device().is_cpu(),
                  "Adam blocks must be contiguous float32 CPU tensors");
      TORCH_CHECK(t->numel() == params[b].numel(), "a block's tensors must have the same size");
    }
    float* p = params[b].data_ptr<float>();
    float* g = grads[b].data_ptr<float>();
    float* m = exp_avgs[b].data_ptr<float>();
    float* v = exp_avg_sqs[b].data_ptr<float>();
    const int64_t n = params[b].numel() - params[b].numel() % 8;
    constexpr int64_t CHUNK = 16 * 1024;  // values a task: whole lines, so no two threads share one
    const int64_t chunks = (n + CHUNK - 1) / CHUNK;
#pragma omp parallel for schedule(static) if (chunks > 1)
    for (int64_t c = 0; c < chunks; ++c) adam_range(p, g, m, v, c * CHUNK, std::min(n, (c + 1) * CHUNK), k);
  }
}
