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
//
// CorotRotations: the element rotations of SimConfig(rotation="large") and the
// preconditioner's node frames in one pass (tripod.fem.elements.rotations and
// tripod.fem.precond.node_rotations; XLA gathers the element nodes into memory, transposes
// them and scatters the tiled rotations in separate passes).
//   x (3, N, B) positions; tets (E, 4) int32; rest (3, 3, E) rest frames, rows first;
//   w (E,) an element's weight in its nodes' frames (V_e / 4); nvi (N,) 1 / the sum of those
//   weights at a node. Q (3, 3, E, B) = F^T rest with F the rows (ex, ey, ez) of the
//   Gram-Schmidt frame of the edges x1 - x0, x2 - x0; R (3, 3, N, B) = nvi_n sum_e w_e Q_e.
//
// Each thread takes whole blocks of copies (each with its own scratch), so no two threads
// write the same output. (Built with -fno-math-errno: with errno semantics g++ does not
// vectorise the square roots' loop, which then ran 3x slower.)
#include <immintrin.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <thread>
#include <vector>

#include "blocks.h"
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
          for (int64_t o = 0; o < nb; o += 16)
            __builtin_prefetch(qe[c][a] + kPrefetch * b_count + o);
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
  tripod::ForBlocks<float>(b_count, kBlock, 6 * n * kBlock,
            [&](int64_t b0, int64_t nb, float* sp) {
              float* so = sp + 3 * n * kBlock;
              Block(p.typed_data(), q.typed_data(), lam.typed_data(), mu.typed_data(),
                    tets.typed_data(), grad.typed_data(), vol.typed_data(),
                    shift.typed_data()[0], out->typed_data(), n, e_count, b_count, b0, nb, sp,
                    so);
            });
  return ffi::Error::Success();
}

constexpr int64_t kRotBlock = 64;

// One block of copies [b0, b0 + nb): the block's positions gathered into contiguous scratch
// rows (as in Block), the node frames summed node-major in scratch (acc[m][k][b], a node's 9
// entries side by side) and written out at the end; each element's rotations staged and
// stored with non-temporal stores where aligned (they are read again only after the whole
// pass: 41 MB at 1,024 copies, so caching them only evicts the scratch).
void RotBlock(const float* x, const int32_t* tets, const float* rest, const float* w,
              const float* nvi, float* q, float* r, float* xs, float* acc, int64_t n,
              int64_t e_count, int64_t b_count, int64_t b0, int64_t nb) {
  for (int64_t k = 0; k < 3 * n; ++k) std::copy_n(x + k * b_count + b0, nb, xs + k * kRotBlock);
  std::fill_n(acc, 9 * n * kRotBlock, 0.0f);
  const bool stream = nb % 8 == 0 && b_count % 8 == 0 &&
                      reinterpret_cast<std::uintptr_t>(q + b0) % 32 == 0;
  alignas(64) float ql[9][kRotBlock];
  for (int64_t e = 0; e < e_count; ++e) {
    const int32_t* t = tets + 4 * e;
    const float* xn[3][3];
    for (int c = 0; c < 3; ++c)
      for (int i = 0; i < 3; ++i) xn[c][i] = xs + (c * n + t[i]) * kRotBlock;
    float fr[3][3];  // rest frame, rows first
    for (int k = 0; k < 3; ++k)
      for (int j = 0; j < 3; ++j) fr[k][j] = rest[(k * 3 + j) * e_count + e];
    float* an[4];
    for (int i = 0; i < 4; ++i) an[i] = acc + t[i] * 9 * kRotBlock;
    const float we = w[e];
#pragma omp simd
    for (int64_t b = 0; b < nb; ++b) {
      float e1[3], e2[3];
      for (int c = 0; c < 3; ++c) {
        e1[c] = xn[c][1][b] - xn[c][0][b];
        e2[c] = xn[c][2][b] - xn[c][0][b];
      }
      const float i1 = 1.0f / std::sqrt(e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2]);
      const float ex[3] = {e1[0] * i1, e1[1] * i1, e1[2] * i1};
      const float cz[3] = {ex[1] * e2[2] - ex[2] * e2[1], ex[2] * e2[0] - ex[0] * e2[2],
                           ex[0] * e2[1] - ex[1] * e2[0]};
      const float iz = 1.0f / std::sqrt(cz[0] * cz[0] + cz[1] * cz[1] + cz[2] * cz[2]);
      const float ez[3] = {cz[0] * iz, cz[1] * iz, cz[2] * iz};
      const float ey[3] = {ez[1] * ex[2] - ez[2] * ex[1], ez[2] * ex[0] - ez[0] * ex[2],
                           ez[0] * ex[1] - ez[1] * ex[0]};
      for (int i = 0; i < 3; ++i)
        for (int j = 0; j < 3; ++j) {
          const float v = ex[i] * fr[0][j] + ey[i] * fr[1][j] + ez[i] * fr[2][j];
          ql[i * 3 + j][b] = v;
          const float vw = we * v;
          for (int k = 0; k < 4; ++k) an[k][(i * 3 + j) * kRotBlock + b] += vw;
        }
    }
    for (int k = 0; k < 9; ++k) {
      float* row = q + (k * e_count + e) * b_count + b0;
      if (stream)
        for (int64_t b = 0; b < nb; b += 8) _mm256_stream_ps(row + b, _mm256_load_ps(ql[k] + b));
      else
        std::copy_n(ql[k], nb, row);
    }
  }
  for (int64_t m = 0; m < n; ++m) {
    const float s = nvi[m];
    for (int64_t k = 0; k < 9; ++k) {
      const float* a = acc + (m * 9 + k) * kRotBlock;
      float* row = r + (k * n + m) * b_count + b0;
      for (int64_t b = 0; b < nb; ++b) row[b] = a[b] * s;
    }
  }
  _mm_sfence();  // the rotations' non-temporal stores, before the thread is joined
}

ffi::Error RotImpl(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::S32> tets,
                   ffi::Buffer<ffi::F32> rest, ffi::Buffer<ffi::F32> w,
                   ffi::Buffer<ffi::F32> nvi, ffi::ResultBuffer<ffi::F32> q,
                   ffi::ResultBuffer<ffi::F32> r) {
  const auto xd = x.dimensions();
  if (xd.size() != 3 || xd[0] != 3) return ffi::Error::InvalidArgument("x must be (3, N, B)");
  const int64_t n = xd[1], b_count = xd[2], e_count = tets.dimensions()[0];
  tripod::ForBlocks<float>(b_count, kRotBlock, 12 * n * kRotBlock,
            [&](int64_t b0, int64_t nb, float* xs) {
              float* acc = xs + 3 * n * kRotBlock;
              RotBlock(x.typed_data(), tets.typed_data(), rest.typed_data(), w.typed_data(),
                       nvi.typed_data(), q->typed_data(), r->typed_data(), xs, acc, n, e_count,
                       b_count, b0, nb);
            });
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

XLA_FFI_DEFINE_HANDLER_SYMBOL(CorotRotations, RotImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
