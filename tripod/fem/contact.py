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
Woodbury correction (see ``pipeline._SlotCorrection``): without it, 4 CG iterations left the
contact forces so inexact that the standing robot chattered and diverged.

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
        (``experiments/gait_chaos.py``).
    """

    height: float = -200.0
    normal: tuple = (0.0, 0.0, 1.0)
    distance: float = 5.0
    touchdown_slip_speed: float | None = None
    depenetration_speed: float = 200.0
    passes: int = 2
    friction_model: str = "projected"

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
        if self.friction_model not in ("lagged", "projected"):
            raise ValueError(f"Floor.friction_model must be 'lagged' or 'projected', got "
                             f"{self.friction_model!r}")
        if self.friction_model == "projected" and self.passes != 2:
            raise ValueError("Floor.friction_model='projected' needs passes=2 (the second "
                             "solve applies the cone)")
        if not self.depenetration_speed > 0:
            raise ValueError(f"Floor.depenetration_speed must be > 0, got "
                             f"{self.depenetration_speed}")
        object.__setattr__(self, "normal", tuple(float(c) for c in n / np.linalg.norm(n)))
        object.__setattr__(self, "height", float(self.height))
        object.__setattr__(self, "distance", float(self.distance))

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
