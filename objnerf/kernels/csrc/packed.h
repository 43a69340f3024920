// Packed samples (nerfacc's layout, objnerf/train/volrend.py): a flat list of samples, ray by ray,
// each with the index of its ray. What the kernels over them share (csrc/compositing.cpp,
// csrc/termination.cpp).
#pragma once
#include <torch/extension.h>
#include <cstdint>
#include <vector>

namespace objnerf_packed {

// starts[r] .. starts[r + 1]: the samples of ray r, from ray_indices (S int64, contiguous,
// non-decreasing, each in [0, n_rays); checked).
inline std::vector<int64_t> ray_starts(const torch::Tensor& ray_indices, int64_t n_rays) {
  TORCH_CHECK(ray_indices.dim() == 1 && ray_indices.scalar_type() == torch::kInt64 && ray_indices.is_contiguous(),
              "ray_indices must be contiguous S int64");
  const int64_t n = ray_indices.size(0);
  const int64_t* ray = ray_indices.data_ptr<int64_t>();
  std::vector<int64_t> starts(n_rays + 1, n);
  int64_t r = 0;
  for (int64_t i = 0; i < n; ++i) {
    TORCH_CHECK(ray[i] >= 0 && ray[i] < n_rays, "ray_indices out of range");
    TORCH_CHECK(i == 0 || ray[i] >= ray[i - 1], "ray_indices must be non-decreasing");
    while (r <= ray[i]) starts[r++] = i;
  }
  return starts;
}

}  // namespace objnerf_packed
