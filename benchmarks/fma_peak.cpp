// This machine's float32 FMA peak, the ceiling of the fused float32 MLP
// (objnerf/kernels/csrc/mlp_f32.cpp; docs/performance.md), in the
// widest vectors the compiler targets: 512-bit with AVX-512F, else 256-bit (AVX2 and FMA):
//
//   g++ -O2 -march=native -fopenmp benchmarks/fma_peak.cpp -o build/fma_peak && build/fma_peak
//
// Each thread runs 16 independent chains of vector FMAs (enough to cover an FMA's latency on
// two ports), first one thread alone, then every thread at once; prints vector FMAs a second
// and float32 multiply-adds a second (lanes times vector FMAs).
// Known to undercount on AVX2: 16 accumulators and 2 constants are more than its 16 ymm registers,
// so the compiler spills and the loop times stores (docs/performance.md).
#include <immintrin.h>
#include <omp.h>

#include <chrono>
#include <cstdio>

namespace {

#ifdef __AVX512F__
using Vector = __m512;
constexpr int LANES = 16;
Vector broadcast(float x) { return _mm512_set1_ps(x); }
Vector fmadd(Vector a, Vector b, Vector c) { return _mm512_fmadd_ps(a, b, c); }
float lane_sum(Vector v) { return _mm512_reduce_add_ps(v); }
#else
using Vector = __m256;
constexpr int LANES = 8;
Vector broadcast(float x) { return _mm256_set1_ps(x); }
Vector fmadd(Vector a, Vector b, Vector c) { return _mm256_fmadd_ps(a, b, c); }
float lane_sum(Vector v) {
  alignas(32) float lanes[8];
  _mm256_store_ps(lanes, v);
  float total = 0.0f;
  for (float x : lanes) total += x;
  return total;
}
#endif

constexpr long ITERATIONS = 20000000;  // of 16 FMAs: 3.2e8 a thread, a fraction of a second

// vector FMAs a second on this thread; `sink` keeps the chains from being optimised away
double fmas_per_second(float* sink) {
  Vector chain[16];
  for (int i = 0; i < 16; ++i) chain[i] = broadcast(0.001f * i);
  const Vector a = broadcast(0.9999f), b = broadcast(0.0001f);
  const auto start = std::chrono::steady_clock::now();
  for (long it = 0; it < ITERATIONS; ++it) {
#pragma GCC unroll 16
    for (int i = 0; i < 16; ++i) chain[i] = fmadd(a, chain[i], b);
    __asm__ volatile("" : "+v"(chain[0]));
  }
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  float total = 0.0f;
  for (int i = 0; i < 16; ++i) total += lane_sum(chain[i]);
  *sink = total;
  return 16.0 * ITERATIONS / seconds;
}

}  // namespace

int main() {
  float sink = 0.0f;
  const double one = fmas_per_second(&sink);
  std::printf("%d-bit vectors; one thread: %.3f G vector FMA/s (%.1f G multiply-adds/s)\n", 32 * LANES, one / 1e9,
              LANES * one / 1e9);
  const int threads = omp_get_max_threads();
  double total = 0.0;
#pragma omp parallel reduction(+ : total)
  {
    float mine = 0.0f;
    total += fmas_per_second(&mine);
  }
  std::printf("%d threads at once: %.3f G vector FMA/s in all (%.1f G multiply-adds/s; checksum %.1f)\n", threads,
              total / 1e9, LANES * total / 1e9, sink);
  return 0;
}
