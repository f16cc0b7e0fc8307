// The cables' embedded points spread onto the mesh nodes: an XLA FFI custom call for CPU (see
// tripod/fem/fused.py, which compiles and registers it), for the cables' geometric stiffness
// and the constraint rows J^T mu inside every CG iteration (tripod.fem.cables._scatter_points).
//   pf (3, C, P, B) point vectors; nodes (C, P, K) int32 and w (C, P, K) each point's embedding
//   nodes and weights; out (3, N, B) = sum_{c,p,k} w[c,p,k] pf[:, c, p] at node nodes[c,p,k].
// XLA CPU broadcasts the products to (3, C, P, K, B), transposes them and scatters them
// (~4 us per copy and call at 1,024 copies on the 2-core CPU); here each block of 64 copies
// zeroes its part of out and adds the weighted rows in, row by row.
//
// ColumnDot: y[c] = sum_k cols[k, c] r[k] per copy, cols (3, N, C, B) and r (3, N, B) read as
// (K, C, B) and (K, B), y (C, B): J P r from the held cable columns P J^T (tripod.fem.solver.
// kkt_solve). XLA CPU runs this sum over the leading axes as a YNNPACK reduction at 5 us per
// copy at 1,024 copies and 145 at 4,096 (every other way of writing it: 33-90).
#include <algorithm>
#include <cstdint>
#include <thread>
#include <vector>

#include "blocks.h"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int64_t kBlock = 64;      // copies per block
constexpr int64_t kDotBlock = 512;  // copies per block of ColumnDot

ffi::Error PointScatterImpl(ffi::Buffer<ffi::F32> pf, ffi::Buffer<ffi::S32> nodes,
                            ffi::Buffer<ffi::F32> w, ffi::ResultBuffer<ffi::F32> out) {
  const auto pd = pf.dimensions(), od = out->dimensions(), nd = nodes.dimensions();
  if (pd.size() != 4 || pd[0] != 3 || od.size() != 3 || od[0] != 3 || od[2] != pd[3] ||
      nd.size() != 3 || nd[0] != pd[1] || nd[1] != pd[2])
    return ffi::Error::InvalidArgument("pf (3, C, P, B), nodes (C, P, K), out (3, N, B)");
  const int64_t cp = pd[1] * pd[2], b_count = pd[3], n = od[1], k_count = nd[2];
  const float* src = pf.typed_data();
  const int32_t* id = nodes.typed_data();
  const float* wt = w.typed_data();
  float* dst = out->typed_data();
  tripod::ForBlocks<float>(b_count, kBlock, 0, [&](int64_t b0, int64_t nb, float*) {
    for (int64_t r = 0; r < 3 * n; ++r) std::fill_n(dst + r * b_count + b0, nb, 0.0f);
    for (int64_t q = 0; q < cp; ++q)
      for (int64_t k = 0; k < k_count; ++k) {
        const float a = wt[q * k_count + k];
        if (a == 0.0f) continue;  // padding
        const int64_t m = id[q * k_count + k];
        for (int c = 0; c < 3; ++c) {
          const float* s = src + (c * cp + q) * b_count + b0;
          float* d = dst + (c * n + m) * b_count + b0;
#pragma omp simd
          for (int64_t b = 0; b < nb; ++b) d[b] += a * s[b];
        }
      }
  });
  return ffi::Error::Success();
}

ffi::Error ColumnDotImpl(ffi::Buffer<ffi::F32> cols, ffi::Buffer<ffi::F32> r,
                         ffi::ResultBuffer<ffi::F32> y) {
  const auto cd = cols.dimensions(), rd = r.dimensions();
  if (cd.size() != 4 || rd.size() != 3 || cd[0] != rd[0] || cd[1] != rd[1] || cd[3] != rd[2])
    return ffi::Error::InvalidArgument("cols (3, N, C, B) and r (3, N, B)");
  const int64_t k_count = cd[0] * cd[1], c_count = cd[2], b_count = cd[3];
  const float* col = cols.typed_data();
  const float* rv = r.typed_data();
  float* out = y->typed_data();
  // wide blocks: each (k, c) row of a block is one stretch of memory, so a block touches a
  // page per row only once per kDotBlock copies (64 copies ran at 9 GB/s)
  tripod::ForBlocks<float>(b_count, kDotBlock, c_count * kDotBlock,
                           [&](int64_t b0, int64_t nb, float* acc) {
    std::fill_n(acc, c_count * kDotBlock, 0.0f);
    for (int64_t k = 0; k < k_count; ++k) {
      const float* rk = rv + k * b_count + b0;
      for (int64_t c = 0; c < c_count; ++c) {
        const float* ck = col + (k * c_count + c) * b_count + b0;
        float* a = acc + c * kDotBlock;
#pragma omp simd
        for (int64_t b = 0; b < nb; ++b) a[b] += ck[b] * rk[b];
      }
    }
    for (int64_t c = 0; c < c_count; ++c)
      std::copy_n(acc + c * kDotBlock, nb, out + c * b_count + b0);
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(ColumnDot, ColumnDotImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(PointScatter, PointScatterImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
