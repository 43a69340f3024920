// The field's bias-free MLPs, forward and backward, in float32, a block of rows at a time: the
// fused MLP of csrc/mlp.cpp for CPUs without AMX tiles, with AVX-512 products (kernel "avx512")
// or AVX2 ones (kernel "avx2": AMD Zen and older Intel CPUs, common on compute clusters).
// objnerf/train/field/mlp.py states the equations and keeps the plain PyTorch path this is tested
// against.
//
// Why: through torch each layer is one product over every row (a 100 k x 64 float32 matrix is
// 25.6 MB, beyond L2) followed by a ReLU pass, and the backward reads the hidden layers again and
// runs a ReLU-mask pass; on a 2-core AVX-512 Xeon without AMX the products and ReLU passes were
// 38 % of a training step (docs/performance.md). Here a block of BLOCK rows goes
// through every layer while it is in L1/L2, with the ReLU applied to each result as it leaves
// the registers. The backward either computes the block's hidden layers again from the input (as
// csrc/mlp.cpp does on AMX, where products are cheap), or, given the hidden layers that
// mlp_forward_f32_keeping kept (N x 64 floats a layer), reads them: in float32 recomputing them
// was about a quarter of the backward's products, dearer than reading them back from memory
// (docs/performance.md). Both give the same bits.
//
// Every product is C (M x N) (+)= A (M x K) B (K x N), B row-major with N a multiple of 16 (at
// most 64), A read through strides, so the same register-blocked loop serves
//   the forward    z   = h W^T      (A = h, B = W^T),
//   the backward   g'  = g W        (A = g, B = W), masked by h > 0 afterwards,
//   the weights    dW += g^T h      (A = g^T, read through strides; B = h).
// Both kernels sum each result over k in order with one fused multiply-add a term, so they give
// the same bits (tests/test_train.py checks it where both are built); the order differs from
// torch's, so results differ from the plain path in the last bits (checked against float64).
#include <torch/extension.h>
#include "mlp_common.h"
#include <algorithm>
#include <cstdint>
#include <cstring>
#include <new>
#include <string>
#include <type_traits>
#include <vector>
#if defined(__AVX512F__)
#define OBJNERF_AVX512_MLP 1
#endif
#if defined(__AVX2__) && defined(__FMA__)
#define OBJNERF_AVX2_MLP 1
#endif
#if defined(OBJNERF_AVX512_MLP) || defined(OBJNERF_AVX2_MLP)
#define OBJNERF_VECTOR_MLP 1
#include <immintrin.h>
#include <omp.h>
#endif

std::vector<std::string> mlp_f32_kernels_built();

namespace {

constexpr int BLOCK = 64;  // rows a block: its activations (~50 kB a thread) stay in L2
constexpr int ROW_GRANULE = 8;  // a block's row count is rounded up to this: every M below is a multiple of 8
// rows rounded up to ROW_GRANULE (a block's, or a whole input's: the kept hidden layers' rows)
template <class Int>
Int rounded_rows(Int rows) { return (rows + ROW_GRANULE - 1) / ROW_GRANULE * ROW_GRANULE; }

using objnerf_mlp::Lines;
using objnerf_mlp::MAX_WIDTH;
using objnerf_mlp::padded16;
using objnerf_mlp::Shapes;

Shapes check_shapes(const torch::Tensor& x, const std::vector<torch::Tensor>& weights) {
  return objnerf_mlp::check_shapes(x, weights, torch::kFloat32, "mlp_f32");
}

#ifdef OBJNERF_AVX512_MLP
// Products in 16-float vectors: rows a register block, 8 for one or two vectors of columns, 4 for
// three or four, so that each product keeps 8 to 16 accumulators in flight (an FMA's latency is 4
// cycles) and at most 21 of the 32 vector registers busy
struct Avx512 {
  // C[m][0..16 NB) (+)= sum_k A(m, k) B[k][..] for the ROWS rows m0 .. m0 + ROWS, A(m, k) at
  // A[m * a_row + k * a_col]; relu: C = max(0, C) as it is stored (torch.relu's NaN and -0: max
  // returns its second operand when either is NaN or both are zeros)
  template <int NB, int ROWS>
  static inline void rows_times(const float* A, int64_t a_row, int64_t a_col, const float* B, int64_t ldb, int K, float* C,
                                int64_t ldc, bool accumulate, bool relu) {
    constexpr int NV = NB;
    __m512 acc[ROWS][NV];
    for (int r = 0; r < ROWS; ++r)
      for (int j = 0; j < NV; ++j) acc[r][j] = accumulate ? _mm512_load_ps(C + r * ldc + 16 * j) : _mm512_setzero_ps();
    for (int k = 0; k < K; ++k) {
      __m512 b[NV];
      for (int j = 0; j < NV; ++j) b[j] = _mm512_load_ps(B + k * ldb + 16 * j);
      for (int r = 0; r < ROWS; ++r) {
        const __m512 a = _mm512_set1_ps(A[r * a_row + k * a_col]);
        for (int j = 0; j < NV; ++j) acc[r][j] = _mm512_fmadd_ps(a, b[j], acc[r][j]);
      }
    }
    const __m512 zero = _mm512_setzero_ps();
    for (int r = 0; r < ROWS; ++r)
      for (int j = 0; j < NV; ++j) _mm512_store_ps(C + r * ldc + 16 * j, relu ? _mm512_max_ps(zero, acc[r][j]) : acc[r][j]);
  }

  // C (M x N, ldc = N) (+)= A (M x K, through strides) B (K x N, its rows ldb >= N apart); M a
  // multiple of the row block (rows_for)
  template <int NB, int ROWS>
  static void product_of(int M, int N, int K, const float* A, int64_t a_row, int64_t a_col, const float* B, int64_t ldb,
                         float* C, bool accumulate, bool relu) {
    for (int m = 0; m < M; m += ROWS)
      rows_times<NB, ROWS>(A + m * a_row, a_row, a_col, B, ldb, K, C + static_cast<int64_t>(m) * N, N, accumulate, relu);
  }

  // the least M >= rows that product takes for N columns (a multiple of its row block)
  static int rows_for(int rows, int N) {
    const int block = N / 16 <= 2 ? 8 : 4;
    return (rows + block - 1) / block * block;
  }

  static void product(int M, int N, int K, const float* A, int64_t a_row, int64_t a_col, const float* B, int64_t ldb,
                      float* C, bool accumulate, bool relu) {
    switch (N / 16) {
      case 1: product_of<1, 8>(M, N, K, A, a_row, a_col, B, ldb, C, accumulate, relu); break;
      case 2: product_of<2, 8>(M, N, K, A, a_row, a_col, B, ldb, C, accumulate, relu); break;
      case 3: product_of<3, 4>(M, N, K, A, a_row, a_col, B, ldb, C, accumulate, relu); break;
      default: product_of<4, 4>(M, N, K, A, a_row, a_col, B, ldb, C, accumulate, relu); break;
    }
  }

  // g = z where h > 0, else +0 (count a multiple of 16)
  static void relu_mask(const float* h, const float* z, float* g, int count) {
    for (int i = 0; i < count; i += 16) {
      const __mmask16 live = _mm512_cmp_ps_mask(_mm512_load_ps(h + i), _mm512_setzero_ps(), _CMP_GT_OQ);
      _mm512_store_ps(g + i, _mm512_maskz_mov_ps(live, _mm512_load_ps(z + i)));
    }
  }
};
#endif  // OBJNERF_AVX512_MLP

#ifdef OBJNERF_AVX2_MLP
// Products in 8-float vectors, with 16 vector registers: a register block is 6 rows by a panel
// of 16 columns (two vectors), 12 accumulators in flight (an FMA's latency is 4 cycles on two
// pipes: 8 is the least that keeps both busy), and per term two loads of B and six broadcasts of
// A for twelve FMAs; rows past the last multiple of 6 (M is even) take 2 or 4 row blocks.
struct Avx2 {
  static constexpr int ROWS = 6, PANEL = 16;

  // C[m][0..16) (+)= sum_k A(m, k) B[k][0..16) for the R rows m0 .. m0 + R, B's rows ldb apart;
  // relu as in the AVX-512 kernel (max returns its second operand on NaN)
  template <int R>
  static inline void rows_times(const float* A, int64_t a_row, int64_t a_col, const float* B, int64_t ldb, int K, float* C,
                                int64_t ldc, bool accumulate, bool relu) {
    __m256 acc[R][2];
    for (int r = 0; r < R; ++r)
      for (int j = 0; j < 2; ++j) acc[r][j] = accumulate ? _mm256_load_ps(C + r * ldc + 8 * j) : _mm256_setzero_ps();
    for (int k = 0; k < K; ++k) {
      const __m256 b0 = _mm256_load_ps(B + k * ldb), b1 = _mm256_load_ps(B + k * ldb + 8);
      for (int r = 0; r < R; ++r) {
        const __m256 a = _mm256_broadcast_ss(A + r * a_row + k * a_col);
        acc[r][0] = _mm256_fmadd_ps(a, b0, acc[r][0]);
        acc[r][1] = _mm256_fmadd_ps(a, b1, acc[r][1]);
      }
    }
    const __m256 zero = _mm256_setzero_ps();
    for (int r = 0; r < R; ++r)
      for (int j = 0; j < 2; ++j) _mm256_store_ps(C + r * ldc + 8 * j, relu ? _mm256_max_ps(zero, acc[r][j]) : acc[r][j]);
  }

  // the least M >= rows that product takes (an even one)
  static int rows_for(int rows, int) { return (rows + 1) / 2 * 2; }

  // C (M x N, ldc = N) (+)= A (M x K, through strides) B (K x N, its rows ldb >= N apart); M
  // even, a group of rows through every panel while its A rows are in L1
  static void product(int M, int N, int K, const float* A, int64_t a_row, int64_t a_col, const float* B, int64_t ldb,
                      float* C, bool accumulate, bool relu) {
    auto rows = [&](auto count, int m) {
      for (int c = 0; c < N; c += PANEL)
        rows_times<decltype(count)::value>(A + m * a_row, a_row, a_col, B + c, ldb, K, C + static_cast<int64_t>(m) * N + c,
                                           N, accumulate, relu);
    };
    int m = 0;
    for (; m + ROWS <= M; m += ROWS) rows(std::integral_constant<int, ROWS>{}, m);
    if (M - m == 4) rows(std::integral_constant<int, 4>{}, m);
    if (M - m == 2) rows(std::integral_constant<int, 2>{}, m);
  }

  // g = z where h > 0, else +0 (count a multiple of 8)
  static void relu_mask(const float* h, const float* z, float* g, int count) {
    const __m256 zero = _mm256_setzero_ps();
    for (int i = 0; i < count; i += 8) {
      const __m256 live = _mm256_cmp_ps(_mm256_load_ps(h + i), zero, _CMP_GT_OQ);
      _mm256_store_ps(g + i, _mm256_and_ps(live, _mm256_load_ps(z + i)));
    }
  }
};
#endif  // OBJNERF_AVX2_MLP

#ifdef OBJNERF_VECTOR_MLP

// A layer's weights twice, zero-padded: W^T (in_p x out_p) for the forward, W (out_p x in_p)
// for the gradient flowing back
struct PaddedLayer {
  Lines<float> transposed, plain;
};

PaddedLayer pad(const torch::Tensor& weight, int in_p, int out_p) {
  auto w = weight.contiguous();
  const float* src = w.data_ptr<float>();
  const int out = static_cast<int>(w.size(0)), in = static_cast<int>(w.size(1));
  PaddedLayer p{Lines<float>(static_cast<size_t>(in_p) * out_p, 0.0f), Lines<float>(static_cast<size_t>(out_p) * in_p, 0.0f)};
  for (int o = 0; o < out; ++o)
    for (int i = 0; i < in; ++i) {
      p.transposed[static_cast<size_t>(i) * out_p + o] = src[o * in + i];
      p.plain[static_cast<size_t>(o) * in_p + i] = src[o * in + i];
    }
  return p;
}

std::vector<PaddedLayer> pad_all(const std::vector<torch::Tensor>& weights, const Shapes& s) {
  std::vector<PaddedLayer> layers;
  for (size_t l = 0; l < weights.size(); ++l) layers.push_back(pad(weights[l], s.padded[l], s.padded[l + 1]));
  return layers;
}

struct Buffers {
  std::vector<Lines<float>> hidden;  // h_0 .. h_{L-1}: BLOCK x padded width
  Lines<float> z, g;                 // a product's result, and the gradient flowing back
  explicit Buffers(int layers)
      : hidden(layers, Lines<float>(BLOCK * MAX_WIDTH, 0.0f)), z(BLOCK * MAX_WIDTH, 0.0f), g(BLOCK * MAX_WIDTH, 0.0f) {}
};

// rows [row0, row0 + rows) of src (N x width) into dst (BLOCK x padded), zeros elsewhere
void load_rows(const float* src, int width, int64_t row0, int rows, int padded, float* dst) {
  std::memset(dst, 0, sizeof(float) * BLOCK * padded);
  for (int r = 0; r < rows; ++r) std::memcpy(dst + r * padded, src + (row0 + r) * width, sizeof(float) * width);
}

// Where layer l's input h_l of the block starting at row0 lives: h_0 (the input, padded) in the
// block's buffer; the hidden layers in `kept` (the N8 x padded rows of each, N8 the rows rounded
// up to 8) when it is given, else in the block's buffers.
inline float* hidden_of(Buffers& b, float* const* kept, int l, int64_t row0, const Shapes& s) {
  return l > 0 && kept != nullptr ? kept[l - 1] + row0 * s.padded[l] : b.hidden[l].data();
}

// h_0 .. h_{L-1} of the block (into `kept` where given), and the last layer's product into b.z
// unless `backward`
template <class Kernel>
void forward_block(const float* x, int64_t row0, int rows, const Shapes& s, const std::vector<PaddedLayer>& layers, Buffers& b,
                   float* const* kept, bool backward) {
  const int L = static_cast<int>(layers.size());
  load_rows(x, s.width[0], row0, rows, s.padded[0], b.hidden[0].data());
  const int m = rounded_rows(rows);
  for (int l = 0; l < L; ++l) {
    if (l == L - 1 && backward) break;
    float* out = l < L - 1 ? hidden_of(b, kept, l + 1, row0, s) : b.z.data();
    Kernel::product(m, s.padded[l + 1], s.padded[l], hidden_of(b, kept, l, row0, s), s.padded[l], 1,
                    layers[l].transposed.data(), s.padded[l + 1], out, false, l < L - 1);
  }
}

// The output (n x out) of the n rows of xp; with `kept`, every hidden layer into it as well
template <class Kernel>
void forward_rows(const float* xp, int64_t n, const Shapes& s, const std::vector<PaddedLayer>& layers, float* op,
                  float* const* kept) {
  const int n_out = s.width.back(), n_out_padded = s.padded.back();
  const int64_t blocks = (n + BLOCK - 1) / BLOCK;
#pragma omp parallel if (blocks > 1)
  {
    Buffers b(static_cast<int>(layers.size()));
#pragma omp for schedule(static)
    for (int64_t block = 0; block < blocks; ++block) {
      const int64_t row0 = block * BLOCK;
      const int rows = static_cast<int>(std::min<int64_t>(BLOCK, n - row0));
      forward_block<Kernel>(xp, row0, rows, s, layers, b, kept, false);
      for (int r = 0; r < rows; ++r) std::memcpy(op + (row0 + r) * n_out, b.z.data() + r * n_out_padded, n_out * sizeof(float));
    }
  }
}

// the block's gradients: the weights' into dw (accumulated), the input's first gx_columns
// columns into gxp (N x gx_columns) unless it is null; the hidden layers from `kept` where given
// (mlp_forward_f32_keeping's), else computed again
template <class Kernel>
void backward_rows(const float* xp, const float* gp, int64_t n, const Shapes& s, const std::vector<PaddedLayer>& layers,
                   float* const* kept, float* gxp, int gx_columns, objnerf_mlp::ThreadGradients& partial) {
  const int L = static_cast<int>(layers.size());
  const int64_t blocks = (n + BLOCK - 1) / BLOCK;
#pragma omp parallel num_threads(static_cast<int>(partial.size()))
  {
    Buffers b(L);
    auto& dw = partial[omp_get_thread_num()] = objnerf_mlp::zero_weight_gradients(s);
#pragma omp for schedule(static)
    for (int64_t block = 0; block < blocks; ++block) {
      const int64_t row0 = block * BLOCK;
      const int rows = static_cast<int>(std::min<int64_t>(BLOCK, n - row0));
      const int m = rounded_rows(rows);
      if (kept != nullptr) {
        load_rows(xp, s.width[0], row0, rows, s.padded[0], b.hidden[0].data());
      } else {
        forward_block<Kernel>(xp, row0, rows, s, layers, b, nullptr, true);
      }
      load_rows(gp, s.width[L], row0, rows, s.padded[L], b.g.data());
      for (int l = L - 1; l >= 0; --l) {
        const int in = s.padded[l], out = s.padded[l + 1];
        // Only the layer's real outputs carry gradient: g's padded columns and W_l's padded rows
        // are zeros, whose terms change no sum. So dW_l's rows past them (which stay zero) are
        // not computed, and g W_l is contracted over the real outputs only: for the colour MLP's
        // 3 outputs, padded to 16, 1,600 of its backward's 14,336 multiply-adds a row.
        const int live_out = s.width[l + 1];
        // dLoss/dW_l += g^T h_{l-1}: A(o, r) = g[r][o], contracted over the block's rows
        const float* h = hidden_of(b, kept, l, row0, s);
        Kernel::product(std::min(out, Kernel::rows_for(live_out, in)), in, rows, b.g.data(), 1, out, h, in, dw[l].data(),
                        true, false);
        if (l == 0 && gxp == nullptr) break;
        // the gradient flowing into the layer: g W_l (rows x in), then the ReLU's mask h > 0; into
        // the input, only its wanted columns (the colour MLP's first 16 of 32: its view
        // directions need none), 1,024 more multiply-adds a row spared
        const int columns = l > 0 ? in : padded16(gx_columns);
        Kernel::product(m, columns, live_out, b.g.data(), out, 1, layers[l].plain.data(), in, b.z.data(), false, false);
        if (l > 0) {
          Kernel::relu_mask(h, b.z.data(), b.g.data(), m * in);
        } else {
          for (int r = 0; r < rows; ++r)
            std::memcpy(gxp + (row0 + r) * gx_columns, b.z.data() + r * columns, gx_columns * sizeof(float));
        }
      }
    }
  }
}

#endif  // OBJNERF_VECTOR_MLP

void check_kernel(const std::string& kernel) {
  const auto built = mlp_f32_kernels_built();
  TORCH_CHECK(std::find(built.begin(), built.end(), kernel) != built.end(), "mlp_f32: kernel '", kernel,
              "' is not built here (this CPU or compiler lacks it); built: ", c10::Join(", ", built));
}

}  // namespace

// The kernels this build holds, fastest first: "avx512" (AVX-512F), "avx2" (AVX2 and FMA).
std::vector<std::string> mlp_f32_kernels_built() {
  std::vector<std::string> built;
#ifdef OBJNERF_AVX512_MLP
  built.push_back("avx512");
#endif
#ifdef OBJNERF_AVX2_MLP
  built.push_back("avx2");
#endif
  return built;
}

// The hidden layers' tensors a forward keeps: h_1 .. h_{L-1}, each N8 x padded width (N8: the
// rows rounded up to 8; the rows past N are zeros)
std::vector<torch::Tensor> kept_hidden_layers(int64_t n, const Shapes& s, const torch::TensorOptions& options) {
  std::vector<torch::Tensor> kept;
  const int64_t rows = rounded_rows(n);
  for (size_t l = 1; l + 1 < s.padded.size(); ++l) kept.push_back(torch::empty({rows, s.padded[l]}, options));
  return kept;
}

std::vector<float*> pointers_of(std::vector<torch::Tensor>& kept) {
  std::vector<float*> pointers;
  for (auto& t : kept) pointers.push_back(t.data_ptr<float>());
  return pointers;
}

torch::Tensor forward_f32(torch::Tensor x, const std::vector<torch::Tensor>& weights, const std::string& kernel,
                          std::vector<torch::Tensor>* kept) {
  const Shapes s = check_shapes(x, weights);
  check_kernel(kernel);
  x = x.contiguous();
  const int64_t n = x.size(0);
  auto out = torch::empty({n, s.width.back()}, x.options());
  if (kept != nullptr) *kept = kept_hidden_layers(n, s, x.options());
#ifdef OBJNERF_VECTOR_MLP
  const auto layers = pad_all(weights, s);
  std::vector<float*> kept_pointers = kept != nullptr ? pointers_of(*kept) : std::vector<float*>();
  float* const* kp = kept != nullptr ? kept_pointers.data() : nullptr;
#ifdef OBJNERF_AVX512_MLP
  if (kernel == "avx512") forward_rows<Avx512>(x.data_ptr<float>(), n, s, layers, out.data_ptr<float>(), kp);
#endif
#ifdef OBJNERF_AVX2_MLP
  if (kernel == "avx2") forward_rows<Avx2>(x.data_ptr<float>(), n, s, layers, out.data_ptr<float>(), kp);
#endif
#endif
  return out;
}

// The MLP's output (N x out) for x (N x in) and weights (out x in each), all float32.
torch::Tensor mlp_forward_f32(torch::Tensor x, std::vector<torch::Tensor> weights, std::string kernel) {
  return forward_f32(x, weights, kernel, nullptr);
}

// [the output, then the hidden layers h_1 .. h_{L-1} (N8 x padded width each) for
// mlp_backward_f32's `kept`]
std::vector<torch::Tensor> mlp_forward_f32_keeping(torch::Tensor x, std::vector<torch::Tensor> weights, std::string kernel) {
  std::vector<torch::Tensor> kept;
  auto out = forward_f32(x, weights, kernel, &kept);
  kept.insert(kept.begin(), out);
  return kept;
}

// [the input's gradient (N x in, or N x input_grad_columns: its first columns; empty unless
// want_input_grad), each weight's gradient (out x in)] for the output's gradient grad_out (N x
// out), all float32. kept: the forward's hidden layers (mlp_forward_f32_keeping) of this very x
// and these weights, or empty to compute them again. input_grad_columns: -1 for every column.
std::vector<torch::Tensor> mlp_backward_f32(torch::Tensor x, std::vector<torch::Tensor> weights, torch::Tensor grad_out,
                                            bool want_input_grad, std::string kernel, std::vector<torch::Tensor> kept,
                                            int64_t input_grad_columns) {
  const Shapes s = check_shapes(x, weights);
  TORCH_CHECK(input_grad_columns == -1 || (input_grad_columns >= 1 && input_grad_columns <= s.width[0]),
              "mlp_f32: input_grad_columns must be -1 (all) or 1 to ", s.width[0], ", got ", input_grad_columns);
  const int gx_columns = input_grad_columns == -1 ? s.width[0] : static_cast<int>(input_grad_columns);
  check_kernel(kernel);
  objnerf_mlp::check_grad_out(grad_out, x, s, "mlp_f32");
  const int64_t n = x.size(0);
  if (!kept.empty()) {
    TORCH_CHECK(kept.size() + 2 == s.padded.size(), "mlp_f32: kept must hold the ", s.padded.size() - 2, " hidden layers");
    for (size_t l = 0; l < kept.size(); ++l) {
      TORCH_CHECK(kept[l].scalar_type() == torch::kFloat32 && kept[l].is_contiguous() && kept[l].dim() == 2 &&
                      kept[l].size(0) == rounded_rows(n) && kept[l].size(1) == s.padded[l + 1],
                  "mlp_f32: kept hidden layers must be mlp_forward_f32_keeping's for this x");
    }
  }
  x = x.contiguous();
  grad_out = grad_out.contiguous();
  auto grad_x = want_input_grad ? torch::empty({n, gx_columns}, x.options()) : torch::Tensor();
  std::vector<torch::Tensor> result{grad_x};
#ifdef OBJNERF_VECTOR_MLP
  const auto layers = pad_all(weights, s);
  const int threads = n > BLOCK ? omp_get_max_threads() : 1;
  objnerf_mlp::ThreadGradients partial(threads);  // summed in thread order: deterministic
  const float *xp = x.data_ptr<float>(), *gp = grad_out.data_ptr<float>();
  float* gxp = want_input_grad ? grad_x.data_ptr<float>() : nullptr;
  std::vector<float*> kept_pointers = pointers_of(kept);
  float* const* kp = kept.empty() ? nullptr : kept_pointers.data();
#ifdef OBJNERF_AVX512_MLP
  if (kernel == "avx512") backward_rows<Avx512>(xp, gp, n, s, layers, kp, gxp, gx_columns, partial);
#endif
#ifdef OBJNERF_AVX2_MLP
  if (kernel == "avx2") backward_rows<Avx2>(xp, gp, n, s, layers, kp, gxp, gx_columns, partial);
#endif
  objnerf_mlp::append_weight_gradients(partial, s, x.options(), result);
#endif
  return result;
}
