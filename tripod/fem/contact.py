"""Unilateral floor contact with Coulomb friction, solved inside the implicit step.

Design (justification in the README, "Contact"). Contact is treated as *velocity constraints
on the contacting surface nodes inside the same projected CG solve as the elastic step* — the
constrained-dof filter of Baraff & Witkin (1998), generalised to a floor of any normal:

* a node is a contact candidate when it carried a compressive contact force in the last step,
  or when it would cross the contact surface within this step at its current velocity
  (predicted gap ``n·x − level + h n·v < 0``; a node resting on the surface with no load is
  not a candidate, so nothing is glued to the floor);
* every candidate's normal velocity is prescribed so that it ends the step exactly on the
  contact surface, ``n·v⁺ = −gap / h`` (inelastic, no penetration at rest: the constraint is
  exact, there is no penalty stiffness);
* friction (``Floor.friction_model = "projected"``, the default) is one projection of
  Coulomb's law per step, in two solves: the first sticks every candidate (tangential velocity
  prescribed to zero) and yields the holding impulses; the second keeps a *friction patch* (a
  foot: by default the whole body, each leg for the robot) stuck if its summed holding impulse
  lies inside μ times its normal load, else lets all its nodes slide with the kinetic force
  μ fₙ along that impulse (the load is the previous step's normal force, the first solve's on
  touch-down). Static friction is exact (stuck patches do not creep), a sliding patch cannot
  be pushed backwards by its own friction, and the friction force is continuous in the state
  across the cone (both modes give the same motion there). There is no stick/slide memory;
* the ``"lagged"`` model (the only one possible with a single solve) decides per node from
  the previous step: a node touching down with a tangential speed above
  ``Floor.touchdown_slip_speed`` (if set) starts sliding; a *sticking* candidate has its
  tangential velocity prescribed to zero; a *sliding* one is free tangentially and receives
  the kinetic friction force ``μ f_n`` opposing its slip velocity (normal force of the
  previous step); a sticking node whose tangential force exceeds the cone slides next step,
  a sliding node whose slip reverses sticks next step. Walking with it is chaotic at rounding
  level (``experiments/gait_chaos.py``): 1e-4 mm perturbations spread the distance the 0°
  gait walks in 10 s over −200…+31 mm (std 68 mm), against 189…276 mm (std 24 mm) with the
  projected model;
* the constraint impulse is the CG residual on the constrained dofs, so the contact forces come
  at no extra cost. After the step, a node whose normal force came out adhesive (≤ 0) is
  released.

The preconditioner is made exact for contacts on a static set of "slot" nodes (the feet) by a
Woodbury correction (see :class:`tripod.fem.precond.SlotCorrection`): without it, 4 CG
iterations left the contact forces so inexact that the standing robot chattered and diverged.

The candidates come from the previous step (like SOFA's collision detection at the start of
its step); with ``Floor.passes = 2`` (default) the second solve also adds the nodes the first
drove below the surface and releases the adhesive ones. Cost per copy: two linear solves plus
a handful of elementwise operations over the surface nodes and one sum per friction patch.
The step is differentiable almost everywhere (the active set and the patch modes are
piecewise constant in the state).

Everything here works on the internal layout: node fields (3, N, B), node scalars (N, B).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

_EPS_V = 1e-6  # mm/s: slip speeds below this have no direction
#: ``Floor.friction_model`` choices (see :class:`Floor`).
FRICTION_MODELS = ("projected", "lagged", "smooth")


@dataclasses.dataclass(frozen=True)
class Floor:
    """A rigid floor plane (static configuration; hashable).

    Attributes:
      height: z of the plane where it crosses the z axis (x = y = 0), mm. The study's floor
        frame sits at z = −200.
      normal: (3,) outward normal (normalised here); tilt it for an incline.
      distance: contact distance (mm): bodies rest this far above the plane (SOFA's
        ``contactDistance``, 5 in the study).
      touchdown_slip_speed: (``"lagged"`` friction only) a node touching down faster than
        this tangentially (mm/s) starts sliding instead of sticking. None (default): touch-down
        always sticks for one step, an inelastic tangential stop (right inside a wide friction
        cone such as the study's μ = 5; set e.g. 50 for a low-μ block landing at speed, where
        sticking would take more than μ times the normal impulse).
      depenetration_speed: a node found below the contact surface (it crossed it within one
        step, unpredicted) is pushed back out at most this fast (mm/s), over several steps if
        needed, instead of in one step: a 30 mm penetration of a flipping robot pushed out in
        one 0.01 s step inverted elements. No effect at rest (penetration 0) or on landing.
      passes: 1 = the active set comes from the previous step only; 2 (default) = a second
        solve in the same step adds the nodes the first one drove below the surface and
        releases the adhesive ones (twice the CG work; a foot slammed down within one step
        otherwise penetrates by up to its speed × h, and crushes elements when pushed out).
      friction_model: ``"projected"`` (default, needs ``passes = 2``): every contact sticks
        in the first solve; the second solve clips each friction patch's tangential impulse to
        its cone (see ``make_body(contact_patches=...)``: a whole body, each node, or e.g. each
        leg of the robot). A patch whose holding impulse exceeds μ times its normal load slides,
        with friction μ fₙ along that impulse; the load is the previous step's normal force
        (the first-solve normal impulse on touch-down). One projection of Coulomb's law per
        step with no stick/slide state: the friction force is a continuous function of the
        state (at the cone boundary both modes give the same motion), and sliding friction
        never reverses a slip. Nodes first caught by the second solve land without friction
        that step. ``"lagged"``: stick or slide per node is decided from the previous step's
        force (on the cone: slide) and slip (reversed: stick); the only choice with
        ``passes = 1``. Walking under ``"lagged"`` is chaotic at rounding level
        (``experiments/gait_chaos.py``). ``"smooth"``: one linear solve per step, no active
        set and no constraints (see :func:`smooth_terms`): a C² penalty below the contact
        surface and regularised Coulomb friction with a lagged normal force, both entering
        the implicit matrix as a PSD 3×3 term per node; ``passes`` is ignored.
      stiffness: (``"smooth"``) penalty coefficient κ (kg/(mm·s²)): a node ``d`` mm below the
        contact surface is pushed out with ``κ d²`` (kg·mm/s²) up to ``stiff_depth``, linearly
        beyond it (slope ``2 κ stiff_depth``). The default rests the coarse robot's feet
        ≈ 0.4 mm below the 5 mm contact distance; its stiffness there, ~2e3 kg/s², is
        well below the elements' (~1e5), so one linearised solve is accurate.
      stiff_depth: (``"smooth"``) depth (mm) where the penalty force turns linear, so a node
        found deep below the surface is pushed out with a bounded stiffness.
      slip_speed: (``"smooth"``) ε_v (mm/s) of the friction regularisation
        ``f_t = −μ fₙ v_t / √(|v_t|² + ε_v²)``: below it friction acts as a viscous
        stiction of coefficient μ fₙ / ε_v, so a node under a tangential load of a fraction
        r of its cone creeps at ≈ r ε_v (the study's μ = 5 on a 25° slope: r = 0.09, ≈ 0.2
        mm/s); far above it, Coulomb's μ fₙ.
      newton_margin: (``"smooth"``) c ≥ 0: slips faster than c times the speed a slide
        loses per step turn the friction's linearisation from the fixed-point step to
        Newton's (see :func:`smooth_terms`); 0 is Newton's for every slip faster than ε_v
        (unstable for sticking contacts), a large value the fixed-point step everywhere.
    """

    height: float = -200.0
    normal: tuple = (0.0, 0.0, 1.0)
    distance: float = 5.0
    touchdown_slip_speed: float | None = None
    depenetration_speed: float = 200.0
    passes: int = 2
    friction_model: str = "projected"
    stiffness: float = 5000.0
    stiff_depth: float = 2.0
    slip_speed: float = 2.0
    newton_margin: float = 1.0

    def __post_init__(self):
        n = np.asarray(self.normal, dtype=float)
        if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) < 1e-12:
            raise ValueError(f"Floor.normal must be a finite non-zero 3-vector, got {self.normal}")
        for k in ("height", "distance"):
            if not np.isfinite(getattr(self, k)):
                raise ValueError(f"Floor.{k} must be finite, got {getattr(self, k)}")
        if self.distance < 0:
            raise ValueError(f"Floor.distance must be >= 0, got {self.distance}")
        if self.passes not in (1, 2):
            raise ValueError(f"Floor.passes must be 1 or 2, got {self.passes}")
        if self.friction_model not in FRICTION_MODELS:
            raise ValueError(f"Floor.friction_model must be one of {FRICTION_MODELS}, got "
                             f"{self.friction_model!r}")
        for k in ("stiffness", "stiff_depth", "slip_speed", "newton_margin"):
            v = getattr(self, k)
            zero_ok = k == "newton_margin"
            if not (np.isfinite(v) and (v > 0 or (zero_ok and v == 0))):
                raise ValueError(f"Floor.{k} must be finite and {'>=' if zero_ok else '>'} 0, "
                                 f"got {v}")
        if self.friction_model == "projected" and self.passes != 2:
            raise ValueError("Floor.friction_model='projected' needs passes=2 (the second "
                             "solve applies the cone)")
        if not self.depenetration_speed > 0:
            raise ValueError(f"Floor.depenetration_speed must be > 0, got "
                             f"{self.depenetration_speed}")
        object.__setattr__(self, "normal", tuple(float(c) for c in n / np.linalg.norm(n)))
        object.__setattr__(self, "height", float(self.height))
        object.__setattr__(self, "distance", float(self.distance))
        for k in ("stiffness", "stiff_depth", "slip_speed", "newton_margin"):
            object.__setattr__(self, k, float(getattr(self, k)))

    @property
    def smooth(self) -> bool:
        """One-solve smooth contact (``friction_model == "smooth"``)."""
        return self.friction_model == "smooth"

    @property
    def level(self) -> float:
        """Offset of the contact surface: contact where ``n·x = level`` (mm)."""
        return self.normal[2] * self.height + self.distance

    def gap(self, x):
        """Signed distance (mm) of points x (..., 3) above the contact surface."""
        return jnp.asarray(x) @ jnp.asarray(self.normal, jnp.asarray(x).dtype) - self.level


def ndot(n, p):
    """n · p over the leading component axis: (3, ...) → (...)."""
    return n[0] * p[0] + n[1] * p[1] + n[2] * p[2]


def nvec(n, s):
    """n s: (...) → (3, ...)."""
    return jnp.stack([n[0] * s, n[1] * s, n[2] * s])


@dataclasses.dataclass(frozen=True)
class ContactSet:
    """Active set of one step (internal layout).

    Attributes:
      normal: python (3,) floor normal.
      act: (N, B) 1.0 where the normal velocity is prescribed.
      stick: (N, B) 1.0 where the tangential velocity is prescribed too (static friction).
      slide: (N, B) act − stick.
      delta0: (3, N, B) prescribed velocity change on the constrained components (0 elsewhere).
      friction: (3, N, B) kinetic friction force on sliding nodes (kg·mm/s²).
      fric_dir: (3, N, B) unit direction of that force (0 where none).
      fn_prev: (N, B) normal contact force of the previous step (kg·mm/s²).
    """

    normal: tuple
    act: jnp.ndarray
    stick: jnp.ndarray
    slide: jnp.ndarray
    delta0: jnp.ndarray
    friction: jnp.ndarray
    fric_dir: jnp.ndarray
    fn_prev: jnp.ndarray

    def keep(self, p, nodes=None):
        """Remove the constrained components of a node field p (3, N, B) or (3, N, M, B)
        (optionally restricted to node indices ``nodes``)."""
        act, stick = self.act, self.stick
        if nodes is not None:
            act, stick = act[nodes], stick[nodes]
        if p.ndim == 4:
            act, stick = act[:, None], stick[:, None]
        n = self.normal
        pn = ndot(n, p)
        pt = p - nvec(n, pn)
        return pt * (1.0 - stick) + nvec(n, pn * (1.0 - act) * (1.0 - stick))

    def constrained(self, p):
        """The constrained part p − keep(p) (3, N, B)."""
        return p - self.keep(p)


def _kinematics(floor: Floor, x, v):
    """Gap (N, B), normal speed (N, B), tangential velocity (3, N, B) and its norm (N, B)."""
    n = floor.normal
    vn = ndot(n, v)
    vt = v - nvec(n, vn)
    return ndot(n, x) - floor.level, vn, vt, jnp.sqrt(ndot(vt, vt) + 1e-30)


def _normal_target(floor: Floor, gap, h):
    """Normal velocity that lands a constrained node on the surface at the end of the step;
    below it, the push-out is capped at ``depenetration_speed``."""
    return jnp.where(gap < 0.0, jnp.minimum(-gap / h, floor.depenetration_speed), -gap / h)


def _touchdown_slip(floor: Floor, new, vtn):
    """Newly touching nodes fast enough tangentially to start sliding (see ``Floor``)."""
    if floor.touchdown_slip_speed is None:
        return jnp.zeros_like(new)
    return new & (vtn > floor.touchdown_slip_speed)


@jax.named_scope("contact")
def candidates(floor: Floor, mask, x, v, force, mu, h) -> ContactSet:
    """First pass of a step: contact candidates and their friction modes from the last step.

    A candidate carried a compressive force last step or would cross the contact surface at
    its current velocity. It slides if its last force was on the friction cone (it was sliding
    or just broke loose), with kinetic friction opposing its slip velocity; otherwise it sticks.

    Args:
      mask: (N,) 1.0 for nodes that may touch the floor (surface nodes).
      x, v: (3, N, B) positions (mm) and velocities (mm/s) at the start of the step.
      force: (3, N, B) contact forces of the previous step (kg·mm/s²).
      mu: (B,) friction coefficient; h: step (s).
    """
    n = floor.normal
    gap, vn, vt, vtn = _kinematics(floor, x, v)
    fn = ndot(n, force)
    ft = force - nvec(n, fn)
    ftn = jnp.sqrt(ndot(ft, ft) + 1e-30)
    was = fn > 0.0
    mu_b = mu[None, :]
    act = (mask[:, None] > 0) & (was | (gap + h * vn < 0.0))
    moving = vtn > _EPS_V
    if floor.friction_model == "projected":  # all stick first; the second solve clips
        slide = jnp.zeros_like(act)
    else:
        slide = act & ((was & (ftn >= mu_b * fn * (1.0 - 1e-3))) | (mu_b <= 0.0)
                       | _touchdown_slip(floor, ~was, vtn))
    fric_dir = jnp.where(moving, -vt / jnp.where(moving, vtn, 1.0), ft / ftn) * slide
    act_f, slide_f = act.astype(x.dtype), slide.astype(x.dtype)
    stick_f = act_f - slide_f
    delta0 = nvec(n, (_normal_target(floor, gap, h) - vn) * act_f) - vt * stick_f
    return ContactSet(normal=n, act=act_f, stick=stick_f, slide=slide_f, delta0=delta0,
                      friction=fric_dir * (mu_b * jnp.maximum(fn, 0.0)), fric_dir=fric_dir,
                      fn_prev=jnp.maximum(fn, 0.0))


@jax.named_scope("contact")
def refine(floor: Floor, cs: ContactSet, mask, x, v, v_pred, impulse, h,
           mu=None, patch=None) -> ContactSet:
    """Second pass of a step, from the first pass's result: nodes the first pass left free
    that would end below the contact surface (``n·(x + h v_pred) < level``, e.g. a foot slammed
    down within the step) become contacts landing on it. ``"lagged"`` friction: the new ones
    stick, constrained nodes whose normal impulse came out adhesive (< 0) are released, and
    friction modes are kept. ``"projected"``: the friction cone is applied per patch, see
    :func:`_project_cone`.

    Args:
      x, v: (3, N, B) state at the start of the step; v_pred: first-pass velocities;
      impulse: (3, N, B) first-pass constraint impulses.
      mu: (B,) friction coefficient, patch: (P, N) friction patches (``projected`` model).
    """
    n = cs.normal
    gap, vn, vt, vtn = _kinematics(floor, x, v)
    hit = (mask[:, None] > 0) & (cs.act == 0) & (gap + h * ndot(n, v_pred) < 0.0)
    pn = ndot(n, impulse)
    if floor.friction_model == "projected":
        return _project_cone(cs, hit, pn, gap, vn, impulse, mu, patch, floor, h)
    keep = (cs.act > 0) & (pn > 0.0)
    hit_slide = _touchdown_slip(floor, hit, vtn)
    hit_f, keep_f = hit.astype(x.dtype), keep.astype(x.dtype)
    hs_f = hit_slide.astype(x.dtype)
    act = keep_f + hit_f
    stick = cs.stick * keep_f + hit_f - hs_f
    slide = cs.slide * keep_f + hs_f
    delta0 = nvec(n, (_normal_target(floor, gap, h) - vn) * act) - vt * stick
    new_dir = jnp.where(vtn > _EPS_V, -vt / vtn, 0.0)
    fric_dir = cs.fric_dir * cs.slide * keep_f + new_dir * hs_f
    return ContactSet(normal=n, act=act, stick=stick, slide=slide, delta0=delta0,
                      friction=cs.friction * cs.slide * keep_f, fric_dir=fric_dir,
                      fn_prev=cs.fn_prev)


def _project_cone(cs: ContactSet, hit, pn, gap, vn, impulse, mu, patch, floor: Floor, h):
    """Second-pass set of the ``projected`` friction model.

    Per friction patch (``patch`` (P, N); per node when P = 0): if the first solve's summed
    tangential (holding) impulse of the patch's contacts lies inside μ times the patch's normal
    load, they stay stuck, and those whose normal impulse came out adhesive are released;
    otherwise the patch slides: all its contacts stay (the first solve's stop distorts their
    normal impulses; any that pull are released after the step) and each receives friction
    μ fₙ along the patch's holding impulse, the patch's impulse clipped onto its cone. The
    load is the previous step's normal force (steady sliding is then exact), or the first
    solve's normal impulse on touch-down; it is shared among the nodes like the previous
    step's (or that) normal force. New hits land without friction this step."""
    n = cs.normal
    dt = impulse.dtype
    act0, hit_f = cs.act, hit.astype(dt)
    mu_b = mu[None, :]
    pt = (impulse - nvec(n, pn)) * act0
    prev = cs.fn_prev * act0
    pos = jnp.maximum(pn, 0.0) * act0 / h  # first-solve normal force (kg·mm/s²)
    if patch is not None and patch.shape[0] > 0:  # sum over each patch, spread back
        # per component: (P, N) @ (N, B) keeps the copies minor (an einsum over (3, N, B) was
        # transposed to (3B, N) first, 37 µs per copy-step at 1,024 copies)
        pt_p = jnp.stack([patch @ pt[c] for c in range(3)])
        prev_p = patch @ prev
        had = prev_p > 0  # (P, B)
        load_p = jnp.where(had, prev_p, jnp.maximum(patch @ (pn * act0), 0.0) / h)
        ptn_p = jnp.sqrt(ndot(pt_p, pt_p) + 1e-30)
        broke = patch.T @ (ptn_p / h > mu_b * load_p).astype(dt)  # (N, B)
        weight = jnp.where(patch.T @ had.astype(dt) > 0, prev, pos)
        weight_p = patch @ weight
        cap = mu_b * weight * (patch.T @ (load_p / jnp.where(weight_p > 0, weight_p, 1.0)))
        dir_ = jnp.stack([patch.T @ (pt_p[c] / ptn_p) for c in range(3)])
    else:
        load = jnp.where(prev > 0, prev, pos)
        ptn = jnp.sqrt(ndot(pt, pt) + 1e-30)
        broke = (ptn / h > mu_b * load).astype(dt)
        cap = mu_b * load
        dir_ = pt / ptn
    keep_f = act0 * jnp.maximum(broke, (pn > 0.0).astype(dt))
    broke_f = keep_f * broke
    stick = keep_f - broke_f
    slide = broke_f + hit_f
    act = keep_f + hit_f
    fric_dir = dir_ * broke_f
    delta0 = nvec(n, (_normal_target(floor, gap, h) - vn) * act)
    delta0 = delta0 + cs.delta0 * stick[None] - nvec(n, ndot(n, cs.delta0)) * stick
    return ContactSet(normal=n, act=act, stick=stick, slide=slide, delta0=delta0,
                      friction=fric_dir * cap, fric_dir=fric_dir, fn_prev=cs.fn_prev)


@jax.named_scope("contact")
def new_forces(cs: ContactSet, impulse, v_new, mu, h):
    """Contact forces (3, N, B) after the final pass, carrying the friction state into the next
    step: sticking nodes store their holding force clipped to the cone (on the cone: they slide
    next step); sliding nodes store their friction on the cone unless their slip reversed
    (then inside it: they stick next step); released nodes store zero."""
    n = cs.normal
    fn = jnp.maximum(ndot(n, impulse) / h * cs.act, 0.0)
    mu_b = mu[None, :]
    cap = mu_b * fn
    pt = (impulse - nvec(n, ndot(n, impulse))) / h * cs.stick
    ptn = jnp.sqrt(ndot(pt, pt) + 1e-30)
    ft_stick = pt * jnp.minimum(1.0, cap / ptn)
    vt = v_new - nvec(n, ndot(n, v_new))
    reversed_ = ndot(vt, cs.fric_dir) > 0.0
    ft_slide = cs.fric_dir * (cap * jnp.where(reversed_, 0.5, 1.0)) * cs.slide
    return (nvec(n, fn) + ft_stick + ft_slide) * (fn > 0)


@dataclasses.dataclass(frozen=True)
class SmoothContact:
    """Linearised smooth contact of one step (``Floor.friction_model = "smooth"``), internal
    layout. The contact force as a function of the step's velocity change Δv is
    ``f(Δv) = force0 − D Δv / h``, with D a PSD 3×3 matrix per node (kg)::

        D = kn n nᵀ + ka (I − n nᵀ) − kb v̄ v̄ᵀ

    the normal part the penalty's secant stiffness, the tangential part the linearised
    friction at the lagged slip v̄ (see :func:`smooth_terms`).

    Attributes:
      normal: python (3,) floor normal.
      force0: (3, N, B) the contact force at Δv = 0 (kg·mm/s²).
      kn: (N, B) h² × the penalty's secant stiffness (kg).
      ka: (N, B) h × the friction coefficient μ fₙ / s (kg).
      kb: (N, B) the reduction along the slip (kg·s²/mm²), ``0 ≤ kb |v̄|² < ka``.
      slip: (3, N, B) the lagged slip velocity v̄ (mm/s).
      root_c: (N, B) √D's coefficient on v̄ v̄ᵀ (see :meth:`root_at`).
      act: (N, B) 1.0 where the node carries a contact force (D ≠ 0).
    """

    normal: tuple
    force0: jnp.ndarray
    kn: jnp.ndarray
    ka: jnp.ndarray
    kb: jnp.ndarray
    slip: jnp.ndarray
    root_c: jnp.ndarray
    act: jnp.ndarray

    def keep(self, p, nodes=None):
        """No constrained components (the contact is a force): p unchanged."""
        return p

    def constrained(self, p):
        return jnp.zeros_like(p)

    def apply(self, p):
        """D p for a node field p (3, N, B) (kg·mm/s)."""
        n = self.normal
        return (nvec(n, (self.kn - self.ka) * ndot(n, p)) + self.ka * p
                - self.slip * (self.kb * ndot(self.slip, p)))

    def force(self, dv, h):
        """Contact force (3, N, B) for the step's velocity change dv (3, N, B)."""
        return self.force0 - self.apply(dv) / h

    def root_at(self, idx):
        """√D = √kn n nᵀ + √ka (I − n nᵀ) − root_c v̄ v̄ᵀ, (3, 3, F, B), at node indices idx
        (F, B)."""
        n = self.normal

        def take(a):
            return jnp.take_along_axis(a, idx, 0)

        rn, rt, rc = _safe_sqrt(take(self.kn)), _safe_sqrt(take(self.ka)), take(self.root_c)
        sl = [take(self.slip[a]) for a in range(3)]
        rows = [[(rn - rt) * (n[a] * n[b]) + rt * (1.0 if a == b else 0.0) - rc * sl[a] * sl[b]
                 for b in range(3)] for a in range(3)]
        return jnp.stack([jnp.stack(r) for r in rows])


def _safe_sqrt(a):
    """√a for a ≥ 0 with a zero (not infinite) derivative where a = 0."""
    pos = a > 0.0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, a, 1.0)), 0.0)


def penalty_force(floor: Floor, depth):
    """Normal penalty force (kg·mm/s²) and its secant stiffness force/depth (kg/s²) at
    ``depth`` (mm, ≥ 0) below the contact surface: ``κ d²`` up to ``stiff_depth``, then
    linear (C¹ force, C² energy)."""
    k, d1 = floor.stiffness, floor.stiff_depth
    deep = depth > d1
    f = jnp.where(deep, k * d1 * (2.0 * depth - d1), k * depth * depth)
    sec = jnp.where(deep, k * d1 * (2.0 - d1 / jnp.where(deep, depth, 1.0)), k * depth)
    return f, sec


@jax.named_scope("contact")
def smooth_terms(floor: Floor, mask, x, v, mu, mass, h) -> SmoothContact:
    """Smooth contact of one step from its start state: one linear solve, no active set.

    * **Normal**: the penalty (:func:`penalty_force`) evaluated at the depth predicted from
      the approach speed, ``d̃ = −gap + h a(vₙ)`` with ``a`` a smooth negative part of the
      normal velocity (a node about to land is caught in the step it lands, so a falling
      body does not cross the surface unopposed; a rising node keeps its current depth:
      predicting its rise too released the contact for a step and left a resting block in
      a limit cycle), and linearised there with its secant stiffness k = f(d̃)/d̃:
      ``fₙ = k d⁺``, d⁺ the end-of-step depth, i.e. ``f(d̃) − k h Δvₙ``. It is exact at the
      linearisation point and vanishes at the contact surface, so a node that stays in
      contact is never pulled towards the floor (the tangent f'(d̃) = 2k would turn the
      force adhesive once a node rises by d̃/2 within a step: on the robot it held the
      lifting foot down with up to 8 N). Resting nodes converge to their equilibrium depth
      in a few steps (the damping of the implicit step; 1e-7 mm after 30 steps for a block).
    * **Friction**: ``f_t(v) = −μ fₙ v_t / √(|v_t|² + ε_v²)`` with the normal force ``fₙ =
      f(d̃)`` lagged (fixed within the step, as Drake's lagged Hunt–Crossley and IPC's
      lagged friction), linearised at the start-of-step slip v̄ (s̄ = √(|v̄|² + ε_v²)):
      ``f_t ≈ f_t(v̄) − J Δv_t`` with ``J = μ fₙ / s̄ (I − n nᵀ − w v̄ v̄ᵀ / s̄²)``. The weight
      ``w = |v̄|² / (|v̄|² + V² + ε_v²)`` blends two linearisations. V = c h μ Σfₙ / M
      (c = ``Floor.newton_margin``) is c times the speed a rigid body's slide loses in one
      step under Coulomb friction with this step's total normal force. A slip that may stop
      within the step (|v̄| ≲ V) gets w ≈ 0, the fixed-point (IRLS) step ``f_t = −(μ fₙ /
      s̄) v_t⁺``, which always opposes the new slip, so a sticking or stopping node is never
      thrown backwards (the pure Newton step, nearly constant along the slip, overshoots
      such nodes into growing oscillations: a stuck block on a slope diverged, and so did a
      block landing on a 25° slope with μ = 5). A slide too fast to stop (|v̄| ≫ V) gets
      w → 1, Newton's step, which keeps Coulomb's μ fₙ while the slide decelerates (the
      fixed-point step alone under-brakes by ≈ h·decel/|v̄|: a block sliding at 300 mm/s
      on μ = 0.5 braked at 0.76 μ g).

    Both are smooth functions of the state (the penalty force is C¹ in the gap, its
    stiffness Lipschitz), so the step is too: no stick/slide switch, no released contacts.

    Args:
      mask: (N,) 1.0 for nodes that may touch the floor.
      x, v: (3, N, B) positions (mm) and velocities (mm/s) at the start of the step.
      mu: (B,) friction coefficient; mass: (B,) total mass (kg); h: step (s).
    """
    n = floor.normal
    gap, vn, vt, _ = _kinematics(floor, x, v)
    eps = floor.slip_speed
    # approach speed (≥ 0): a smooth negative part of vₙ (kink-free at vₙ = 0)
    approach = 0.5 * (jnp.sqrt(vn * vn + eps * eps) - vn - eps)
    depth = jnp.maximum(h * approach - gap, 0.0) * mask[:, None]
    fn, stiff = penalty_force(floor, depth)
    s2 = ndot(vt, vt) + eps * eps
    s = jnp.sqrt(s2)
    a = mu[None, :] * fn / s  # kg/s
    ka = h * a
    v2 = ndot(vt, vt)
    # the speed a rigid body's slide loses in one step under Coulomb friction (per copy)
    stop = h * mu * jnp.sum(fn, axis=0) / mass  # (B,) mm/s
    vs = floor.newton_margin * stop[None, :]
    w = v2 / (v2 + vs * vs + eps * eps)  # 0 (fixed point) … 1 (Newton)
    q = w * v2 / s2  # the relative reduction of D along the slip, < 1
    kb = ka * w / s2
    root_c = _safe_sqrt(ka) * (w / s2) / (1.0 + jnp.sqrt(1.0 - q))
    return SmoothContact(normal=n, force0=nvec(n, fn) - a * vt, kn=h * h * stiff, ka=ka,
                         kb=kb, slip=vt, root_c=root_c, act=(fn > 0.0).astype(x.dtype))
