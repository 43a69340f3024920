// Ray marching through the occupancy grid, packed output (nerfacc's layout).
//
// Same definition as objnerf/train/render.py (march_rays_reference): ray r takes steps
// t_k = t_near + (k + offset_r) step for k < max_samples, keeps those with t_k < t_far whose
// position o + t_k d falls in an occupied cell, and returns them ray by ray, in order. The float
// operations are the reference's, one by one (this file is built with -ffp-contract=off), so
// both give the same samples bit for bit.
#include <torch/extension.h>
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
  std::vector<int64_t> start(n_rays + 1, 0);
#pragma omp parallel for schedule(static)
  for (int64_t r = 0; r < n_rays; ++r) {
    int64_t count = 0;
    for (int64_t k = 0; k < m.max_samples; ++k) {
      const float t = m.t_mid(r, k);
      if (!(t < m.t_far[r])) break;  // t grows with k
      count += m.keep(r, t);
    }
    start[r + 1] = count;
  }
  for (int64_t r = 0; r < n_rays; ++r) start[r + 1] += start[r];
  auto ray_indices = torch::empty({start[n_rays]}, torch::kInt64);
  auto t_mid = torch::empty({start[n_rays]}, torch::kFloat32);
  int64_t* ri = ray_indices.data_ptr<int64_t>();
  float* tm = t_mid.data_ptr<float>();
#pragma omp parallel for schedule(static)
  for (int64_t r = 0; r < n_rays; ++r) {
    int64_t out = start[r];
    for (int64_t k = 0; k < m.max_samples; ++k) {
      const float t = m.t_mid(r, k);
      if (!(t < m.t_far[r])) break;
      if (m.keep(r, t)) {
        ri[out] = r;
        tm[out] = t;
        ++out;
      }
    }
  }
  return {ray_indices, t_mid};
}
