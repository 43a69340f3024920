// What the fused MLP kernels share (csrc/mlp.cpp on AMX tiles, csrc/mlp_f32.cpp in AVX-512 or AVX2):
// cache-line-aligned buffers and the check of an MLP's shapes.
#pragma once
#include <torch/extension.h>
#include <cstdint>
#include <new>
#include <vector>

namespace objnerf_mlp {

constexpr int MAX_WIDTH = 64;  // every layer's width, padded to 16, must fit four 16-column tiles or vectors

inline int padded16(int64_t n) { return static_cast<int>((n + 15) / 16 * 16); }

// Buffers aligned to cache lines: a 64-byte load or store that straddles two lines costs about
// three aligned ones (measured on csrc/mlp.cpp's conversions)
template <class T>
struct CacheLineAllocator {
  using value_type = T;
  CacheLineAllocator() = default;
  template <class U>
  CacheLineAllocator(const CacheLineAllocator<U>&) {}
  T* allocate(size_t n) { return static_cast<T*>(::operator new(n * sizeof(T), std::align_val_t(64))); }
  void deallocate(T* p, size_t) { ::operator delete(p, std::align_val_t(64)); }
  bool operator==(const CacheLineAllocator&) const { return true; }
  bool operator!=(const CacheLineAllocator&) const { return false; }
};
template <class T>
using Lines = std::vector<T, CacheLineAllocator<T>>;

struct Shapes {
  std::vector<int> width;   // real widths: input, then each layer's output
  std::vector<int> padded;  // the same, rounded up to 16
};

// x: N x in float32; weights: out x in each, of `weight_type`, each taking the one before's outputs
inline Shapes check_shapes(const torch::Tensor& x, const std::vector<torch::Tensor>& weights, torch::ScalarType weight_type,
                           const char* name) {
  TORCH_CHECK(x.device().is_cpu() && x.scalar_type() == torch::kFloat32 && x.dim() == 2, name, ": x must be a 2-D float32 CPU tensor");
  TORCH_CHECK(!weights.empty(), name, ": no layers");
  Shapes s;
  s.width.push_back(static_cast<int>(x.size(1)));
  for (const auto& w : weights) {
    TORCH_CHECK(w.device().is_cpu() && w.scalar_type() == weight_type && w.dim() == 2, name, ": weights must be 2-D ",
                c10::toString(weight_type), " CPU tensors");
    TORCH_CHECK(w.size(1) == s.width.back(), name, ": a layer takes ", w.size(1), " inputs, the one before gives ", s.width.back());
    s.width.push_back(static_cast<int>(w.size(0)));
  }
  for (int w : s.width) {
    TORCH_CHECK(w >= 1 && w <= MAX_WIDTH, name, ": widths must be 1 to ", MAX_WIDTH, ", got ", w);
    s.padded.push_back(padded16(w));
  }
  return s;
}

// grad_out: N x out float32, for x (N x in) through the MLP of shapes s
inline void check_grad_out(const torch::Tensor& grad_out, const torch::Tensor& x, const Shapes& s, const char* name) {
  TORCH_CHECK(grad_out.scalar_type() == torch::kFloat32 && grad_out.dim() == 2 && grad_out.size(0) == x.size(0) &&
                  grad_out.size(1) == s.width.back(), name, ": grad_out must be float32, N x ", s.width.back());
}

// Each thread's weight gradients, a padded out x padded in buffer a layer, summed in thread order
// at the end so that a run's result does not depend on which thread finished first
using ThreadGradients = std::vector<std::vector<Lines<float>>>;

inline std::vector<Lines<float>> zero_weight_gradients(const Shapes& s) {
  std::vector<Lines<float>> dw;
  for (size_t l = 0; l + 1 < s.padded.size(); ++l) dw.emplace_back(static_cast<size_t>(s.padded[l + 1]) * s.padded[l], 0.0f);
  return dw;
}

// The threads' gradients of each layer summed in thread order, unpadded (out x in), appended to result
inline void append_weight_gradients(const ThreadGradients& partial, const Shapes& s, const torch::TensorOptions& options,
                                    std::vector<torch::Tensor>& result) {
  for (size_t l = 0; l + 1 < s.width.size(); ++l) {
    auto grad_w = torch::zeros({s.width[l + 1], s.width[l]}, options);
    float* gw = grad_w.data_ptr<float>();
    for (const auto& thread : partial)
      for (int o = 0; o < s.width[l + 1]; ++o)
        for (int i = 0; i < s.width[l]; ++i) gw[o * s.width[l] + i] += thread[l][o * s.padded[l] + i];
    result.push_back(grad_w);
  }
}

}  // namespace objnerf_mlp
