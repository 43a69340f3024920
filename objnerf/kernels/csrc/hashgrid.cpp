// Fused CPU hash encoding (Instant-NGP), forward and backward, with OpenMP.
//
// Same definition as objnerf/train/field/encoding.py (the reference): for each level, the point's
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
//   the same values to the bit: docs/performance.md).
// - Corners are prefetched a few points ahead (for_each_cell).
// - With AVX-512 and F = 2, sixteen points at a time in vector lanes (locate16): the forward
//   took half the time (docs/performance.md); bit for bit the scalar loops' results.
//   With AVX2 only (AMD Zen), eight at a time (locate8), also bit for bit.
// - Indices are computed in 32 bits: T is a power of two no larger than 2^24, and the low 32
//   bits of a product depend only on the low 32 bits of its factors, so (h mod T) is exact.
#include <torch/extension.h>
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <string>
#include <vector>
#if defined(__AVX512F__) || defined(__AVX2__)
#include <immintrin.h>
#endif
#include <omp.h>

#include "adam.h"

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

// The forward of one point at one level: its f features, blended from its cell's corners.
inline void forward_point(const Cell& cell, const float* level_table, float* target, int64_t f) {
  for (int64_t k = 0; k < f; ++k) target[k] = 0.0f;
  for (int c = 0; c < 8; ++c) {
    const float* entry = level_table + static_cast<int64_t>(cell.index[c]) * f;
    for (int64_t k = 0; k < f; ++k) target[k] += cell.weight[c] * entry[k];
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
        forward_point(cell, level_table, out + p * width, f);
      });
    }
  }
}

// The backward of one point at one level: its corners' entries of level_grad get weight x
// upstream, and with gp set, the point's gradient gp[0..2] at this level.
inline void backward_point(const Cell& cell, const float* upstream, float* level_grad, const float* level_table, float* gp,
                           float resolution, int64_t f) {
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
    gp[a] = total * resolution;
  }
}

// The forward for F = 2 through a vector path's one-level function: threads split the points in
// chunks as forward_impl does, and each chunk's coordinates are copied once into three arrays
// (x, y, z) for the lanes to load
template <typename LevelForward>
void forward_f2_in_chunks(const float* x, const float* table, float* y, int64_t n, const std::vector<Level>& levels,
                          int64_t table_size, LevelForward level_forward) {
  const int64_t n_levels = static_cast<int64_t>(levels.size());
  const int64_t width = n_levels * 2;
  const uint32_t mask = static_cast<uint32_t>(table_size - 1);
  const int64_t n_chunks = (n + CHUNK - 1) / CHUNK;
#pragma omp parallel
  {
    std::vector<float> soa(3 * CHUNK);
#pragma omp for schedule(dynamic, 1)
    for (int64_t chunk = 0; chunk < n_chunks; ++chunk) {
      const int64_t first = chunk * CHUNK, count = std::min(CHUNK, n - first);
      float *xs = soa.data(), *ys = xs + CHUNK, *zs = ys + CHUNK;
      for (int64_t p = 0; p < count; ++p) {
        xs[p] = x[3 * (first + p)];
        ys[p] = x[3 * (first + p) + 1];
        zs[p] = x[3 * (first + p) + 2];
      }
      for (int64_t l = 0; l < n_levels; ++l)
        level_forward(xs, ys, zs, x + 3 * first, count, levels[l], mask, table + l * table_size * 2, y + first * width + l * 2, width);
    }
  }
}

#ifdef __AVX512F__
// The forward for F = 2, sixteen points at a time in AVX-512 lanes: the scalar loop above spent
// more than half its time computing cells, hashes and weights (with a table small enough for L1 a
// forward took 60 % of the time it takes with the real one). Each lane computes exactly what
// locate() and the scalar blend compute, in the same order and without fused multiply-adds, so
// the output is the same to the bit (tests/test_train.py checks it against the scalar path).
// The 8-byte entries (two float features) are gathered as doubles, 8 points per gather.
struct Lanes {
  __m512i index[8];
  __m512 weight[8];
  __m512 frac[3], rest[3];  // per axis: the point's place in its cell, and 1 minus it
};

inline void locate16(const float* xs, const float* ys, const float* zs, const Level& level, uint32_t table_mask, Lanes& out) {
  const __m512 resolution = _mm512_set1_ps(static_cast<float>(level.resolution));
  const __m512 top = _mm512_set1_ps(static_cast<float>(level.resolution - 1));
  const __m512 zero = _mm512_setzero_ps(), one = _mm512_set1_ps(1.0f);
  __m512i base[3];
  __m512* frac = out.frac;
  __m512* rest = out.rest;
  const float* axes[3] = {xs, ys, zs};
  for (int a = 0; a < 3; ++a) {
    const __m512 scaled = _mm512_mul_ps(_mm512_loadu_ps(axes[a]), resolution);
    const __m512 floored = _mm512_roundscale_ps(scaled, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
    // operand order as std::min(std::max(v, 0), top): max_ps(a, b) is a > b ? a : b
    const __m512 lower = _mm512_min_ps(top, _mm512_max_ps(zero, floored));
    base[a] = _mm512_cvttps_epi32(lower);
    frac[a] = _mm512_sub_ps(scaled, lower);
    rest[a] = _mm512_sub_ps(one, frac[a]);
  }
  const __m512i unit = _mm512_set1_epi32(1);
  const __m512i side = _mm512_set1_epi32(static_cast<int>(level.resolution + 1));
  const __m512i prime_y = _mm512_set1_epi32(static_cast<int>(PRIME_Y)), prime_z = _mm512_set1_epi32(static_cast<int>(PRIME_Z));
  const __m512i mask = _mm512_set1_epi32(static_cast<int>(table_mask));
  for (int c = 0; c < 8; ++c) {
    const __m512i i = (c & 1) ? _mm512_add_epi32(base[0], unit) : base[0];
    const __m512i j = ((c >> 1) & 1) ? _mm512_add_epi32(base[1], unit) : base[1];
    const __m512i k = ((c >> 2) & 1) ? _mm512_add_epi32(base[2], unit) : base[2];
    out.index[c] = level.dense
        ? _mm512_add_epi32(i, _mm512_mullo_epi32(side, _mm512_add_epi32(j, _mm512_mullo_epi32(side, k))))
        : _mm512_and_si512(_mm512_xor_si512(_mm512_xor_si512(i, _mm512_mullo_epi32(j, prime_y)), _mm512_mullo_epi32(k, prime_z)), mask);
    const __m512 wx = (c & 1) ? frac[0] : rest[0];
    const __m512 wy = ((c >> 1) & 1) ? frac[1] : rest[1];
    const __m512 wz = ((c >> 2) & 1) ? frac[2] : rest[2];
    out.weight[c] = _mm512_mul_ps(_mm512_mul_ps(wx, wy), wz);
  }
}

// One level of the forward for `count` points of a chunk (SoA coordinates xs, ys, zs), writing
// their two features at out + p * width; the last count % 16 go through the scalar code.
void forward_level_f2_avx512(const float* xs, const float* ys, const float* zs, const float* x_rows, int64_t count,
                             const Level& level, uint32_t mask, const float* level_table, float* out, int64_t width) {
  // lane p of a half takes weight p (permutes [0,0,1,1,...]); rows are width floats = width / 2 doubles apart
  const __m512i low_pairs = _mm512_set_epi32(7, 7, 6, 6, 5, 5, 4, 4, 3, 3, 2, 2, 1, 1, 0, 0);
  const __m512i high_pairs = _mm512_add_epi32(low_pairs, _mm512_set1_epi32(8));
  const __m256i row_step = _mm256_mullo_epi32(_mm256_set_epi32(7, 6, 5, 4, 3, 2, 1, 0), _mm256_set1_epi32(static_cast<int>(width / 2)));
  const double* entries = reinterpret_cast<const double*>(level_table);
  Lanes lanes;
  int64_t p = 0;
  for (; p + 16 <= count; p += 16) {
    locate16(xs + p, ys + p, zs + p, level, mask, lanes);
    __m512 low = _mm512_setzero_ps(), high = _mm512_setzero_ps();
    for (int c = 0; c < 8; ++c) {
      const __m512 g_low = _mm512_castpd_ps(_mm512_i32gather_pd(_mm512_castsi512_si256(lanes.index[c]), entries, 8));
      const __m512 g_high = _mm512_castpd_ps(_mm512_i32gather_pd(_mm512_extracti64x4_epi64(lanes.index[c], 1), entries, 8));
      low = _mm512_add_ps(low, _mm512_mul_ps(_mm512_permutexvar_ps(low_pairs, lanes.weight[c]), g_low));
      high = _mm512_add_ps(high, _mm512_mul_ps(_mm512_permutexvar_ps(high_pairs, lanes.weight[c]), g_high));
    }
    double* target = reinterpret_cast<double*>(out + p * width);
    _mm512_i32scatter_pd(target, row_step, _mm512_castps_pd(low), 8);
    _mm512_i32scatter_pd(target + 8 * (width / 2), row_step, _mm512_castps_pd(high), 8);
  }
  for (; p < count; ++p) {
    Cell cell;
    locate(x_rows + 3 * p, level, mask, cell);
    forward_point(cell, level_table, out + p * width, 2);
  }
}

// The points' gradients at one level for sixteen points (backward_point's, lane by lane, in
// its order): dot_c = <entry_c, g>, gp_a = N sum_c (+-1) prod_{b != a} w_b dot_c. Writes the
// sixteen points' rows of three at gp.
void point_gradients16(const Lanes& lanes, __m512 g0, __m512 g1, const float* level_table, uint32_t resolution, float* gp) {
  const __m512i even = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
  const __m512i odd = _mm512_add_epi32(even, _mm512_set1_epi32(1));
  const double* values = reinterpret_cast<const double*>(level_table);
  const __m512 zero = _mm512_setzero_ps(), plus = _mm512_set1_ps(1.0f), minus = _mm512_set1_ps(-1.0f);
  __m512 total[3] = {zero, zero, zero};
  for (int c = 0; c < 8; ++c) {
    const __m512 low = _mm512_castpd_ps(_mm512_i32gather_pd(_mm512_castsi512_si256(lanes.index[c]), values, 8));
    const __m512 high = _mm512_castpd_ps(_mm512_i32gather_pd(_mm512_extracti64x4_epi64(lanes.index[c], 1), values, 8));
    const __m512 e0 = _mm512_permutex2var_ps(low, even, high), e1 = _mm512_permutex2var_ps(low, odd, high);
    const __m512 dot = _mm512_add_ps(_mm512_add_ps(zero, _mm512_mul_ps(e0, g0)), _mm512_mul_ps(e1, g1));
    for (int a = 0; a < 3; ++a) {
      __m512 partial = ((c >> a) & 1) ? plus : minus;
      for (int b = 0; b < 3; ++b) {
        if (b != a) partial = _mm512_mul_ps(partial, ((c >> b) & 1) ? lanes.frac[b] : lanes.rest[b]);
      }
      total[a] = _mm512_add_ps(total[a], _mm512_mul_ps(partial, dot));
    }
  }
  const __m512 n = _mm512_set1_ps(static_cast<float>(resolution));
  alignas(64) float rows[3][16];
  for (int a = 0; a < 3; ++a) _mm512_store_ps(rows[a], _mm512_mul_ps(total[a], n));
  for (int q = 0; q < 16; ++q)
    for (int a = 0; a < 3; ++a) gp[3 * q + a] = rows[a][q];
}

// One level of the backward for F = 2 (with gp set, also the points' gradient): cells, hashes
// and weights sixteen points at a time (locate16), the products weight x upstream in lanes, then
// the adds into the entries one by one, in the scalar loop's order (points, then corners), so the
// sums are the same to the bit.
void backward_level_f2_avx512(const float* x, const float* upstream, float* level_grad, const float* level_table, float* gp,
                              int64_t n, const Level& level, uint32_t mask) {
  // upstream rows (g0, g1) of 16 points -> g0 lanes and g1 lanes
  const __m512i even = _mm512_set_epi32(30, 28, 26, 24, 22, 20, 18, 16, 14, 12, 10, 8, 6, 4, 2, 0);
  const __m512i odd = _mm512_add_epi32(even, _mm512_set1_epi32(1));
  const double* entries = reinterpret_cast<const double*>(level_grad);
  const double* values = reinterpret_cast<const double*>(level_table);
  const int64_t blocks = n / 16;
  // block b + 1 is located while block b is added, and its entries prefetched: the adds are
  // read-modify-writes of lines that are mostly not in cache
  alignas(64) float coords[3][16];
  alignas(64) uint32_t index[2][8][16];
  Lanes lanes[2];
  auto locate_block = [&](int64_t b, int slot) {
    for (int q = 0; q < 16; ++q)
      for (int a = 0; a < 3; ++a) coords[a][q] = x[3 * (16 * b + q) + a];
    locate16(coords[0], coords[1], coords[2], level, mask, lanes[slot]);
    for (int c = 0; c < 8; ++c) _mm512_store_si512(index[slot][c], lanes[slot].index[c]);
    for (int c = 0; c < 8; c += 2)  // corners c and c + 1 mostly share a line
      for (int q = 0; q < 16; ++q) __builtin_prefetch(entries + index[slot][c][q], 1);
    if (gp != nullptr)  // the points' gradients read the table's entries too
      for (int c = 0; c < 8; c += 2)
        for (int q = 0; q < 16; ++q) __builtin_prefetch(values + index[slot][c][q]);
  };
  if (blocks > 0) locate_block(0, 0);
  alignas(64) float product[8][2][16];
  for (int64_t b = 0; b < blocks; ++b) {
    const int slot = static_cast<int>(b & 1);
    if (b + 1 < blocks) locate_block(b + 1, slot ^ 1);
    const float* g = upstream + 32 * b;
    const __m512 first = _mm512_loadu_ps(g), second = _mm512_loadu_ps(g + 16);
    const __m512 g0 = _mm512_permutex2var_ps(first, even, second), g1 = _mm512_permutex2var_ps(first, odd, second);
    for (int c = 0; c < 8; ++c) {
      _mm512_store_ps(product[c][0], _mm512_mul_ps(lanes[slot].weight[c], g0));
      _mm512_store_ps(product[c][1], _mm512_mul_ps(lanes[slot].weight[c], g1));
    }
    for (int q = 0; q < 16; ++q) {
      for (int c = 0; c < 8; ++c) {
        float* entry = level_grad + static_cast<int64_t>(index[slot][c][q]) * 2;
        entry[0] += product[c][0][q];
        entry[1] += product[c][1][q];
      }
    }
    if (gp != nullptr) point_gradients16(lanes[slot], g0, g1, level_table, level.resolution, gp + 3 * 16 * b);
  }
  for (int64_t p = 16 * blocks; p < n; ++p) {
    Cell cell;
    locate(x + 3 * p, level, mask, cell);
    backward_point(cell, upstream + 2 * p, level_grad, level_table, gp != nullptr ? gp + 3 * p : nullptr,
                   static_cast<float>(level.resolution), 2);
  }
}
#elif defined(__AVX2__)
#define OBJNERF_AVX2_HASHGRID 1
// The AVX-512 paths above for CPUs with AVX2 only (AMD Zen, older Intel): eight points at a time
// in 256-bit lanes, the same arithmetic in the same order (no fused multiply-adds), so the
// results are again the scalar loops' to the bit. AVX2 has gathers but no scatters: a point's
// two features go out as one 8-byte store each.
struct Lanes8 {
  __m256i index[8];
  __m256 weight[8];
  __m256 frac[3], rest[3];  // per axis: the point's place in its cell, and 1 minus it
};

inline void locate8(const float* xs, const float* ys, const float* zs, const Level& level, uint32_t table_mask, Lanes8& out) {
  const __m256 resolution = _mm256_set1_ps(static_cast<float>(level.resolution));
  const __m256 top = _mm256_set1_ps(static_cast<float>(level.resolution - 1));
  const __m256 zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.0f);
  __m256i base[3];
  const float* axes[3] = {xs, ys, zs};
  for (int a = 0; a < 3; ++a) {
    const __m256 scaled = _mm256_mul_ps(_mm256_loadu_ps(axes[a]), resolution);
    const __m256 floored = _mm256_round_ps(scaled, _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC);
    // operand order as std::min(std::max(v, 0), top): max_ps(a, b) is a > b ? a : b
    const __m256 lower = _mm256_min_ps(top, _mm256_max_ps(zero, floored));
    base[a] = _mm256_cvttps_epi32(lower);
    out.frac[a] = _mm256_sub_ps(scaled, lower);
    out.rest[a] = _mm256_sub_ps(one, out.frac[a]);
  }
  const __m256i unit = _mm256_set1_epi32(1);
  const __m256i side = _mm256_set1_epi32(static_cast<int>(level.resolution + 1));
  const __m256i prime_y = _mm256_set1_epi32(static_cast<int>(PRIME_Y)), prime_z = _mm256_set1_epi32(static_cast<int>(PRIME_Z));
  const __m256i mask = _mm256_set1_epi32(static_cast<int>(table_mask));
  for (int c = 0; c < 8; ++c) {
    const __m256i i = (c & 1) ? _mm256_add_epi32(base[0], unit) : base[0];
    const __m256i j = ((c >> 1) & 1) ? _mm256_add_epi32(base[1], unit) : base[1];
    const __m256i k = ((c >> 2) & 1) ? _mm256_add_epi32(base[2], unit) : base[2];
    out.index[c] = level.dense
        ? _mm256_add_epi32(i, _mm256_mullo_epi32(side, _mm256_add_epi32(j, _mm256_mullo_epi32(side, k))))
        : _mm256_and_si256(_mm256_xor_si256(_mm256_xor_si256(i, _mm256_mullo_epi32(j, prime_y)), _mm256_mullo_epi32(k, prime_z)), mask);
    const __m256 wx = (c & 1) ? out.frac[0] : out.rest[0];
    const __m256 wy = ((c >> 1) & 1) ? out.frac[1] : out.rest[1];
    const __m256 wz = ((c >> 2) & 1) ? out.frac[2] : out.rest[2];
    out.weight[c] = _mm256_mul_ps(_mm256_mul_ps(wx, wy), wz);
  }
}

// The entries (two floats each) of corner `index` for eight points: points 0-3 in `low`, 4-7 in
// `high`, each point's pair side by side
inline void gather_pairs(const double* entries, __m256i index, __m256& low, __m256& high) {
  low = _mm256_castpd_ps(_mm256_i32gather_pd(entries, _mm256_castsi256_si128(index), 8));
  high = _mm256_castpd_ps(_mm256_i32gather_pd(entries, _mm256_extracti128_si256(index, 1), 8));
}

// pairs (p0 f0, p0 f1, ..., p3 f1) and (p4 f0, ..., p7 f1) -> (p0 f0 .. p7 f0) and (p0 f1 .. p7 f1)
inline void split_pairs(__m256 low, __m256 high, __m256& first, __m256& second) {
  // shuffle_ps works within 128-bit halves: (p0 p1 p4 p5 | p2 p3 p6 p7), then the halves' 64-bit parts reordered
  const __m256 evens = _mm256_shuffle_ps(low, high, _MM_SHUFFLE(2, 0, 2, 0));
  const __m256 odds = _mm256_shuffle_ps(low, high, _MM_SHUFFLE(3, 1, 3, 1));
  first = _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(evens), _MM_SHUFFLE(3, 1, 2, 0)));
  second = _mm256_castpd_ps(_mm256_permute4x64_pd(_mm256_castps_pd(odds), _MM_SHUFFLE(3, 1, 2, 0)));
}

void forward_level_f2_avx2(const float* xs, const float* ys, const float* zs, const float* x_rows, int64_t count,
                           const Level& level, uint32_t mask, const float* level_table, float* out, int64_t width) {
  const __m256i low_pairs = _mm256_set_epi32(3, 3, 2, 2, 1, 1, 0, 0);  // lane q of a half takes weight q / 2
  const __m256i high_pairs = _mm256_set_epi32(7, 7, 6, 6, 5, 5, 4, 4);
  const double* entries = reinterpret_cast<const double*>(level_table);
  // block b + AHEAD_BLOCKS is located while block b is blended, and its corners prefetched: the
  // gathers alone wait for every line (no faster than the scalar loop's prefetching on 2^19 tables)
  constexpr int AHEAD_BLOCKS = 2;
  Lanes8 ring[AHEAD_BLOCKS + 1];
  alignas(32) uint32_t index[8];
  const int64_t blocks = count / 8;
  auto locate_block = [&](int64_t b) {
    Lanes8& lanes = ring[b % (AHEAD_BLOCKS + 1)];
    locate8(xs + 8 * b, ys + 8 * b, zs + 8 * b, level, mask, lanes);
    for (int c = 0; c < 8; c += 2) {  // corners c and c + 1 mostly share a line
      _mm256_store_si256(reinterpret_cast<__m256i*>(index), lanes.index[c]);
      for (int q = 0; q < 8; ++q) __builtin_prefetch(entries + index[q]);
    }
  };
  for (int64_t b = 0; b < std::min<int64_t>(AHEAD_BLOCKS, blocks); ++b) locate_block(b);
  int64_t p = 0;
  for (int64_t b = 0; b < blocks; ++b, p += 8) {
    if (b + AHEAD_BLOCKS < blocks) locate_block(b + AHEAD_BLOCKS);
    const Lanes8& lanes = ring[b % (AHEAD_BLOCKS + 1)];
    __m256 low = _mm256_setzero_ps(), high = _mm256_setzero_ps();
    for (int c = 0; c < 8; ++c) {
      __m256 g_low, g_high;
      gather_pairs(entries, lanes.index[c], g_low, g_high);
      low = _mm256_add_ps(low, _mm256_mul_ps(_mm256_permutevar8x32_ps(lanes.weight[c], low_pairs), g_low));
      high = _mm256_add_ps(high, _mm256_mul_ps(_mm256_permutevar8x32_ps(lanes.weight[c], high_pairs), g_high));
    }
    double* target = reinterpret_cast<double*>(out + p * width);
    const int64_t row = width / 2;  // in doubles
    const __m128d parts[4] = {_mm256_castpd256_pd128(_mm256_castps_pd(low)), _mm256_extractf128_pd(_mm256_castps_pd(low), 1),
                              _mm256_castpd256_pd128(_mm256_castps_pd(high)), _mm256_extractf128_pd(_mm256_castps_pd(high), 1)};
    for (int h = 0; h < 4; ++h) {
      _mm_storel_pd(target + (2 * h) * row, parts[h]);
      _mm_storeh_pd(target + (2 * h + 1) * row, parts[h]);
    }
  }
  for (; p < count; ++p) {
    Cell cell;
    locate(x_rows + 3 * p, level, mask, cell);
    forward_point(cell, level_table, out + p * width, 2);
  }
}

// point_gradients16 for eight points
void point_gradients8(const Lanes8& lanes, __m256 g0, __m256 g1, const float* level_table, uint32_t resolution, float* gp) {
  const double* values = reinterpret_cast<const double*>(level_table);
  const __m256 zero = _mm256_setzero_ps(), plus = _mm256_set1_ps(1.0f), minus = _mm256_set1_ps(-1.0f);
  __m256 total[3] = {zero, zero, zero};
  for (int c = 0; c < 8; ++c) {
    __m256 low, high, e0, e1;
    gather_pairs(values, lanes.index[c], low, high);
    split_pairs(low, high, e0, e1);
    const __m256 dot = _mm256_add_ps(_mm256_add_ps(zero, _mm256_mul_ps(e0, g0)), _mm256_mul_ps(e1, g1));
    for (int a = 0; a < 3; ++a) {
      __m256 partial = ((c >> a) & 1) ? plus : minus;
      for (int b = 0; b < 3; ++b) {
        if (b != a) partial = _mm256_mul_ps(partial, ((c >> b) & 1) ? lanes.frac[b] : lanes.rest[b]);
      }
      total[a] = _mm256_add_ps(total[a], _mm256_mul_ps(partial, dot));
    }
  }
  const __m256 n = _mm256_set1_ps(static_cast<float>(resolution));
  alignas(32) float rows[3][8];
  for (int a = 0; a < 3; ++a) _mm256_store_ps(rows[a], _mm256_mul_ps(total[a], n));
  for (int q = 0; q < 8; ++q)
    for (int a = 0; a < 3; ++a) gp[3 * q + a] = rows[a][q];
}

// backward_level_f2_avx512 for eight points a block
void backward_level_f2_avx2(const float* x, const float* upstream, float* level_grad, const float* level_table, float* gp,
                            int64_t n, const Level& level, uint32_t mask) {
  const double* entries = reinterpret_cast<const double*>(level_grad);
  const double* values = reinterpret_cast<const double*>(level_table);
  const int64_t blocks = n / 8;
  // block b + 1 is located while block b is added, and its entries prefetched: the adds are
  // read-modify-writes of lines that are mostly not in cache
  alignas(32) float coords[3][8];
  alignas(32) uint32_t index[2][8][8];
  Lanes8 lanes[2];
  auto locate_block = [&](int64_t b, int slot) {
    for (int q = 0; q < 8; ++q)
      for (int a = 0; a < 3; ++a) coords[a][q] = x[3 * (8 * b + q) + a];
    locate8(coords[0], coords[1], coords[2], level, mask, lanes[slot]);
    for (int c = 0; c < 8; ++c) _mm256_store_si256(reinterpret_cast<__m256i*>(index[slot][c]), lanes[slot].index[c]);
    for (int c = 0; c < 8; c += 2)  // corners c and c + 1 mostly share a line
      for (int q = 0; q < 8; ++q) __builtin_prefetch(entries + index[slot][c][q], 1);
    if (gp != nullptr)  // the points' gradients read the table's entries too
      for (int c = 0; c < 8; c += 2)
        for (int q = 0; q < 8; ++q) __builtin_prefetch(values + index[slot][c][q]);
  };
  if (blocks > 0) locate_block(0, 0);
  alignas(32) float product[8][2][8];
  for (int64_t b = 0; b < blocks; ++b) {
    const int slot = static_cast<int>(b & 1);
    if (b + 1 < blocks) locate_block(b + 1, slot ^ 1);
    const float* g = upstream + 16 * b;
    __m256 g0, g1;
    split_pairs(_mm256_loadu_ps(g), _mm256_loadu_ps(g + 8), g0, g1);
    for (int c = 0; c < 8; ++c) {
      _mm256_store_ps(product[c][0], _mm256_mul_ps(lanes[slot].weight[c], g0));
      _mm256_store_ps(product[c][1], _mm256_mul_ps(lanes[slot].weight[c], g1));
    }
    for (int q = 0; q < 8; ++q) {
      for (int c = 0; c < 8; ++c) {
        float* entry = level_grad + static_cast<int64_t>(index[slot][c][q]) * 2;
        entry[0] += product[c][0][q];
        entry[1] += product[c][1][q];
      }
    }
    if (gp != nullptr) point_gradients8(lanes[slot], g0, g1, level_table, level.resolution, gp + 3 * 8 * b);
  }
  for (int64_t p = 8 * blocks; p < n; ++p) {
    Cell cell;
    locate(x + 3 * p, level, mask, cell);
    backward_point(cell, upstream + 2 * p, level_grad, level_table, gp != nullptr ? gp + 3 * p : nullptr,
                   static_cast<float>(level.resolution), 2);
  }
}
#endif

// The tables' Adam step taken inside the backward (hashgrid_backward_adam): a thread scatters
// a level's gradient into its own scratch table, which stays in cache, and steps that level's
// live values at once; the 67 MB gradient of all levels never goes to memory and back.
struct TableStep {
  float* tables;                       // L x T x F, stepped in place
  float* exp_avg;                      // Adam's moments, L x T x F
  float* exp_avg_sq;
  float* scratch;                      // T x F for each OpenMP thread
  float* tails;                        // L x 8: each level's gradient past its vector part
  const std::vector<int64_t>* live;    // each level's live values (rows points can reach, x F)
  objnerf_adam::Constants constants;

  // Level l's gradient is complete in `grad`: step its live values, leaving the last few
  // (vector_part) to torch through `tails`.
  void level(int64_t l, const float* grad, int64_t level_stride) const {
    const int64_t n = (*live)[l], stepped = objnerf_adam::vector_part(n);
    const int64_t offset = l * level_stride;
    objnerf_adam::step_values(tables + offset, grad, exp_avg + offset, exp_avg_sq + offset, stepped, constants);
    std::memcpy(tails + 8 * l, grad + stepped, sizeof(float) * (n - stepped));
  }
};

// g_level_major: the upstream gradient as L x N x F. With `step`, the gradient goes to its
// scratch and the tables are stepped (grad_table unused); else to grad_table (L x T x F).
template <int F>
void backward_impl(const float* x, const float* g_level_major, const float* table, float* grad_table, float* grad_points_by_level,
                   int64_t n, const std::vector<Level>& levels, int64_t table_size, int64_t f_runtime, bool vectorised,
                   const TableStep* step) {
  const int64_t f = F > 0 ? F : f_runtime;
  const int64_t n_levels = static_cast<int64_t>(levels.size());
  const uint32_t mask = static_cast<uint32_t>(table_size - 1);
#pragma omp parallel for schedule(dynamic, 1)
  for (int64_t l = 0; l < n_levels; ++l) {
    float* level_grad = step != nullptr ? step->scratch + omp_get_thread_num() * table_size * f : grad_table + l * table_size * f;
    // zeroed by the thread that fills it, just before, so the scatter's adds find it in cache;
    // a scratch only where points can reach (they never add beyond)
    std::memset(level_grad, 0, sizeof(float) * (step != nullptr ? (*step->live)[l] : table_size * f));
    const float* level_table = table + l * table_size * f;
    const float* upstream_level = g_level_major + l * n * f;
    float* gp = grad_points_by_level != nullptr ? grad_points_by_level + l * n * 3 : nullptr;
    bool done = false;
#ifdef __AVX512F__
    if (vectorised && F == 2) {
      backward_level_f2_avx512(x, upstream_level, level_grad, level_table, gp, n, levels[l], mask);
      done = true;
    }
#elif defined(OBJNERF_AVX2_HASHGRID)
    if (vectorised && F == 2) {
      backward_level_f2_avx2(x, upstream_level, level_grad, level_table, gp, n, levels[l], mask);
      done = true;
    }
#endif
    if (!done) {
      const float resolution = static_cast<float>(levels[l].resolution);
      for_each_cell(x, n, levels[l], mask, level_grad, f, [&](int64_t p, const Cell& cell) {
        backward_point(cell, upstream_level + p * f, level_grad, level_table, gp != nullptr ? gp + 3 * p : nullptr, resolution, f);
      });
    }
    // the points' gradients above read this level's table: it is stepped only after them
    if (step != nullptr) step->level(l, level_grad, table_size * f);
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

// The vector paths this build holds (compiled with -march=native): "avx512" on a CPU with
// AVX-512, else "avx2" on one with AVX2, else "" (the scalar loops only).
std::string hashgrid_vector_isa() {
#ifdef __AVX512F__
  return "avx512";
#elif defined(OBJNERF_AVX2_HASHGRID)
  return "avx2";
#else
  return "";
#endif
}

// vectorised: the vector path where it applies (F = 2, compiled for AVX-512 or AVX2); false: the
// scalar loop (the tests compare the two, bit for bit).
torch::Tensor hashgrid_forward(torch::Tensor points, torch::Tensor tables, std::vector<int64_t> resolutions,
                               std::vector<bool> dense, bool vectorised) {
  check_inputs(points, tables, resolutions.size());
  const auto levels = make_levels(resolutions, dense);
  const int64_t n = points.size(0), table_size = tables.size(1), f = tables.size(2);
  const int64_t n_levels = static_cast<int64_t>(levels.size());
  auto rows = torch::empty({n, n_levels * f}, points.options());
#ifdef __AVX512F__
  if (vectorised && f == 2) {
    forward_f2_in_chunks(points.data_ptr<float>(), tables.data_ptr<float>(), rows.data_ptr<float>(), n, levels, table_size,
                         forward_level_f2_avx512);
    return rows;
  }
#elif defined(OBJNERF_AVX2_HASHGRID)
  if (vectorised && f == 2) {
    forward_f2_in_chunks(points.data_ptr<float>(), tables.data_ptr<float>(), rows.data_ptr<float>(), n, levels, table_size,
                         forward_level_f2_avx2);
    return rows;
  }
#endif
  if (f == 2) {
    forward_impl<2>(points.data_ptr<float>(), tables.data_ptr<float>(), rows.data_ptr<float>(), n, levels, table_size, f);
  } else {
    forward_impl<0>(points.data_ptr<float>(), tables.data_ptr<float>(), rows.data_ptr<float>(), n, levels, table_size, f);
  }
  return rows;
}

namespace {

// The backward's common part: checks, the upstream gradient made level-major, the scatter.
// Returns grad_points (summed over the levels) or an empty tensor.
torch::Tensor run_backward(torch::Tensor grad_out, const torch::Tensor& points, const torch::Tensor& tables,
                           const std::vector<int64_t>& resolutions, const std::vector<bool>& dense, bool want_point_grad,
                           bool vectorised, float* grad_tables, const TableStep* step) {
  const auto levels = make_levels(resolutions, dense);
  const int64_t n = points.size(0), n_levels = tables.size(0), table_size = tables.size(1), f = tables.size(2);
  TORCH_CHECK(grad_out.dim() == 2 && grad_out.size(0) == n && grad_out.size(1) == n_levels * f, "grad_out must be N x (L F)");
  TORCH_CHECK(grad_out.scalar_type() == torch::kFloat32, "grad_out must be float32");
  grad_out = grad_out.contiguous();
  // N x L x F -> L x N x F, one contiguous stream per level
  auto level_major = torch::empty({n_levels, n, f}, grad_out.options());
  rows_to_level_major(grad_out.data_ptr<float>(), level_major.data_ptr<float>(), n, n_levels, f);
  auto point_grad_by_level = want_point_grad ? torch::empty({n_levels, n, 3}, points.options()) : torch::Tensor();
  float* gpl = want_point_grad ? point_grad_by_level.data_ptr<float>() : nullptr;
  if (f == 2) {
    backward_impl<2>(points.data_ptr<float>(), level_major.data_ptr<float>(), tables.data_ptr<float>(), grad_tables, gpl, n,
                     levels, table_size, f, vectorised, step);
  } else {
    backward_impl<0>(points.data_ptr<float>(), level_major.data_ptr<float>(), tables.data_ptr<float>(), grad_tables, gpl, n,
                     levels, table_size, f, vectorised, step);
  }
  return want_point_grad ? point_grad_by_level.sum(0) : torch::Tensor();
}

}  // namespace

// Returns (grad_tables, grad_points); grad_points is empty unless want_point_grad.
std::vector<torch::Tensor> hashgrid_backward(torch::Tensor grad_out, torch::Tensor points, torch::Tensor tables,
                                             std::vector<int64_t> resolutions, std::vector<bool> dense,
                                             bool want_point_grad, bool vectorised) {
  check_inputs(points, tables, resolutions.size());
  auto grad_tables = torch::empty_like(tables);
  auto grad_points = run_backward(grad_out, points, tables, resolutions, dense, want_point_grad, vectorised,
                                  grad_tables.data_ptr<float>(), nullptr);
  return {grad_tables, grad_points};
}

// The backward that takes the tables' Adam step itself, level by level (TableStep; the
// arithmetic is csrc/adam.h's): exp_avg and exp_avg_sq are the tables' moments, stepped in
// place with the tables; live_rows each level's rows points can reach (the encoding's live
// blocks; nothing beyond ever has a gradient, and it stays as it is); step the step count after
// this step. Returns (grad_points or empty, tails): tails (L x 8) holds the gradient of each
// level's last (live_rows F) % 8 live values, which the caller steps with torch's own kernel.
std::vector<torch::Tensor> hashgrid_backward_adam(torch::Tensor grad_out, torch::Tensor points, torch::Tensor tables,
                                                  std::vector<int64_t> resolutions, std::vector<bool> dense,
                                                  bool want_point_grad, bool vectorised, torch::Tensor exp_avg,
                                                  torch::Tensor exp_avg_sq, std::vector<int64_t> live_rows, double lr,
                                                  double beta1, double beta2, double eps, double step) {
  check_inputs(points, tables, resolutions.size());
  for (const auto* moment : {&exp_avg, &exp_avg_sq}) {
    TORCH_CHECK(moment->device().is_cpu() && moment->scalar_type() == torch::kFloat32 && moment->is_contiguous() &&
                    moment->sizes() == tables.sizes(),
                "Adam's moments must be contiguous float32 CPU tensors shaped as the tables");
  }
  const int64_t n_levels = tables.size(0), table_size = tables.size(1), f = tables.size(2);
  TORCH_CHECK(static_cast<int64_t>(live_rows.size()) == n_levels, "one live row count per level");
  std::vector<int64_t> live_values;
  for (const int64_t rows : live_rows) {
    TORCH_CHECK(rows >= 0 && rows <= table_size, "live rows must lie in [0, T]");
    live_values.push_back(rows * f);
  }
  auto scratch = torch::empty({omp_get_max_threads(), table_size, f}, tables.options());
  auto tails = torch::zeros({n_levels, 8}, tables.options());
  const TableStep table_step{tables.data_ptr<float>(), exp_avg.data_ptr<float>(), exp_avg_sq.data_ptr<float>(),
                             scratch.data_ptr<float>(), tails.data_ptr<float>(), &live_values,
                             objnerf_adam::constants(lr, beta1, beta2, eps, step)};
  auto grad_points = run_backward(grad_out, points, tables, resolutions, dense, want_point_grad, vectorised, nullptr,
                                  &table_step);
  return {grad_points, tails};
}
