"""Batched PPO: one jit-compiled PPO program ``vmap``-ped over many configurations.

Brax's ``ppo.train`` cannot be vmapped (a host loop around a pmap, hyperparameters baked in as
constants). This module assembles the same algorithm from Brax's own parts —
``ppo.networks.make_ppo_networks``, ``ppo.losses.compute_ppo_loss``,
``acting.generate_unroll``, ``acme.running_statistics`` — and optax, with every continuous
setting an array argument, so ``jax.vmap`` runs K configurations in one program:

- PPO: :data:`PPO_HYPER` (learning rate, entropy cost, discount, GAE λ, clip ε, reward scaling,
  gradient-norm clip, critic warm-up), and the seed;
- env: the env's ``HYPER_KEYS`` (reward-term scales, domain-randomisation spreads of E, ν, μ),
  handed to ``env.reset(rng, hyper)`` at every (auto-)reset.

Everything else (:data:`PPO_STATIC` and the env's other config fields) fixes shapes or loop
counts; configurations that agree on them form a *group*, compiled once (:class:`Program`, cached
per group in-process). Inside the program the env copies of all K configurations reach the FEM
kernel as one batch (``pipeline.batching_step`` merges nested vmaps).

The algorithm follows ``brax.training.agents.ppo.train`` step for step: per training step
``batch_size · num_minibatches / num_envs`` unrolls of ``unroll_length``, the observation
normaliser updated before SGD, ``num_updates_per_batch`` passes of ``num_minibatches``
shuffled minibatches, Adam after global-norm clipping, and ``num_evals`` evaluations (the first
before training) of ``num_eval_envs`` episodes with the deterministic policy. One configuration
run alone (K = 1) is "a single run through the same code"; ``tests/test_sweep.py`` checks that
it reproduces that configuration's curve inside a sweep.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.training import acting
from brax.training.acme import running_statistics
from brax.training.agents.ppo import losses as ppo_losses
from brax.training.agents.ppo import networks as ppo_networks
from flax import struct

from tripod import envs
from tripod.envs.base import AutoResetWrapper, EpisodeWrapper
from tripod.train.config import PPOConfig, make_env, network_factory, zero_mean_policy

#: PPOConfig fields that may differ inside one compiled group (vmapped arrays)
PPO_HYPER = ("learning_rate", "entropy_cost", "discounting", "gae_lambda", "clipping_epsilon",
             "reward_scaling", "max_grad_norm", "critic_warmup_steps")
#: PPOConfig fields that set shapes, loop counts or the initial policy: one compile per
#: distinct combination
PPO_STATIC = ("num_timesteps", "num_envs", "episode_length", "unroll_length", "batch_size",
              "num_minibatches", "num_updates_per_batch", "normalize_observations", "num_evals",
              "num_eval_envs", "deterministic_eval", "policy_hidden", "value_hidden",
              "init_action_std")


@struct.dataclass
class TrainState:
    """One configuration's training state (a batch of them has a leading (K,) axis)."""

    params: object  # ppo_losses.PPONetworkParams (policy, value)
    opt_state: object
    normalizer: object  # running_statistics.RunningStatisticsState
    env_state: object  # brax State of num_envs copies
    key: jax.Array
    env_steps: jax.Array
    #: () bool: a training step made the networks, optimizer or loss non-finite; from then on
    #: the configuration is frozen at its last finite parameters (its envs keep stepping)
    diverged: jax.Array


def _optimizer(hp):
    return optax.chain(optax.clip_by_global_norm(hp["max_grad_norm"]),
                       optax.adam(learning_rate=hp["learning_rate"]))


def _wrap(env, episode_length: int, hyper: dict, auto_reset: bool = True):
    """Vmap → Episode (→ full-reset AutoReset) env whose resets call
    ``env.reset(key, hyper)`` with the configuration's (traced) env hyperparameters, so reward
    scales and randomisation spreads hold for every episode of that configuration."""
    wrapped = EpisodeWrapper(_HyperVmap(env, hyper), episode_length, 1)
    return AutoResetWrapper(wrapped) if auto_reset else wrapped


class _HyperVmap:
    """``VmapWrapper`` whose ``reset`` passes the configuration's env hyperparameters."""

    def __init__(self, env, hyper):
        self.env, self.hyper = env, hyper

    def reset(self, keys):
        return jax.vmap(lambda k: self.env.reset(k, self.hyper))(keys)

    def step(self, state, action):
        return jax.vmap(self.env.step)(state, action)

    def __getattr__(self, name):
        return getattr(self.env, name)


class Program:
    """The compiled PPO program of one group: ``run(seeds, hypers)`` trains K configurations.

    Args:
      env: the group's env (``reset(rng, hyper)``, ``HYPER_KEYS``).
      ppo: a :class:`~tripod.train.config.PPOConfig`; only its :data:`PPO_STATIC` fields are used
        (the rest comes per configuration).
    """

    def __init__(self, env, ppo):
        self.env, self.cfg = env, ppo
        c = ppo
        if (c.batch_size * c.num_minibatches) % c.num_envs:
            raise ValueError("batch_size × num_minibatches must be a multiple of num_envs")
        self.steps_per_training_step = self.training_step_size(c)
        self.evals_after_init = max(c.num_evals - 1, 1)
        self.training_steps_per_epoch = self.epoch_steps(c)
        self.normalize = (running_statistics.normalize if c.normalize_observations
                          else (lambda x, y: x))
        self.net = network_factory(c)(env.observation_size, env.action_size,
                                      preprocess_observations_fn=self.normalize)
        self.make_policy = ppo_networks.make_inference_fn(self.net)
        self.traces = {"init": 0, "epoch": 0, "evaluate": 0}  # Python traces = compiles
        #: host function told the env steps of each unroll as it finishes (a progress bar
        #: between evaluations; one ``jax.debug.callback`` per unroll, for all K at once).
        #: Set it before ``run``: ``run`` picks the ticking program only if it is set then.
        self.on_step = None
        self._init = jax.jit(jax.vmap(self._init_one))
        # Two epoch programs: with the progress callback (on_step set) and without. A program
        # with a host callback is never written to JAX's persistent compilation cache, so the
        # quiet one is what another process (a resumed run, a sweep's second process) reuses.
        self._epoch = jax.jit(jax.vmap(functools.partial(self._epoch_one, tick=True)))
        self._epoch_quiet = jax.jit(jax.vmap(functools.partial(self._epoch_one, tick=False)))
        self._evaluate = jax.jit(jax.vmap(self._evaluate_one))

    # ------------------------------------------------------------------ one configuration
    def _init_one(self, key, hp):
        self.traces["init"] += 1
        k_pol, k_val, k_env, key = jax.random.split(key, 4)
        policy = self.net.policy_network.init(k_pol)
        if self.cfg.init_action_std is not None:
            policy = zero_mean_policy(policy, self.env.action_size, self.cfg.init_action_std)
        params = ppo_losses.PPONetworkParams(policy=policy,
                                             value=self.net.value_network.init(k_val))
        norm = running_statistics.init_state(
            jax.ShapeDtypeStruct((self.env.observation_size,), jnp.float32))
        # a restored checkpoint holds a plain float32 std_eps; the fresh one is a weakly typed
        # Python 0.0, and the epoch program compiled for one did not serve the other
        norm = norm.replace(std_eps=jnp.asarray(norm.std_eps, jnp.float32))
        env = _wrap(self.env, self.cfg.episode_length, self.env_hyper(hp))
        env_state = env.reset(jax.random.split(k_env, self.cfg.num_envs))
        return TrainState(params=params, opt_state=_optimizer(hp).init(params), normalizer=norm,
                          env_state=env_state, key=key, env_steps=jnp.zeros((), jnp.int32),
                          diverged=jnp.zeros((), bool))

    def env_hyper(self, hp) -> dict:
        return {k: hp[k] for k in self.env.HYPER_KEYS if k in hp}

    def _loss_fn(self, hp):
        return functools.partial(
            ppo_losses.compute_ppo_loss, ppo_network=self.net,
            entropy_cost=hp["entropy_cost"], discounting=hp["discounting"],
            reward_scaling=hp["reward_scaling"], gae_lambda=hp["gae_lambda"],
            clipping_epsilon=hp["clipping_epsilon"], normalize_advantage=True)

    def _tick(self) -> None:
        if self.on_step is not None:
            self.on_step(self.cfg.num_envs * self.cfg.unroll_length)

    def _training_step(self, ts: TrainState, hp, tick: bool):
        c = self.cfg
        env = _wrap(self.env, c.episode_length, self.env_hyper(hp))
        opt = _optimizer(hp)
        loss_and_grad = jax.value_and_grad(self._loss_fn(hp), has_aux=True)
        key_sgd, key_unroll, new_key = jax.random.split(ts.key, 3)
        policy = self.make_policy((ts.normalizer, ts.params.policy, ts.params.value))

        def unroll(carry, _):
            state, k = carry
            k, k_next = jax.random.split(k)
            state, data = acting.generate_unroll(env, state, policy, k, c.unroll_length,
                                                 extra_fields=("truncation",))
            if tick:
                jax.debug.callback(self._tick)
            return (state, k_next), data

        (state, _), data = jax.lax.scan(unroll, (ts.env_state, key_unroll), (),
                                        length=c.batch_size * c.num_minibatches // c.num_envs)
        data = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 1, 2), data)
        data = jax.tree_util.tree_map(lambda x: jnp.reshape(x, (-1,) + x.shape[2:]), data)
        normalizer = running_statistics.update(ts.normalizer, data.observation)

        # critic warm-up: the policy is held (the training step's updates dropped) for the
        # first env steps
        hold = ts.env_steps.astype(jnp.float32) < hp["critic_warmup_steps"]

        def minibatch(carry, batch):
            opt_state, params, k = carry
            k, k_loss = jax.random.split(k)
            (_, metrics), grads = loss_and_grad(params, normalizer, batch, k_loss)
            updates, opt_state = opt.update(grads, opt_state)
            return (opt_state, optax.apply_updates(params, updates), k), metrics

        def sgd(carry, _):
            opt_state, params, k = carry
            k, k_perm, k_grad = jax.random.split(k, 3)
            shuffled = jax.tree_util.tree_map(
                lambda x: jnp.reshape(jax.random.permutation(k_perm, x),
                                      (c.num_minibatches, -1) + x.shape[1:]), data)
            (opt_state, params, _), metrics = jax.lax.scan(
                minibatch, (opt_state, params, k_grad), shuffled, length=c.num_minibatches)
            return (opt_state, params, k), metrics

        (opt_state, params, _), metrics = jax.lax.scan(
            sgd, (ts.opt_state, ts.params, key_sgd), (), length=c.num_updates_per_batch)
        # (the hold acts on the SGD loop's result, so the loop's program is the same with and
        # without it: a select inside it changed the round-off of every run)
        params = params.replace(policy=jax.tree_util.tree_map(
            lambda new, old: jnp.where(hold, old, new), params.policy, ts.params.policy))
        metrics = jax.tree_util.tree_map(jnp.mean, metrics)
        learned = (params, opt_state, normalizer)
        finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in
                                    jax.tree_util.tree_leaves((learned, metrics))]))
        ok = finite & ~ts.diverged  # a diverged configuration stays frozen (failure isolation)
        params, opt_state, normalizer = jax.tree_util.tree_map(
            lambda new, old: jnp.where(ok, new, old), learned,
            (ts.params, ts.opt_state, ts.normalizer))
        ts = TrainState(params=params, opt_state=opt_state, normalizer=normalizer,
                        env_state=state, key=new_key,
                        env_steps=ts.env_steps + self.steps_per_training_step,
                        diverged=ts.diverged | ~finite)
        return ts, metrics

    def _epoch_one(self, ts, hp, tick: bool):
        self.traces["epoch"] += 1
        ts, metrics = jax.lax.scan(lambda t, _: self._training_step(t, hp, tick), ts, (),
                                   length=self.training_steps_per_epoch)
        return ts, jax.tree_util.tree_map(lambda m: m[-1], metrics)

    def _evaluate_one(self, ts, hp, key):
        """Means over ``num_eval_envs`` episodes (no auto-reset; each copy counts until its
        first done): ``eval/episode_<metric>`` (sums over the episode, as Brax reports them;
        ``episode_reward`` is the return), ``eval/final_<metric>`` (value at the episode's
        last step, e.g. the final distance) and ``eval/episode_length``."""
        self.traces["evaluate"] += 1
        c = self.cfg
        env = _wrap(self.env, c.episode_length, self.env_hyper(hp), auto_reset=False)
        policy = self.make_policy((ts.normalizer, ts.params.policy, ts.params.value),
                                  deterministic=c.deterministic_eval)
        k_reset, k_act = jax.random.split(key)
        state = env.reset(jax.random.split(k_reset, c.num_eval_envs))
        names = sorted(state.metrics)
        zeros = jnp.zeros(c.num_eval_envs, jnp.float32)

        def body(carry, k):
            state, active, sums, last, length = carry
            action, _ = policy(state.obs, k)
            state = env.step(state, action)
            sums = {n: sums[n] + active * state.metrics[n] for n in names}
            last = {n: jnp.where(active > 0, state.metrics[n], last[n]) for n in names}
            length = length + active
            active = active * (1.0 - state.done)
            return (state, active, sums, last, length), None

        init = (state, jnp.ones(c.num_eval_envs, jnp.float32), {n: zeros for n in names},
                {n: zeros for n in names}, zeros)
        (_, _, sums, last, length), _ = jax.lax.scan(
            body, init, jax.random.split(k_act, c.episode_length))
        out = {f"eval/episode_{n}": jnp.mean(v) for n, v in sums.items()}
        out.update({f"eval/final_{n}": jnp.mean(v) for n, v in last.items()})
        out["eval/episode_length"] = jnp.mean(length)
        return out

    # ------------------------------------------------------------------ many at once
    @staticmethod
    def training_step_size(c) -> int:
        """Env steps per training step of PPO settings ``c`` (one batch of unrolls)."""
        return c.batch_size * c.unroll_length * c.num_minibatches

    @staticmethod
    def epoch_steps(c) -> int:
        """Training steps per epoch (between two evaluations) of PPO settings ``c``: Brax's
        ``num_timesteps / (num_evals − 1)`` env steps, rounded up to whole training steps."""
        return int(math.ceil(c.num_timesteps / (max(c.num_evals - 1, 1)
                                                * Program.training_step_size(c))))

    def run(self, seeds, hypers: dict, on_eval=None, resume=None, on_checkpoint=None):
        """Train K configurations together.

        Args:
          seeds: (K,) ints; hypers: name → (K,) values (every :data:`PPO_HYPER` name and any of
            the env's ``HYPER_KEYS``).
          on_eval: ``callback(i_eval, env_steps (K,), metrics name → (K,))`` after each eval.
          resume: ``(i_eval, state, curves)`` saved by ``on_checkpoint``: continue after that
            evaluation (the evaluation keys are re-derived from the seeds, the training key is
            in the state), exactly as if never stopped.
          on_checkpoint: ``callback(i_eval, state, curves)`` after each evaluation, with
            everything ``resume`` needs (curves: name → list of (K,) arrays so far).

        Returns:
          ``(curves, state)``: curves name → (num_evals, K) numpy (``env_steps`` included),
          and the final batched :class:`TrainState`.
        """
        seeds = np.asarray(seeds, np.int64)
        hp = self.hyper_arrays(hypers)
        keys = jax.vmap(jax.random.PRNGKey)(jnp.asarray(seeds, jnp.uint32))
        k_train, k_eval = jax.vmap(jax.random.split, out_axes=1)(keys)
        eval_keys = jax.vmap(lambda k: jax.random.split(k, self.cfg.num_evals))(k_eval)
        n_evals = self.cfg.num_evals if self.cfg.num_evals > 1 else 2

        def record(i, metrics, ts):
            m = {k: np.asarray(v) for k, v in metrics.items()}
            m["env_steps"] = np.asarray(ts.env_steps)
            for k, v in m.items():
                curves.setdefault(k, []).append(v)
            if on_eval is not None:
                on_eval(i, m["env_steps"], m)
            if on_checkpoint is not None:
                on_checkpoint(i, ts, curves)

        if resume is None:
            curves: dict[str, list] = {}
            ts = self._init(k_train, hp)
            record(0, self._evaluate(ts, hp, eval_keys[:, 0]), ts)
            first = 1
        else:
            done, ts, saved = resume
            curves = {k: list(v) for k, v in saved.items()}
            first = done + 1
        epoch = self._epoch if self.on_step is not None else self._epoch_quiet
        for i in range(first, n_evals):
            ts, train_metrics = epoch(ts, hp)
            ev = dict(self._evaluate(ts, hp, eval_keys[:, min(i, self.cfg.num_evals - 1)]))
            ev.update({f"training/{k}": v for k, v in train_metrics.items()})
            record(i, ev, ts)
        out = {k: np.stack(v) for k, v in curves.items()}
        for k in out:  # no training metrics before the first epoch
            if k.startswith("training/"):
                out[k] = np.concatenate([np.full_like(out[k][:1], np.nan), out[k]])
        return out, ts

    def hyper_arrays(self, hypers: dict) -> dict:
        """name → (K,) float32 arrays, checked for every :data:`PPO_HYPER` name."""
        hp = {k: jnp.asarray(v, jnp.float32) for k, v in hypers.items()}
        missing = [k for k in PPO_HYPER if k not in hp]
        if missing:
            raise ValueError(f"missing hyperparameters {missing}")
        return hp

    def state_shape(self, k: int):
        """The structure of a K-configuration :class:`TrainState` (shapes only), the target a
        saved state is read into."""
        keys = jax.ShapeDtypeStruct((k, 2), jnp.uint32)
        hp = {n: jax.ShapeDtypeStruct((k,), jnp.float32)
              for n in PPO_HYPER + tuple(self.env.HYPER_KEYS)}
        return jax.eval_shape(self._init, keys, hp)

    def policy_params(self, ts: TrainState, k: int):
        """(normalizer, policy, value) of configuration k (what ``save_params`` writes)."""
        pick = functools.partial(jax.tree_util.tree_map, lambda a: a[k])
        return (pick(ts.normalizer), pick(ts.params.policy), pick(ts.params.value))


def static_key(ppo) -> tuple:
    """The :data:`PPO_STATIC` part of a PPOConfig (hashable; equal keys share a program)."""
    return tuple((k, getattr(ppo, k)) for k in PPO_STATIC)


@functools.lru_cache(maxsize=8)
def _program(env_name: str, env_cfg, ppo_static: tuple) -> Program:
    env = make_env(env_name, env_cfg)
    return Program(env, PPOConfig(**dict(ppo_static)))


def program(env_name: str, env_cfg, ppo) -> Program:
    """The (cached) compiled program of a group: env name, its static env config (the
    traceable ``HYPER_KEYS`` fields are taken per configuration, so they do not split
    groups) and the PPO config's static fields."""
    keys = make_env_class(env_name).HYPER_KEYS
    base = dataclasses.replace(env_cfg, **{k: getattr(type(env_cfg)(), k) for k in keys})
    return _program(env_name, base, static_key(ppo))


def make_env_class(env_name: str):
    return envs.lookup(env_name)[0]


def hypers_of(env_name: str, env_cfg, ppo) -> dict:
    """name → float of one configuration: its :data:`PPO_HYPER` values and the env's
    ``HYPER_KEYS`` values."""
    out = {k: float(getattr(ppo, k)) for k in PPO_HYPER}
    out.update({k: float(getattr(env_cfg, k)) for k in make_env_class(env_name).HYPER_KEYS})
    return out


def train_one(env_name: str, env_cfg, ppo, on_eval=None):
    """A single run through the batched code (K = 1): ``(curves name → (num_evals,), prog,
    state)``."""
    prog = program(env_name, env_cfg, ppo)
    h = hypers_of(env_name, env_cfg, ppo)
    curves, ts = prog.run([ppo.seed], {k: [v] for k, v in h.items()}, on_eval)
    return {k: v[:, 0] for k, v in curves.items()}, prog, ts
