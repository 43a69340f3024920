// This machine's AVX-512 float32 FMA peak, the ceiling of the fused float32 MLP
// (objnerf/train/csrc/mlp_f32.cpp; docs/performance.md, tenth round):
//
//   g++ -O2 -march=native -fopenmp tools/fma_peak.cpp -o /tmp/fma_peak && /tmp/fma_peak
//
// Each thread runs 16 independent chains of 512-bit FMAs (enough to cover an FMA's latency on
// two ports), first one thread alone, then every thread at once; prints vector FMAs a second.
// The kernel's own rate is its vector FMAs over its time (tools/mlp_paths.py kernels).
#include <immintrin.h>
#include <omp.h>

#include <chrono>
#include <cstdio>

namespace {

constexpr long ITERATIONS = 20000000;  // of 16 FMAs: 3.2e8 a thread, a fraction of a second

// vector FMAs a second on this thread; `sink` keeps the chains from being optimised away
double fmas_per_second(float* sink) {
  __m512 chain[16];
  for (int i = 0; i < 16; ++i) chain[i] = _mm512_set1_ps(0.001f * i);
  const __m512 a = _mm512_set1_ps(0.9999f), b = _mm512_set1_ps(0.0001f);
  const auto start = std::chrono::steady_clock::now();
  for (long it = 0; it < ITERATIONS; ++it) {
#pragma GCC unroll 16
    for (int i = 0; i < 16; ++i) chain[i] = _mm512_fmadd_ps(a, chain[i], b);
    __asm__ volatile("" : "+v"(chain[0]));
  }
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  float total = 0.0f;
  for (int i = 0; i < 16; ++i) total += _mm512_reduce_add_ps(chain[i]);
  *sink = total;
  return 16.0 * ITERATIONS / seconds;
}

}  // namespace

int main() {
  float sink = 0.0f;
  std::printf("one thread: %.3f G vector FMA/s\n", fmas_per_second(&sink) / 1e9);
  const int threads = omp_get_max_threads();
  double total = 0.0;
#pragma omp parallel reduction(+ : total)
  {
    float mine = 0.0f;
    total += fmas_per_second(&mine);
  }
  std::printf("%d threads at once: %.3f G vector FMA/s in all (checksum %.1f)\n", threads, total / 1e9, sink);
  return 0;
}
