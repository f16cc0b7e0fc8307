"""TripodWalk (the study's goal-reaching task) and TripodTrack (waypoint following).

One env = one robot on the floor (:func:`tripod.robot.scenes.tripod_scene`), written for a
single copy and batched by ``jax.vmap`` (the physics step's batching rule hands the batch to the
batched FEM kernel, :func:`tripod.fem.pipeline.batching_step`). Constant mesh data lives on the
env object; ``State.pipeline_state`` is the per-copy FEM :class:`~tripod.fem.types.State`.

Observation (study): platform pose (x, y, z mm; roll, pitch, yaw rad) and goal (x_g, y_g mm),
optionally followed by the platform velocity (mm/s) and angular velocity (rad/s), the goal in
the robot's frame (mm), and the previous action. Action: 9 values in [−1, 1] →
shortenings in [0, ``max_shortening``] mm (``action_mode="absolute"``), increments of
``delta_scale`` mm per control step (``"delta"``), or corrections of ±``residual_mm`` mm on top
of the scripted steering gait :class:`tripod.robot.gait.GaitController` with the gaits searched
on the floor's friction model (``"residual"``: residual policy learning; the gait's state rides
in ``info``, and the observation gains the gait cycle's phase as cos/sin and the playing gait's
heading in the robot frame as cos/sin).
Reward (the paper's equation, named terms with scales):
``20·(1 − ln(1+d)/ln(1+d_max)) − |roll°| − |pitch°| + v_x·sign(x_g−x) + v_y·sign(y_g−y)``
(+ an optional success bonus, and an optional progress term ``w_progress · (d_before −
d_after) / (control period)``, mm/s: the study's velocity term reads the platform's velocity
at the end of the step, which a soft body's vibration makes noisy once an action is held for
several physics steps; the progress term is the mean approach speed over the step.)
Terminates when the planar distance < ``success_radius``; ends
(as failure) when the platform drops ``max_height_drop`` mm, |roll| or |pitch| >
``max_tilt_deg``, or the state is not finite; the episode length is Brax's
``EpisodeWrapper``'s, counted in actions (the study's 10 s: 1,000 actions, or 200 held for
``control_steps=5``).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State

from tripod.envs.base import check_spreads, hyper_values, randomize_params
from tripod.fem import pipeline
from tripod.fem.contact import FRICTION_MODELS
from tripod.fem.types import ELEMENT_KERNELS, TANGENTS, Params, load_params
from tripod.robot.gait import GaitController, model_gait_dir
from tripod.robot.scenes import robot_config, study_floor, tripod_scene


@dataclasses.dataclass(frozen=True)
class WalkConfig:
    """Locked defaults of TripodWalk (override with :func:`tripod.envs.make`).

    Attributes:
      mesh: robot mesh (``tripod_coarse``); cg_iters: CG iterations per physics step.
      tangent: the implicit matrix's stiffness (``SimConfig.tangent``): ``element`` (SOFA's,
        the default) or ``warped`` (a cheaper step whose transients depart from the element
        tangent's by a few per cent of the travel; ``experiments/README.md``).
      element_kernel: ``SimConfig.element_kernel``: ``auto`` (the fused C++ element kernel
        where the host builds it, else XLA), ``fused`` or ``xla``; the same physics to
        float32 round-off.
      friction_model: the floor's friction model (``Floor.friction_model``): ``projected``
        (the scene default: Coulomb cones per friction patch, two contact solves per step),
        ``lagged`` (stick or slide per node from the previous step) or ``smooth`` (penalty
        and regularised friction, one solve, smooth in the state); the cables' force limit
        is that model's (:data:`tripod.robot.scenes.CABLE_TENSION_LIMIT`).
      control_steps: physics steps (0.01 s) per action.
      action_mode: ``absolute``, ``delta`` or ``residual``; max_shortening: mm; delta_scale:
        mm per step; residual_mm: largest correction (mm) of the ``residual`` mode.
      goal_min, goal_max: goal coordinates uniform in goal_min < |x_g|, |y_g| < goal_max (mm).
      goal_quadrant_weights: relative odds (4,) of the goal's quadrant, in the order
        (+x +y, −x +y, −x −y, +x −y); uniform (the study's draw) by default. A training
        curriculum: oversampling the quadrant a policy walks slowest to gives it more of
        those episodes; evaluation (:mod:`tripod.train.evaluate`) always draws uniformly.
      success_radius: planar distance that ends an episode as a success (mm).
      d_max: distance scale of the reward's log term (mm).
      w_distance, w_roll, w_pitch, w_velocity: reward term scales; success_bonus: reward
        added on success (the study's code used 1000); w_progress: scale of the approach
        speed over the control period (mm/s; not in the study, 0 by default).
      max_height_drop (mm), max_tilt_deg: failure limits.
      obs_velocity, obs_goal_relative, obs_prev_action: optional observation extras.
      friction, E, nu: physical parameters (None: the study's); params_file: a sysid
        ``params.json`` overriding them.
      randomize_E, randomize_nu, randomize_friction: domain randomisation spreads s in
        [0, 1): every reset draws the copy's parameter as ``p · (1 + s·U(−1, 1))``.
    """

    mesh: str = "tripod_coarse"
    cg_iters: int = 4
    tangent: str = "element"
    element_kernel: str = "auto"
    friction_model: str = "projected"
    control_steps: int = 1
    action_mode: str = "absolute"
    max_shortening: float = 25.0
    delta_scale: float = 2.5
    residual_mm: float = 3.0
    goal_min: float = 40.0
    goal_max: float = 100.0
    goal_quadrant_weights: tuple = (1.0, 1.0, 1.0, 1.0)
    success_radius: float = 20.0
    d_max: float = 20.0
    w_distance: float = 1.0
    w_roll: float = 1.0
    w_pitch: float = 1.0
    w_velocity: float = 1.0
    success_bonus: float = 0.0
    w_progress: float = 0.0
    max_height_drop: float = 40.0
    max_tilt_deg: float = 40.0
    obs_velocity: bool = False
    obs_goal_relative: bool = False
    obs_prev_action: bool = False
    friction: float | None = None
    E: float | None = None
    nu: float | None = None
    params_file: str | None = None
    randomize_E: float = 0.0
    randomize_nu: float = 0.0
    randomize_friction: float = 0.0

    def __post_init__(self):
        check_spreads(self)
        if self.friction_model not in FRICTION_MODELS:
            raise ValueError(f"friction_model must be one of {FRICTION_MODELS}, got "
                             f"{self.friction_model!r}")
        if self.tangent not in TANGENTS:
            raise ValueError(f"tangent must be one of {TANGENTS}, got {self.tangent!r}")
        if self.element_kernel not in ELEMENT_KERNELS:
            raise ValueError(f"element_kernel must be one of {ELEMENT_KERNELS}, got "
                             f"{self.element_kernel!r}")
        if self.action_mode not in ("absolute", "delta", "residual"):
            raise ValueError(f"action_mode must be 'absolute', 'delta' or 'residual', got "
                             f"{self.action_mode!r}")
        if self.action_mode == "residual" and self.control_steps != 1:
            raise ValueError("action_mode='residual' plays the gait one step per action: "
                             f"needs control_steps=1, got {self.control_steps}")
        if not 0 <= self.goal_min < self.goal_max:
            raise ValueError(f"need 0 <= goal_min < goal_max, got {self.goal_min}, "
                             f"{self.goal_max}")
        w = self.goal_quadrant_weights
        if (not isinstance(w, tuple) or len(w) != 4
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                           and x >= 0 for x in w) or not sum(w) > 0):
            raise ValueError("goal_quadrant_weights must be a tuple of 4 non-negative numbers, not "
                             f"all zero (quadrants +x+y, -x+y, -x-y, +x-y), got {w!r}")
        for k in ("control_steps", "cg_iters"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"{k} must be >= 1, got {getattr(self, k)}")
        for k in ("max_shortening", "success_radius", "d_max", "max_tilt_deg",
                  "max_height_drop", "delta_scale", "residual_mm"):
            if not getattr(self, k) > 0:
                raise ValueError(f"{k} must be positive, got {getattr(self, k)}")


def _scene(mesh: str, cg_iters: int, friction_model: str, tangent: str, element_kernel: str):
    config = robot_config(friction_model).replace(cg_iters=cg_iters, tangent=tangent,
                                                  element_kernel=element_kernel)
    return tripod_scene(mesh, config=config,
                        floor=study_floor(model=friction_model),
                        dtype=jnp.float32)


#: (4, 2) signs of (x_g, y_g) in the quadrants of ``WalkConfig.goal_quadrant_weights``
_QUADRANT_SIGNS = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))


class TripodWalk(Env):
    """Walk the robot's platform to a planar goal (the study's task; see the module)."""

    name = "TripodWalk"
    #: reward-term scales (read from ``info["scales"]`` each step)
    SCALE_KEYS = ("w_distance", "w_roll", "w_pitch", "w_velocity", "success_bonus",
                  "w_progress")
    #: config fields ``reset(rng, hyper)`` accepts as (traced) values (batched sweeps)
    HYPER_KEYS = SCALE_KEYS + ("randomize_E", "randomize_nu", "randomize_friction")

    def __init__(self, config: WalkConfig | None = None, scene=None):
        self.config = config = config or WalkConfig()
        self.scene = scene or _scene(config.mesh, config.cg_iters, config.friction_model,
                                     config.tangent, config.element_kernel)
        floor = self.scene.body.config.floor
        have = (self.scene.mesh.name, self.scene.body.config.cg_iters,
                floor.friction_model if floor is not None else None,
                self.scene.body.config.tangent, self.scene.body.config.element_kernel)
        want = (config.mesh, config.cg_iters, config.friction_model, config.tangent,
                config.element_kernel)
        if have != want:
            raise ValueError("the scene given is (mesh, cg_iters, friction_model, tangent, "
                             f"element_kernel) = "
                             f"{have}; the config asks for {want}")
        p = self.scene.params
        if config.params_file:
            p = load_params(config.params_file, p)
        for k in ("friction", "E", "nu"):
            if getattr(config, k) is not None:
                p = p.replace(**{k: jnp.asarray(getattr(config, k), jnp.float32)})
        Params.validate(p)
        self.params = p
        self._step = pipeline.batching_step(self.scene.body)
        s0 = self.scene.settled
        self._s0 = s0
        pose0 = self.scene.pose(s0.x)
        self._z0 = float(pose0.position[2])
        self._xy0 = np.asarray(pose0.position[:2])
        self._n_cables = self.scene.body.n_cables
        self._gait = None
        if config.action_mode == "residual":
            self._gait = GaitController(self.scene.body.cable_names,
                                        gait_dir=model_gait_dir(config.friction_model),
                                        max_shortening=config.max_shortening)

    # -- sizes
    @property
    def observation_size(self) -> int:
        c = self.config
        return 8 + 6 * c.obs_velocity + 2 * c.obs_goal_relative + self.action_size * \
            c.obs_prev_action + 4 * (c.action_mode == "residual")

    @property
    def action_size(self) -> int:
        return self._n_cables

    @property
    def backend(self) -> str:
        return "tripod-fem"

    # -- goals
    def sample_goal(self, rng) -> jnp.ndarray:
        """(2,) goal (mm): goal_min < |x_g|, |y_g| < goal_max with random signs, relative to
        the settled start (the origin of the study's floor)."""
        c = self.config
        k1, k2 = jax.random.split(rng)
        mag = jax.random.uniform(k1, (2,), minval=c.goal_min, maxval=c.goal_max)
        w = c.goal_quadrant_weights
        if len(set(w)) == 1:  # the study's draw: independent random signs
            sign = jnp.where(jax.random.bernoulli(k2, 0.5, (2,)), 1.0, -1.0)
        else:
            q = jax.random.choice(k2, 4, p=jnp.asarray(w, jnp.float32) / sum(w))
            sign = jnp.asarray(_QUADRANT_SIGNS, jnp.float32)[q]
        return (mag * sign + jnp.asarray(self._xy0, jnp.float32)).astype(jnp.float32)

    def _goal_info(self, rng) -> dict:
        return {"goal": self.sample_goal(rng)}

    def current_goal(self, info) -> jnp.ndarray:
        return info["goal"]

    # -- API
    def reset(self, rng: jax.Array, hyper: dict | None = None) -> State:
        """New episode from the settled start with a new goal. The copy's physical parameters
        (drawn when randomised) and reward scales go to ``info["params"]`` and
        ``info["scales"]``; ``hyper`` overrides ``HYPER_KEYS`` values (numbers or traced)."""
        rng, kg = jax.random.split(rng)
        info = self._goal_info(kg)
        h = hyper_values(self.config, self.HYPER_KEYS, hyper)
        info["params"] = randomize_params(self.params, jax.random.fold_in(kg, 1), h)
        info["scales"] = {k: h[k] for k in self.SCALE_KEYS}
        info["prev_action"] = jnp.zeros(self.action_size, jnp.float32)
        info["command"] = jnp.zeros(self.action_size, jnp.float32)
        if self._gait is not None:
            info["gait_index"] = jnp.zeros((), jnp.int32)
            info["gait_phase"] = jnp.zeros((), jnp.int32)
        info["rng"] = rng
        ps = self._s0
        pose = self.pose(ps)
        obs = self._observe(pose, info)
        zero = jnp.zeros((), jnp.float32)
        metrics = {k: zero for k in self.metric_names()}
        metrics["distance"] = self._distance(pose, self.current_goal(info))
        return State(pipeline_state=ps, obs=obs, reward=zero, done=zero, metrics=metrics,
                     info=info)

    def metric_names(self):
        return ("reward", "reward_distance", "reward_roll", "reward_pitch", "reward_velocity",
                "reward_progress", "reward_success", "distance", "success", "fell",
                "solver_residual", "solver_iterations", "friction_excess")

    def commands(self, action, info) -> jnp.ndarray:
        """Cable shortenings (C,) mm for an action in [−1, 1] (clipped)."""
        c = self.config
        a = jnp.clip(action, -1.0, 1.0)
        if c.action_mode == "absolute":
            return (a + 1.0) * (0.5 * c.max_shortening)
        if c.action_mode == "residual":  # info["gait_command"]: this step's gait shortenings
            return jnp.clip(info["gait_command"] + c.residual_mm * a, 0.0, c.max_shortening)
        return jnp.clip(info["command"] + c.delta_scale * a, 0.0, c.max_shortening)

    def _gait_step(self, obs, info) -> dict:
        """Residual mode: advance the scripted gait from the step's starting observation; puts
        its shortenings (C,) mm in ``info["gait_command"]`` and its next state in info."""
        info = dict(info)
        u, nxt = self._gait.commands({"gait": info["gait_index"], "phase": info["gait_phase"]},
                                     obs)
        info["gait_command"] = u.astype(jnp.float32)
        info["gait_index"], info["gait_phase"] = nxt["gait"], nxt["phase"]
        return info

    def step(self, state: State, action: jax.Array) -> State:
        c = self.config
        action = jnp.where(jnp.isfinite(action), action, 0.0)  # a NaN action is a no-op
        info = state.info
        if self._gait is not None:
            info = self._gait_step(state.obs, info)
        u = self.commands(action, info)

        params = state.info["params"]

        def sub(s, _):
            return self._step(params, s, u), None

        ps, _ = jax.lax.scan(sub, state.pipeline_state, None, length=c.control_steps)
        info = {k: v for k, v in info.items() if k != "gait_command"}
        info["prev_action"] = jnp.clip(action, -1.0, 1.0).astype(jnp.float32)
        info["command"] = u.astype(jnp.float32)
        pose = self.pose(ps)  # once per step: goal advance, observation and reward share it
        info = self._advance_goal(info, pose)
        obs = self._observe(pose, info)
        finite = jnp.all(jnp.isfinite(ps.x)) & jnp.all(jnp.isfinite(obs))
        goal = self.current_goal(info)
        terms, dist = self._reward_terms(pose, goal, info["scales"])
        before = self._distance(self.pose(state.pipeline_state), goal)
        period = c.control_steps * self.scene.body.config.dt
        terms["reward_progress"] = (info["scales"]["w_progress"] * (before - dist)
                                    / period).astype(jnp.float32)
        success = self._success(info, dist)
        fell = self.fell(pose) | ~finite
        terms["reward_success"] = info["scales"]["success_bonus"] * success.astype(jnp.float32)
        reward = sum(terms.values())
        reward = jnp.where(finite, reward, 0.0)
        obs = jnp.where(finite, obs, 0.0)
        # a diverged copy is replaced by its reset state (the auto-reset also redraws it)
        ps = jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), ps, self._s0)
        done = (success | fell).astype(jnp.float32)
        metrics = {k: jnp.where(finite, v, 0.0).astype(jnp.float32) for k, v in terms.items()}
        metrics.update(distance=jnp.where(finite, dist, 0.0), success=success.astype(
            jnp.float32), fell=fell.astype(jnp.float32), reward=reward.astype(jnp.float32),
            solver_residual=jnp.where(finite, ps.diag.residual, 0.0).astype(jnp.float32),
            solver_iterations=ps.diag.cg_iterations.astype(jnp.float32),
            friction_excess=ps.diag.friction_excess.astype(jnp.float32))
        return state.replace(pipeline_state=ps, obs=obs.astype(jnp.float32),
                             reward=reward.astype(jnp.float32), done=done, metrics=metrics,
                             info=info)

    # -- pieces
    def fell(self, pose):
        """Failure: |roll| or |pitch| beyond ``max_tilt_deg`` or the platform more than
        ``max_height_drop`` mm below its settled height."""
        c = self.config
        tilt = jnp.rad2deg(jnp.maximum(jnp.abs(pose.rpy[0]), jnp.abs(pose.rpy[1])))
        return (tilt > c.max_tilt_deg) | (self._z0 - pose.position[2] > c.max_height_drop)

    def _advance_goal(self, info, pose):
        return info

    def _success(self, info, dist):
        return dist < self.config.success_radius

    def pose(self, ps):
        return self.scene.pose(ps.x, ps.v)

    def _observe(self, pose, info):
        c = self.config
        goal = self.current_goal(info)
        parts = [pose.position, pose.rpy, goal]
        if c.obs_velocity:
            parts += [pose.velocity, pose.angular_velocity]
        if c.obs_goal_relative:
            yaw = pose.rpy[2]
            d = goal - pose.position[:2]
            cy, sy = jnp.cos(yaw), jnp.sin(yaw)
            parts.append(jnp.stack([cy * d[0] + sy * d[1], -sy * d[0] + cy * d[1]]))
        if c.obs_prev_action:
            parts.append(info["prev_action"])
        if self._gait is not None:  # the gait's phase in its cycle and its heading (robot frame)
            g = self._gait
            ph = 2.0 * jnp.pi * info["gait_phase"] / jnp.asarray(g.lengths)[info["gait_index"]]
            hd = jnp.asarray(g.headings)[info["gait_index"]]
            parts.append(jnp.stack([jnp.cos(ph), jnp.sin(ph), jnp.cos(hd), jnp.sin(hd)]))
        return jnp.concatenate(parts).astype(jnp.float32)

    @staticmethod
    def _distance(pose, goal):
        return jnp.linalg.norm(pose.position[:2] - goal).astype(jnp.float32)

    def _reward_terms(self, pose, goal, scales: dict | None = None):
        """Named reward terms (the paper's equation) and the planar distance (mm); ``scales``
        (``SCALE_KEYS`` → value) default to the config's."""
        c = self.config
        w = scales or {k: getattr(c, k) for k in self.SCALE_KEYS}
        d = self._distance(pose, goal)
        roll, pitch = jnp.rad2deg(pose.rpy[0]), jnp.rad2deg(pose.rpy[1])
        vx, vy = pose.velocity[0], pose.velocity[1]
        x, y = pose.position[0], pose.position[1]
        terms = {
            "reward_distance": w["w_distance"] * 20.0 * (1.0 - jnp.log1p(d)
                                                         / math.log1p(c.d_max)),
            "reward_roll": -w["w_roll"] * jnp.abs(roll),
            "reward_pitch": -w["w_pitch"] * jnp.abs(pitch),
            "reward_velocity": w["w_velocity"] * (vx * jnp.sign(goal[0] - x)
                                                  + vy * jnp.sign(goal[1] - y)),
        }
        return {k: v.astype(jnp.float32) for k, v in terms.items()}, d


def quarter_circle(radius: float = 100.0, spacing: float = 20.0) -> np.ndarray:
    """(K, 2) waypoints (mm) on a quarter circle from the start (0, 0) to (r, r), centred at
    (r, 0), every ``spacing`` mm of arc (the study's path test)."""
    n = max(int(round(0.5 * math.pi * radius / spacing)), 1)
    th = np.linspace(math.pi, math.pi / 2, n + 1)[1:]
    return np.stack([radius + radius * np.cos(th), radius * np.sin(th)], 1)


@dataclasses.dataclass(frozen=True)
class TrackConfig(WalkConfig):
    """TripodTrack: WalkConfig plus the path.

    Attributes:
      waypoints: ((x, y), …) mm relative to the start; empty = :func:`quarter_circle` of
        ``radius`` and ``spacing``.
      reach_radius: distance (mm) at which the current waypoint counts as reached and the next
        one becomes the goal; the episode succeeds at the last one.
    """

    waypoints: tuple = ()
    radius: float = 100.0
    spacing: float = 20.0
    reach_radius: float = 20.0


class TripodTrack(TripodWalk):
    """Follow a sequence of waypoints: the current one is the observed goal."""

    name = "TripodTrack"

    def __init__(self, config: TrackConfig | None = None, scene=None):
        config = config or TrackConfig()
        super().__init__(config, scene)
        wp = np.asarray(config.waypoints, float) if len(config.waypoints) else \
            quarter_circle(config.radius, config.spacing)
        if wp.ndim != 2 or wp.shape[1] != 2 or len(wp) == 0:
            raise ValueError(f"waypoints must be (K, 2), got {wp.shape}")
        self.waypoints = jnp.asarray(wp + self._xy0, jnp.float32)

    def _goal_info(self, rng) -> dict:
        return {"waypoint": jnp.zeros((), jnp.int32)}

    def current_goal(self, info):
        return self.waypoints[jnp.minimum(info["waypoint"], len(self.waypoints) - 1)]

    def _advance_goal(self, info, pose):
        d = self._distance(pose, self.current_goal(info))
        last = len(self.waypoints) - 1
        reached = (d < self.config.reach_radius) & (info["waypoint"] < last)
        info["waypoint"] = info["waypoint"] + reached.astype(jnp.int32)
        return info

    def _success(self, info, dist):
        return (info["waypoint"] == len(self.waypoints) - 1) & (dist < self.config.reach_radius)
