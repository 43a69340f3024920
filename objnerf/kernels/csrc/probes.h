// Two ceilings of this machine that the bench sets its figures beside (docs/performance.md):
// the float32 vector-FMA rate and the memory copy bandwidth, in the vectors and threads the
// kernels use. No torch here, so that the probe can be compiled and read on its own:
//
//   g++ -O3 -march=native -fopenmp -S -o - objnerf/kernels/csrc/probes.h -x c++ | less
#pragma once
#include <immintrin.h>
#include <omp.h>
#include <time.h>

#include <chrono>
#include <cstring>
#include <vector>

namespace probes {

inline double thread_cpu_seconds() {  // a busy machine slows the wall clock, not this
  timespec now;
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &now);
  return static_cast<double>(now.tv_sec) + 1e-9 * static_cast<double>(now.tv_nsec);
}

#ifdef __AVX512F__
using Vector = __m512;
constexpr int LANES = 16;
inline Vector broadcast(float x) { return _mm512_set1_ps(x); }
inline Vector fmadd(Vector a, Vector b, Vector c) { return _mm512_fmadd_ps(a, b, c); }
inline Vector add(Vector a, Vector b) { return _mm512_add_ps(a, b); }
inline float lane_sum(Vector v) { return _mm512_reduce_add_ps(v); }
#else
using Vector = __m256;
constexpr int LANES = 8;
inline Vector broadcast(float x) { return _mm256_set1_ps(x); }
inline Vector fmadd(Vector a, Vector b, Vector c) { return _mm256_fmadd_ps(a, b, c); }
inline Vector add(Vector a, Vector b) { return _mm256_add_ps(a, b); }
inline float lane_sum(Vector v) {
  alignas(32) float lanes[8];
  _mm256_store_ps(lanes, v);
  float total = 0.0f;
  for (float x : lanes) total += x;
  return total;
}
#endif

// Vector FMAs a second of this thread's CPU time. Twelve independent chains: a core with two
// FMA pipes of 4 cycles' latency needs 8 in flight, and 12 chains plus the 2 constants fit in
// AVX2's 16 ymm registers, so nothing is spilled (the loop is 12 FMAs, a compare and a branch).
inline double fma_rate(long iterations, float* sink) {
  Vector c0 = broadcast(0.00f), c1 = broadcast(0.01f), c2 = broadcast(0.02f), c3 = broadcast(0.03f);
  Vector c4 = broadcast(0.04f), c5 = broadcast(0.05f), c6 = broadcast(0.06f), c7 = broadcast(0.07f);
  Vector c8 = broadcast(0.08f), c9 = broadcast(0.09f), c10 = broadcast(0.10f), c11 = broadcast(0.11f);
  const Vector a = broadcast(0.9999f), b = broadcast(0.0001f);
  const double start = thread_cpu_seconds();
  for (long it = 0; it < iterations; ++it) {
    c0 = fmadd(a, c0, b); c1 = fmadd(a, c1, b); c2 = fmadd(a, c2, b); c3 = fmadd(a, c3, b);
    c4 = fmadd(a, c4, b); c5 = fmadd(a, c5, b); c6 = fmadd(a, c6, b); c7 = fmadd(a, c7, b);
    c8 = fmadd(a, c8, b); c9 = fmadd(a, c9, b); c10 = fmadd(a, c10, b); c11 = fmadd(a, c11, b);
  }
  const double seconds = thread_cpu_seconds() - start;
  *sink = lane_sum(add(add(add(c0, c1), add(c2, c3)), add(add(c4, c5), add(c6, c7)))) +
          lane_sum(add(add(c8, c9), add(c10, c11)));
  return 12.0 * static_cast<double>(iterations) / seconds;
}

// {lanes per vector, one thread's vector FMAs a second, the sum over `threads` threads running
// at once}, each from thread CPU time.
inline std::vector<double> fma_peak(int threads, long iterations) {
  float sink = 0.0f;
  const double one = fma_rate(iterations, &sink);
  double all = 0.0;
#pragma omp parallel num_threads(threads) reduction(+ : all)
  {
    float mine = 0.0f;
    all += fma_rate(iterations, &mine);
    if (mine == 12345.678f) all += 1e-300;  // keeps the chains alive
  }
  if (sink == 12345.678f) all += 1e-300;
  return {static_cast<double>(LANES), one, all};
}

// Bytes moved a second (each byte read once and written once counts twice), copying a buffer
// of `bytes` in `threads` contiguous parts at once: the best wall-clock time of `repeats`.
inline double copy_bandwidth(long bytes, int threads, int repeats) {
  std::vector<char> source(bytes, 1), target(bytes, 0);
  double best = 1e30;
  for (int r = 0; r < repeats; ++r) {
    const auto start = std::chrono::steady_clock::now();
#pragma omp parallel num_threads(threads)
    {
      const long part = (bytes + omp_get_num_threads() - 1) / omp_get_num_threads();
      const long begin = part * omp_get_thread_num();
      const long end = begin + part < bytes ? begin + part : bytes;
      if (begin < end) std::memcpy(target.data() + begin, source.data() + begin, end - begin);
    }
    const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    best = seconds < best ? seconds : best;
    source[r % bytes] = static_cast<char>(target[(r * 7919) % bytes] + 1);  // each copy is needed
  }
  return 2.0 * static_cast<double>(bytes) / best;
}

}  // namespace probes
