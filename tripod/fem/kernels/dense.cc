// Small dense factorisations of a batch, with eight copies side by side in the AVX lanes:
// XLA FFI custom calls for CPU (see tripod/fem/fused.py, which compiles and registers them).
//
// CholInverse: the inverse X = L^-1 of the lower Cholesky factor L of each symmetric
// positive definite W of a batch, for the contact slots' Woodbury factor (tripod.fem.precond.
// SlotCorrection: W is 72 x 72 or 96 x 96 per copy and step on the robot).
//   w (..., n, n), its lower triangle read; x (..., n, n), zero above the diagonal.
// SlotSolve: W^-1 c = X^T X c for each copy's X = L^-1 (from CholInverse) and M right-hand
// sides: the slot correction's two triangular products in every CG iteration and for the
// cable columns.
//   x (B, n, n) lower triangular; c (n, M, B), copies minor (the solver's layout); out (n, M, B).
//
// XLA CPU runs CholInverse as a LAPACK potrf per copy after a transpose into column-major order and
// then the library's blocked triangular inverse (tripod.fem.precond.lower_inverse), ~40 us per
// copy-step at 1,024 copies on the 2-core CPU. Here each block of eight copies is interleaved
// into scratch (entry (i, j) of copy l at (i n + j) 8 + l), factored with every operation on
// eight lanes at once, inverted by forward substitution column by column, and written back.
// The arithmetic is that of the unblocked algorithms, in float32: the same values to
// round-off. A W that is not positive definite gives NaN, as potrf's output does here.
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

constexpr int64_t kLanes = 8;
typedef float v8 __attribute__((vector_size(32)));

// The 8 x 8 block of eight rows (r[l] + j, j < 8) as eight lane vectors: out[j][l] = r[l][j].
inline void Transpose8(const float* const r[8], v8* out) {
  __m256 t[8], u[8];
  for (int l = 0; l < 8; l += 2) {
    const __m256 a = _mm256_loadu_ps(r[l]), b = _mm256_loadu_ps(r[l + 1]);
    t[l] = _mm256_unpacklo_ps(a, b);
    t[l + 1] = _mm256_unpackhi_ps(a, b);
  }
  for (int h = 0; h < 8; h += 4)
    for (int k = 0; k < 2; ++k) {
      u[h + k] = _mm256_shuffle_ps(t[h + k], t[h + 2 + k], _MM_SHUFFLE(1, 0, 1, 0));
      u[h + 2 + k] = _mm256_shuffle_ps(t[h + k], t[h + 2 + k], _MM_SHUFFLE(3, 2, 3, 2));
    }
  // u[0]: rows 0-3, cols 0,4; u[1]: cols 2,6; u[2]: cols 1,5; u[3]: cols 3,7 (u[4..7]: rows 4-7)
  const int col[4] = {0, 2, 1, 3};
  for (int k = 0; k < 4; ++k) {
    out[col[k]] = (v8)_mm256_permute2f128_ps(u[k], u[4 + k], 0x20);
    out[col[k] + 4] = (v8)_mm256_permute2f128_ps(u[k], u[4 + k], 0x31);
  }
}

// The lower triangles of copies [b0, b0 + nb) of the n x n matrices m, in lanes: out[i n + j]
// [l] = m[b0 + l][i][j] for j <= i (whole 8 x 8 tiles on the diagonal, so a few entries above
// it too); the lanes of missing copies get `pad` on the diagonal and 0 elsewhere.
void LowerToLanes(const float* m, int64_t n, int64_t b0, int64_t nb, float pad, v8* out) {
  const int64_t nn = n * n;
  if (nb == kLanes && n % 8 == 0) {
    for (int64_t i = 0; i < n; ++i)
      for (int64_t j = 0; j <= i; j += 8) {
        const float* r[8];
        for (int l = 0; l < 8; ++l) r[l] = m + (b0 + l) * nn + i * n + j;
        Transpose8(r, out + i * n + j);
      }
    return;
  }
  for (int64_t i = 0; i < n; ++i)
    for (int64_t j = 0; j <= i; ++j) {
      v8 v;
      for (int64_t l = 0; l < kLanes; ++l)
        v[l] = l < nb ? m[(b0 + l) * nn + i * n + j] : (i == j ? pad : 0.0f);
      out[i * n + j] = v;
    }
}

// Copies [b0, b0 + nb) of w (n x n each) → x. Scratch: a (n n) and xi (n n) lanes.
void CholInvBlock(const float* w, float* x, int64_t n, int64_t b0, int64_t nb, v8* a,
                  v8* xi) {
  const int64_t nn = n * n;
  const bool fast = nb == kLanes && n % 8 == 0;  // whole 8 x 8 tiles
  LowerToLanes(w, n, b0, nb, 1.0f, a);  // unused lanes: the identity, factored harmlessly
  // Cholesky, left-looking by columns: L(i, j) = (W(i, j) - sum_k<j L(i, k) L(j, k)) / L(j, j);
  // eight rows at once share the loads of row j and keep eight independent sums in flight
  v8 inv[256];
  v8* const invp = n <= 256 ? inv : xi;  // (xi is free until the inverse)
  for (int64_t j = 0; j < n; ++j) {
    const v8* rj = a + j * n;
    v8 s0 = rj[j], s1 = {};
    int64_t k = 0;
    for (; k + 2 <= j; k += 2) {
      s0 -= rj[k] * rj[k];
      s1 -= rj[k + 1] * rj[k + 1];
    }
    if (k < j) s0 -= rj[k] * rj[k];
    s0 += s1;
    v8 d;
    for (int64_t l = 0; l < kLanes; ++l) d[l] = std::sqrt(s0[l]);
    a[j * n + j] = d;
    const v8 id = 1.0f / d;
    invp[j] = id;
    int64_t i = j + 1;
    for (; i + 8 <= n; i += 8) {
      const v8* r = a + i * n;
      v8 t[8];
      for (int m = 0; m < 8; ++m) t[m] = r[m * n + j];
      for (int64_t k = 0; k < j; ++k) {
        const v8 c = rj[k];
        for (int m = 0; m < 8; ++m) t[m] -= r[m * n + k] * c;
      }
      for (int m = 0; m < 8; ++m) a[(i + m) * n + j] = t[m] * id;
    }
    for (; i < n; ++i) {
      const v8* ri = a + i * n;
      v8 t = ri[j];
      for (int64_t k = 0; k < j; ++k) t -= ri[k] * rj[k];
      a[i * n + j] = t * id;
    }
  }
  if (invp == xi) return;  // (n > 256: not reached from the library; see CholInvImpl)
  // X = L^-1 by forward substitution, L X e_j = e_j, for eight columns j0 + c at once
  // (X(k, j) = 0 for k < j, so every column sums over k from j0)
  for (int64_t j0 = 0; j0 < n; j0 += 8) {
    const int64_t nc = std::min<int64_t>(8, n - j0);
    for (int64_t c = 0; c < nc; ++c)
      for (int64_t k = j0; k <= j0 + c; ++k) xi[k * n + j0 + c] = k == j0 + c ? inv[k] : v8{};
    for (int64_t i = j0 + 1; i < n; ++i) {
      const v8* ri = a + i * n;
      v8 t[8] = {};
      for (int64_t k = j0; k < i; ++k) {
        const v8 l = ri[k];
        const v8* xk = xi + k * n + j0;
        for (int c = 0; c < 8; ++c) t[c] += l * xk[c];
      }
      for (int64_t c = 0; c < nc; ++c)
        if (j0 + c < i) xi[i * n + j0 + c] = -t[c] * inv[i];
    }
  }
  for (int64_t i = 0; i < n; ++i)  // zero above the diagonal
    for (int64_t j = i + 1; j < n; ++j) xi[i * n + j] = v8{};
  if (fast) {
    for (int64_t i = 0; i < n; ++i)
      for (int64_t j = 0; j < n; j += 8) {
        v8 t[8];
        const float* r[8];
        for (int c = 0; c < 8; ++c) r[c] = reinterpret_cast<const float*>(xi + i * n + j + c);
        Transpose8(r, t);
        for (int l = 0; l < 8; ++l)
          _mm256_storeu_ps(x + (b0 + l) * nn + i * n + j, (__m256)t[l]);
      }
  } else {
    for (int64_t l = 0; l < nb; ++l)
      for (int64_t i = 0; i < n; ++i)
        for (int64_t j = 0; j < n; ++j) x[(b0 + l) * nn + i * n + j] = xi[i * n + j][l];
  }
}

// Copies [b0, b0 + nb) of out = X^T X c. Scratch: xt (n n) X's tiles in lanes, y and z (n M).
void SlotSolveBlock(const float* x, const float* c, float* out, int64_t n, int64_t m,
                    int64_t b_count, int64_t b0, int64_t nb, v8* xt, v8* y, v8* z) {
  LowerToLanes(x, n, b0, nb, 0.0f, xt);
  for (int64_t q = 0; q < n * m; ++q) {  // c's rows (k, j) for the block, into z for now
    v8 v = {};
    if (nb == kLanes)
      __builtin_memcpy(&v, c + q * b_count + b0, sizeof(v));
    else
      for (int64_t l = 0; l < nb; ++l) v[l] = c[q * b_count + b0 + l];
    z[q] = v;
  }
  for (int64_t i = 0; i < n; ++i) {  // y = X c
    const v8* xi = xt + i * n;
    v8* yi = y + i * m;
    for (int64_t j = 0; j < m; ++j) yi[j] = v8{};
    for (int64_t k = 0; k <= i; ++k) {
      const v8 a = xi[k];
      const v8* ck = z + k * m;
      for (int64_t j = 0; j < m; ++j) yi[j] += a * ck[j];
    }
  }
  for (int64_t q = 0; q < n * m; ++q) z[q] = v8{};
  for (int64_t i = 0; i < n; ++i) {  // z = X^T y
    const v8* xi = xt + i * n;
    const v8* yi = y + i * m;
    for (int64_t k = 0; k <= i; ++k) {
      const v8 a = xi[k];
      v8* zk = z + k * m;
      for (int64_t j = 0; j < m; ++j) zk[j] += a * yi[j];
    }
  }
  for (int64_t q = 0; q < n * m; ++q) {
    if (nb == kLanes)
      __builtin_memcpy(out + q * b_count + b0, &z[q], sizeof(v8));
    else
      for (int64_t l = 0; l < nb; ++l) out[q * b_count + b0 + l] = z[q][l];
  }
}

ffi::Error SlotSolveImpl(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> c,
                         ffi::ResultBuffer<ffi::F32> out) {
  const auto xd = x.dimensions(), cd = c.dimensions();
  if (xd.size() != 3 || xd[1] != xd[2] || cd.size() != 3 || cd[0] != xd[1] || cd[2] != xd[0])
    return ffi::Error::InvalidArgument("x must be (B, n, n) and c (n, M, B)");
  const int64_t b_count = xd[0], n = xd[1], m = cd[1];
  tripod::ForBlocks<v8>(b_count, kLanes, n * n + 2 * n * m, [&](int64_t b0, int64_t nb, v8* s) {
    SlotSolveBlock(x.typed_data(), c.typed_data(), out->typed_data(), n, m, b_count, b0, nb,
                   s, s + n * n, s + n * n + n * m);
  });
  return ffi::Error::Success();
}

ffi::Error CholInvImpl(ffi::Buffer<ffi::F32> w, ffi::ResultBuffer<ffi::F32> x) {
  const auto d = w.dimensions();
  if (d.size() < 2 || d[d.size() - 1] != d[d.size() - 2])
    return ffi::Error::InvalidArgument("w must be (..., n, n)");
  const int64_t n = d[d.size() - 1];
  int64_t b_count = 1;
  for (size_t k = 0; k + 2 < d.size(); ++k) b_count *= d[k];
  if (n > 256) return ffi::Error::InvalidArgument("w larger than 256 x 256");
  tripod::ForBlocks<v8>(b_count, kLanes, 2 * n * n + 8, [&](int64_t b0, int64_t nb, v8* s) {
    CholInvBlock(w.typed_data(), x->typed_data(), n, b0, nb, s, s + n * n);
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(CholInverse, CholInvImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(SlotSolve, SlotSolveImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
