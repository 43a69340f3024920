// Fused CPU hash encoding (Instant-NGP), forward and backward, with OpenMP.
//
// Same definition as objnerf/train/encoding.py (the reference): for each level, the point's
// cell is clamp(floor(x N), 0, N - 1), its 8 corners index the level's table directly
// (dense levels) or through the spatial hash, and the features are blended trilinearly.
//
// What made it fast here (measured on 2 cores, see the README):
// - In the backward, threads split the *levels*: each level has its own table, so the backward
//   scatters gradients without atomics (2.4x faster than point-parallel atomic adds), and a
//   thread works in one table at a time. It works in level-major order (L x N x F), the upstream
//   gradient transposed first: writing N x (L F) rows level by level made both threads write
//   into the same cache lines (2.5x slower).
// - In the forward, threads split the *points* in chunks that go through every level, writing
//   the N x (L F) rows directly (no transpose; 3 to 13 % faster than levels split and a transpose,
//   the same values to the bit: docs/performance.md, fourth round).
// - Corners are prefetched a few points ahead (for_each_cell).
// - Indices are computed in 32 bits: T is a power of two no larger than 2^24, and the low 32
//   bits of a product depend only on the low 32 bits of its factors, so (h mod T) is exact.
#include <torch/extension.h>
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

namespace {

constexpr uint32_t PRIME_Y = 2654435761u;
constexpr uint32_t PRIME_Z = 805459861u;

struct Level {
  uint32_t resolution;
  bool dense;
};

struct Cell {
  uint32_t index[8];
  float weight[8];
  float frac[3];
};

inline void locate(const float* x, const Level& level, uint32_t table_mask, Cell& cell) {
  uint32_t base[3];
  const float top = static_cast<float>(level.resolution - 1);
  for (int a = 0; a < 3; ++a) {
    const float scaled = x[a] * static_cast<float>(level.resolution);
    const float lower = std::min(std::max(std::floor(scaled), 0.0f), top);
    base[a] = static_cast<uint32_t>(lower);
    cell.frac[a] = scaled - lower;
  }
  const uint32_t side = level.resolution + 1;
  for (int c = 0; c < 8; ++c) {
    const uint32_t i = base[0] + (c & 1), j = base[1] + ((c >> 1) & 1), k = base[2] + ((c >> 2) & 1);
    cell.index[c] = level.dense ? i + side * (j + side * k) : (i ^ (j * PRIME_Y) ^ (k * PRIME_Z)) & table_mask;
    const float wx = (c & 1) ? cell.frac[0] : 1.0f - cell.frac[0];
    const float wy = ((c >> 1) & 1) ? cell.frac[1] : 1.0f - cell.frac[1];
    const float wz = ((c >> 2) & 1) ? cell.frac[2] : 1.0f - cell.frac[2];
    cell.weight[c] = (wx * wy) * wz;
  }
}

std::vector<Level> make_levels(const std::vector<int64_t>& resolutions, const std::vector<bool>& dense) {
  TORCH_CHECK(resolutions.size() == dense.size(), "one dense flag per level");
  std::vector<Level> levels;
  for (size_t l = 0; l < resolutions.size(); ++l) levels.push_back({static_cast<uint32_t>(resolutions[l]), dense[l]});
  return levels;
}

void check_inputs(const torch::Tensor& points, const torch::Tensor& tables, size_t n_levels) {
  TORCH_CHECK(points.device().is_cpu() && tables.device().is_cpu(), "fused hash grid: CPU tensors only");
  TORCH_CHECK(points.scalar_type() == torch::kFloat32 && tables.scalar_type() == torch::kFloat32, "fused hash grid: float32 only");
  TORCH_CHECK(points.dim() == 2 && points.size(1) == 3 && points.is_contiguous(), "points must be contiguous N x 3");
  TORCH_CHECK(tables.dim() == 3 && tables.is_contiguous(), "tables must be contiguous L x T x F");
  TORCH_CHECK(static_cast<size_t>(tables.size(0)) == n_levels, "one resolution per table");
  const int64_t t = tables.size(1);
  TORCH_CHECK(t > 0 && t <= (int64_t{1} << 24) && (t & (t - 1)) == 0, "the table size must be a power of two, at most 2^24");
}

// Calls visit(p, cell) for every point p in order, having located point p + AHEAD already and
// prefetched its corners' entries of `prefetch_base` (rows of f floats): the tables are far
// larger than L2, and fetching ahead hides most of the latency (1.4x on the forward here).
constexpr int64_t AHEAD = 8;

template <typename Visit>
void for_each_cell(const float* x, int64_t n, const Level& level, uint32_t mask, const float* prefetch_base,
                   int64_t f, Visit&& visit) {
  Cell ring[AHEAD];
  for (int64_t p = 0; p < std::min(AHEAD, n); ++p) locate(x + 3 * p, level, mask, ring[p]);
  for (int64_t p = 0; p < n; ++p) {
    const Cell cell = ring[p % AHEAD];
    if (p + AHEAD < n) {
      Cell& next = ring[p % AHEAD];
      locate(x + 3 * (p + AHEAD), level, mask, next);
      // corners c and c + 1 differ in x only, which the hash keeps in neighbouring entries
      for (int c = 0; c < 8; c += 2) __builtin_prefetch(prefetch_base + static_cast<int64_t>(next.index[c]) * f);
    }
    visit(p, cell);
  }
}

// F is a template parameter so that the common F = 2 unrolls; F = 0 means "read it at run time".
// Writes y as N x (L F) rows. Threads split the points in chunks, each chunk going through every
// level while its rows (CHUNK x L F floats, 256 KB) stay in L2; so no two threads write one line,
// and no transpose is needed afterwards (splitting the levels instead, as the backward must,
// wrote level-major and transposed: a pass over the output more).
constexpr int64_t CHUNK = 2048;

template <int F>
void forward_impl(const float* x, const float* table, float* y, int64_t n, const std::vector<Level>& levels,
                  int64_t table_size, int64_t f_runtime) {
  const int64_t f = F > 0 ? F : f_runtime;
  const int64_t n_levels = static_cast<int64_t>(levels.size());
  const int64_t width = n_levels * f;
  const uint32_t mask = static_cast<uint32_t>(table_size - 1);
  const int64_t n_chunks = (n + CHUNK - 1) / CHUNK;
#pragma omp parallel for schedule(dynamic, 1)
  for (int64_t chunk = 0; chunk < n_chunks; ++chunk) {
    const int64_t first = chunk * CHUNK, count = std::min(CHUNK, n - first);
    for (int64_t l = 0; l < n_levels; ++l) {
      const float* level_table = table + l * table_size * f;
      float* out = y + first * width + l * f;
      for_each_cell(x + 3 * first, count, levels[l], mask, level_table, f, [&](int64_t p, const Cell& cell) {
        float* target = out + p * width;
        for (int64_t k = 0; k < f; ++k) target[k] = 0.0f;
        for (int c = 0; c < 8; ++c) {
          const float* entry = level_table + static_cast<int64_t>(cell.index[c]) * f;
          for (int64_t k = 0; k < f; ++k) target[k] += cell.weight[c] * entry[k];
        }
      });
    }
  }
}

// g_level_major: the upstream gradient as L x N x F.
template <int F>
void backward_impl(const float* x, const float* g_level_major, const float* table, float* grad_table, float* grad_points_by_level,
                   int64_t n, const std::vector<Level>& levels, int64_t table_size, int64_t f_runtime) {
  const int64_t f = F > 0 ? F : f_runtime;
  const int64_t n_levels = static_cast<int64_t>(levels.size());
  const uint32_t mask = static_cast<uint32_t>(table_size - 1);
#pragma omp parallel for schedule(dynamic, 1)
  for (int64_t l = 0; l < n_levels; ++l) {
    float* level_grad = grad_table + l * table_size * f;
    std::memset(level_grad, 0, sizeof(float) * table_size * f);  // zeroed by the thread that fills it
    const float* level_table = table + l * table_size * f;
    const float* upstream_level = g_level_major + l * n * f;
    float* gp = grad_points_by_level != nullptr ? grad_points_by_level + l * n * 3 : nullptr;
    const float resolution = static_cast<float>(levels[l].resolution);
    for_each_cell(x, n, levels[l], mask, level_grad, f, [&](int64_t p, const Cell& cell) {
      const float* upstream = upstream_level + p * f;
      for (int c = 0; c < 8; ++c) {
        float* entry = level_grad + static_cast<int64_t>(cell.index[c]) * f;
        for (int64_t k = 0; k < f; ++k) entry[k] += cell.weight[c] * upstream[k];
      }
      if (gp == nullptr) return;
      // d/dx_a sum_c w_c <f_c, g> with dw_c/dfrac_a = (+-1) prod_{b != a} w_b and dfrac_a/dx_a = N
      float dot[8];
      for (int c = 0; c < 8; ++c) {
        const float* entry = level_table + static_cast<int64_t>(cell.index[c]) * f;
        dot[c] = 0.0f;
        for (int64_t k = 0; k < f; ++k) dot[c] += entry[k] * upstream[k];
      }
      for (int a = 0; a < 3; ++a) {
        float total = 0.0f;
        for (int c = 0; c < 8; ++c) {
          float partial = ((c >> a) & 1) ? 1.0f : -1.0f;
          for (int b = 0; b < 3; ++b) {
            if (b != a) partial *= ((c >> b) & 1) ? cell.frac[b] : 1.0f - cell.frac[b];
          }
          total += partial * dot[c];
        }
        gp[3 * p + a] = total * resolution;
      }
    });
  }
}

// Row-major N x (L F) -> level-major L x N x F (the backward's upstream gradient). torch's
// generic strided copy took 6 to 9 ms for one such transpose of 100k points here; this takes
// about 2.
void rows_to_level_major(const float* rows, float* level_major, int64_t n, int64_t n_levels, int64_t f) {
#pragma omp parallel for schedule(static)
  for (int64_t p = 0; p < n; ++p) {
    for (int64_t l = 0; l < n_levels; ++l) {
      for (int64_t k = 0; k < f; ++k) level_major[(l * n + p) * f + k] = rows[(p * n_levels + l) * f + k];
    }
  }
}

}  // namespace

torch::Tensor hashgrid_forward(torch::Tensor points, torch::Tensor tables, std::vector<int64_t> resolutions,
                               std::vector<bool> dense) {
  check_inputs(points, tables, resolutions.size());
  const auto levels = make_levels(resolutions, dense);
  const int64_t n = points.size(0), table_size = tables.size(1), f = tables.size(2);
  const int64_t n_levels = static_cast<int64_t>(levels.size());
  auto rows = torch::empty({n, n_levels * f}, points.options());
  if (f == 2) {
    forward_impl<2>(points.data_ptr<float>(), tables.data_ptr<float>(), rows.data_ptr<float>(), n, levels, table_size, f);
  } else {
    forward_impl<0>(points.data_ptr<float>(), tables.data_ptr<float>(), rows.data_ptr<float>(), n, levels, table_size, f);
  }
  return rows;
}

// Returns (grad_tables, grad_points); grad_points is empty unless want_point_grad.
std::vector<torch::Tensor> hashgrid_backward(torch::Tensor grad_out, torch::Tensor points, torch::Tensor tables,
                                             std::vector<int64_t> resolutions, std::vector<bool> dense,
                                             bool want_point_grad) {
  check_inputs(points, tables, resolutions.size());
  const auto levels = make_levels(resolutions, dense);
  const int64_t n = points.size(0), n_levels = tables.size(0), table_size = tables.size(1), f = tables.size(2);
  TORCH_CHECK(grad_out.dim() == 2 && grad_out.size(0) == n && grad_out.size(1) == n_levels * f, "grad_out must be N x (L F)");
  TORCH_CHECK(grad_out.scalar_type() == torch::kFloat32, "grad_out must be float32");
  grad_out = grad_out.contiguous();
  // N x L x F -> L x N x F, one contiguous stream per level
  auto level_major = torch::empty({n_levels, n, f}, grad_out.options());
  rows_to_level_major(grad_out.data_ptr<float>(), level_major.data_ptr<float>(), n, n_levels, f);
  auto grad_tables = torch::empty_like(tables);
  auto point_grad_by_level = want_point_grad ? torch::empty({n_levels, n, 3}, points.options()) : torch::Tensor();
  float* gpl = want_point_grad ? point_grad_by_level.data_ptr<float>() : nullptr;
  if (f == 2) {
    backward_impl<2>(points.data_ptr<float>(), level_major.data_ptr<float>(), tables.data_ptr<float>(), grad_tables.data_ptr<float>(),
                     gpl, n, levels, table_size, f);
  } else {
    backward_impl<0>(points.data_ptr<float>(), level_major.data_ptr<float>(), tables.data_ptr<float>(), grad_tables.data_ptr<float>(),
                     gpl, n, levels, table_size, f);
  }
  return {grad_tables, want_point_grad ? point_grad_by_level.sum(0) : torch::Tensor()};
}
