// The field's bias-free MLPs, forward and backward, in bfloat16 on Intel AMX tiles, a block of
// rows at a time (tiny-cuda-nn's fully fused MLP, for CPUs). objnerf/train/field/mlp.py states the
// equations and keeps the PyTorch paths this is tested against.
//
// Why: each layer through oneDNN reads and writes its activations from and to memory (a 100 k x
// 64 bfloat16 matrix is 12.8 MB, beyond L2), and the backward reads them again, so the products
// run at memory speed, far below the tiles' arithmetic. Here a block of BLOCK rows goes through
// every layer while it is in L1/L2; the backward computes the block's hidden layers again from the
// input instead of keeping them, so memory sees only the input, the output and their gradients.
//
// Rounding: the input, the weights, each hidden layer and each gradient flowing back into a layer
// are rounded to bfloat16 (nearest even, as torch's .to(torch.bfloat16)); products accumulate in
// float32 inside the tiles. The output, the input's gradient and the weights' gradients stay
// float32 (the oneDNN path rounds them to bfloat16 too).
//
// Layouts. AMX multiplies an A tile (16 rows x 32 bfloat16) by a B tile given in pairs of rows
// ("VNNI": B[k/2][n][k%2]) into a 16 x 16 float32 tile. The products the backward needs contract
// over different dimensions: g W (over a layer's outputs) and g^T h (over the rows), so g is laid
// out twice: row-major for the first, and pairs of rows transposed for the second.
#include <torch/extension.h>
#include "mlp_common.h"
#include <algorithm>
#include <cstdint>
#include <cstring>
#include <new>
#include <vector>
#if defined(__AMX_TILE__) && defined(__AMX_BF16__) && defined(__AVX512BF16__) && defined(__AVX512BW__) && defined(__linux__)
#define OBJNERF_AMX 1
#include <immintrin.h>
#include <omp.h>
#include <sys/syscall.h>
#include <unistd.h>
#endif

namespace {

constexpr int BLOCK = 128;     // rows a block: its activations (~150 kB a thread) stay in L2

using objnerf_mlp::Lines;
using objnerf_mlp::MAX_WIDTH;
using objnerf_mlp::padded16;
using objnerf_mlp::Shapes;

Shapes check_shapes(const torch::Tensor& x, const std::vector<torch::Tensor>& weights) {
  return objnerf_mlp::check_shapes(x, weights, torch::kBFloat16, "mlp");
}

#ifdef OBJNERF_AMX

// The weights of layer W (out x in, bfloat16) as B operands, zero-padded to multiples of 16:
// forward (x W^T: B = W^T, in x out): fwd[k/2][n][k%2] = W[n][k];
// backward (g W: B = W, out x in):    bwd[n/2][k][n%2] = W[n][k].
struct PackedLayer {
  Lines<uint16_t> fwd, bwd;
};

PackedLayer pack(const torch::Tensor& weight, int in_padded, int out_padded) {
  auto w = weight.contiguous();
  const auto* src = reinterpret_cast<const uint16_t*>(w.data_ptr<at::BFloat16>());
  const int64_t out = w.size(0), in = w.size(1);
  PackedLayer p{Lines<uint16_t>(static_cast<size_t>(in_padded) * out_padded, 0),
                Lines<uint16_t>(static_cast<size_t>(in_padded) * out_padded, 0)};
  for (int64_t n = 0; n < out; ++n)
    for (int64_t k = 0; k < in; ++k) {
      p.fwd[(k / 2) * out_padded * 2 + n * 2 + k % 2] = src[n * in + k];
      p.bwd[(n / 2) * in_padded * 2 + k * 2 + n % 2] = src[n * in + k];
    }
  return p;
}

// a bfloat16 vector's bits as integers
inline __m256i bits(__m256bh v) {
  __m256i out;
  std::memcpy(&out, &v, sizeof out);
  return out;
}

bool tiles_permitted() {
  // Linux hands out the tiles' 8 kB of state only on request (oneDNN asks too; asking again is harmless)
  static const bool ok = syscall(SYS_arch_prctl, 0x1023 /* ARCH_REQ_XCOMP_PERM */, 18 /* XFEATURE_XTILEDATA */) == 0;
  return ok;
}

struct alignas(64) TileConfig {
  uint8_t palette = 1, start_row = 0, reserved[14] = {};
  uint16_t colsb[16] = {};
  uint8_t rows[16] = {};
};

// tiles 0-3: float32 results, 16 x 16 each; 4 and 5: A and B with 32 values a row (K = 32);
// 6 and 7: A and B for a remaining K = 16
void configure_tiles() {
  TileConfig c;
  for (int t = 0; t < 6; ++t) c.rows[t] = 16, c.colsb[t] = 64;
  c.rows[6] = 16, c.colsb[6] = 32;
  c.rows[7] = 8, c.colsb[7] = 64;
  _tile_loadconfig(&c);
}

// C (M x 16 NB, float32, row stride ldc) = or += A (M x K bfloat16, row stride lda) B, with B in
// pairs of rows (B[k/2][n][k%2], 16 NB columns). M and K multiples of 16.
template <int NB>
void gemm(const uint16_t* A, int64_t lda, const uint16_t* B, int K, float* C, int64_t ldc, int M, bool accumulate) {
  constexpr int N = 16 * NB;
  for (int m = 0; m < M; m += 16) {
    float* c = C + m * ldc;
    const uint16_t* a = A + m * lda;
#define OBJNERF_START(j) if (NB > j) { if (accumulate) _tile_loadd(j, c + 16 * j, ldc * 4); else _tile_zero(j); }
    OBJNERF_START(0) OBJNERF_START(1) OBJNERF_START(2) OBJNERF_START(3)
#undef OBJNERF_START
    int k = 0;
    for (; k + 32 <= K; k += 32) {
      _tile_loadd(4, a + k, lda * 2);
#define OBJNERF_STEP(j) if (NB > j) { _tile_loadd(5, B + (k / 2) * N * 2 + 32 * j, N * 4); _tile_dpbf16ps(j, 4, 5); }
      OBJNERF_STEP(0) OBJNERF_STEP(1) OBJNERF_STEP(2) OBJNERF_STEP(3)
#undef OBJNERF_STEP
    }
    if (k < K) {
      _tile_loadd(6, a + k, lda * 2);
#define OBJNERF_STEP(j) if (NB > j) { _tile_loadd(7, B + (k / 2) * N * 2 + 32 * j, N * 4); _tile_dpbf16ps(j, 6, 7); }
      OBJNERF_STEP(0) OBJNERF_STEP(1) OBJNERF_STEP(2) OBJNERF_STEP(3)
#undef OBJNERF_STEP
    }
#define OBJNERF_STORE(j) if (NB > j) _tile_stored(j, c + 16 * j, ldc * 4);
    OBJNERF_STORE(0) OBJNERF_STORE(1) OBJNERF_STORE(2) OBJNERF_STORE(3)
#undef OBJNERF_STORE
  }
}

void gemm_n(int N, const uint16_t* A, int64_t lda, const uint16_t* B, int K, float* C, int64_t ldc, int M, bool accumulate) {
  switch (N / 16) {
    case 1: gemm<1>(A, lda, B, K, C, ldc, M, accumulate); break;
    case 2: gemm<2>(A, lda, B, K, C, ldc, M, accumulate); break;
    case 3: gemm<3>(A, lda, B, K, C, ldc, M, accumulate); break;
    default: gemm<4>(A, lda, B, K, C, ldc, M, accumulate); break;
  }
}

// Each conversion below writes a block in bfloat16 twice when `pairs` is given: row-major (an A
// operand) and in pairs of rows, pairs[r/2][c][r%2] = x[r][c] (a B operand over the rows).

// two rows of 16 bfloat16 values each -> row-major and paired
inline void store_two_rows(__m256i even, __m256i odd, int n, int r, int c, uint16_t* x, uint16_t* pairs) {
  _mm256_store_si256(reinterpret_cast<__m256i*>(x + r * n + c), even);
  _mm256_store_si256(reinterpret_cast<__m256i*>(x + (r + 1) * n + c), odd);
  if (pairs) {
    const __m512i interleave = _mm512_set_epi16(31, 15, 30, 14, 29, 13, 28, 12, 27, 11, 26, 10, 25, 9, 24, 8,
                                                23, 7, 22, 6, 21, 5, 20, 4, 19, 3, 18, 2, 17, 1, 16, 0);
    const __m512i both = _mm512_inserti64x4(_mm512_castsi256_si512(even), odd, 1);
    _mm512_store_si512(pairs + (r / 2) * n * 2 + c * 2, _mm512_permutexvar_epi16(interleave, both));
  }
}

// 16 values of row r of src (float32, `width` columns, rows [row0, row0 + rows) in the block)
// from column c, in bfloat16; zeros past the rows and the width
inline __m256i source_bf16(const float* src, int64_t width, int64_t row0, int rows, int r, int c) {
  __m512 v = _mm512_setzero_ps();
  if (r < rows && c < width) {
    const __mmask16 mask = width - c >= 16 ? 0xFFFF : static_cast<__mmask16>((1u << (width - c)) - 1);
    v = _mm512_maskz_loadu_ps(mask, src + (row0 + r) * width + c);
  }
  return bits(_mm512_cvtneps_pbh(v));
}

// the block's rows of src into dst (BLOCK x `padded` bfloat16)
void rows_to_bf16(const float* src, int64_t width, int64_t row0, int rows, int padded, uint16_t* dst, uint16_t* pairs) {
  for (int r = 0; r < BLOCK; r += 2)
    for (int c = 0; c < padded; c += 16)
      store_two_rows(source_bf16(src, width, row0, rows, r, c), source_bf16(src, width, row0, rows, r + 1, c), padded, r, c,
                     dst, pairs);
}

// h = bfloat16(relu(z)) for a BLOCK x n block. max(0, z) returns its second operand z when z
// is NaN or -0, so NaNs carry on and -0 stays -0, as in torch.relu.
void relu_to_bf16(const float* z, int n, uint16_t* h, uint16_t* pairs) {
  const __m512 zero = _mm512_setzero_ps();
  for (int r = 0; r < BLOCK; r += 2)
    for (int c = 0; c < n; c += 16)
      store_two_rows(bits(_mm512_cvtneps_pbh(_mm512_max_ps(zero, _mm512_load_ps(z + r * n + c)))),
                     bits(_mm512_cvtneps_pbh(_mm512_max_ps(zero, _mm512_load_ps(z + (r + 1) * n + c)))), n, r, c, h, pairs);
}

// g = bfloat16(d) where h > 0, else 0 (ReLU's derivative). On bfloat16 bits as integers, h > 0
// is 0 < h <= +inf (0x7F80): negatives, -0 and NaNs (above +inf) fail it, as in torch.
inline __m256i masked_row(const float* d, const uint16_t* h, int i) {
  const __m256i hv = _mm256_load_si256(reinterpret_cast<const __m256i*>(h + i));
  const __mmask16 positive = _mm256_cmpgt_epi16_mask(hv, _mm256_setzero_si256()) &
                             _mm256_cmple_epi16_mask(hv, _mm256_set1_epi16(0x7F80));
  return _mm256_maskz_mov_epi16(positive, bits(_mm512_cvtneps_pbh(_mm512_load_ps(d + i))));
}

void masked_to_bf16(const float* d, const uint16_t* h, int n, uint16_t* g, uint16_t* pairs) {
  for (int r = 0; r < BLOCK; r += 2)
    for (int c = 0; c < n; c += 16) store_two_rows(masked_row(d, h, r * n + c), masked_row(d, h, (r + 1) * n + c), n, r, c, g, pairs);
}

// dst (16 x 16 32-bit values, row stride dst_stride) = the transpose of src: unpacking 32- then
// 64-bit halves transposes the 4 x 4 blocks inside each 128-bit lane, then two rounds of lane
// shuffles transpose the 4 x 4 lanes
inline void transpose16x16(const int32_t* src, int64_t src_stride, int32_t* dst, int64_t dst_stride) {
  __m512i r[16], t[16];
  for (int i = 0; i < 16; ++i) r[i] = _mm512_loadu_si512(src + i * src_stride);
  for (int i = 0; i < 16; i += 2) {
    t[i] = _mm512_unpacklo_epi32(r[i], r[i + 1]);
    t[i + 1] = _mm512_unpackhi_epi32(r[i], r[i + 1]);
  }
  for (int i = 0; i < 16; i += 4) {  // r[i + m], lane L: column 4L + m of rows i .. i + 3
    r[i] = _mm512_unpacklo_epi64(t[i], t[i + 2]);
    r[i + 1] = _mm512_unpackhi_epi64(t[i], t[i + 2]);
    r[i + 2] = _mm512_unpacklo_epi64(t[i + 1], t[i + 3]);
    r[i + 3] = _mm512_unpackhi_epi64(t[i + 1], t[i + 3]);
  }
  for (int m = 0; m < 4; ++m) {
    const __m512i x0 = _mm512_shuffle_i32x4(r[m], r[4 + m], 0x44), x1 = _mm512_shuffle_i32x4(r[m], r[4 + m], 0xEE);
    const __m512i x2 = _mm512_shuffle_i32x4(r[8 + m], r[12 + m], 0x44), x3 = _mm512_shuffle_i32x4(r[8 + m], r[12 + m], 0xEE);
    _mm512_storeu_si512(dst + m * dst_stride, _mm512_shuffle_i32x4(x0, x2, 0x88));
    _mm512_storeu_si512(dst + (4 + m) * dst_stride, _mm512_shuffle_i32x4(x0, x2, 0xDD));
    _mm512_storeu_si512(dst + (8 + m) * dst_stride, _mm512_shuffle_i32x4(x1, x3, 0x88));
    _mm512_storeu_si512(dst + (12 + m) * dst_stride, _mm512_shuffle_i32x4(x1, x3, 0xDD));
  }
}

// A operand over the rows: out[c][r/2] (a pair) = pairs[r/2][c], an n x BLOCK bfloat16 matrix,
// g^T with its rows paired
void transpose_pairs(const uint16_t* pairs, int n, uint16_t* out) {
  const auto* src = reinterpret_cast<const int32_t*>(pairs);
  auto* dst = reinterpret_cast<int32_t*>(out);
  for (int p = 0; p < BLOCK / 2; p += 16)
    for (int c = 0; c < n; c += 16) transpose16x16(src + p * n + c, n, dst + c * (BLOCK / 2) + p, BLOCK / 2);
}

struct Buffers {
  std::vector<Lines<uint16_t>> hidden, hidden_pairs;  // h_0 .. h_{L-1}: BLOCK x padded width
  Lines<float> z;                                      // a product's result: BLOCK x MAX_WIDTH
  Lines<uint16_t> g, g_pairs, g_t;
  explicit Buffers(int layers)
      : hidden(layers, Lines<uint16_t>(BLOCK * MAX_WIDTH)), hidden_pairs(layers, Lines<uint16_t>(BLOCK * MAX_WIDTH)),
        z(BLOCK * MAX_WIDTH), g(BLOCK * MAX_WIDTH), g_pairs(BLOCK * MAX_WIDTH), g_t(BLOCK * MAX_WIDTH) {}
};

// h_0 .. h_{L-1} of the rows [row0, row0 + rows), paired too for the backward (`backward`);
// without it the last layer's product, the output, is left in b.z
void forward_block(const float* x, int64_t row0, int rows, const Shapes& s, const std::vector<PackedLayer>& packed,
                   Buffers& b, bool backward) {
  const int L = static_cast<int>(packed.size());
  auto pairs = [&](int l) { return backward ? b.hidden_pairs[l].data() : nullptr; };
  rows_to_bf16(x, s.width[0], row0, rows, s.padded[0], b.hidden[0].data(), pairs(0));
  for (int l = 0; l < L; ++l) {
    if (l == L - 1 && backward) break;
    gemm_n(s.padded[l + 1], b.hidden[l].data(), s.padded[l], packed[l].fwd.data(), s.padded[l], b.z.data(), s.padded[l + 1], BLOCK, false);
    if (l < L - 1) relu_to_bf16(b.z.data(), s.padded[l + 1], b.hidden[l + 1].data(), pairs(l + 1));
  }
}

#endif  // OBJNERF_AMX

}  // namespace

bool mlp_amx() {
#ifdef OBJNERF_AMX
  return tiles_permitted();
#else
  return false;
#endif
}

// The MLP's output (N x out, float32) for x (N x in, float32) and bfloat16 weights (out x in each).
torch::Tensor mlp_forward(torch::Tensor x, std::vector<torch::Tensor> weights) {
  const Shapes s = check_shapes(x, weights);
  TORCH_CHECK(mlp_amx(), "mlp: this build or this CPU has no AMX tiles");
  x = x.contiguous();
  const int64_t n = x.size(0);
  auto out = torch::empty({n, s.width.back()}, x.options());
#ifdef OBJNERF_AMX
  std::vector<PackedLayer> packed;
  for (size_t l = 0; l < weights.size(); ++l) packed.push_back(pack(weights[l], s.padded[l], s.padded[l + 1]));
  const float* xp = x.data_ptr<float>();
  float* op = out.data_ptr<float>();
  const int n_out = s.width.back(), n_out_padded = s.padded.back();
  const int64_t blocks = (n + BLOCK - 1) / BLOCK;
#pragma omp parallel if (blocks > 1)
  {
    configure_tiles();
    Buffers b(static_cast<int>(weights.size()));
#pragma omp for schedule(static)
    for (int64_t block = 0; block < blocks; ++block) {
      const int64_t row0 = block * BLOCK;
      const int rows = static_cast<int>(std::min<int64_t>(BLOCK, n - row0));
      forward_block(xp, row0, rows, s, packed, b, false);
      for (int r = 0; r < rows; ++r) std::memcpy(op + (row0 + r) * n_out, b.z.data() + r * n_out_padded, n_out * sizeof(float));
    }
    _tile_release();
  }
#endif
  return out;
}

// [the input's gradient (N x in; empty unless want_input_grad), each weight's gradient (out x in)],
// float32, for the output's gradient grad_out (N x out, float32).
std::vector<torch::Tensor> mlp_backward(torch::Tensor x, std::vector<torch::Tensor> weights, torch::Tensor grad_out, bool want_input_grad) {
  const Shapes s = check_shapes(x, weights);
  TORCH_CHECK(mlp_amx(), "mlp: this build or this CPU has no AMX tiles");
  objnerf_mlp::check_grad_out(grad_out, x, s, "mlp");
  x = x.contiguous();
  grad_out = grad_out.contiguous();
  const int64_t n = x.size(0);
  const int L = static_cast<int>(weights.size());
  auto grad_x = want_input_grad ? torch::empty({n, s.width[0]}, x.options()) : torch::Tensor();
  std::vector<torch::Tensor> result{grad_x};
#ifdef OBJNERF_AMX
  std::vector<PackedLayer> packed;
  for (int l = 0; l < L; ++l) packed.push_back(pack(weights[l], s.padded[l], s.padded[l + 1]));
  const float* xp = x.data_ptr<float>();
  const float* gp = grad_out.data_ptr<float>();
  float* gxp = want_input_grad ? grad_x.data_ptr<float>() : nullptr;
  const int64_t blocks = (n + BLOCK - 1) / BLOCK;
  const int threads = blocks > 1 ? omp_get_max_threads() : 1;
  objnerf_mlp::ThreadGradients partial(threads);  // summed in thread order: deterministic
#pragma omp parallel num_threads(threads)
  {
    configure_tiles();
    Buffers b(L);
    auto& dw = partial[omp_get_thread_num()] = objnerf_mlp::zero_weight_gradients(s);
#pragma omp for schedule(static)
    for (int64_t block = 0; block < blocks; ++block) {
      const int64_t row0 = block * BLOCK;
      const int rows = static_cast<int>(std::min<int64_t>(BLOCK, n - row0));
      forward_block(xp, row0, rows, s, packed, b, true);
      rows_to_bf16(gp, s.width[L], row0, rows, s.padded[L], b.g.data(), b.g_pairs.data());
      for (int l = L - 1; l >= 0; --l) {
        const int in = s.padded[l], out = s.padded[l + 1];
        // dLoss/dW_l += g^T h_{l-1}: A = g^T (out x rows, rows paired), B = h over the rows
        transpose_pairs(b.g_pairs.data(), out, b.g_t.data());
        gemm_n(in, b.g_t.data(), BLOCK, b.hidden_pairs[l].data(), BLOCK, dw[l].data(), in, out, true);
        if (l == 0 && !want_input_grad) break;
        // the gradient flowing into the layer: g W_l (rows x in)
        gemm_n(in, b.g.data(), out, packed[l].bwd.data(), out, b.z.data(), in, BLOCK, false);
        if (l > 0) {
          masked_to_bf16(b.z.data(), b.hidden[l].data(), in, b.g.data(), b.g_pairs.data());
        } else {
          for (int r = 0; r < rows; ++r)
            std::memcpy(gxp + (row0 + r) * s.width[0], b.z.data() + r * in, s.width[0] * sizeof(float));
        }
      }
    }
    _tile_release();
  }
  objnerf_mlp::append_weight_gradients(partial, s, x.options(), result);
#endif
  return result;
}
