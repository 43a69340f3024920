// Volume compositing of packed samples, forward and backward (objnerf/train/volrend.py,
// composite_reference, is the plain PyTorch definition and the path on CUDA).
//
// Per ray, over its samples i in order, with optical depth tau_i = sigma_i delta_i:
//   T_i = exp(-sum_{j<i} tau_j) (the sum in double, as the reference's exclusive sum),
//   w_i = T_i (1 - exp(-tau_i)),
//   colour = sum w_i c_i, opacity O = sum w_i, depth = sum w_i t_i, final = exp(-sum tau_i),
//   surface = sum (w_i / max(O, 1e-6)) c_i with those weights held fixed.
// The reference runs this as some twenty small PyTorch operators and autograd as as many again
// (about 5 ms of a 50 ms late step); here each ray is one loop, the rays in parallel.
//
// Backward, with v_i = dL/dw_i = g_colour . c_i + g_opacity + g_depth t_i:
//   dL/dtau_k = v_k T_k exp(-tau_k) - sum_{i>k} v_i w_i - g_final final,
//   dL/dsigma_k = delta_k dL/dtau_k,  dL/dc_k = g_colour w_k + g_surface w_k / max(O, 1e-6).
// The suffix sum runs in double from each ray's last sample back.
#include <torch/extension.h>

#include <algorithm>
#include <cmath>
#include <vector>

#include "packed.h"

namespace {

void check(const torch::Tensor& sigmas, const torch::Tensor& colours, const torch::Tensor& deltas,
           const torch::Tensor& t_mid, const torch::Tensor& ray_indices) {
  const int64_t n = sigmas.size(0);
  TORCH_CHECK(sigmas.dim() == 1 && sigmas.scalar_type() == torch::kFloat32, "sigmas must be S float32");
  TORCH_CHECK(colours.dim() == 2 && colours.size(0) == n && colours.size(1) == 3 && colours.scalar_type() == torch::kFloat32,
              "colours must be S x 3 float32");
  TORCH_CHECK(deltas.dim() == 1 && deltas.size(0) == n && deltas.scalar_type() == torch::kFloat32, "deltas must be S float32");
  TORCH_CHECK(t_mid.dim() == 1 && t_mid.size(0) == n && t_mid.scalar_type() == torch::kFloat32, "t_mid must be S float32");
  TORCH_CHECK(ray_indices.dim() == 1 && ray_indices.size(0) == n, "ray_indices must be S int64");
  for (const auto* x : {&sigmas, &colours, &deltas, &t_mid}) TORCH_CHECK(x->is_contiguous(), "inputs must be contiguous");
}

}  // namespace

// Returns [colour R x 3 (without background), opacity R, depth R, final transmittance R,
// surface colour R x 3, weights S]. Inputs contiguous (the caller makes them so).
std::vector<torch::Tensor> composite_forward(torch::Tensor sigmas, torch::Tensor colours, torch::Tensor deltas,
                                             torch::Tensor t_mid, torch::Tensor ray_indices, int64_t n_rays) {
  check(sigmas, colours, deltas, t_mid, ray_indices);
  const auto starts = objnerf_packed::ray_starts(ray_indices, n_rays);
  const auto options = sigmas.options();
  auto colour = torch::zeros({n_rays, 3}, options), surface = torch::zeros({n_rays, 3}, options);
  auto opacity = torch::zeros({n_rays}, options), depth = torch::zeros({n_rays}, options);
  auto final_transmittance = torch::empty({n_rays}, options), weights = torch::empty({sigmas.size(0)}, options);
  const float *sigma = sigmas.data_ptr<float>(), *c = colours.data_ptr<float>(), *delta = deltas.data_ptr<float>(),
              *t = t_mid.data_ptr<float>();
  float *out_colour = colour.data_ptr<float>(), *out_surface = surface.data_ptr<float>(),
        *out_opacity = opacity.data_ptr<float>(), *out_depth = depth.data_ptr<float>(),
        *out_final = final_transmittance.data_ptr<float>(), *w = weights.data_ptr<float>();
#pragma omp parallel for schedule(static) if (n_rays > 1024)
  for (int64_t r = 0; r < n_rays; ++r) {
    double before = 0.0;  // sum of tau over the ray's earlier samples
    float total = 0.0f, o = 0.0f, d = 0.0f, rgb[3] = {0.0f, 0.0f, 0.0f};
    for (int64_t i = starts[r]; i < starts[r + 1]; ++i) {
      const float tau = sigma[i] * delta[i];
      w[i] = std::exp(-static_cast<float>(before)) * (1.0f - std::exp(-tau));
      before += static_cast<double>(tau);
      total += tau;
      o += w[i];
      d += w[i] * t[i];
      for (int a = 0; a < 3; ++a) rgb[a] += w[i] * c[3 * i + a];
    }
    const float held = std::max(o, 1e-6f);
    float s[3] = {0.0f, 0.0f, 0.0f};
    for (int64_t i = starts[r]; i < starts[r + 1]; ++i)
      for (int a = 0; a < 3; ++a) s[a] += (w[i] / held) * c[3 * i + a];
    out_opacity[r] = o, out_depth[r] = d, out_final[r] = std::exp(-total);
    for (int a = 0; a < 3; ++a) out_colour[3 * r + a] = rgb[a], out_surface[3 * r + a] = s[a];
  }
  return {colour, opacity, depth, final_transmittance, surface, weights};
}

// The gradients of composite_forward's first five outputs in, [sigma gradient S, colour
// gradient S x 3] out; weights, opacity and final are what the forward returned.
std::vector<torch::Tensor> composite_backward(torch::Tensor grad_colour, torch::Tensor grad_opacity, torch::Tensor grad_depth,
                                              torch::Tensor grad_final, torch::Tensor grad_surface, torch::Tensor sigmas,
                                              torch::Tensor colours, torch::Tensor deltas, torch::Tensor t_mid,
                                              torch::Tensor ray_indices, torch::Tensor weights, torch::Tensor opacity,
                                              torch::Tensor final_transmittance) {
  check(sigmas, colours, deltas, t_mid, ray_indices);
  const int64_t n_rays = opacity.size(0);
  for (const auto* g : {&grad_colour, &grad_surface})
    TORCH_CHECK(g->dim() == 2 && g->size(0) == n_rays && g->size(1) == 3 && g->is_contiguous(), "colour gradients must be R x 3");
  for (const auto* g : {&grad_opacity, &grad_depth, &grad_final, &final_transmittance})
    TORCH_CHECK(g->dim() == 1 && g->size(0) == n_rays && g->is_contiguous(), "per-ray gradients must be R");
  const auto starts = objnerf_packed::ray_starts(ray_indices, n_rays);
  auto grad_sigmas = torch::empty_like(sigmas), grad_colours = torch::empty_like(colours);
  const float *sigma = sigmas.data_ptr<float>(), *c = colours.data_ptr<float>(), *delta = deltas.data_ptr<float>(),
              *t = t_mid.data_ptr<float>(), *w = weights.data_ptr<float>(), *o = opacity.data_ptr<float>(),
              *fin = final_transmittance.data_ptr<float>(), *gc = grad_colour.data_ptr<float>(),
              *go = grad_opacity.data_ptr<float>(), *gd = grad_depth.data_ptr<float>(), *gf = grad_final.data_ptr<float>(),
              *gs = grad_surface.data_ptr<float>();
  float *g_sigma = grad_sigmas.data_ptr<float>(), *g_c = grad_colours.data_ptr<float>();
#pragma omp parallel for schedule(static) if (n_rays > 1024)
  for (int64_t r = 0; r < n_rays; ++r) {
    const int64_t first = starts[r], end = starts[r + 1];
    if (first == end) continue;
    // T_k exp(-tau_k) = T_{k+1}, the transmittance after sample k, with the forward's roundings
    thread_local std::vector<float> transmitted;
    transmitted.resize(end - first);
    double before = 0.0;
    for (int64_t k = first; k < end; ++k) {
      const float tau = sigma[k] * delta[k];
      transmitted[k - first] = std::exp(-static_cast<float>(before)) * std::exp(-tau);
      before += static_cast<double>(tau);
    }
    const float held = std::max(o[r], 1e-6f);
    const double behind = static_cast<double>(gf[r]) * fin[r];
    double later = 0.0;  // sum_{i>k} v_i w_i
    for (int64_t k = end - 1; k >= first; --k) {
      const double v = static_cast<double>(gc[3 * r] * c[3 * k] + gc[3 * r + 1] * c[3 * k + 1] + gc[3 * r + 2] * c[3 * k + 2]) +
                       go[r] + static_cast<double>(gd[r] * t[k]);
      g_sigma[k] = static_cast<float>((v * transmitted[k - first] - later - behind) * delta[k]);
      later += v * w[k];
      const float fixed = w[k] / held;
      for (int a = 0; a < 3; ++a) g_c[3 * k + a] = gc[3 * r + a] * w[k] + gs[3 * r + a] * fixed;
    }
  }
  return {grad_sigmas, grad_colours};
}
