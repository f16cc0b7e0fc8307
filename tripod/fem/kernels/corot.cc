// The corotational stiffness product sum_e Q_e K0_e Q_e^T p of a batch, in one pass over the
// elements per block of copies: an XLA FFI custom call for CPU, SimConfig(element_kernel=
// "fused") (see tripod/fem/fused.py, which compiles and registers it). XLA CPU emits each of
// an element's 12 output planes as a loop of its own that re-reads the rotations and the
// gathered nodes; this computes them in one pass. Layouts are the library's, copies minor:
//   p, out (3, N, B); Q (3, 3, E, B) with Q[c][a] the (c, a) entry; lam, mu (B,);
//   tets (E, 4) int32; grad (E, 4, 3) shape-function gradients; vol (E,); shift (1,): 0 for
//   the product with a direction p, 1 for the elastic gradient Q K0 (Q^T x - X) of positions
//   x (the identity subtracted from Q^T G, as tripod.fem.elements.corotational_stress_product
//   does with subtract_identity=True).
// Each thread takes whole blocks of copies (each with its own scratch), so no two threads
// write the same output.
#include <algorithm>
#include <cstdint>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kBlock = 64;    // copies per block
constexpr int64_t kPrefetch = 6;  // elements ahead whose rotations are prefetched

// One block of copies [b0, b0 + nb). The block's p and out are gathered into contiguous
// scratch rows (3 N, kBlock): in the (3, N, B) layout a node row of a block is 256 bytes on
// a page of its own, so the elements' scattered node reads and writes would touch ~2,400
// pages per block, more than the TLB holds (3x slower at 1,024 copies than in scratch). The
// rotations are read once each, as they come, with the next elements' prefetched.
void Block(const float* p, const float* q, const float* lam, const float* mu,
           const int32_t* tets, const float* grad, const float* vol, float shift, float* out,
           int64_t n, int64_t e_count, int64_t b_count, int64_t b0, int64_t nb, float* sp,
           float* so) {
  for (int64_t r = 0; r < 3 * n; ++r) {
    std::copy_n(p + r * b_count + b0, nb, sp + r * kBlock);
    std::fill_n(so + r * kBlock, kBlock, 0.0f);
  }
  for (int64_t e = 0; e < e_count; ++e) {
    const int32_t* t = tets + 4 * e;
    const float* g = grad + 12 * e;  // g[3 i + j]
    const float v = vol[e];
    const float* pn[3][4];
    float* on[3][4];
    for (int c = 0; c < 3; ++c)
      for (int i = 0; i < 4; ++i) {
        pn[c][i] = sp + (c * n + t[i]) * kBlock;
        on[c][i] = so + (c * n + t[i]) * kBlock;
      }
    const float* qe[3][3];
    for (int c = 0; c < 3; ++c)
      for (int a = 0; a < 3; ++a) {
        qe[c][a] = q + ((c * 3 + a) * e_count + e) * b_count + b0;
        if (e + kPrefetch < e_count)
          for (int64_t o = 0; o < nb; o += 16) __builtin_prefetch(qe[c][a] + kPrefetch * b_count + o);
      }
#pragma omp simd
    for (int64_t b = 0; b < nb; ++b) {
      float G[3][3], L[3][3], S[3][3], Q[3][3];
      for (int c = 0; c < 3; ++c) {
        const float x0 = pn[c][0][b], x1 = pn[c][1][b], x2 = pn[c][2][b], x3 = pn[c][3][b];
        for (int j = 0; j < 3; ++j)
          G[c][j] = x0 * g[j] + x1 * g[3 + j] + x2 * g[6 + j] + x3 * g[9 + j];
        for (int a = 0; a < 3; ++a) Q[c][a] = qe[c][a][b];
      }
      for (int a = 0; a < 3; ++a)
        for (int j = 0; j < 3; ++j)
          L[a][j] = Q[0][a] * G[0][j] + Q[1][a] * G[1][j] + Q[2][a] * G[2][j];
      const float m = mu[b0 + b], l = lam[b0 + b];
      for (int a = 0; a < 3; ++a) L[a][a] -= shift;
      const float tr = L[0][0] + L[1][1] + L[2][2];
      float sig[3][3];
      for (int a = 0; a < 3; ++a)
        for (int j = 0; j < 3; ++j) sig[a][j] = m * (L[a][j] + L[j][a]) + (a == j ? l * tr : 0.0f);
      for (int c = 0; c < 3; ++c)
        for (int j = 0; j < 3; ++j)
          S[c][j] = v * (Q[c][0] * sig[0][j] + Q[c][1] * sig[1][j] + Q[c][2] * sig[2][j]);
      for (int c = 0; c < 3; ++c)
        for (int i = 0; i < 4; ++i)
          on[c][i][b] += S[c][0] * g[3 * i] + S[c][1] * g[3 * i + 1] + S[c][2] * g[3 * i + 2];
    }
  }
  for (int64_t r = 0; r < 3 * n; ++r) std::copy_n(so + r * kBlock, nb, out + r * b_count + b0);
}

ffi::Error Impl(ffi::Buffer<ffi::F32> p, ffi::Buffer<ffi::F32> q, ffi::Buffer<ffi::F32> lam,
                ffi::Buffer<ffi::F32> mu, ffi::Buffer<ffi::S32> tets,
                ffi::Buffer<ffi::F32> grad, ffi::Buffer<ffi::F32> vol,
                ffi::Buffer<ffi::F32> shift, ffi::ResultBuffer<ffi::F32> out) {
  const auto pd = p.dimensions();
  if (pd.size() != 3 || pd[0] != 3) return ffi::Error::InvalidArgument("p must be (3, N, B)");
  const int64_t n = pd[1], b_count = pd[2], e_count = tets.dimensions()[0];
  const int64_t blocks = (b_count + kBlock - 1) / kBlock;
  const int64_t workers = std::max<int64_t>(
      1, std::min<int64_t>(blocks, std::thread::hardware_concurrency()));
  auto work = [&](int64_t w) {
    std::vector<float> sp(3 * n * kBlock), so(3 * n * kBlock);
    for (int64_t k = w; k < blocks; k += workers) {
      const int64_t b0 = k * kBlock, nb = std::min(kBlock, b_count - b0);
      Block(p.typed_data(), q.typed_data(), lam.typed_data(), mu.typed_data(),
            tets.typed_data(), grad.typed_data(), vol.typed_data(), shift.typed_data()[0],
            out->typed_data(), n, e_count, b_count, b0, nb, sp.data(), so.data());
    }
  };
  std::vector<std::thread> pool;
  for (int64_t w = 1; w < workers; ++w) pool.emplace_back(work, w);
  work(0);
  for (auto& th : pool) th.join();
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(CorotProduct, Impl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
