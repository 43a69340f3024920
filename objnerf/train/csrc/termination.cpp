// Early termination in rounds (objnerf/train/render.py, terminate_early): the density pass that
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
// The caller applies the keep rule itself to what was evaluated; a ray stops here only once its
// optical depth exceeds `stop_optical` (the caller passes a margin over the threshold), so every
// sample the one-pass would keep is evaluated.
#include <torch/extension.h>
#include <algorithm>
#include <cmath>
#include <cstring>
#include <string>
#include <vector>

torch::Tensor hashgrid_forward(torch::Tensor points, torch::Tensor tables, std::vector<int64_t> resolutions,
                               std::vector<bool> dense, bool vectorised);
torch::Tensor mlp_forward(torch::Tensor x, std::vector<torch::Tensor> weights);
torch::Tensor mlp_forward_f32(torch::Tensor x, std::vector<torch::Tensor> weights, std::string kernel);

// points: S x 3 (the encoding's unit cube, packed by ray); deltas: S; counts: R (samples of each
// ray, in order); weights: bfloat16 for the AMX MLP (csrc/mlp.cpp), float32 for the fused float32
// one (csrc/mlp_f32.cpp; float32_kernel names which: "avx512" or "avx2"; unused for bfloat16).
// Returns [encoded features S x E, density MLP outputs S x O (rows not evaluated are left unset),
// evaluated R (int64: each ray's evaluated samples, a prefix of its own)].
std::vector<torch::Tensor> density_in_rounds(torch::Tensor points, torch::Tensor deltas, torch::Tensor counts,
                                             torch::Tensor tables, std::vector<int64_t> resolutions, std::vector<bool> dense,
                                             std::vector<torch::Tensor> weights, double stop_optical, int64_t first_round,
                                             std::string float32_kernel) {
  TORCH_CHECK(points.dim() == 2 && points.size(1) == 3 && points.scalar_type() == torch::kFloat32, "points must be S x 3 float32");
  TORCH_CHECK(deltas.dim() == 1 && deltas.size(0) == points.size(0) && deltas.scalar_type() == torch::kFloat32, "deltas must be S float32");
  TORCH_CHECK(counts.dim() == 1 && counts.scalar_type() == torch::kInt64, "counts must be R int64");
  TORCH_CHECK(first_round >= 1, "first_round must be at least 1");
  TORCH_CHECK(!weights.empty(), "no density MLP layers");
  const bool amx = weights[0].scalar_type() == torch::kBFloat16;
  points = points.contiguous();
  deltas = deltas.contiguous();
  counts = counts.contiguous();
  const int64_t n_samples = points.size(0), n_rays = counts.size(0);
  const int64_t* count = counts.data_ptr<int64_t>();
  std::vector<int64_t> start(n_rays);
  int64_t total = 0;
  for (int64_t r = 0; r < n_rays; ++r) start[r] = total, total += count[r];
  TORCH_CHECK(total == n_samples, "counts must add up to the samples");
  const int64_t encoded_width = tables.size(0) * tables.size(2);
  const int64_t out_width = weights.back().size(0);
  auto features = torch::empty({n_samples, encoded_width}, points.options());
  auto outputs = torch::empty({n_samples, out_width}, points.options());
  auto evaluated = torch::zeros({n_rays}, counts.options());
  int64_t* done = evaluated.data_ptr<int64_t>();
  std::vector<double> optical(n_rays, 0.0);
  std::vector<int64_t> alive;
  for (int64_t r = 0; r < n_rays; ++r)
    if (count[r] > 0) alive.push_back(r);
  const float* xyz = points.data_ptr<float>();
  const float* delta = deltas.data_ptr<float>();
  float* feature_rows = features.data_ptr<float>();
  float* output_rows = outputs.data_ptr<float>();
  std::vector<int64_t> offset;  // where each live ray's samples of this round start in the batch
  for (int64_t round = 0, size = first_round; !alive.empty(); ++round) {
    const int64_t n_alive = static_cast<int64_t>(alive.size());
    offset.assign(n_alive + 1, 0);
    for (int64_t a = 0; a < n_alive; ++a) offset[a + 1] = offset[a] + std::min(count[alive[a]] - done[alive[a]], size);
    const int64_t n = offset[n_alive];
    auto batch = torch::empty({n, 3}, points.options());
    float* b = batch.data_ptr<float>();
#pragma omp parallel for schedule(static) if (n_alive > 256)
    for (int64_t a = 0; a < n_alive; ++a) {
      const int64_t first = start[alive[a]] + done[alive[a]];
      std::memcpy(b + 3 * offset[a], xyz + 3 * first, 3 * (offset[a + 1] - offset[a]) * sizeof(float));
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
        optical[r] += static_cast<double>(std::exp(o[(offset[a] + j) * out_width]) * delta[first + j]);
      done[r] += take;
    }
    std::vector<int64_t> next;
    for (int64_t r : alive)
      if (done[r] < count[r] && optical[r] < stop_optical) next.push_back(r);
    alive.swap(next);
    if (round >= 1) size *= 2;
  }
  return {features, outputs, evaluated};
}
