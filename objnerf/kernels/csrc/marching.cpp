// Ray marching through the occupancy grid, packed output (nerfacc's layout).
//
// Same definition as objnerf/train/sampling/marching.py (march_rays_reference): ray r takes steps
// t_k = t_near + (k + offset_r) step for k < max_samples, keeps those with t_k < t_far whose
// position o + t_k d falls in an occupied cell, and returns them ray by ray, in order. The float
// operations are the reference's, one by one (this file is built with -ffp-contract=off), so
// both give the same samples bit for bit.
//
// Empty space is skipped without changing that result. When a step lands in an empty block of
// 8^3 cells, the ray's stretch inside that block is found in double precision, shrunk on every
// side by a margin far larger than the float rounding of a position (SkipBounds), and the steps
// whose t falls in it are passed over: each of them would have computed an empty cell of the
// block. Steps near a block's faces are still checked one by one, so a ray grazing a face gets
// the reference's cells however it rounds. (Skipping single empty cells too was slower: most
// such stretches hold two or three steps, fewer than the skip's arithmetic is worth.)

#include <omp.h>
#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

namespace {

// Cells a side of a block whose emptiness lets a ray skip (file comment): about 20 to 40 steps
// of a late training step's ray at once. 8 measured faster than 4 or 16 on the bench's cup.
constexpr int64_t BLOCK = 8;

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
  const uint8_t* block_occupied;  // blocks^3: whether any cell of the block is occupied
  int64_t blocks;                 // a side: ceil(resolution / BLOCK)

  inline float t_mid(int64_t r, int64_t k) const {
    const float offset = offsets != nullptr ? offsets[r] : 0.5f;
    return t_near[r] + (static_cast<float>(k) + offset) * step;
  }

  inline void cell_of(int64_t r, float t, int64_t cell[3]) const {
    for (int a = 0; a < 3; ++a) {
      const float position = origins[3 * r + a] + t * directions[3 * r + a];
      const float unit = (position - lower[a]) / extent[a];
      int64_t c = static_cast<int64_t>(unit * static_cast<float>(resolution));
      cell[a] = c < 0 ? 0 : (c > resolution - 1 ? resolution - 1 : c);
    }
  }

  inline int64_t cell_index(const int64_t cell[3]) const { return cell[0] + resolution * (cell[1] + resolution * cell[2]); }

  inline int64_t block_index(const int64_t cell[3]) const {
    return cell[0] / BLOCK + blocks * (cell[1] / BLOCK + blocks * (cell[2] / BLOCK));
  }
};

// A ray in the grid's cell coordinates, x_a(t) = x0_a + t g_a (x_a = (o_a + t d_a - lower_a) /
// extent_a * resolution, in double), with how far the marcher's float computation of x_a can be
// from it for any t up to the ray's t_far.
struct SkipBounds {
  double x0[3], inverse_g[3], margin[3];
  bool usable;  // false: a ray with a t_far that is not finite is checked step by step

  SkipBounds(const Marcher& m, int64_t r) {
    const double far = std::max(std::fabs(static_cast<double>(m.t_far[r])), std::fabs(static_cast<double>(m.t_near[r])));
    usable = std::isfinite(far);
    constexpr double unit_roundoff = 0x1p-24;
    for (int a = 0; a < 3; ++a) {
      const double o = m.origins[3 * r + a], d = m.directions[3 * r + a];
      const double lower = m.lower[a], extent = m.extent[a], n = static_cast<double>(m.resolution);
      x0[a] = (o - lower) / extent * n;
      const double g = d / extent * n;
      inverse_g[a] = 1.0 / g;  // inf for an axis the ray does not move along
      usable = usable && std::isfinite(x0[a]) && std::isfinite(g);
      // the float x_a is o + t d, minus lower, over extent, times n, each operation rounding by
      // at most unit_roundoff of its result: off by at most u n / extent (5 reach + 3 |lower|)
      // for |t| <= far. The margin is over three times that (about 1e-3 cells for a unit-sized
      // scene and a 64^3 grid over a 0.2 m box); a ray whose margin exceeds a block never skips.
      const double reach = std::fabs(o) + far * std::fabs(d);
      margin[a] = 4.0 * unit_roundoff * (n / extent * (4.0 * reach + 2.0 * std::fabs(lower) + extent) + n) + 1e-9;
    }
  }

  // The last t of the ray's stretch that stays inside cells first[a]..last[a] (each axis) by the
  // margin, if t lies in that stretch; -inf otherwise. The grid's edge cells reach to infinity,
  // as the marcher's clamping makes them.
  double stretch_end(const Marcher& m, double t, const int64_t first[3], const int64_t last[3]) const {
    double begin = -INFINITY, end = INFINITY;
    for (int a = 0; a < 3; ++a) {
      const double lo = first[a] == 0 ? -INFINITY : static_cast<double>(first[a]) + margin[a];
      const double hi = last[a] == m.resolution - 1 ? INFINITY : static_cast<double>(last[a] + 1) - margin[a];
      if (std::isinf(inverse_g[a])) {  // constant along the ray
        if (!(x0[a] >= lo && x0[a] <= hi)) return -INFINITY;
        continue;
      }
      double enter = (lo - x0[a]) * inverse_g[a], leave = (hi - x0[a]) * inverse_g[a];
      if (enter > leave) std::swap(enter, leave);
      begin = std::max(begin, enter);
      end = std::min(end, leave);
    }
    return begin <= t && t <= end ? end : -INFINITY;
  }
};

// The last step k' >= k of ray r whose t_mid(k') is at most `end` (steps are non-decreasing in t).
int64_t last_step_before(const Marcher& m, int64_t r, int64_t k, double end) {
  const double offset = m.offsets != nullptr ? m.offsets[r] : 0.5;
  const double estimate = std::floor((end - static_cast<double>(m.t_near[r])) / m.step - offset);
  int64_t last = estimate < static_cast<double>(k) ? k
                 : (estimate > static_cast<double>(m.max_samples - 1) ? m.max_samples - 1 : static_cast<int64_t>(estimate));
  while (last > k && !(static_cast<double>(m.t_mid(r, last)) <= end)) --last;
  while (last + 1 < m.max_samples && static_cast<double>(m.t_mid(r, last + 1)) <= end) ++last;
  return last;
}

// Ray r's samples, appended to rays and ts. A step in an empty block passes over the steps after
// it that stay in the block's safe interior (file comment).
void march_ray(const Marcher& m, int64_t r, std::vector<int64_t>& rays, std::vector<float>& ts) {
  const float far = m.t_far[r];
  if (m.occupied == nullptr) {
    for (int64_t k = 0; k < m.max_samples; ++k) {
      const float t = m.t_mid(r, k);
      if (!(t < far)) break;  // t grows with k
      rays.push_back(r);
      ts.push_back(t);
    }
    return;
  }
  const SkipBounds bounds(m, r);
  for (int64_t k = 0; k < m.max_samples; ++k) {
    const float t = m.t_mid(r, k);
    if (!(t < far)) break;
    int64_t cell[3];
    m.cell_of(r, t, cell);
    if (m.occupied[m.cell_index(cell)]) {
      rays.push_back(r);
      ts.push_back(t);
      continue;
    }
    if (!bounds.usable || m.block_occupied[m.block_index(cell)]) continue;
    int64_t first[3], last[3];
    for (int a = 0; a < 3; ++a) {
      first[a] = cell[a] / BLOCK * BLOCK;
      last[a] = std::min(first[a] + BLOCK - 1, m.resolution - 1);
    }
    const double end = bounds.stretch_end(m, t, first, last);
    if (end > static_cast<double>(t)) k = last_step_before(m, r, k, end);
  }
}

// Whether each BLOCK^3 block of the grid holds an occupied cell (blocks^3, x fastest).
std::vector<uint8_t> occupied_blocks(const bool* occupied, int64_t resolution, int64_t blocks) {
  std::vector<uint8_t> out(blocks * blocks * blocks, 0);
#pragma omp parallel for schedule(static)
  for (int64_t bz = 0; bz < blocks; ++bz) {  // a thread owns whole z-slabs of blocks: no races
    for (int64_t z = bz * BLOCK; z < std::min((bz + 1) * BLOCK, resolution); ++z) {
      for (int64_t y = 0; y < resolution; ++y) {
        const bool* row = occupied + resolution * (y + resolution * z);
        uint8_t* block_row = out.data() + blocks * (y / BLOCK + blocks * bz);
        for (int64_t x = 0; x < resolution; ++x) block_row[x / BLOCK] |= static_cast<uint8_t>(row[x]);
      }
    }
  }
  return out;
}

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
  const int64_t blocks = (resolution + BLOCK - 1) / BLOCK;
  const std::vector<uint8_t> block_occupied =
      occupied_c.numel() ? occupied_blocks(occupied_c.data_ptr<bool>(), resolution, blocks) : std::vector<uint8_t>();
  Marcher m{origins.data_ptr<float>(), directions.data_ptr<float>(), t_near.data_ptr<float>(), t_far.data_ptr<float>(),
            offsets_c.numel() ? offsets_c.data_ptr<float>() : nullptr,
            occupied_c.numel() ? occupied_c.data_ptr<bool>() : nullptr, static_cast<float>(step), max_samples, {}, {}, resolution,
            block_occupied.data(), blocks};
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
    for (int64_t r = n_rays * id / n_threads; r < n_rays * (id + 1) / n_threads; ++r) {
      march_ray(m, r, block_rays[id], block_t[id]);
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
