// The machine's ceilings for the bench (probes.h): float32 vector-FMA rate and copy bandwidth.
#include <torch/extension.h>

#include <vector>

#include "probes.h"

std::vector<double> fma_peak(int64_t threads, int64_t iterations) {
  return probes::fma_peak(static_cast<int>(threads), static_cast<long>(iterations));
}

double copy_bandwidth(int64_t bytes, int64_t threads, int64_t repeats) {
  return probes::copy_bandwidth(static_cast<long>(bytes), static_cast<int>(threads), static_cast<int>(repeats));
}
