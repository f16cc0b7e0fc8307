"""Training configuration: Brax PPO settings, the named presets, and how a preset with overrides
resolves to an env and its config (one place, shared by training, sweeps and evaluation)."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax.numpy as jnp
from brax.training.agents.ppo import networks as ppo_networks

from tripod import envs
from tripod.envs.base import apply_overrides

#: the smallest std of Brax's tanh-normal policy (``NormalTanhDistribution``'s ``min_std``)
MIN_STD = 0.001


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Brax PPO settings (names as ``brax.training.agents.ppo.train.train``)."""

    num_timesteps: int = 800_000
    num_envs: int = 128
    episode_length: int = 1000
    unroll_length: int = 16
    batch_size: int = 128
    num_minibatches: int = 4
    num_updates_per_batch: int = 4
    learning_rate: float = 3e-4
    entropy_cost: float = 1e-3
    discounting: float = 0.97
    gae_lambda: float = 0.95
    clipping_epsilon: float = 0.2
    reward_scaling: float = 0.1
    max_grad_norm: float = 1.0
    normalize_observations: bool = True
    num_evals: int = 3
    num_eval_envs: int = 16
    deterministic_eval: bool = True
    policy_hidden: tuple = (64, 64)
    value_hidden: tuple = (128, 128)
    seed: int = 0
    #: None: Brax's initial policy (lecun-uniform layers: a random mean action of a few tenths,
    #: exploration std softplus(·) ≈ 0.7 before the tanh). A number s: the output layer starts
    #: at zero mean action and std s, so a residual policy first plays its base controller
    #: exactly (residual policy learning, Silver et al. 2018; Johannink et al. 2019)
    init_action_std: float | None = None
    #: Env steps at the start of training during which only the value network learns; the
    #: policy's updates are dropped (Adam's moments still follow its gradients, so its first
    #: real step is a normal one). A residual policy then plays its base controller while the
    #: critic learns that controller's returns, instead of following the advantages of an
    #: untrained critic away from it (the critic burn-in of residual policy learning, Silver
    #: et al. 2018). 0: none (Brax's PPO).
    critic_warmup_steps: int = 0

    def __post_init__(self):
        if (self.batch_size * self.num_minibatches) % self.num_envs:
            raise ValueError(f"batch_size × num_minibatches ({self.batch_size} × "
                             f"{self.num_minibatches}) must be a multiple of num_envs "
                             f"({self.num_envs})")
        for k in ("num_timesteps", "num_envs", "episode_length", "unroll_length", "batch_size",
                  "num_minibatches", "num_updates_per_batch", "num_evals", "num_eval_envs"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"PPOConfig.{k} must be >= 1, got {getattr(self, k)}")
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be positive, got {self.learning_rate}")
        w = self.critic_warmup_steps
        if isinstance(w, bool) or not isinstance(w, int) or not 0 <= w < self.num_timesteps:
            raise ValueError(f"critic_warmup_steps must be an integer in [0, num_timesteps = "
                             f"{self.num_timesteps}), got {w!r}")
        s = self.init_action_std
        if s is not None and (not isinstance(s, (int, float)) or isinstance(s, bool)
                              or not s > MIN_STD):
            raise ValueError(f"init_action_std must be None or > {MIN_STD} (the policy's "
                             f"smallest std), got {self.init_action_std}")


#: The raw-action task (issue: PPO learns the study's task from raw cable commands). The
#: action is the study's (nine absolute shortenings, 0..25 mm), held for 5 physics steps
#: (0.05 s) so that a decision moves the soft legs before the next one; the observation adds
#: what a robot would sense (platform velocity, goal in the robot frame, its last command).
#: The episode is the study's 10 s (200 actions of 0.05 s).
RAW_ENV = dict(control_steps=5, action_mode="absolute", obs_velocity=True,
               obs_goal_relative=True, obs_prev_action=True, success_bonus=1000.0,
               w_progress=1.0)
#: The raw preset's goal curriculum: twice the goals in the quadrant x > 0, y < 0, where the
#: policy trained on the uniform draw walked slowest and had all its misses (experiments/README.md).
RAW_CURRICULUM = dict(goal_quadrant_weights=(1.0, 1.0, 1.0, 2.0))
RAW_PPO = dict(num_timesteps=600_000, num_envs=128, episode_length=200, unroll_length=16,
               batch_size=32, num_minibatches=4, num_updates_per_batch=4, entropy_cost=1e-2,
               discounting=0.97, num_evals=7, num_eval_envs=16, policy_hidden=(128, 128),
               value_hidden=(256, 256))

#: Residual PPO on the smooth contact: its gaits break under Brax's random initial mean
#: residual and under the first updates of an untrained critic, so the policy starts as the
#: base controller (zero mean, std 0.3), is held while the value network learns, then moves
#: with a third of the default learning rate (experiments/README.md).
RESIDUAL_SMOOTH_PPO = dict(num_timesteps=400_000, init_action_std=0.3,
                           critic_warmup_steps=100_000, learning_rate=1e-4)

#: name → (env name, env overrides, PPO overrides, what it is for)
PRESETS = {
    "cpu": ("TripodWalk", {}, {},
            "the study's raw cable actions on a 2-core CPU, 800k env steps (≈ 50 min at ~300 "
            "env-steps/s)"),
    "gpu": ("TripodWalk", {}, dict(num_timesteps=50_000_000, num_envs=2048, batch_size=1024,
                                   num_minibatches=16, unroll_length=32, num_evals=20,
                                   num_eval_envs=128), "long GPU run: 50M env steps"),
    "raw": ("TripodWalk", {**RAW_ENV, **RAW_CURRICULUM}, RAW_PPO,
            "the study's task from raw cable commands, no gait prior: absolute shortenings "
            "held 0.05 s, proprioceptive observation, twice the goals toward +x −y, 600k "
            "actions (3M physics steps, ≈ 74 min on a 2-core CPU, then ≈ 3 min of "
            "evaluation)"),
    "raw-step": ("TripodWalk", {**RAW_ENV, "control_steps": 1},
                 {**RAW_PPO, **dict(num_timesteps=500_000, episode_length=1000, num_evals=2)},
                 "raw with the study's control period, a new command every 0.01 s: 500k "
                 "actions = 500k physics steps (≈ 21 min on a 2-core CPU)"),
    "raw-gpu": ("TripodWalk", {**RAW_ENV, **RAW_CURRICULUM}, {**RAW_PPO, **dict(
        num_timesteps=30_000_000, num_envs=2048, batch_size=512, num_minibatches=4,
        num_evals=20, num_eval_envs=128)}, "raw, sized for one H100: 30M actions"),
    "residual": ("TripodWalk", {"action_mode": "residual"}, dict(num_timesteps=400_000),
                 "default: residual policy on the scripted steering gait, 400k env steps "
                 "(≈ 13 min on a 2-core CPU, then ≈ 3 min of evaluation)"),
    "residual-smooth": ("TripodWalk", {"action_mode": "residual", "friction_model": "smooth"},
                        RESIDUAL_SMOOTH_PPO,
                        "residual on the smooth floor contact and its gaits: the policy starts "
                        "as the steering baseline, the critic learns alone for the first 100k "
                        "env steps, a third of the learning rate (≈ 6 min on a 2-core CPU, then "
                        "≈ 1.5 min of evaluation)"),
    "smoke": ("TripodLeg", {}, dict(num_timesteps=20_000, num_envs=32, episode_length=50,
                                    unroll_length=10, batch_size=32, num_minibatches=4,
                                    num_evals=9, num_eval_envs=16, learning_rate=1e-3),
              "seconds: TripodLeg smoke run (tests)"),
}


def resolve(preset: str, env: str | None = None, env_overrides: dict | None = None,
            ppo_overrides: dict | None = None):
    """(env name, env config, PPOConfig) of a preset with overrides (clear errors)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {list(PRESETS)}")
    p_env, p_envo, p_ppo, _ = PRESETS[preset]
    name = env or p_env
    env_cfg = envs.make_config(name, {**(p_envo if name == p_env else {}),
                                      **(env_overrides or {})})
    ppo_cfg = apply_overrides(apply_overrides(PPOConfig(), p_ppo), ppo_overrides)
    return name, env_cfg, ppo_cfg


def network_factory(ppo_cfg: PPOConfig):
    return functools.partial(ppo_networks.make_ppo_networks,
                             policy_hidden_layer_sizes=tuple(ppo_cfg.policy_hidden),
                             value_hidden_layer_sizes=tuple(ppo_cfg.value_hidden))


def zero_mean_policy(policy_params, action_size: int, std: float):
    """Brax policy parameters whose output layer gives mean action 0 and std ``std`` (before
    the tanh) for every observation (see ``PPOConfig.init_action_std``).

    The last dense layer outputs (loc (A,), raw scale (A,)), std = softplus(raw) + MIN_STD:
    its kernel is zeroed, loc's bias set to 0 and the raw scale's to softplus⁻¹(std − MIN_STD).
    The hidden layers keep their initialisation, so the output layer's gradient is non-zero
    from the first update."""
    layers = policy_params["params"]
    last = max(layers, key=lambda name: int(name.rsplit("_", 1)[-1]))
    kernel, bias = layers[last]["kernel"], layers[last]["bias"]
    if bias.shape[-1] != 2 * action_size:
        raise ValueError(f"the policy's output layer has {bias.shape[-1]} outputs, expected "
                         f"2 × {action_size} (loc, scale)")
    raw = math.log(math.expm1(std - MIN_STD))
    bias = jnp.concatenate([jnp.zeros(action_size, bias.dtype),
                            jnp.full(action_size, raw, bias.dtype)])
    return {**policy_params,
            "params": {**layers, last: {"kernel": jnp.zeros_like(kernel), "bias": bias}}}


def make_env(name: str, env_cfg):
    cls, _ = envs.lookup(name)
    return cls(env_cfg)
