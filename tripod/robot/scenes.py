"""Ready-made physics scenes (no RL here): the single leg, the whole robot on the floor.

The leg scene: one leg of the robot (radius 25 mm, 175 mm) hanging along −z from its fixed top
face, with the study's three cables (23 mm off the axis, 120° apart, 17.5 → 175 mm down), the
study's material, uniform mass and gravity. Its read-out is the tip position (mean of the
``leg_tip`` node set).

The tripod scene: the free robot (platform z −6..44, legs to z = −181), its nine cables
``leg{i}_c{090,210,330}``, the floor at z = −200 with SOFA's 5 mm contact distance and μ = 5,
gravity, the study's 2 kg. It starts above the floor (as the study's does), drops and settles;
the settled state (:attr:`Scene.settled`) is computed once per scene and is the reset state of
every episode. Its read-out is the platform pose (:func:`tripod.robot.pose.fit_pose` on the
``platform`` node set).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from tripod.fem import pipeline
from tripod.fem.body import Body, make_body
from tripod.fem.contact import Floor
from tripod.fem.mesh import Mesh, load_mesh, surface_nodes
from tripod.fem.types import Params, SimConfig, State
from tripod.robot.pose import Pose, fit_pose

#: Cable-end anchor disc radius used by the scenes (mm): spreads the end load over the disc so the
#: bending response does not depend on the element size at the anchor (see ``pack_cables``).
ANCHOR_RADIUS = 12.0

#: Mass of the leg scene (kg): the study's 2 kg robot spread over volume; one leg ≈ 0.16 kg.
LEG_MASS = 2.0 * 3.4361e5 / 4.159e6


#: Study scene: floor frame at z = −200, contact distance 5 mm (the robot rests 5 mm above it).
STUDY_FLOOR = Floor(height=-200.0, normal=(0.0, 0.0, 1.0), distance=5.0)


def study_floor(passes: int = 2, model: str | None = None) -> Floor:
    """The study's floor with friction ``model`` (``Floor.friction_model``), or by the number
    of contact solves per step: ``passes`` 1 = the lagged model, 2 = the projected one. The
    ``"smooth"`` model is one solve whatever ``passes`` says."""
    if model is None:
        model = "projected" if passes == 2 else "lagged"
    return dataclasses.replace(STUDY_FLOOR, passes=1 if model == "smooth" else passes,
                               friction_model=model)


#: Friction patches of the robot: each leg sticks or slides as a whole, the platform too.
LEG_PATCHES = ("leg0", "leg1", "leg2")
#: Surface nodes this close to a leg's bottom (mm) form the ``feet`` set.
FEET_HEIGHT = 15.0

#: Contacts per copy the preconditioner is made exact for (``make_body(contact_slots=...)``),
#: as a share of the slot candidates (the nodes below :data:`SLOT_HEIGHT`): 32 of the 48 on
#: ``tripod_coarse``, whose standing robot touches with 24 nodes. (24 slots were tried: the
#: step was 5 % faster, but the scripted controller then needed 471 instead of 421 steps on
#: the 50 goals, so more than 24 contacts do occur, and an unslotted contact is inexact.) A
#: share, not a count, because a finer foot touches with more nodes: ``tripod_fine``'s first
#: step under random commands touches with 46, and with 32 slots its 4 CG iterations left a
#: relative residual of 0.38 (95 slots: 1.5e-3, the coarse robot's level; see
#: experiments/README.md, "Solver residuals per committed mesh").
CONTACT_SLOT_SHARE = 2 / 3
#: The slots are chosen among the surface nodes this close to a leg's bottom (mm): every
#: contact of the walking and soaked robot happened on the 24 ``feet`` nodes; 30 mm adds the
#: next ring of the foot for a tilted or strongly bent leg (48 nodes on ``tripod_coarse``).
SLOT_HEIGHT = 30.0

#: Smooth contact: slots per copy beyond the feet, chosen every step among the other contact
#: nodes (``make_body(contact_roaming_slots=...)``). A robot thrown onto its platform or a
#: leg's side by random commands rests on 20–80 such nodes; without these slots 4 CG
#: iterations left its contacts unresolved (relative residual ≈ 1), it sank through the
#: floor and 2 of 1,024 soaked copies inverted elements (``experiments/soak_replay.py``).
#: Built for every copy they cost 15–30 % of the smooth floor step's throughput (``python -m
#: tripod.bench --floor --friction-model smooth --roaming-slots 0``), for the copies that need
#: them (:data:`ROAMING_SHARE`) 2–6 % (see experiments/README.md).
ROAMING_SLOTS = 8
#: The share of a batch's copies that get them (``make_body(contact_roaming_share=...)``):
#: the copies touching off the feet, usually none of them; a step in which more touch takes
#: 4× the share (:data:`tripod.fem.precond.ROAMING_SHARE_STEP`), and one with more still
#: builds them for every copy. Random commands from the settled state touched off the feet
#: with 18 of 256 and 49 of 1,024 copies in one of their first three steps and with at most
#: 1 in each of the next 13–38. At 1,024 copies a share of 1/32 made the step 12 % cheaper,
#: 1/8 9 % (``experiments/ab_floor_cost.py``; the subset's cost grows with its size).
ROAMING_SHARE = 1 / 32

#: Zero-command steps of the drop-and-settle that produces the reset state (2 s).
SETTLE_STEPS = 200

#: Solver defaults of the robot scene. Two actuator limits depart from SOFA (which reaches any
#: command in one step with unbounded force): 500 mm/s (a 25 mm jump takes 5 steps) and 100 N.
#: Without them, random 0..25 mm jumps every step invert elements (even with 20 CG
#: iterations) and a single contact node can carry kN cable loads; with them, the soak runs
#: clean (``experiments/soak.py``). Override by passing ``config``.
ROBOT_CONFIG = SimConfig(max_cable_speed=500.0, max_cable_tension=1.0e5)

#: The cables' force limit (mN) on each floor friction model (:func:`robot_config`): the
#: limit that model's soak and gaits are validated at. The ``smooth`` contact's per-node
#: Coulomb friction at the current load holds a μ = 5 foot against 100 N cables (the best
#: searched gaits walked ≈ 45 mm in 10 s); at 200 N its searched gaits walk ≥ 100 mm in 10 s
#: in all 12 directions, and the 1,024-copy soak of random commands runs clean with the
#: :data:`ROAMING_SLOTS` (at 400 N, 4 CG iterations diverged on 128 copies and 20 threw most
#: robots over). The constraint contacts' results (shipped gaits, policies, sysid)
#: stand on 100 N. See ``experiments/README.md``, "The smooth contact walks with 200 N".
CABLE_TENSION_LIMIT = {"projected": 1.0e5, "lagged": 1.0e5, "smooth": 2.0e5}


def robot_config(friction_model: str | None = None) -> SimConfig:
    """:data:`ROBOT_CONFIG` with the cable force limit of the floor's friction model
    (:data:`CABLE_TENSION_LIMIT`; None: the study floor's model, also used for no floor)."""
    model = STUDY_FLOOR.friction_model if friction_model is None else friction_model
    if model not in CABLE_TENSION_LIMIT:
        raise ValueError(f"friction model must be one of {tuple(CABLE_TENSION_LIMIT)}, got "
                         f"{model!r}")
    return ROBOT_CONFIG.replace(max_cable_tension=CABLE_TENSION_LIMIT[model])


@dataclasses.dataclass(frozen=True)
class Scene:
    """A body, its nominal parameters and the node sets it reads out.

    Attributes:
      body, params, mesh: the simulated body, its nominal parameters and its host mesh.
      readout: node set whose mean is :meth:`tip` (the leg scene's tip).
      pose_set: node set whose best-fit frame is :meth:`pose` (the tripod's platform), or None.
      settle_steps: zero-command steps from the initial to the :attr:`settled` state (0: the
        initial state is the settled one).
    """

    body: Body
    params: Params
    mesh: Mesh
    readout: str
    pose_set: str | None = None
    settle_steps: int = 0

    def tip(self, x) -> jnp.ndarray:
        """Mean position (mm) of the read-out node set: x (N, 3) → (3,), (B, N, 3) → (B, 3)."""
        idx = self.body.node_set(self.readout)
        return jnp.mean(jnp.asarray(x)[..., idx, :], axis=-2)

    def pose(self, x, v=None) -> Pose:
        """Platform pose from positions x (..., N, 3) and velocities v (optional)."""
        if self.pose_set is None:
            raise ValueError("this scene has no pose node set")
        idx = self.body.node_set(self.pose_set)
        rest = self.body.rest_x[idx]
        return fit_pose(rest, jnp.asarray(x)[..., idx, :],
                        None if v is None else jnp.asarray(v)[..., idx, :])

    @functools.cached_property
    def settled(self) -> State:
        """The state after ``settle_steps`` zero-command steps from rest (time reset to 0),
        computed once per scene and cached on it. Raises SimulationError if it diverged."""
        with jax.ensure_compile_time_eval():  # concrete even when first used under a trace
            return self._settle()

    def _settle(self) -> State:
        s0 = pipeline.init_state(self.body)
        if self.settle_steps == 0:
            return s0
        u = jnp.zeros((self.settle_steps, self.body.n_cables), self.body.rest_x.dtype)
        fin, _ = jax.jit(lambda s: pipeline.rollout(self.body, self.params, s, u,
                                                    remat=False, save_every=self.settle_steps)
                         )(s0)
        if not bool(jnp.all(jnp.isfinite(fin.x))):
            raise pipeline.SimulationError("the robot diverged while settling")
        return fin.replace(t=jnp.zeros_like(fin.t))


def leg_scene(mesh: str | Mesh = "leg_coarse", config: SimConfig | None = None,
              params: Params | None = None, anchor_radius: float = ANCHOR_RADIUS,
              dtype=None) -> Scene:
    """The single-leg scene: fixed top (``leg_top``), three cables, tip read-out (``leg_tip``).

    Args:
      mesh: a committed mesh name (``leg_coarse``, ``leg_fine``), a path, or a :class:`Mesh`.
      config: solver configuration (default :class:`SimConfig`).
      params: physical parameters (default: the study's material, ``LEG_MASS``).
      anchor_radius: cable-end anchor disc radius (mm); 0 = SOFA's single-element attachment.
    """
    m = mesh if isinstance(mesh, Mesh) else load_mesh(mesh)
    params = params or Params.create(mass=LEG_MASS, dtype=dtype)
    body = make_body(m, fixed="leg_top", config=config, params=params,
                     anchor_radius=anchor_radius, dtype=dtype)
    return Scene(body=body, params=params, mesh=m, readout="leg_tip")


def tip_rotation_angle(rest: np.ndarray, cur: np.ndarray) -> float:
    """Rotation angle (rad) of the best-fit rigid transform rest → cur of a node set (Kabsch)."""
    a = rest - rest.mean(0)
    b = cur - cur.mean(0)
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1, 1, d]) @ u.T
    return float(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))


def _patches(m: Mesh, spec):
    """Friction patches present in the mesh. The study's mesh has no leg node sets: its
    patches are then the three feet, the ``feet`` nodes split at the three widest angular
    gaps around the robot's vertical axis."""
    if isinstance(spec, str) or all(k in m.node_sets for k in spec):
        return spec
    feet = feet_nodes(m)
    c = m.nodes[feet, :2] - m.nodes[feet, :2].mean(0)
    order = np.argsort(np.arctan2(c[:, 1], c[:, 0]))
    ang = np.arctan2(c[order, 1], c[order, 0])
    gaps = np.diff(np.concatenate([ang, ang[:1] + 2 * np.pi]))
    cuts = np.sort(np.argsort(gaps)[-3:]) + 1  # each cut starts a new foot (circularly)
    groups = np.split(np.roll(order, -cuts[0]), cuts[1:] - cuts[0])
    return [np.sort(feet[g]) for g in groups]


def feet_nodes(mesh: Mesh, height: float = FEET_HEIGHT) -> np.ndarray:
    """Surface nodes within ``height`` mm of the mesh's lowest point (the robot's feet)."""
    sn = surface_nodes(mesh.tets)
    z = mesh.nodes[sn, 2]
    return sn[z < z.min() + height]


def tripod_scene(mesh: str | Mesh = "tripod_coarse", config: SimConfig | None = None,
                 params: Params | None = None, floor: Floor | None = STUDY_FLOOR,
                 anchor_radius: float = ANCHOR_RADIUS, settle_steps: int = SETTLE_STEPS,
                 cable_max_outside: float = 5.0, contact_patches=LEG_PATCHES,
                 roaming_slots: int | None = None, contact_slots: int | None = None,
                 roaming_share: float | None = None, dtype=None) -> Scene:
    """The whole robot on the floor (see the module docstring).

    Args:
      mesh: ``tripod_coarse`` (RL), ``tripod_fine`` (validation), a path (e.g. the study's
        ``robot_50mm.vtk``, with cables from :func:`tripod.robot.geometry.study_tripod_cables`
        attached), or a :class:`Mesh` with ``platform`` and ``leg{i}_c…`` cables.
      config: solver configuration (default :func:`robot_config` of the floor's friction
        model); its ``floor`` is replaced by ``floor`` (default: the study's floor). Pass
        ``floor=None`` for a falling robot.
      params: physical parameters (default: the study's; μ = 5).
      settle_steps: drop-and-settle steps for :attr:`Scene.settled`.
      cable_max_outside: tolerance (mm) for cable points outside the mesh (the study's
        faceted 50 mm mesh leaves cable points up to 13.5 mm outside; SOFA extrapolates them).
      contact_patches: friction patches of the ``projected`` friction model (default: each leg
        one patch, the platform another; see :func:`tripod.fem.make_body`).
      roaming_slots: preconditioner slots per copy for contacts off the feet (default
        :data:`ROAMING_SLOTS` for the smooth contact with the dense preconditioner, 0
        otherwise; see :func:`tripod.fem.make_body`).
      roaming_share: the share of a batch's copies that get them (default
        :data:`ROAMING_SHARE` with roaming slots, else 1).
      contact_slots: preconditioner slots per copy of the constraint contacts (default
        :data:`CONTACT_SLOT_SHARE` of the foot nodes below :data:`SLOT_HEIGHT`; the smooth
        contact always gives every such node its own slot; the dense and the two-level
        preconditioner take slots, node blocks alone none).
    """
    m = mesh if isinstance(mesh, Mesh) else load_mesh(mesh)
    if "platform" not in m.node_sets:
        raise ValueError(f"tripod mesh {m.name!r} has no 'platform' node set; it has "
                         f"{sorted(m.node_sets)}")
    if len(m.cables) != 9:
        raise ValueError(f"tripod mesh {m.name!r} must carry 9 cables, got {sorted(m.cables)}")
    m = m.with_node_sets(feet=feet_nodes(m))
    config = (config or robot_config(None if floor is None else floor.friction_model)
              ).replace(floor=floor)
    params = params or Params.create(dtype=dtype)
    # smooth contact: every foot node is its own slot (a static layout, no per-copy choice),
    # and the stiffest contacts elsewhere get the roaming slots
    smooth = floor is not None and floor.smooth
    slot_nodes = feet_nodes(m, FEET_HEIGHT if smooth else SLOT_HEIGHT)
    dense = config.dense_for(3 * m.n_nodes)
    if floor is None or not (dense or config.coarse_for(3 * m.n_nodes)):  # node blocks: none
        slots = 0
    elif smooth:
        slots = len(slot_nodes)
    elif contact_slots is None:
        slots = math.ceil(CONTACT_SLOT_SHARE * len(slot_nodes))
    else:
        slots = contact_slots
    if roaming_slots is None:
        roaming_slots = ROAMING_SLOTS if smooth and dense else 0
    body = make_body(m, config=config, params=params, anchor_radius=anchor_radius,
                     contact_slots=slots, contact_slot_nodes=slot_nodes,
                     contact_roaming_slots=roaming_slots if slots else 0,
                     contact_roaming_share=(
                         roaming_share if roaming_share is not None
                         else ROAMING_SHARE if slots and roaming_slots and smooth else 1.0),
                     contact_patches=_patches(m, contact_patches),
                     cable_max_outside=cable_max_outside, dtype=dtype)
    return Scene(body=body, params=params, mesh=m, readout="platform", pose_set="platform",
                 settle_steps=settle_steps if floor is not None else 0)
