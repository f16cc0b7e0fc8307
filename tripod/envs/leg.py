"""TripodLeg: one leg of the robot (fixed top, 3 cables) reaching tip targets — fast; used by
tests and smoke training.

Targets are drawn from a table of tip equilibria of random cable commands computed once at
construction (so every target is reachable). Observation: tip position and velocity relative
to the rest tip (mm, mm/s), target relative to the rest tip (mm), current commands (mm).
Action: 3 values in [−1, 1] → shortenings in [0, ``max_shortening``] mm. Reward:
``−w_distance · d / 10`` (d in mm) plus ``success_bonus`` within ``success_radius``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State

from tripod.envs.base import check_spreads, hyper_values, randomize_params
from tripod.fem import pipeline
from tripod.fem.types import SimConfig
from tripod.robot.scenes import leg_scene


@dataclasses.dataclass(frozen=True)
class LegConfig:
    """Locked defaults of TripodLeg.

    Attributes:
      mesh: leg mesh; cg_iters: CG iterations; max_cable_speed: actuator limit (mm/s).
      max_shortening: mm; n_targets: size of the reachable-target table; target_seed: its seed.
      w_distance: reward scale; success_radius: mm; success_bonus: reward within it.
      randomize_E, randomize_nu: domain randomisation spreads s in [0, 1): every reset draws
        the copy's E and ν as ``p · (1 + s·U(−1, 1))`` (0: the study's values).
    """

    mesh: str = "leg_coarse"
    cg_iters: int = 4
    max_cable_speed: float = 500.0
    max_shortening: float = 25.0
    n_targets: int = 128
    target_seed: int = 0
    w_distance: float = 1.0
    success_radius: float = 3.0
    success_bonus: float = 0.0
    randomize_E: float = 0.0
    randomize_nu: float = 0.0

    def __post_init__(self):
        check_spreads(self)
        if self.n_targets < 1 or self.cg_iters < 1:
            raise ValueError("n_targets and cg_iters must be >= 1")
        if not self.max_shortening > 0:
            raise ValueError(f"max_shortening must be positive, got {self.max_shortening}")


class TripodLeg(Env):
    """Reach a tip target with the single leg (see the module docstring)."""

    name = "TripodLeg"
    #: config fields ``reset(rng, hyper)`` accepts as (traced) values: reward scales and
    #: randomisation spreads (what batched sweeps vary per configuration)
    HYPER_KEYS = ("w_distance", "success_bonus", "randomize_E", "randomize_nu")

    def __init__(self, config: LegConfig | None = None, scene=None):
        self.config = c = config or LegConfig()
        self.scene = scene or leg_scene(c.mesh, config=SimConfig(
            cg_iters=c.cg_iters, max_cable_speed=c.max_cable_speed), dtype=jnp.float32)
        self.params = self.scene.params
        self._step = pipeline.batching_step(self.scene.body)
        self._s0 = self.scene.settled
        self._tip0 = self.scene.tip(self._s0.x)
        self.targets = self._target_table()

    def _target_table(self) -> jnp.ndarray:
        c = self.config
        rng = np.random.default_rng(c.target_seed)
        u = rng.uniform(0, c.max_shortening, (c.n_targets, 3)) * (rng.random((c.n_targets, 3))
                                                                   < 0.7)
        ramp = np.minimum(np.arange(1, 41) / 10.0, 1.0)
        ctrl = jnp.asarray(ramp[:, None, None] * u[None], jnp.float32)
        batch = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (c.n_targets,) + a.shape),
                                       self._s0)
        fin, _ = jax.jit(lambda s: pipeline.rollout(self.scene.body, self.params, s, ctrl,
                                                    batched=True, remat=False,
                                                    save_every=40))(batch)
        tips = self.scene.tip(fin.x) - self._tip0
        if not bool(jnp.all(jnp.isfinite(tips))):
            raise pipeline.SimulationError("TripodLeg: the target table diverged")
        return tips

    @property
    def observation_size(self) -> int:
        return 12

    @property
    def action_size(self) -> int:
        return 3

    @property
    def backend(self) -> str:
        return "tripod-fem"

    def metric_names(self):
        return ("reward", "reward_distance", "reward_success", "distance", "success",
                "solver_residual", "solver_iterations")

    def reset(self, rng, hyper: dict | None = None):
        """New episode: a random reachable target; the copy's physical parameters (drawn when
        randomised) and reward scales go to ``info["params"]`` / ``info["scales"]``.
        ``hyper`` overrides ``HYPER_KEYS`` config values (numbers or traced arrays)."""
        rng, k = jax.random.split(rng)
        target = self.targets[jax.random.randint(k, (), 0, self.targets.shape[0])]
        h = hyper_values(self.config, self.HYPER_KEYS, hyper)
        info = {"target": target, "command": jnp.zeros(3, jnp.float32), "rng": rng,
                "params": randomize_params(self.params, jax.random.fold_in(k, 1), h),
                "scales": {n: h[n] for n in ("w_distance", "success_bonus")}}
        obs = self._observe(self._s0, info)
        zero = jnp.zeros((), jnp.float32)
        metrics = {k: zero for k in self.metric_names()}
        return State(pipeline_state=self._s0, obs=obs, reward=zero, done=zero,
                     metrics=metrics, info=info)

    def _observe(self, ps, info):
        idx = self.scene.body.node_set(self.scene.readout)
        tip = self.scene.tip(ps.x) - self._tip0
        vel = jnp.mean(ps.v[idx], axis=0)
        return jnp.concatenate([tip, vel / 100.0, info["target"], info["command"]]
                               ).astype(jnp.float32)

    def step(self, state, action):
        c = self.config
        action = jnp.where(jnp.isfinite(action), action, 0.0)
        u = (jnp.clip(action, -1.0, 1.0) + 1.0) * (0.5 * c.max_shortening)
        ps = self._step(state.info["params"], state.pipeline_state, u)
        info = dict(state.info, command=u.astype(jnp.float32))
        finite = jnp.all(jnp.isfinite(ps.x))
        ps = jax.tree_util.tree_map(lambda a, b: jnp.where(finite, a, b), ps, self._s0)
        d = jnp.linalg.norm(self.scene.tip(ps.x) - self._tip0 - info["target"])
        success = d < c.success_radius
        sc = state.info["scales"]
        terms = {"reward_distance": -sc["w_distance"] * d / 10.0,
                 "reward_success": sc["success_bonus"] * success.astype(jnp.float32)}
        reward = jnp.where(finite, sum(terms.values()), 0.0).astype(jnp.float32)
        metrics = {k: v.astype(jnp.float32) for k, v in terms.items()}
        metrics.update(distance=d.astype(jnp.float32), success=success.astype(jnp.float32),
                       reward=reward, solver_residual=jnp.where(
                           finite, ps.diag.residual, 0.0).astype(jnp.float32),
                       solver_iterations=ps.diag.cg_iterations.astype(jnp.float32))
        return state.replace(pipeline_state=ps, obs=self._observe(ps, info), reward=reward,
                             done=(~finite).astype(jnp.float32), metrics=metrics, info=info)
