// Fused CPU hash encoding (Instant-NGP), forward and backward, with OpenMP.
//
// Same definition as objnerf/train/encoding.py (the reference): for each level, the point's
// cell is clamp(floor(x N), 0, N - 1), its 8 corners index the level's table directly
// (dense levels) or through the spatial hash, and the features are blended trilinearly.
//
// What made it fast here (measured on 2 cores, see the README):
// - Threads split the *levels*: each level has its own table, so the backward scatters
//   gradients without atomics (2.4x faster than point-parallel atomic adds), and a thread works
//   in one table at a time.
// - Both passes work in level-major order (L x N x F): the forward writes it and transposes once
//   at the end, the backward transposes the upstream gradient first. Writing N x (L F) rows
//   level by level made both threads write into the same cache lines (2.5x slower forward).
// - Corners are prefetched a few points ahead (for_each_cell).
// - Indices are computed in 32 bits: T is a power of two no larger than 2^24, and the low 32
//   bits of a product depend only on the low 32 bits of its factors, so (h mod T) is exact.
#include <torch/extension.h>
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>
#ifdef __AVX512F__
#include <immintrin.h>
#endif

namespace {

constexpr uint32_t PRIME_Y = 2654435761u;
constexpr uint32_t PRIME_Z = 805459861u;
// floats in one 64-byte cache line: the lazy Adam step's unit of work
constexpr int64_t LINE = 16;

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
// Writes y as L x N x F (level-major: one contiguous stream per thread).
template <int F>
void forward_impl(const float* x, const float* table, float* y, int64_t n, const std::vector<Level>& levels,
                  int64_t table_size, int64_t f_runtime) {
  const int64_t f = F > 0 ? F : f_runtime;
  const int64_t n_levels = static_cast<int64_t>(levels.size());
  const uint32_t mask = static_cast<uint32_t>(table_size - 1);
#pragma omp parallel for schedule(dynamic, 1)
  for (int64_t l = 0; l < n_levels; ++l) {
    const float* level_table = table + l * table_size * f;
    float* out = y + l * n * f;
    for_each_cell(x, n, levels[l], mask, level_table, f, [&](int64_t p, const Cell& cell) {
      float* target = out + p * f;
      for (int64_t k = 0; k < f; ++k) target[k] = 0.0f;
      for (int c = 0; c < 8; ++c) {
        const float* entry = level_table + static_cast<int64_t>(cell.index[c]) * f;
        for (int64_t k = 0; k < f; ++k) target[k] += cell.weight[c] * entry[k];
      }
    });
  }
}

// g_level_major: the upstream gradient as L x N x F.
// line_marks == nullptr: grad_table is overwritten. Otherwise the gradient is added to grad_table
// and every LINE of it that a point touches is marked in line_marks (see lazy_adam_step).
template <int F>
void backward_impl(const float* x, const float* g_level_major, const float* table, float* grad_table, float* grad_points_by_level,
                   uint8_t* line_marks, int64_t n, const std::vector<Level>& levels, int64_t table_size, int64_t f_runtime) {
  const int64_t f = F > 0 ? F : f_runtime;
  const int64_t n_levels = static_cast<int64_t>(levels.size());
  const uint32_t mask = static_cast<uint32_t>(table_size - 1);
#pragma omp parallel for schedule(dynamic, 1)
  for (int64_t l = 0; l < n_levels; ++l) {
    float* level_grad = grad_table + l * table_size * f;
    if (line_marks == nullptr) std::memset(level_grad, 0, sizeof(float) * table_size * f);  // zeroed by the thread that fills it
    const float* level_table = table + l * table_size * f;
    const float* upstream_level = g_level_major + l * n * f;
    float* gp = grad_points_by_level != nullptr ? grad_points_by_level + l * n * 3 : nullptr;
    const float resolution = static_cast<float>(levels[l].resolution);
    for_each_cell(x, n, levels[l], mask, level_grad, f, [&](int64_t p, const Cell& cell) {
      const float* upstream = upstream_level + p * f;
      for (int c = 0; c < 8; ++c) {
        const int64_t first = (l * table_size + static_cast<int64_t>(cell.index[c])) * f;
        float* entry = grad_table + first;
        for (int64_t k = 0; k < f; ++k) entry[k] += cell.weight[c] * upstream[k];
        if (line_marks != nullptr) {
          // a level's lines are its own (table_size * f is a multiple of LINE), so threads never share a mark
          line_marks[first / LINE] = 1;
          line_marks[(first + f - 1) / LINE] = 1;
        }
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

// Between level-major L x N x F and row-major N x (L F). torch's generic strided copy took
// 6 to 9 ms for one such transpose of 100k points here; this takes about 2.
void transpose_levels(const float* in, float* out, int64_t n, int64_t n_levels, int64_t f, bool to_rows) {
#pragma omp parallel for schedule(static)
  for (int64_t p = 0; p < n; ++p) {
    for (int64_t l = 0; l < n_levels; ++l) {
      const int64_t level_major = (l * n + p) * f, row_major = (p * n_levels + l) * f;
      for (int64_t k = 0; k < f; ++k) {
        if (to_rows) {
          out[row_major + k] = in[level_major + k];
        } else {
          out[level_major + k] = in[row_major + k];
        }
      }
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
  auto out = torch::empty({n_levels, n, f}, points.options());
  if (f == 2) {
    forward_impl<2>(points.data_ptr<float>(), tables.data_ptr<float>(), out.data_ptr<float>(), n, levels, table_size, f);
  } else {
    forward_impl<0>(points.data_ptr<float>(), tables.data_ptr<float>(), out.data_ptr<float>(), n, levels, table_size, f);
  }
  auto rows = torch::empty({n, n_levels * f}, points.options());
  transpose_levels(out.data_ptr<float>(), rows.data_ptr<float>(), n, n_levels, f, true);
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
  transpose_levels(grad_out.data_ptr<float>(), level_major.data_ptr<float>(), n, n_levels, f, false);
  auto grad_tables = torch::empty_like(tables);
  auto point_grad_by_level = want_point_grad ? torch::empty({n_levels, n, 3}, points.options()) : torch::Tensor();
  float* gpl = want_point_grad ? point_grad_by_level.data_ptr<float>() : nullptr;
  if (f == 2) {
    backward_impl<2>(points.data_ptr<float>(), level_major.data_ptr<float>(), tables.data_ptr<float>(), grad_tables.data_ptr<float>(),
                     gpl, nullptr, n, levels, table_size, f);
  } else {
    backward_impl<0>(points.data_ptr<float>(), level_major.data_ptr<float>(), tables.data_ptr<float>(), grad_tables.data_ptr<float>(),
                     gpl, nullptr, n, levels, table_size, f);
  }
  return {grad_tables, want_point_grad ? point_grad_by_level.sum(0) : torch::Tensor()};
}

// The backward of a training step with the lazy Adam step (objnerf/train/optim.py, LazyAdam):
// adds the tables' gradient to `grad_tables` (kept zero between steps by lazy_adam_step) and marks
// the 64-byte lines it touched in `line_marks` (one byte a line), instead of zeroing and filling a
// whole dense gradient. Returns the points' gradient (empty unless want_point_grad).
torch::Tensor hashgrid_backward_accumulate(torch::Tensor grad_out, torch::Tensor points, torch::Tensor tables,
                                           std::vector<int64_t> resolutions, std::vector<bool> dense, bool want_point_grad,
                                           torch::Tensor grad_tables, torch::Tensor line_marks) {
  check_inputs(points, tables, resolutions.size());
  const auto levels = make_levels(resolutions, dense);
  const int64_t n = points.size(0), n_levels = tables.size(0), table_size = tables.size(1), f = tables.size(2);
  TORCH_CHECK(grad_out.dim() == 2 && grad_out.size(0) == n && grad_out.size(1) == n_levels * f, "grad_out must be N x (L F)");
  TORCH_CHECK(grad_out.scalar_type() == torch::kFloat32, "grad_out must be float32");
  TORCH_CHECK(grad_tables.sizes() == tables.sizes() && grad_tables.scalar_type() == torch::kFloat32 && grad_tables.is_contiguous(),
              "grad_tables must be a contiguous float32 tensor shaped like the tables");
  TORCH_CHECK((table_size * f) % LINE == 0, "lazy Adam: a level's table must fill whole 64-byte lines (T F a multiple of 16)");
  TORCH_CHECK(line_marks.scalar_type() == torch::kUInt8 && line_marks.is_contiguous() && line_marks.numel() == tables.numel() / LINE,
              "line_marks must be contiguous uint8, one per 16 table values");
  grad_out = grad_out.contiguous();
  auto level_major = torch::empty({n_levels, n, f}, grad_out.options());
  transpose_levels(grad_out.data_ptr<float>(), level_major.data_ptr<float>(), n, n_levels, f, false);
  auto point_grad_by_level = want_point_grad ? torch::empty({n_levels, n, 3}, points.options()) : torch::Tensor();
  float* gpl = want_point_grad ? point_grad_by_level.data_ptr<float>() : nullptr;
  uint8_t* marks = line_marks.data_ptr<uint8_t>();
  if (f == 2) {
    backward_impl<2>(points.data_ptr<float>(), level_major.data_ptr<float>(), tables.data_ptr<float>(), grad_tables.data_ptr<float>(),
                     gpl, marks, n, levels, table_size, f);
  } else {
    backward_impl<0>(points.data_ptr<float>(), level_major.data_ptr<float>(), tables.data_ptr<float>(), grad_tables.data_ptr<float>(),
                     gpl, marks, n, levels, table_size, f);
  }
  return want_point_grad ? point_grad_by_level.sum(0) : torch::Tensor();
}

// One line of lazy_adam_step (16 values from `first`); returns 1 if a value's step count would pass
// max_step (it is then left alone). AVX-512 where the build has it: the compiler does not vectorise
// the scalar loop (its blends and gathers), which ran 2x slower than dense Adam over every value.
// Both forms do the same IEEE float operations in the same order.
static inline int32_t lazy_adam_line(int64_t first, float* p, float* g, float* m, float* v, int32_t* t, const float* size_of_step,
                              const float* bias2, int32_t max_step, float b1, float one_minus_b1, float b2, float one_minus_b2,
                              float epsilon) {
#ifdef __AVX512F__
  static_assert(LINE == 16, "one AVX-512 register a line");
  const __m512 gv = _mm512_loadu_ps(g + first);
  const __mmask16 touched = _mm512_cmp_ps_mask(gv, _mm512_setzero_ps(), _CMP_NEQ_UQ);  // as C++'s g != 0
  _mm512_storeu_ps(g + first, _mm512_setzero_ps());
  if (touched == 0) return 0;
  const __m512i next = _mm512_add_epi32(_mm512_loadu_si512(t + first), _mm512_set1_epi32(1));
  const __m512i top = _mm512_set1_epi32(max_step);
  const __mmask16 past = _mm512_mask_cmpgt_epi32_mask(touched, next, top);
  const __mmask16 step = touched & static_cast<__mmask16>(~past);
  const __m512i row = _mm512_mask_blend_epi32(step, _mm512_set1_epi32(1), next);
  const __m512 mi = _mm512_add_ps(_mm512_mul_ps(_mm512_set1_ps(b1), _mm512_loadu_ps(m + first)),
                                  _mm512_mul_ps(_mm512_set1_ps(one_minus_b1), gv));
  const __m512 vi = _mm512_add_ps(_mm512_mul_ps(_mm512_set1_ps(b2), _mm512_loadu_ps(v + first)),
                                  _mm512_mul_ps(_mm512_mul_ps(_mm512_set1_ps(one_minus_b2), gv), gv));
  const __m512 denom = _mm512_add_ps(_mm512_div_ps(_mm512_sqrt_ps(vi), _mm512_i32gather_ps(row, bias2, 4)),
                                     _mm512_set1_ps(epsilon));
  const __m512 pi = _mm512_sub_ps(_mm512_loadu_ps(p + first),
                                  _mm512_div_ps(_mm512_mul_ps(_mm512_i32gather_ps(row, size_of_step, 4), mi), denom));
  _mm512_mask_storeu_epi32(t + first, step, next);
  _mm512_mask_storeu_ps(m + first, step, mi);
  _mm512_mask_storeu_ps(v + first, step, vi);
  _mm512_mask_storeu_ps(p + first, step, pi);
  return past != 0;
#else
  int32_t overflow = 0;
  for (int64_t i = first; i < first + LINE; ++i) {
    const float gi = g[i];
    g[i] = 0.0f;
    if (gi == 0.0f) continue;
    const int32_t ti = t[i] + 1;
    if (ti > max_step) {
      overflow = 1;
      continue;
    }
    t[i] = ti;
    m[i] = b1 * m[i] + one_minus_b1 * gi;
    v[i] = b2 * v[i] + (one_minus_b2 * gi) * gi;
    const float denom = std::sqrt(v[i]) / bias2[ti] + epsilon;
    p[i] = p[i] - (size_of_step[ti] * m[i]) / denom;
  }
  return overflow;
#endif
}

// tiny-cuda-nn's Adam over the marked lines only: each value of a marked line whose gradient is
// not zero takes one Adam step with its own step count t (bias corrections per value):
//   t += 1;  m = b1 m + (1 - b1) g;  v = b2 v + ((1 - b2) g) g;
//   p -= step_size[t] m / (sqrt(v) / bias2_sqrt[t] + eps)
// with step_size[t] = lr / (1 - b1^t) and bias2_sqrt[t] = sqrt(1 - b2^t) tabulated by the caller.
// Values with a zero gradient (every value no sample touched) are left as they are. The marked
// lines' gradients and the marks are cleared, ready for the next backward. The order of the
// float operations is LazyAdam.reference_step's (no FMA here: -ffp-contract=off), so the two
// agree to rounding: std::sqrt is correctly rounded, torch's vectorised sqrt is sometimes 1 ulp off.
void lazy_adam_step(torch::Tensor params, torch::Tensor grads, torch::Tensor line_marks, torch::Tensor exp_avg,
                    torch::Tensor exp_avg_sq, torch::Tensor steps, torch::Tensor step_size, torch::Tensor bias2_sqrt,
                    double beta1, double beta2, double eps) {
  const int64_t n = params.numel();
  for (const auto* t : {&params, &grads, &exp_avg, &exp_avg_sq}) {
    TORCH_CHECK(t->device().is_cpu() && t->scalar_type() == torch::kFloat32 && t->is_contiguous() && t->numel() == n,
                "lazy Adam: parameters, gradients and moments must be contiguous float32 CPU tensors of one size");
  }
  TORCH_CHECK(steps.scalar_type() == torch::kInt32 && steps.is_contiguous() && steps.numel() == n, "lazy Adam: int32 step counts, one a value");
  TORCH_CHECK(n % LINE == 0 && line_marks.scalar_type() == torch::kUInt8 && line_marks.numel() == n / LINE, "lazy Adam: one mark per 16 values");
  TORCH_CHECK(step_size.scalar_type() == torch::kFloat32 && bias2_sqrt.scalar_type() == torch::kFloat32 &&
              step_size.is_contiguous() && bias2_sqrt.is_contiguous() && step_size.numel() == bias2_sqrt.numel(),
              "lazy Adam: float32 tables of step sizes and bias corrections");
  float* p = params.data_ptr<float>();
  float* g = grads.data_ptr<float>();
  float* m = exp_avg.data_ptr<float>();
  float* v = exp_avg_sq.data_ptr<float>();
  int32_t* t = steps.data_ptr<int32_t>();
  uint8_t* marks = line_marks.data_ptr<uint8_t>();
  const float* size_of_step = step_size.data_ptr<float>();
  const float* bias2 = bias2_sqrt.data_ptr<float>();
  TORCH_CHECK(step_size.numel() >= 2, "lazy Adam: the step-size table needs a row for t = 1");
  const int32_t max_step = static_cast<int32_t>(step_size.numel() - 1);
  const int64_t lines = n / LINE;
  const float b1 = static_cast<float>(beta1), one_minus_b1 = static_cast<float>(1.0 - beta1);
  const float b2 = static_cast<float>(beta2), one_minus_b2 = static_cast<float>(1.0 - beta2);
  const float epsilon = static_cast<float>(eps);
  int32_t overflow = 0;
#pragma omp parallel for schedule(static) reduction(| : overflow)
  for (int64_t line = 0; line < lines; ++line) {
    if (marks[line] == 0) continue;
    marks[line] = 0;
    overflow |= lazy_adam_line(line * LINE, p, g, m, v, t, size_of_step, bias2, max_step, b1, one_minus_b1, b2,
                               one_minus_b2, epsilon);
  }
  TORCH_CHECK(overflow == 0, "lazy Adam: a value stepped past the step-size table (", max_step, " steps): the step counts and the table disagree");
}
