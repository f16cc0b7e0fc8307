"""The corotational element's products as one C++ pass per product on CPU
(``SimConfig.element_kernel``: ``"fused"``, or ``"auto"``, the default, where it builds), and
with them the contact slots' Cholesky factor and its inverse (:func:`cholesky_inverse`).

XLA CPU emits each of an element's 12 nodal outputs as a loop of its own, and each loop
re-reads the rotations and the gathered nodes and recomputes the stress chain
(``experiments/README.md``: no reordering of the XLA kernel changed that). ``kernels/corot.cc``
is an XLA FFI custom call that computes an element's outputs in one pass and adds them into
the nodes, for blocks of 64 copies, one block per thread. It computes what
:func:`tripod.fem.elements.corotational_stress_product` and a scatter compute, to float32
round-off. ``kernels/dense.cc`` factors and inverts the slots' small matrices (72 × 72 per
copy on the robot) with eight copies in the vector lanes, where XLA runs a LAPACK call per
copy after a transpose.

* **Build.** :func:`load` compiles the source with the host's C++ compiler (``$CXX``, else
  ``g++``) against jaxlib's FFI headers, into ``$TRIPOD_KERNEL_DIR`` (default
  ``~/.cache/tripod/kernels``) under a name made from the source, the jaxlib version, the
  compiler and the CPU, and registers it with XLA, once per process, on the first program
  that uses it. Without a compiler (or with one that fails) ``"fused"`` raises
  :class:`FusedKernelError` naming the problem, and ``"auto"`` runs the XLA kernel after
  one warning (:func:`resolve`).
* **Where.** float32 arrays on CPU. Float64 programs and other backends run the XLA kernel
  (``jax.lax.platform_dependent``).
* **Derivatives.** The forward value comes from the custom call; JVPs (and so gradients) are
  those of the XLA kernel, exact, at the cost of computing its tangent in XLA.
* **Batching.** The call takes the copies as its last axis; a ``vmap`` over it (a plain
  ``vmap`` of :func:`tripod.fem.step`, a fit's starts) folds the mapped axis into that one,
  so S mapped batches of B copies are one call of S·B copies.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import jaxlib

#: the C++ sources, built into one shared library
SOURCES = tuple(Path(__file__).with_name("kernels") / f for f in ("corot.cc", "dense.cc",
                                                                       "cables.cc"))
TARGET = "tripod_corot_product"
ROTATIONS_TARGET = "tripod_corot_rotations"
#: the header the sources share (in the build's cache key)
HEADER = SOURCES[0].with_name("blocks.h")
CHOL_TARGET = "tripod_chol_inverse"
SCATTER_TARGET = "tripod_point_scatter"
SOLVE_TARGET = "tripod_slot_solve"
DOT_TARGET = "tripod_column_dot"
#: g++ flags (with errno semantics g++ does not vectorise the rotations' square roots)
FLAGS = ("-O3", "-march=native", "-fopenmp-simd", "-fno-math-errno", "-std=c++17")


class FusedKernelError(ValueError):
    """The fused element kernel cannot be built here (no compiler, a failed compile): a
    setting this machine cannot run, so the command-line tools report it in one line."""


def kernel_dir() -> Path:
    """Where compiled kernels are kept: ``$TRIPOD_KERNEL_DIR`` or ``~/.cache/tripod/kernels``."""
    env = os.environ.get("TRIPOD_KERNEL_DIR")
    return Path(env) if env else Path.home() / ".cache" / "tripod" / "kernels"


def _compiler() -> str:
    cxx = os.environ.get("CXX") or shutil.which("g++")
    if not cxx:
        raise FusedKernelError("SimConfig.element_kernel='fused' needs a C++ compiler: none "
                               "found (set CXX or install g++), or use element_kernel='xla'")
    return cxx


def _host() -> bytes:
    """The CPU the build is for (it is compiled with ``-march=native``, so a cache shared by
    two kinds of host must keep one build each): its model and flags where Linux tells them."""
    try:
        info = Path("/proc/cpuinfo").read_text().split("\n\n")[0]
    except OSError:
        info = ""
    return (platform.machine() + platform.processor() + info).encode()


def _build(cxx: str, so: Path):
    so.parent.mkdir(parents=True, exist_ok=True)
    cmd = [cxx, *FLAGS, "-shared", "-fPIC", "-w", f"-I{jax.ffi.include_dir()}",
           *map(str, SOURCES), "-lpthread"]
    with tempfile.TemporaryDirectory(dir=so.parent) as tmp:  # atomic: concurrent builds
        out = Path(tmp) / so.name
        done = subprocess.run(cmd + ["-o", str(out)], capture_output=True, text=True)
        if done.returncode:
            raise FusedKernelError(f"compiling {' and '.join(f.name for f in SOURCES)} with "
                                   f"{cxx} failed: "
                                   f"{done.stderr.strip()[-400:]}")
        os.replace(out, so)


@functools.cache
def load() -> Path:
    """Compile (unless a build of this source, jaxlib, compiler and host exists) and register
    the custom call; the shared library's path. Raises :class:`FusedKernelError`."""
    cxx = _compiler()
    src = b"".join(f.read_bytes() for f in SOURCES + (HEADER,))
    key = hashlib.sha256(src + jaxlib.__version__.encode() + cxx.encode()
                         + " ".join(FLAGS).encode() + _host()).hexdigest()[:16]
    so = kernel_dir() / f"corot-{key}.so"
    try:
        if not so.exists():
            _build(cxx, so)
        lib = ctypes.cdll.LoadLibrary(str(so))
    except OSError as e:  # an unwritable cache, a compiler that does not run, a bad build
        raise FusedKernelError(f"building or loading {so} failed: {e}") from None
    targets = {TARGET: lib.CorotProduct, ROTATIONS_TARGET: lib.CorotRotations,
               CHOL_TARGET: lib.CholInverse, SCATTER_TARGET: lib.PointScatter,
               SOLVE_TARGET: lib.SlotSolve, DOT_TARGET: lib.ColumnDot}
    for name, fn in targets.items():
        try:
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(fn), platform="cpu")
        except jax.errors.JaxRuntimeError as e:
            # XLA keeps the first registration of a name for the process: a later build
            # (another kernel folder, after ``load.cache_clear()``) is built and loaded, and
            # the calls keep going to the first
            if "Duplicate FFI handler registration" not in str(e):
                raise
    return so


@functools.cache
def available() -> bool:
    """Whether the kernel builds and loads on this host (tried once per process); when it does
    not, warns once with the reason."""
    try:
        load()
    except FusedKernelError as e:
        warnings.warn(f"SimConfig.element_kernel='auto' runs the XLA element kernel (slower): "
                      f"{e}", RuntimeWarning, stacklevel=3)
        return False
    return True


def resolve(kernel: str) -> str:
    """The kernel ``SimConfig.element_kernel`` runs on this host: ``"fused"`` or ``"xla"``
    as asked, and for ``"auto"`` ``"fused"`` where it builds (:func:`available`), else
    ``"xla"``; ``"auto"`` is ``"xla"`` where JAX's default backend is not the CPU. (Float64
    and non-CPU programs take the XLA kernel inside the fused path too.)"""
    if kernel == "auto":
        return "fused" if jax.default_backend() == "cpu" and available() else "xla"
    return kernel


def _ffi(p, Q, lam, mu, tets, grad_n, vol, shift):
    # (3, N, B), (3, 3, E, B), (B,), (B,), (E, 4) int32, (E, 4, 3), (E,), (1,) → (3, N, B)
    call = jax.ffi.ffi_call(TARGET, jax.ShapeDtypeStruct(p.shape, jnp.float32),
                            vmap_method="sequential")
    return call(p, Q, lam, mu, tets, grad_n, vol, shift)


def _rotations_ffi(x, tets, rest_frame, w, nvi):
    # (3, N, B), (E, 4) int32, (3, 3, E), (E,), (N,) → (3, 3, E, B), (3, 3, N, B)
    n, b = x.shape[1:]
    out = (jax.ShapeDtypeStruct((3, 3, tets.shape[0], b), jnp.float32),
           jax.ShapeDtypeStruct((3, 3, n, b), jnp.float32))
    return jax.ffi.ffi_call(ROTATIONS_TARGET, out, vmap_method="sequential")(
        x, tets, rest_frame, w, nvi)


def _folding(ffi, n_batched: int):
    """``ffi`` (its first ``n_batched`` arguments and all its outputs with the copies as
    their last axis, the rest mesh data) with a ``vmap`` rule that folds the mapped axis into
    the copy axis.

    A ``vmap`` over S (of the step, a fit's starts, a Jacobian's columns) puts S in front of
    the copy axis B. The call takes copies last, so the S·B copies go into one call (index
    s·B + b) instead of S calls of B copies (``vmap_method="sequential"``, which runs a
    vmapped step of one copy as S calls of one copy). A mapped mesh argument (never in the
    library) keeps the sequential calls."""

    @jax.custom_batching.custom_vmap
    def call(*args):
        return ffi(*args)

    @call.def_vmap
    def rule(axis_size, in_batched, *args):
        if any(in_batched[n_batched:]):
            out = jax.vmap(ffi, in_axes=tuple(0 if b else None for b in in_batched))(*args)
            return out, jax.tree.map(lambda _: True, out)

        def fold(a, batched):
            a = a if batched else jnp.broadcast_to(a, (axis_size,) + a.shape)
            a = jnp.moveaxis(a, 0, -2)  # (…, S, B)
            return a.reshape(a.shape[:-2] + (-1,))

        b = args[0].shape[-1]
        folded = [fold(a, m) for a, m in zip(args[:n_batched], in_batched[:n_batched],
                                             strict=True)]
        out = call(*folded, *args[n_batched:])  # copies S·B; nested vmaps fold on

        def unfold(o):
            return jnp.moveaxis(o.reshape(o.shape[:-1] + (axis_size, b)), -2, 0)

        out = jax.tree.map(unfold, out)
        return out, jax.tree.map(lambda _: True, out)

    return call


def _scatter_ffi(pf, nodes, w, n_nodes):
    # (3, C, P, B), (C, P, K) int32, (C, P, K), (N,) (only its length) → (3, N, B)
    return jax.ffi.ffi_call(SCATTER_TARGET, jax.ShapeDtypeStruct(
        (3, n_nodes.shape[0], pf.shape[-1]), jnp.float32), vmap_method="sequential")(
            pf, nodes, w)


_batched_call = _folding(_ffi, 4)  # p, Q, lam, mu
_batched_rotations = _folding(_rotations_ffi, 1)  # x
_batched_scatter = _folding(_scatter_ffi, 1)  # pf
_batched_dot = _folding(lambda cols, r: jax.ffi.ffi_call(
    DOT_TARGET, jax.ShapeDtypeStruct(cols.shape[2:], jnp.float32), vmap_method="sequential")(
        cols, r), 2)  # (3, N, C, B), (3, N, B) → (C, B)


def _call(p, Q, lam, mu, tets, grad_n, vol, shift: float):
    f32 = jnp.float32
    batch = p.shape[-1:]
    return _batched_call(p, Q, jnp.broadcast_to(lam, batch), jnp.broadcast_to(mu, batch),
                         tets.astype(jnp.int32), grad_n.astype(f32), vol.astype(f32),
                         jnp.full((1,), shift, f32))


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 8))
def _product(xla_product, p, Q, lam, mu, tets, grad_n, vol, shift):
    return jax.lax.platform_dependent(
        p, Q, lam, mu, tets, grad_n, vol, cpu=lambda *a: _call(*a, shift), default=xla_product)


@_product.defjvp
def _product_jvp(xla_product, shift, primals, tangents):
    return _product(xla_product, *primals, shift), jax.jvp(xla_product, primals, tangents)[1]


def corot_product(xla_product, p, Q, lam, mu, tets, grad_n, vol, shift: float):
    """``Σ_e Q_e K0_e (Q_eᵀ p_e − shift · X_e)`` summed into nodes, (3, N, B).

    Args:
      xla_product: the same product in XLA, ``(p, Q, lam, mu, tets, grad_n, vol) → (3, N,
        B)`` (:func:`tripod.fem.elements.element_product` with its static options bound): run
        on other backends and in float64, and differentiated for the JVP.
      p: (3, N, B) directions (``shift=0``: the stiffness product) or positions (``shift=1``:
        the elastic gradient, the identity subtracted from ``Qᵀ G``) (mm).
      Q: (3, 3, E, B) element rotations. lam, mu: (B,) Lamé parameters (kPa).
      tets: (E, 4) connectivity. grad_n: (E, 4, 3) shape-function gradients (1/mm). vol: (E,)
        rest volumes (mm³).
    """
    if p.dtype != jnp.float32 or Q.dtype != jnp.float32:
        return xla_product(p, Q, lam, mu, tets, grad_n, vol)
    load()
    return _product(xla_product, p, Q, lam, mu, tets, grad_n, vol, float(shift))


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _rotations(xla_rotations, x, tets, rest_frame, w, nvi):
    return jax.lax.platform_dependent(
        x, tets, rest_frame, w, nvi, default=xla_rotations,
        cpu=lambda x, tets, rest_frame, w, nvi: _batched_rotations(
            x, tets.astype(jnp.int32), rest_frame.astype(jnp.float32), w.astype(jnp.float32),
            nvi.astype(jnp.float32)))


@_rotations.defjvp
def _rotations_jvp(xla_rotations, primals, tangents):
    return _rotations(xla_rotations, *primals), jax.jvp(xla_rotations, primals, tangents)[1]


def rotations_and_frames(xla_rotations, x, tets, rest_frame, w, nvi):
    """Element rotations (3, 3, E, B) of ``SimConfig(rotation="large")`` and the
    preconditioner's node frames (3, 3, N, B) in one C++ pass (float32 on CPU).

    Args:
      xla_rotations: the same in XLA, ``(x, tets, rest_frame, w, nvi) → (Q, R)``
        (:func:`tripod.fem.precond.large_rotations_and_frames`): run on other backends and in
        float64, and differentiated for the JVP.
      x: (3, N, B) positions (mm). tets: (E, 4) connectivity. rest_frame: (3, 3, E) rest
        Gram–Schmidt frames, rows first. w: (E,) an element's weight in its nodes' frames
        (V_e / 4, mm³). nvi: (N,) 1 / the sum of the weights at a node (1/mm³).
    """
    if x.dtype != jnp.float32:
        return xla_rotations(x, tets, rest_frame, w, nvi)
    load()
    return _rotations(xla_rotations, x, tets, rest_frame, w, nvi)


def _chol_ffi(w):
    # (..., n, n) → (..., n, n); the kernel takes every leading axis as copies, so a vmap
    # is the same call on the stacked batch
    return jax.ffi.ffi_call(CHOL_TARGET, jax.ShapeDtypeStruct(w.shape, jnp.float32),
                            vmap_method="broadcast_all")(w)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _chol_inverse(xla_chol_inverse, w):
    return jax.lax.platform_dependent(w, cpu=_chol_ffi, default=xla_chol_inverse)


@_chol_inverse.defjvp
def _chol_inverse_jvp(xla_chol_inverse, primals, tangents):
    # X = L⁻¹ with L Lᵀ = W: dL = L Φ(X dW Xᵀ) (Φ: the lower triangle, half the diagonal),
    # so dX = −X dL X = −Φ(X dW Xᵀ) X, with dW read from its lower triangle as W is
    (w,), (dw,) = primals, tangents
    x = _chol_inverse(xla_chol_inverse, w)
    dw = jnp.tril(dw) + jnp.swapaxes(jnp.tril(dw, -1), -1, -2)
    s = x @ dw @ jnp.swapaxes(x, -1, -2)
    phi = jnp.tril(s) - 0.5 * jnp.eye(w.shape[-1], dtype=w.dtype) * s
    return x, -phi @ x


def cholesky_inverse(xla_chol_inverse, w):
    """``L⁻¹`` (…, n, n), zero above the diagonal, for the lower Cholesky factor L of each
    symmetric positive definite ``w`` (…, n, n) (its lower triangle read): one C++ pass
    with eight matrices in the vector lanes (float32 on CPU; NaN where a ``w`` is not
    positive definite, as LAPACK's factor gives).

    Args:
      xla_chol_inverse: the same in XLA, ``w → L⁻¹`` (Cholesky and
        :func:`tripod.fem.precond.lower_inverse`): run on other backends and in float64.
        The JVP is the factor's own, ``dX = −Φ(X dW Xᵀ) X``.
      w: (…, n, n) matrices, e.g. the contact slots' W (B, 3F, 3F).
    """
    if w.dtype != jnp.float32:
        return xla_chol_inverse(w)
    load()
    return _chol_inverse(xla_chol_inverse, w)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _scatter(xla_scatter, pf, nodes, w, like):
    return jax.lax.platform_dependent(
        pf, nodes, w, like, default=lambda pf, nodes, w, like: xla_scatter(pf, nodes, w),
        cpu=lambda pf, nodes, w, like: _batched_scatter(pf, nodes.astype(jnp.int32),
                                                        w.astype(jnp.float32), like))


@_scatter.defjvp
def _scatter_jvp(xla_scatter, primals, tangents):
    pf, nodes, w, _ = primals
    return (_scatter(xla_scatter, *primals),
            jax.jvp(lambda pf, w: xla_scatter(pf, nodes, w), (pf, w),
                    (tangents[0], tangents[2]))[1])


def scatter_points(xla_scatter, pf, nodes, w, n_nodes: int):
    """``Σ_{c,p,k} w[c,p,k] pf[:, c, p]`` added at node ``nodes[c,p,k]``, (3, N, B): the cables'
    embedded point vectors spread onto the mesh in one C++ pass (float32 on CPU).

    Args:
      xla_scatter: the same in XLA, ``(pf, nodes, w) → (3, N, B)``: run on other backends and
        in float64, and differentiated for the JVP.
      pf: (3, C, P, B) point vectors. nodes: (C, P, K) embedding nodes. w: (C, P, K) weights.
      n_nodes: N.
    """
    if pf.dtype != jnp.float32:
        return xla_scatter(pf, nodes, w)
    load()
    return _scatter(xla_scatter, pf, nodes, w, jnp.zeros((n_nodes,), jnp.float32))


def _solve_ffi(x, c):
    # (B, n, n), (n, M, B) → (n, M, B)
    return jax.ffi.ffi_call(SOLVE_TARGET, jax.ShapeDtypeStruct(c.shape, jnp.float32),
                            vmap_method="sequential")(x, c)


@jax.custom_batching.custom_vmap
def _batched_solve(x, c):
    return _solve_ffi(x, c)


@_batched_solve.def_vmap
def _batched_solve_rule(axis_size, in_batched, x, c):
    # S mapped batches of B copies as one call of S·B (copy s·B + b): x's copies lead, c's
    # are minor
    x = x if in_batched[0] else jnp.broadcast_to(x, (axis_size,) + x.shape)
    c = c if in_batched[1] else jnp.broadcast_to(c, (axis_size,) + c.shape)
    b = x.shape[1]
    out = _batched_solve(x.reshape((-1,) + x.shape[2:]),
                         jnp.moveaxis(c, 0, -2).reshape(c.shape[1:-1] + (-1,)))
    return jnp.moveaxis(out.reshape(out.shape[:-1] + (axis_size, b)), -2, 0), True


def _xla_solve(x, c):
    y = jnp.einsum("bkl,lmb->kmb", x, c)
    return jnp.einsum("blk,lmb->kmb", x, y)


def _with_xla_jvp(kernel, xla):
    """``kernel`` on CPU and ``xla`` elsewhere, with ``xla``'s JVP (the kernels compute what
    the XLA forms do, so their derivatives are the XLA forms' own)."""

    @jax.custom_jvp
    def call(*args):
        return jax.lax.platform_dependent(*args, cpu=kernel, default=xla)

    @call.defjvp
    def _jvp(primals, tangents):
        return call(*primals), jax.jvp(xla, primals, tangents)[1]

    return call


_solve = _with_xla_jvp(_batched_solve, _xla_solve)


def slot_solve(x, c):
    """``Xᵀ X c`` (n, M, B) for each copy's lower-triangular ``x`` (B, n, n) (the inverse
    Cholesky factor of :func:`cholesky_inverse`, so ``W⁻¹ c``) and its M columns of ``c``
    (n, M, B), in one C++ pass with eight copies in the vector lanes (float32 on CPU; other
    backends and float64 run the same two products as XLA einsums, which also give the JVP).
    """
    if x.dtype != jnp.float32 or c.dtype != jnp.float32:
        return _xla_solve(x, c)
    load()
    return _solve(x, c)


def _xla_column_dot(cols, r):
    return jnp.sum(cols * r[:, :, None, :], axis=(0, 1))


_column_dot = _with_xla_jvp(_batched_dot, _xla_column_dot)


def column_dot(cols, r):
    """``Σ_{a,n} cols[a, n, c] r[a, n]`` per copy, (C, B), for columns ``cols`` (3, N, C, B)
    and a field ``r`` (3, N, B): the cable rows J P r from the held columns P Jᵀ, in one C++
    pass (float32 on CPU; the JVP and other backends from the same sum in XLA)."""
    if cols.dtype != jnp.float32 or r.dtype != jnp.float32:
        return _xla_column_dot(cols, r)
    load()
    return _column_dot(cols, r)
