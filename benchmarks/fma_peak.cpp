// This machine's float32 FMA peak and copy bandwidth, the ceilings of docs/performance.md, as a
// program of its own (the bench measures the same probe, objnerf/kernels/csrc/probes.h, in its run):
//
//   g++ -O3 -march=native -fopenmp benchmarks/fma_peak.cpp -o build/fma_peak && build/fma_peak
//
// Twelve independent FMA chains per thread, in registers (no spills: read the loop with -S), timed
// by each thread's CPU time, so that other jobs on the cores do not count against the peak.
// Prints vector FMAs a second, float32 multiply-adds a second (lanes times vector FMAs), the clock
// they imply at two vector FMAs a cycle, and the copy bandwidth of a 256 MB buffer.
#include <omp.h>

#include <cstdio>

#include "../objnerf/kernels/csrc/probes.h"

int main() {
  const int threads = omp_get_max_threads();
  const std::vector<double> peak = probes::fma_peak(threads, 200000000L);
  const double lanes = peak[0], one = peak[1], all = peak[2];
  std::printf("%d-bit vectors; one thread: %.3f G vector FMA/s (%.1f G multiply-adds/s; %.2f GHz at 2 FMAs a cycle)\n",
              static_cast<int>(32 * lanes), one / 1e9, lanes * one / 1e9, one / 2e9);
  std::printf("%d threads at once: %.3f G vector FMA/s in all (%.1f G multiply-adds/s)\n", threads, all / 1e9,
              lanes * all / 1e9);
  std::printf("copy bandwidth, %d threads, 256 MB: %.1f GB/s\n", threads,
              probes::copy_bandwidth(256L << 20, threads, 5) / 1e9);
  return 0;
}
