// Flushing subnormal floats to zero in every thread of the OpenMP pool, not only the caller's.
//
// torch.set_flush_denormal sets the flags (MXCSR's FTZ and DAZ on x86) of the calling thread
// alone, and OpenMP's worker threads made before the call keep their own. Adam's moments of
// table entries that no ray touches decay into subnormals, and a thread without the flags
// computes those about a hundred times slower: after 2000 steps of the bench's cup the fused
// Adam step took 18.6 ms instead of 8.5 (docs/performance.md).
#include <torch/extension.h>
#include <omp.h>
#include <vector>
#if defined(__SSE__) || defined(__x86_64__)
#include <xmmintrin.h>
#define OBJNERF_HAS_MXCSR 1
#endif

// Sets (on) or clears the flags in every thread of the pool (omp_get_max_threads of them) and
// returns, thread by thread, whether each had both flags set before.
std::vector<bool> flush_subnormals_everywhere(bool on) {
  const int threads = omp_get_max_threads();
  std::vector<int> had(threads, 0);
#ifdef OBJNERF_HAS_MXCSR
  constexpr unsigned FLAGS = 0x8040;  // FTZ (bit 15) | DAZ (bit 6)
#pragma omp parallel num_threads(threads)
  {
    const unsigned csr = _mm_getcsr();
    had[omp_get_thread_num()] = (csr & FLAGS) == FLAGS;
    _mm_setcsr(on ? (csr | FLAGS) : (csr & ~FLAGS));
  }
#endif
  return std::vector<bool>(had.begin(), had.end());
}
