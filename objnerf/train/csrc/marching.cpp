// Ray marching through the occupancy grid, packed output (nerfacc's layout).
//
// Same definition as objnerf/train/render.py (march_rays_reference): ray r takes steps
// t_k = t_near + (k + offset_r) step for k < max_samples, keeps those with t_k < t_far whose
// position o + t_k d falls in an occupied cell, and returns them ray by ray, in order. The float
// operations are the reference's, one by one (this file is built with -ffp-contract=off), so
// both give the same samples bit for bit.
#include <omp.h>
#include <torch/extension.h>

#include <algorithm>
#include <cstdint>
#include <vector>

namespace {

struct Marcher {
  const float* origins;
  const float* directions;
  const float* t_near;
  const float* t_far;
  const float* offsets;  // nullptr: 0.5 for every ray
  const bool* occupied;  // nullptr: every cell occupied
  float step;
  int64_t max_samples;
  float lower[3], extent[3];
  int64_t resolution;

  inline float t_mid(int64_t r, int64_t k) const {
    const float offset = offsets != nullptr ? offsets[r] : 0.5f;
    return t_near[r] + (static_cast<float>(k) + offset) * step;
  }

  inline bool keep(int64_t r, float t) const {
    if (!(t < t_far[r])) return false;
    if (occupied == nullptr) return true;
    int64_t cell[3];
    for (int a = 0; a < 3; ++a) {
      const float position = origins[3 * r + a] + t * directions[3 * r + a];
      const float unit = (position - lower[a]) / extent[a];
      int64_t c = static_cast<int64_t>(unit * static_cast<float>(resolution));
      cell[a] = c < 0 ? 0 : (c > resolution - 1 ? resolution - 1 : c);
    }
    return occupied[cell[0] + resolution * (cell[1] + resolution * cell[2])];
  }
};

}  // namespace

// Returns (ray_indices int64 S, t_mid float S).
std::vector<torch::Tensor> march(torch::Tensor origins, torch::Tensor directions, torch::Tensor t_near, torch::Tensor t_far,
                                 torch::Tensor offsets, double step, int64_t max_samples, torch::Tensor occupied,
                                 torch::Tensor aabb, int64_t resolution) {
  const int64_t n_rays = origins.size(0);
  for (const auto& t : {origins, directions, t_near, t_far, offsets, occupied, aabb}) {
    TORCH_CHECK(t.device().is_cpu(), "march: CPU tensors only");
  }
  TORCH_CHECK(origins.dim() == 2 && origins.size(1) == 3 && directions.sizes() == origins.sizes(),
              "march: origins and directions must both be N x 3");
  TORCH_CHECK(t_near.dim() == 1 && t_near.size(0) == n_rays && t_far.sizes() == t_near.sizes(),
              "march: t_near and t_far must have one entry per ray");
  TORCH_CHECK(offsets.numel() == 0 || (offsets.dim() == 1 && offsets.size(0) == n_rays),
              "march: offsets must be empty or have one entry per ray");
  for (const auto& t : {origins, directions, t_near, t_far, aabb}) {
    TORCH_CHECK(t.scalar_type() == torch::kFloat32, "march: float32 inputs");
  }
  TORCH_CHECK(offsets.numel() == 0 || offsets.scalar_type() == torch::kFloat32, "march: float32 offsets");
  TORCH_CHECK(origins.is_contiguous() && directions.is_contiguous() && t_near.is_contiguous() && t_far.is_contiguous(),
              "march: contiguous inputs");
  TORCH_CHECK(resolution >= 1 && max_samples >= 0 && step > 0, "march: need resolution >= 1, max_samples >= 0, step > 0");
  TORCH_CHECK(occupied.numel() == 0 || (occupied.scalar_type() == torch::kBool && occupied.numel() == resolution * resolution * resolution),
              "march: the occupancy grid must be empty (all occupied) or hold resolution^3 bools");
  TORCH_CHECK(aabb.numel() == 6, "march: aabb must be 2 x 3");
  // named, so that the data they point to outlives the marcher (a temporary's would not)
  const auto box = aabb.contiguous();
  const auto offsets_c = offsets.contiguous();
  const auto occupied_c = occupied.contiguous();
  Marcher m{origins.data_ptr<float>(), directions.data_ptr<float>(), t_near.data_ptr<float>(), t_far.data_ptr<float>(),
            offsets_c.numel() ? offsets_c.data_ptr<float>() : nullptr,
            occupied_c.numel() ? occupied_c.data_ptr<bool>() : nullptr, static_cast<float>(step), max_samples, {}, {}, resolution};
  const float* b = box.data_ptr<float>();
  for (int a = 0; a < 3; ++a) {
    m.lower[a] = b[a];
    m.extent[a] = b[3 + a] - b[a];
  }
  // One pass: each thread marches a contiguous block of rays into its own buffers, which are
  // then concatenated in block order (packed, as two passes, count then write, would give; the
  // single pass halves the marching, about 2 ms of a late training step here).
  const int max_threads = omp_get_max_threads();
  std::vector<std::vector<int64_t>> block_rays(max_threads);
  std::vector<std::vector<float>> block_t(max_threads);
#pragma omp parallel num_threads(max_threads)
  {
    const int64_t id = omp_get_thread_num(), n_threads = omp_get_num_threads();
    std::vector<int64_t>& rays = block_rays[id];
    std::vector<float>& ts = block_t[id];
    for (int64_t r = n_rays * id / n_threads; r < n_rays * (id + 1) / n_threads; ++r) {
      for (int64_t k = 0; k < m.max_samples; ++k) {
        const float t = m.t_mid(r, k);
        if (!(t < m.t_far[r])) break;  // t grows with k
        if (m.keep(r, t)) {
          rays.push_back(r);
          ts.push_back(t);
        }
      }
    }
  }
  std::vector<int64_t> start(max_threads + 1, 0);
  for (int i = 0; i < max_threads; ++i) start[i + 1] = start[i] + static_cast<int64_t>(block_rays[i].size());
  auto ray_indices = torch::empty({start[max_threads]}, torch::kInt64);
  auto t_mid = torch::empty({start[max_threads]}, torch::kFloat32);
  int64_t* ri = ray_indices.data_ptr<int64_t>();
  float* tm = t_mid.data_ptr<float>();
#pragma omp parallel for schedule(static)
  for (int i = 0; i < max_threads; ++i) {
    std::copy(block_rays[i].begin(), block_rays[i].end(), ri + start[i]);
    std::copy(block_t[i].begin(), block_t[i].end(), tm + start[i]);
  }
  return {ray_indices, t_mid};
}
