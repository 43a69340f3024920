// Early termination in rounds (objnerf/train/sampling/termination.py, terminate_early): the density pass that
// decides which marched samples a ray keeps evaluates each ray's samples a round at a time and
// stops a ray once its transmittance has fallen well below the threshold, instead of evaluating
// every marched sample (late in training a step marches ~54 k samples and keeps ~19 k).
//
// Round 1 and 2 take `first_round` samples of each live ray, then each round twice as many as the
// one before. Each round's points go through the fused encoding and the density MLP as one batch
// (the bookkeeping in Python cost as much as the rounds saved), the MLP the field uses (AMX tiles
// in bfloat16, or AVX-512 or AVX2 in float32). Every evaluated row is what the
// one-pass would compute for it, bit for bit: both kernels compute each row alone.
//
// A ray stops here only once its optical depth exceeds `stop_optical` (the caller passes a margin
// over the threshold), so every sample the one-pass would keep is evaluated; the keep rule then
// runs over what was evaluated, and only the kept rows come back.
#include <torch/extension.h>
#include <algorithm>
#include <cmath>
#include <cstring>
#include <string>
#include <vector>

#include "packed.h"

torch::Tensor hashgrid_forward(torch::Tensor points, torch::Tensor tables, std::vector<int64_t> resolutions,
                               std::vector<bool> dense, bool vectorised);
torch::Tensor mlp_forward(torch::Tensor x, std::vector<torch::Tensor> weights);
torch::Tensor mlp_forward_f32(torch::Tensor x, std::vector<torch::Tensor> weights, std::string kernel);

// One sample's position in the encoding's unit cube, as render.py computes it, operation by
// operation (this file is built with -ffp-contract=off): t = 0.5 (t_start + t_end),
// p = o + t d, u = clamp((p - lower) / (upper - lower), 0, 1).
struct Positions {
  const float *origins, *directions, *t_starts, *t_ends;
  float lower[3], extent[3];

  inline void at(int64_t ray, int64_t sample, float* out) const {
    const float t = 0.5f * (t_starts[sample] + t_ends[sample]);
    for (int a = 0; a < 3; ++a) {
      const float p = origins[3 * ray + a] + t * directions[3 * ray + a];
      out[a] = std::min(std::max((p - lower[a]) / extent[a], 0.0f), 1.0f);
    }
  }
};

// origins, directions: R x 3 (world metres); t_starts, t_ends: S, packed by ray (ray_indices S,
// non-decreasing); aabb: 2 x 3, the field's box; weights: bfloat16 for the AMX MLP
// (csrc/mlp.cpp), float32 for the fused float32 one (csrc/mlp_f32.cpp; float32_kernel names
// which: "avx512" or "avx2"; unused for bfloat16). raw_density_offset: added to the MLP's raw
// density before its exp (ObjectField.raw_density_offset: the density's unit).
// Returns [encoded features K x E, density MLP outputs K x O, kept K (int64: the rows of the
// marched samples kept, in order), evaluated R (int64: each ray's evaluated samples, a prefix
// of its own)]: the keep rule, render.py's kept_rows over the evaluated samples, runs here too,
// with the same operations in the same order (its exponentials are torch's own), so the same
// samples are kept as there.
std::vector<torch::Tensor> density_in_rounds(torch::Tensor origins, torch::Tensor directions, torch::Tensor t_starts,
                                             torch::Tensor t_ends, torch::Tensor ray_indices, torch::Tensor aabb,
                                             torch::Tensor tables, std::vector<int64_t> resolutions, std::vector<bool> dense,
                                             std::vector<torch::Tensor> weights, double stop_optical,
                                             double min_transmittance, int64_t first_round, std::string float32_kernel,
                                             double raw_density_offset) {
  for (const auto* rays : {&origins, &directions})
    TORCH_CHECK(rays->dim() == 2 && rays->size(1) == 3 && rays->scalar_type() == torch::kFloat32 && rays->is_contiguous(),
                "origins and directions must be contiguous R x 3 float32");
  TORCH_CHECK(directions.size(0) == origins.size(0), "origins and directions must have the same rays");
  const int64_t n_samples = t_starts.size(0), n_rays = origins.size(0);
  for (const auto* t : {&t_starts, &t_ends})
    TORCH_CHECK(t->dim() == 1 && t->size(0) == n_samples && t->scalar_type() == torch::kFloat32 && t->is_contiguous(),
                "t_starts and t_ends must be contiguous S float32");
  TORCH_CHECK(ray_indices.dim() == 1 && ray_indices.size(0) == n_samples, "ray_indices must be contiguous S int64");
  TORCH_CHECK(aabb.dim() == 2 && aabb.size(0) == 2 && aabb.size(1) == 3 && aabb.scalar_type() == torch::kFloat32,
              "aabb must be 2 x 3 float32");
  TORCH_CHECK(first_round >= 1, "first_round must be at least 1");
  TORCH_CHECK(!weights.empty(), "no density MLP layers");
  const bool amx = weights[0].scalar_type() == torch::kBFloat16;
  // each ray's samples: start[r] .. start[r] + count[r]
  const auto start = objnerf_packed::ray_starts(ray_indices, n_rays);
  std::vector<int64_t> count(n_rays);
  for (int64_t r = 0; r < n_rays; ++r) count[r] = start[r + 1] - start[r];
  const auto box = aabb.contiguous();
  const float* bounds = box.data_ptr<float>();
  Positions where{origins.data_ptr<float>(), directions.data_ptr<float>(), t_starts.data_ptr<float>(),
                  t_ends.data_ptr<float>(), {}, {}};
  for (int a = 0; a < 3; ++a) where.lower[a] = bounds[a], where.extent[a] = bounds[3 + a] - bounds[a];
  const float *t0 = t_starts.data_ptr<float>(), *t1 = t_ends.data_ptr<float>();
  const auto options = t_starts.options();
  const int64_t encoded_width = tables.size(0) * tables.size(2);
  const int64_t out_width = weights.back().size(0);
  auto features = torch::empty({n_samples, encoded_width}, options);
  auto outputs = torch::empty({n_samples, out_width}, options);
  auto evaluated = torch::zeros({n_rays}, ray_indices.options());
  int64_t* done = evaluated.data_ptr<int64_t>();
  std::vector<double> optical(n_rays, 0.0);
  const float offset_f = static_cast<float>(raw_density_offset);
  std::vector<int64_t> alive;
  for (int64_t r = 0; r < n_rays; ++r)
    if (count[r] > 0) alive.push_back(r);
  float* feature_rows = features.data_ptr<float>();
  float* output_rows = outputs.data_ptr<float>();
  std::vector<int64_t> offset;  // where each live ray's samples of this round start in the batch
  for (int64_t round = 0, size = first_round; !alive.empty(); ++round) {
    const int64_t n_alive = static_cast<int64_t>(alive.size());
    offset.assign(n_alive + 1, 0);
    for (int64_t a = 0; a < n_alive; ++a) offset[a + 1] = offset[a] + std::min(count[alive[a]] - done[alive[a]], size);
    const int64_t n = offset[n_alive];
    auto batch = torch::empty({n, 3}, options);
    float* b = batch.data_ptr<float>();
#pragma omp parallel for schedule(static) if (n_alive > 256)
    for (int64_t a = 0; a < n_alive; ++a) {
      const int64_t r = alive[a], first = start[r] + done[r];
      for (int64_t j = 0; j < offset[a + 1] - offset[a]; ++j) where.at(r, first + j, b + 3 * (offset[a] + j));
    }
    auto encoded = hashgrid_forward(batch, tables, resolutions, dense, true);
    auto out = amx ? mlp_forward(encoded, weights) : mlp_forward_f32(encoded, weights, float32_kernel);
    const float* e = encoded.data_ptr<float>();
    const float* o = out.data_ptr<float>();
    // each ray's rows back in place, and its optical depth summed in sample order
#pragma omp parallel for schedule(static) if (n_alive > 256)
    for (int64_t a = 0; a < n_alive; ++a) {
      const int64_t r = alive[a], first = start[r] + done[r], take = offset[a + 1] - offset[a];
      std::memcpy(feature_rows + first * encoded_width, e + offset[a] * encoded_width, take * encoded_width * sizeof(float));
      std::memcpy(output_rows + first * out_width, o + offset[a] * out_width, take * out_width * sizeof(float));
      for (int64_t j = 0; j < take; ++j)
        optical[r] += static_cast<double>(std::exp(o[(offset[a] + j) * out_width] + offset_f) * (t1[first + j] - t0[first + j]));
      done[r] += take;
    }
    std::vector<int64_t> next;
    for (int64_t r : alive)
      if (done[r] < count[r] && optical[r] < stop_optical) next.push_back(r);
    alive.swap(next);
    if (round >= 1) size *= 2;
  }

  // The keep rule over the evaluated samples, ray by ray in order, as kept_rows computes it on
  // them: sigma = exp(raw + offset) (torch's add and exp over the same strided column), tau = sigma delta, the
  // exclusive sum by ray from one float64 cumsum over the batch, T = exp(-that, in float32),
  // kept where T > min_transmittance.
  std::vector<int64_t> seen;  // marched rows evaluated, in order
  seen.reserve(n_samples);
  for (int64_t r = 0; r < n_rays; ++r)
    for (int64_t j = 0; j < done[r]; ++j) seen.push_back(start[r] + j);
  const int64_t n_seen = static_cast<int64_t>(seen.size());
  auto raw = torch::empty({n_seen, out_width}, options);  // only its first column is read
  float* raw_rows = raw.data_ptr<float>();
  for (int64_t k = 0; k < n_seen; ++k) raw_rows[k * out_width] = output_rows[seen[k] * out_width];
  const auto sigmas = raw_density_offset == 0.0 ? torch::exp(raw.select(1, 0)) : torch::exp(raw.select(1, 0) + raw_density_offset);
  const float* sigma = sigmas.data_ptr<float>();
  auto minus_before = torch::empty({n_seen}, options);
  float* minus = minus_before.data_ptr<float>();
  {
    const int64_t* ray = ray_indices.data_ptr<int64_t>();
    double inclusive = 0.0, ray_start = 0.0;
    for (int64_t k = 0; k < n_seen; ++k) {
      const double wide = static_cast<double>(sigma[k] * (t1[seen[k]] - t0[seen[k]]));
      inclusive += wide;
      const double exclusive = inclusive - wide;
      if (k == 0 || ray[seen[k]] != ray[seen[k - 1]]) ray_start = exclusive;
      minus[k] = -static_cast<float>(exclusive - ray_start);
    }
  }
  const auto keep = torch::gt(torch::exp(minus_before), min_transmittance);
  const bool* keeping = keep.data_ptr<bool>();
  std::vector<int64_t> kept_rows;
  kept_rows.reserve(n_seen);
  for (int64_t k = 0; k < n_seen; ++k)
    if (keeping[k]) kept_rows.push_back(seen[k]);
  const int64_t n_kept = static_cast<int64_t>(kept_rows.size());
  auto kept = torch::empty({n_kept}, ray_indices.options());
  std::memcpy(kept.data_ptr<int64_t>(), kept_rows.data(), n_kept * sizeof(int64_t));
  if (n_kept == n_samples) return {features, outputs, kept, evaluated};  // every sample kept: no copies
  auto kept_features = torch::empty({n_kept, encoded_width}, options);
  auto kept_outputs = torch::empty({n_kept, out_width}, options);
  float *kf = kept_features.data_ptr<float>(), *ko = kept_outputs.data_ptr<float>();
#pragma omp parallel for schedule(static) if (n_kept > 4096)
  for (int64_t k = 0; k < n_kept; ++k) {
    std::memcpy(kf + k * encoded_width, feature_rows + kept_rows[k] * encoded_width, encoded_width * sizeof(float));
    std::memcpy(ko + k * out_width, output_rows + kept_rows[k] * out_width, out_width * sizeof(float));
  }
  return {kept_features, kept_outputs, kept, evaluated};
}
