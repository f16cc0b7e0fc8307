"""Pytrees of the FEM core: physical parameters, per-copy state, static solver configuration.

Units throughout: mm, kg, s. Forces are kg·mm/s² (= mN), stresses and moduli kg/(mm·s²) (= kPa),
energies kg·mm²/s² (= µJ).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from flax import struct

from tripod.fem.contact import Floor

#: Study values: E = 15997.6 kPa (16 MPa), ν = 0.0822, 2 kg, g = −9810 mm/s² along z.
STUDY_E = 15997.6155
STUDY_NU = 0.0821706941
STUDY_MASS = 2.0
STUDY_FRICTION = 5.0
GRAVITY = (0.0, 0.0, -9810.0)

INTEGRATORS = ("implicit", "explicit")
TANGENTS = ("element", "warped")
PRECONDITIONERS = ("auto", "dense", "two_level", "block_jacobi")
ROTATIONS = ("large", "polar")
MATERIALS = ("corotational", "neo_hookean")
CABLE_MODES = ("two_sided", "pull_only", "force")
MASS_MODES = ("uniform", "lumped")
ELEMENT_LAYOUTS = ("auto", "stacked", "planes")
ELEMENT_KERNELS = ("auto", "xla", "fused")


@struct.dataclass
class Params:
    """Differentiable physical parameters (array leaves: vmap them, differentiate them).

    Attributes:
      E: () Young's modulus (kPa = kg/(mm·s²)).
      nu: () Poisson ratio, −1 < ν < 0.5.
      mass: () total mass (kg), spread over nodes by the body's mass mode.
      alpha: () Rayleigh mass damping (1/s); SOFA's rayleighMass (0 in the study).
      beta: () Rayleigh stiffness damping (s); SOFA's rayleighStiffness (0 in the study).
      gravity: (3,) gravitational acceleration (mm/s²).
      friction: () Coulomb friction coefficient μ ≥ 0 with the floor (the study's 5; unused
        without a floor).
    """

    E: jnp.ndarray
    nu: jnp.ndarray
    mass: jnp.ndarray
    alpha: jnp.ndarray
    beta: jnp.ndarray
    gravity: jnp.ndarray
    friction: jnp.ndarray

    @classmethod
    def create(cls, E=STUDY_E, nu=STUDY_NU, mass=STUDY_MASS, alpha=0.0, beta=0.0,
               gravity=GRAVITY, friction=STUDY_FRICTION, dtype=None) -> Params:
        """Build parameters (study defaults), validating plain-number inputs."""
        dtype = dtype or jnp.zeros(()).dtype
        vals = dict(E=E, nu=nu, mass=mass, alpha=alpha, beta=beta, friction=friction)
        for k, v in vals.items():
            if not isinstance(v, jnp.ndarray) or not hasattr(v, "aval"):
                _check_param(k, np.asarray(v))
        g = jnp.asarray(gravity, dtype)
        if g.shape[-1:] != (3,):
            raise ValueError(f"gravity must have a trailing dimension of 3, got {g.shape}")
        return cls(**{k: jnp.asarray(v, dtype) for k, v in vals.items()}, gravity=g)

    def validate(self) -> Params:
        """Check concrete values (host side); raises ValueError naming the bad parameter."""
        for k in PARAM_NAMES:
            _check_param(k, np.asarray(getattr(self, k)))
        return self


#: The scalar physical parameters, in field order: the one list every parameter file, fit,
#: sweep and command line uses (gravity, a vector, is set by the scene or experiment).
PARAM_NAMES = tuple(f.name for f in dataclasses.fields(Params) if f.name != "gravity")


def params_config(values: dict) -> dict:
    """Parameter values (any of :data:`PARAM_NAMES`, plus fitted cable ``offsets``) as the
    parameter file that :func:`load_params` reads (``params.json``)."""
    return {"params": {k: float(values[k]) for k in PARAM_NAMES if k in values},
            "cable_offsets": np.asarray(values.get("offsets", [])).tolist()}


def load_params(path: str | Path, base: Params | None = None) -> Params:
    """Read a parameter file (``{"params": {"E": …, …}}``, e.g. a fit's ``params.json``) into
    :class:`Params`, over ``base`` (default: the study's). Raises ``FileNotFoundError`` or
    ``ValueError`` naming the file and the problem."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"parameter file not found: {path}")
    try:
        d = json.loads(path.read_text())["params"]
    except (json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path} is not a parameter file (needs a 'params' object): {err}"
                         ) from None
    if not isinstance(d, dict):
        raise ValueError(f"{path}: 'params' must be an object of {list(PARAM_NAMES)}")
    unknown = [k for k in d if k not in PARAM_NAMES]
    if unknown:
        raise ValueError(f"{path}: unknown parameters {unknown}; known: {list(PARAM_NAMES)}")
    base = base or Params.create()
    Params.create(**d)  # validates values
    return base.replace(**{k: jnp.asarray(v, base.E.dtype) for k, v in d.items()})


def _check_param(name: str, v: np.ndarray) -> None:
    if not np.all(np.isfinite(v)):
        raise ValueError(f"parameter {name} must be finite, got {v}")
    if name == "E" and np.any(v <= 0):
        raise ValueError(f"Young's modulus E must be positive, got {v}")
    if name == "nu" and np.any((v <= -1.0) | (v >= 0.5)):
        raise ValueError(f"Poisson ratio nu must lie in (-1, 0.5), got {v}")
    if name == "mass" and np.any(v <= 0):
        raise ValueError(f"mass must be positive, got {v}")
    if name in ("alpha", "beta") and np.any(v < 0):
        raise ValueError(f"damping {name} must be non-negative, got {v}")
    if name == "friction" and np.any(v < 0):
        raise ValueError(f"friction coefficient must be non-negative, got {v}")


@struct.dataclass
class Diagnostics:
    """Solver diagnostics of the last step of one copy (a batch adds a leading axis); reported,
    not differentiated (their derivative is zero).

    Attributes:
      residual: () relative residual of the step's last linear solve on its unconstrained
        dofs, ``‖r‖ / √(‖b‖² + ‖h M g‖²)`` (b the solve's right-hand side; the weight's
        impulse keeps the ratio meaningful at rest, where b → 0). The fixed CG iteration
        count leaves it; ~1e-7 is float32 round-off. 0 for the explicit integrator.
      cable_error: () largest |L − L_target| (mm) at the end of the step over the cables held
        to a length (not force-controlled, slack or held at the force limit): the linearised
        constraint is met exactly, this is its nonlinear remainder.
      cg_iterations: () CG iterations the step's linear solves took for this copy, summed over
        its solves (the projected floor makes two, a force-limit re-solve or a Newton
        correction adds one each): ``cg_iters`` per solve in the fixed count (fewer once a
        solve is exact to round-off), in the tolerance mode those this copy needed to reach
        ``cg_tol`` (the batch runs on to its slowest copy). A float, like the other fields; 0
        for the explicit integrator.
      friction_excess: () the part of the step's floor friction outside Coulomb's cone at
        each node's own normal force, ``Σ max(0, |f_t| − μ fₙ) / Σ |f_t|`` over the nodes
        (0 without friction). The projected contact enforces the cone (0 to round-off); the
        smooth contact's friction, computed with the start-of-step load and linearised at
        the start-of-step slip, leaves it where a node unloads or starts to slide within the
        step.
    """

    residual: jnp.ndarray
    cable_error: jnp.ndarray
    cg_iterations: jnp.ndarray
    friction_excess: jnp.ndarray

    @classmethod
    def zeros(cls, zero):
        """Every field ``zero`` (the diagnostics of a state before its first step)."""
        return cls(residual=zero, cable_error=zero, cg_iterations=zero, friction_excess=zero)


@struct.dataclass
class State:
    """State of one copy (a batch of copies has a leading axis on every field).

    Attributes:
      x: (N, 3) node positions (mm).
      v: (N, 3) node velocities (mm/s).
      t: () simulated time (s).
      tension: (C,) cable tensions from the last step (kg·mm/s²); positive pulls.
      contact: (N, 3) floor contact forces on the nodes from the last step (kg·mm/s²); zero
        without a floor. They also carry the friction state (stick / slide) into the next step.
      diag: :class:`Diagnostics` of the last step (``init_state`` sets zeros; None only in
        states built by hand, which ``step`` then fills).
    """

    x: jnp.ndarray
    v: jnp.ndarray
    t: jnp.ndarray
    tension: jnp.ndarray
    contact: jnp.ndarray
    diag: Diagnostics | None = None


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static solver configuration (hashable; changing it recompiles).

    Attributes:
      dt: time step (s); the study uses 0.01.
      integrator: ``"implicit"`` backward Euler (SOFA's EulerImplicit) or ``"explicit"``
        symplectic Euler with ``substeps`` sub-steps (only for soft or tiny problems).
      newton_iters: linear solves per step; 1 is SOFA's linearised step, more are Newton
        iterations of nonlinear backward Euler (rotations and forces re-evaluated).
      cg_iters: preconditioned CG iterations per linear solve (fixed, so it jits and vmaps).
      cg_tol: tolerance mode: after ``cg_iters`` iterations, go on until the relative residual
        (:class:`Diagnostics`, of every copy of the batch) is at most this, or ``cg_max_iters``, or
        the copies left have stalled at round-off (a tolerance below it costs nothing). A while
        loop: forward-mode derivatives only, no ``jax.grad``. ``None``: fixed count. ``"auto"``
        (default): None with the dense preconditioner, 1e-4 with the others (meshes above
        ``dense_max_dofs``), whose few fixed iterations can leave part of a solve undone: with
        block-Jacobi a clamped beam of ~10k tetrahedra swung at a fraction of its bending frequency
        instead of settling.
      cg_max_iters: iteration cap of the tolerance mode (at least ``cg_iters`` run).
      tangent: stiffness used in the implicit matrix: ``"element"`` (default) is SOFA's
        per-element corotational tangent ``Σ Q K0 Qᵀ``; ``"warped"`` rotates one shared sparse
        rest stiffness by per-node rotations ``R K0 Rᵀ`` (Müller et al. 2002), cheaper per CG
        iteration. Forces are always the exact per-element corotational (or neo-Hookean)
        forces, so equilibria are identical. ``R K0 Rᵀ`` is not translation or rotation
        invariant once node rotations differ; for a body with no fixed nodes the matrix is
        projected off the rigid modes of the current shape, so a linearised step conserves
        linear and angular momentum. Its transients still differ from the element tangent's
        (6–8 % of the travel within a second for the robot, ``experiments/README.md``).
      preconditioner: ``"dense"`` (shared exact inverse of the rest matrix, rotated per node),
        ``"two_level"`` (3×3 node blocks plus the rest matrix's ``coarse_modes`` lowest
        eigenmodes solved exactly, rotated per node; see
        :func:`tripod.fem.precond.coarse_space`), ``"block_jacobi"`` (3×3 node blocks
        alone), ``"auto"`` (dense up to ``dense_max_dofs``, two-level above).
      dense_max_dofs: size limit of the dense preconditioner.
      precond_compression: the dense preconditioner kept as blocks of node clusters with
        low-rank coupling (:func:`tripod.fem.precond.compress`): singular values of a
        cluster's coupling below this share of ‖P0‖₂ are dropped. The compressed matrix
        replaces P0 everywhere (contact slots, cable columns), and is used only where it costs
        at most half the dense product and its spectrum against P0 stays within 1 ± 0.02
        (tripod_coarse at 5e-7: 0.33 of the multiply-adds, eigenvalues of P0⁻¹ P within
        1 ± 0.011). ``None``: the dense product.
      coarse_modes: size of the two-level preconditioner's coarse space (at most the free
        dofs less one). The slow bending modes are what node blocks cannot reach: on a
        clamped beam of 8,640 tetrahedra CG needed 591 iterations to a relative residual of
        1e-4 with block-Jacobi, 45 with 32 modes, 27 with 64, 22 with 128.
      rotation: element rotation extraction, ``"large"`` (SOFA) or ``"polar"``.
      material: ``"corotational"`` or ``"neo_hookean"``.
      cable_mode: ``"two_sided"`` length constraint (SOFA default), ``"pull_only"`` (slack
        tendon), or ``"force"`` (the command is the tension, kg·mm/s²).
      mass_mode: ``"uniform"`` (SOFA UniformMass) or ``"lumped"`` (volume-weighted).
      substeps: explicit sub-steps per step.
      max_cable_speed: actuator speed limit (mm/s) or None (SOFA: the command is reached in one
        step). With a limit, each step's length target is clamped to within ``speed · dt`` of the
        current length; equilibria are unchanged. A command jumping 25 mm in one 0.01 s step asks
        for 2500 mm/s and can invert elements of a free robot.
      floor: a :class:`~tripod.fem.contact.Floor` (unilateral contact with Coulomb friction,
        coefficient ``Params.friction``) or None (no contact). Needs the implicit integrator.
      max_cable_tension: actuator force limit (kg·mm/s² = mN) or None (SOFA: unbounded). A
        cable whose solved tension (pull or push) exceeds it is held at the limit instead of
        reaching its length (a second solve in the same step), like a servo at stall torque.
        One re-solve: a cable below the limit in the first solve can end above it in the
        second (seen under random 25 mm jumps), and that re-solve is sensitive to round-off.
        Without a floor, or with the projected / lagged contact, the re-solve runs only when
        some copy of the batch saturates. With the smooth floor contact (one solve per step)
        the limit is decided from the last step instead: a cable whose last tension reached
        it is held at it while still short of its target length; a cable first exceeding it
        does so for that one step.
      rigid_balance: after each linear solve, remove the net force and torque of the CG
        residual by a rigid velocity correction (momentum balance despite the fixed
        iteration count; see :func:`tripod.fem.solver.rigid_balance`). Bodies with fixed
        nodes skip it.
      element_layout: how the element kernels hold their per-element 3×3 fields: ``"auto"``
        (lists of (E, B) planes from :data:`tripod.fem.xla.PLANES_MIN_BATCH` copies on,
        stacked (3, 3, E, B) arrays below), ``"stacked"`` or ``"planes"``. It changes the
        schedule, not the result. Programs differentiated in forward mode (system
        identification's Jacobians, the Fisher information) want ``"stacked"``: XLA CPU runs
        the JVP of the planes kernel 13× slower than the stacked one (the leg's stiffness
        product at 24 copies: 253 against 20 µs per copy and CG iteration; tripod_coarse at
        256: 830 against 113), while their plain costs are alike (9 against 6; 37 against 38).
      element_kernel: how the corotational element's products (the CG's stiffness product
        and the step's elastic force, element tangent) and, with ``rotation="large"``, its
        rotations and the preconditioner's node frames (and the contact slots' Cholesky factor
        and its inverse) are computed: ``"fused"`` as one C++ pass each on CPU
        (:mod:`tripod.fem.fused`: compiled on first use with the host's C++ compiler; the
        same values to float32 round-off, derivatives from the XLA
        kernel; float64 and other backends run the XLA kernel), ``"xla"`` as JAX array code,
        or ``"auto"`` (default): fused where the host can build it, else XLA with a warning.
        The fused kernel makes the robot's step 1.2–2.0× faster on the 2-core CPU
        (``experiments/README.md``).
    """

    dt: float = 0.01
    integrator: str = "implicit"
    newton_iters: int = 1
    cg_iters: int = 4
    cg_tol: float | str | None = "auto"
    cg_max_iters: int = 1000
    tangent: str = "element"
    preconditioner: str = "auto"
    dense_max_dofs: int = 6000
    precond_compression: float | None = 5e-7
    coarse_modes: int = 64
    rotation: str = "large"
    material: str = "corotational"
    cable_mode: str = "two_sided"
    mass_mode: str = "uniform"
    substeps: int = 1
    max_cable_speed: float | None = None
    floor: Floor | None = None
    rigid_balance: bool = True
    max_cable_tension: float | None = None
    element_layout: str = "auto"
    element_kernel: str = "auto"

    def __post_init__(self):
        checks = dict(integrator=INTEGRATORS, tangent=TANGENTS, preconditioner=PRECONDITIONERS,
                      rotation=ROTATIONS, material=MATERIALS, cable_mode=CABLE_MODES,
                      mass_mode=MASS_MODES, element_layout=ELEMENT_LAYOUTS,
                      element_kernel=ELEMENT_KERNELS)
        for k, allowed in checks.items():
            if getattr(self, k) not in allowed:
                raise ValueError(f"SimConfig.{k}={getattr(self, k)!r}; choose one of {allowed}")
        if not (self.dt > 0 and np.isfinite(self.dt)):
            raise ValueError(f"SimConfig.dt must be positive, got {self.dt}")
        if self.max_cable_tension is not None and not self.max_cable_tension > 0:
            raise ValueError(f"SimConfig.max_cable_tension must be positive or None, got "
                             f"{self.max_cable_tension}")
        if self.max_cable_speed is not None and not self.max_cable_speed > 0:
            raise ValueError(f"SimConfig.max_cable_speed must be positive or None, got "
                             f"{self.max_cable_speed}")
        if self.floor is not None:
            if not isinstance(self.floor, Floor):
                raise ValueError(f"SimConfig.floor must be a Floor or None, got {self.floor!r}")
            if self.integrator != "implicit":
                raise ValueError("SimConfig.floor (contact) needs integrator='implicit'")
        if not (self.cg_tol is None or self.cg_tol == "auto" or (
                isinstance(self.cg_tol, (int, float)) and 0 < self.cg_tol < 1)):
            raise ValueError(f"SimConfig.cg_tol must be None, 'auto' or a number in (0, 1), "
                             f"got {self.cg_tol!r}")
        if self.precond_compression is not None and not (
                isinstance(self.precond_compression, (int, float))
                and 0 < self.precond_compression < 1):
            raise ValueError(f"SimConfig.precond_compression must be None or a number in "
                             f"(0, 1), got {self.precond_compression!r}")
        for k in ("newton_iters", "cg_iters", "substeps", "coarse_modes"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"SimConfig.{k} must be >= 1, got {getattr(self, k)}")

    def dense_for(self, n_dofs: int) -> bool:
        """Whether a body with ``n_dofs`` degrees of freedom gets the dense preconditioner."""
        return self.preconditioner == "dense" or (
            self.preconditioner == "auto" and n_dofs <= self.dense_max_dofs)

    def coarse_for(self, n_dofs: int) -> bool:
        """Whether a body with ``n_dofs`` degrees of freedom gets the two-level
        preconditioner's coarse space (node blocks otherwise, or the dense inverse)."""
        return not self.dense_for(n_dofs) and self.preconditioner in ("auto", "two_level")

    def replace(self, **kw) -> SimConfig:
        return dataclasses.replace(self, **kw)
