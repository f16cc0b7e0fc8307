"""Batched hyperparameter sweeps: many PPO configurations of one env trained at once.

A sweep file (JSON or YAML; examples in ``experiments/sweeps/``)::

    name: leg-lr-entropy          # run folder prefix
    env: TripodLeg                # a registered env
    preset: smoke                 # base PPO settings (tripod.train.config.PRESETS)
    env_config: {}                # fixed env overrides
    ppo: {num_timesteps: 20000}   # fixed PPO overrides
    seeds: [0, 1]                 # every configuration runs once per seed
    grid:                         # cartesian product ...
      learning_rate: [3.0e-4, 1.0e-3]
      entropy_cost: [0.0, 1.0e-2]
    random:                       # ... times random samples (optional)
      num_samples: 4
      seed: 0
      space:
        discounting: {uniform: [0.9, 0.99]}
        learning_rate: {log_uniform: [1.0e-4, 3.0e-3]}
        num_envs: {choice: [16, 32]}
    metric: eval/episode_reward   # ranks configurations (final value)
    mode: max
    max_batch: 16                 # most configurations in one compiled batch

Swept names are PPO settings or env config fields. Continuous ones
(:data:`~tripod.train.batched.PPO_HYPER` and the env's ``HYPER_KEYS``: reward scales,
randomisation spreads) are vmapped inside one compiled program; the others (network sizes,
number of envs, unroll length, mesh, …) split the sweep into groups, one compile each. A group
larger than ``max_batch`` runs in chunks of equal size (the last padded), so it still
compiles once.

Output folder ``runs/sweep-<name>-<time>/``: ``sweep.json`` (the spec and every resolved
configuration), ``results.csv`` / ``results.json`` (final and best metrics per
configuration), ``curves.csv`` and ``curves.png`` (learning curves), ``timing.json``,
``best_config.json`` (accepted by ``python -m tripod.train --config``) and ``best/`` (the best
configuration's policy: ``python -m tripod.eval runs/sweep-…/best``).

Several processes (hosts or GPUs, ``jax.distributed``) share one sweep: process p of P runs the
configurations with ``id % P == p`` and writes ``parts/part-<p>.json``; process 0 merges.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import matplotlib.pyplot as plt
import numpy as np
import yaml
from flax import serialization
from tqdm.auto import tqdm

from tripod.envs.base import apply_overrides, as_dict
from tripod.train import batched
from tripod.train.checkpoints import save_params
from tripod.train.compat import patch_jax
from tripod.train.config import PPOConfig, make_env, resolve

SPEC_KEYS = ("name", "env", "preset", "env_config", "ppo", "seeds", "grid", "random", "metric",
             "mode", "max_batch")
DISTRIBUTIONS = ("uniform", "log_uniform", "choice")
#: metrics summarised in the results table (when the env reports them)
SUMMARY = ("eval/episode_reward", "eval/episode_success", "eval/final_distance",
           "eval/episode_fell", "eval/episode_length")


class SweepError(ValueError):
    """A malformed sweep file or spec (the message names the problem)."""


@dataclasses.dataclass(frozen=True)
class Spec:
    """A parsed sweep file (see the module docstring)."""

    name: str = "sweep"
    env: str = "TripodLeg"
    preset: str = "smoke"
    env_config: dict = dataclasses.field(default_factory=dict)
    ppo: dict = dataclasses.field(default_factory=dict)
    seeds: tuple = (0,)
    grid: dict | None = None
    random: dict | None = None
    metric: str = "eval/episode_reward"
    mode: str = "max"
    max_batch: int = 16


@dataclasses.dataclass(frozen=True)
class Config:
    """One resolved configuration: id, swept values, seed, full env and PPO configs."""

    id: int
    values: dict
    seed: int
    env_cfg: object
    ppo_cfg: object


# --------------------------------------------------------------------------- parsing


def load_spec(path) -> Spec:
    """Read a sweep file (``.json``, ``.yaml``/``.yml``); SweepError names what is wrong."""
    p = Path(path)
    if not p.is_file():
        raise SweepError(f"sweep file {p} not found")
    text = p.read_text()
    try:
        if p.suffix.lower() in (".yaml", ".yml"):
            raw = yaml.safe_load(text)
        else:
            raw = json.loads(text)
    except Exception as err:  # yaml.YAMLError, json.JSONDecodeError
        raise SweepError(f"malformed sweep file {p}: {err}") from None
    return parse_spec(raw, source=str(p))


def parse_spec(raw, source: str = "sweep") -> Spec:
    """A :class:`Spec` from a dict (checked: keys, types, distributions, non-empty grid)."""
    if not isinstance(raw, dict):
        raise SweepError(f"{source}: the sweep must be a mapping, got {type(raw).__name__}")
    unknown = sorted(set(raw) - set(SPEC_KEYS))
    if unknown:
        raise SweepError(f"{source}: unknown sweep keys {unknown}; known: {list(SPEC_KEYS)}")
    kw = dict(raw)
    for k in ("env_config", "ppo"):
        if not isinstance(kw.get(k, {}), dict):
            raise SweepError(f"{source}: {k} must be a mapping")
    seeds = kw.get("seeds", [0])
    if isinstance(seeds, int):
        seeds = [seeds]
    if not isinstance(seeds, (list, tuple)) or not seeds or not all(
            isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise SweepError(f"{source}: seeds must be a non-empty list of integers, got {seeds!r}")
    kw["seeds"] = tuple(seeds)
    grid = kw.get("grid")
    if grid is not None:
        if not isinstance(grid, dict) or not grid:
            raise SweepError(f"{source}: empty grid (give at least one name with values)")
        for k, v in grid.items():
            if not isinstance(v, (list, tuple)) or len(v) == 0:
                raise SweepError(f"{source}: grid entry {k!r} must be a non-empty list, got "
                                 f"{v!r}")
    rnd = kw.get("random")
    if rnd is not None:
        if not isinstance(rnd, dict) or not isinstance(rnd.get("space"), dict) or \
                not rnd["space"]:
            raise SweepError(f"{source}: random needs a non-empty 'space' mapping")
        extra = sorted(set(rnd) - {"num_samples", "seed", "space"})
        if extra:
            raise SweepError(f"{source}: unknown random keys {extra}")
        n = rnd.get("num_samples", 1)
        if not isinstance(n, int) or n < 1:
            raise SweepError(f"{source}: random.num_samples must be a positive integer")
        for k, d in rnd["space"].items():
            if not isinstance(d, dict) or len(d) != 1 or next(iter(d)) not in DISTRIBUTIONS:
                raise SweepError(f"{source}: random.space.{k} must be one of "
                                 f"{{{', '.join(DISTRIBUTIONS)}: …}}, got {d!r}")
            kind, arg = next(iter(d.items()))
            if kind == "choice":
                if not isinstance(arg, (list, tuple)) or not arg:
                    raise SweepError(f"{source}: random.space.{k}.choice must be a non-empty "
                                     f"list")
            elif not (isinstance(arg, (list, tuple)) and len(arg) == 2
                      and all(isinstance(a, (int, float)) for a in arg) and arg[0] <= arg[1]):
                raise SweepError(f"{source}: random.space.{k}.{kind} needs [low, high] with "
                                 f"low <= high, got {arg!r}")
            elif kind == "log_uniform" and not arg[0] > 0:
                raise SweepError(f"{source}: random.space.{k}.log_uniform needs low > 0")
    if kw.get("mode", "max") not in ("max", "min"):
        raise SweepError(f"{source}: mode must be 'max' or 'min'")
    mb = kw.get("max_batch", 16)
    if not isinstance(mb, int) or mb < 1:
        raise SweepError(f"{source}: max_batch must be a positive integer")
    return Spec(**kw)


def _samples(rnd: dict) -> list[dict]:
    rng = np.random.default_rng(rnd.get("seed", 0))
    out = []
    for _ in range(rnd.get("num_samples", 1)):
        s = {}
        for k, d in rnd["space"].items():  # insertion order: reproducible
            kind, arg = next(iter(d.items()))
            if kind == "uniform":
                s[k] = float(rng.uniform(arg[0], arg[1]))
            elif kind == "log_uniform":
                s[k] = float(math.exp(rng.uniform(math.log(arg[0]), math.log(arg[1]))))
            else:
                s[k] = arg[int(rng.integers(len(arg)))]
        out.append(s)
    return out


def expand(spec: Spec) -> list[Config]:
    """Every configuration of the sweep (grid × random samples × seeds), each resolved and
    checked (unknown names and out-of-range values raise SweepError)."""
    try:
        name, env_base, ppo_base = resolve(spec.preset, spec.env, spec.env_config, spec.ppo)
    except (ValueError, TypeError) as err:
        raise SweepError(f"sweep base configuration: {err}") from None
    ppo_fields = {f.name for f in dataclasses.fields(PPOConfig)}
    env_fields = {f.name for f in dataclasses.fields(env_base)}
    swept = list(spec.grid or {}) + list((spec.random or {}).get("space", {}))
    dup = sorted({k for k in swept if swept.count(k) > 1})
    if dup:
        raise SweepError(f"{dup} appear in both grid and random")
    for k in swept:
        if k not in ppo_fields | env_fields:
            raise SweepError(f"unknown hyperparameter {k!r}: not a PPO setting "
                             f"({sorted(ppo_fields)}) nor a {name} config field "
                             f"({sorted(env_fields)})")
    if "seed" in swept and len(spec.seeds) > 1:
        raise SweepError("give seeds either as 'seeds' or swept as 'seed', not both")
    grid = spec.grid or {}
    points = [dict(zip(grid, combo, strict=True))
              for combo in itertools.product(*grid.values())] if grid else [{}]
    samples = _samples(spec.random) if spec.random else [{}]
    configs = []
    for point in points:
        for sample in samples:
            for seed in spec.seeds:
                values = {**point, **sample}
                ppo_over = {k: v for k, v in values.items() if k in ppo_fields}
                env_over = {k: v for k, v in values.items() if k in env_fields}
                ppo_over.setdefault("seed", seed)
                try:
                    ppo_cfg = apply_overrides(ppo_base, ppo_over)
                    env_cfg = apply_overrides(env_base, env_over)
                except (ValueError, TypeError) as err:
                    raise SweepError(f"configuration {values}: {err}") from None
                values = {k: getattr(ppo_cfg if k in ppo_fields else env_cfg, k)
                          for k in values}  # parsed values ("3e-4" from YAML → 0.0003)
                configs.append(Config(id=len(configs), values=values, seed=ppo_cfg.seed,
                                      env_cfg=env_cfg, ppo_cfg=ppo_cfg))
    return configs


def group_key(spec: Spec, c: Config) -> tuple:
    """Configurations with equal keys share one compiled program."""
    keys = batched.make_env_class(spec.env).HYPER_KEYS
    env_static = tuple((f.name, getattr(c.env_cfg, f.name))
                       for f in dataclasses.fields(c.env_cfg) if f.name not in keys)
    return (env_static, batched.static_key(c.ppo_cfg))


def groups(spec: Spec, configs: list[Config]) -> list[list[Config]]:
    """Configurations split into shape groups (in order of first appearance)."""
    out: dict = {}
    for c in configs:
        out.setdefault(group_key(spec, c), []).append(c)
    return list(out.values())


# --------------------------------------------------------------------------- running


def _row(spec: Spec, c: Config, gi: int, curves: dict, k: int, proc: int,
         diverged: bool = False) -> dict:
    row = {"id": c.id, "group": gi, "process": proc, "seed": c.seed}
    row.update({f"hp/{n}": v for n, v in c.values.items()})
    final_steps = int(curves["env_steps"][-1, k])
    row["env_steps"] = final_steps
    finite = True
    for m in SUMMARY + ((spec.metric,) if spec.metric not in SUMMARY else ()):
        if m not in curves:
            continue
        col = curves[m][:, k].astype(float)
        finite &= bool(np.all(np.isfinite(col)))
        row[f"final/{m}"] = float(col[-1])
        lower = spec.mode == "min" if m == spec.metric else ("distance" in m or "fell" in m)
        row[f"best/{m}"] = float(np.nanmin(col) if lower else np.nanmax(col))
    row["status"] = "ok" if finite and not diverged else "diverged"
    return row


def _curve_rows(c: Config, curves: dict, k: int) -> list[dict]:
    rows = []
    for i in range(curves["env_steps"].shape[0]):
        r = {"id": c.id, "eval": i}
        r.update({m: float(v[i, k]) for m, v in curves.items()})
        rows.append(r)
    return rows


def _chunk_file(chunk_dir: Path, process: int, gi: int, start: int) -> Path:
    return chunk_dir / f"chunk-p{process}-g{gi:03d}-s{start:05d}.msgpack"


def _load_chunk(path: Path):
    """A finished chunk's results, or None when absent or unreadable (then it is retrained)."""
    if not path.is_file():
        return None
    try:
        return serialization.msgpack_restore(path.read_bytes())
    except Exception:  # a damaged file: train the chunk again
        return None


def _save_chunk(path: Path, result: dict) -> None:
    tmp = path.with_name("." + path.name)
    tmp.write_bytes(serialization.msgpack_serialize(result))
    os.replace(tmp, path)  # whole or absent


def run_configs(spec: Spec, configs: list[Config], progress: bool = True,
                process: int = 0, keep_params: bool = True, chunk_dir: Path | None = None):
    """Train ``configs`` group by group (chunks of ``max_batch``, the last padded).

    With ``chunk_dir`` every finished chunk's results are saved there, and chunks already
    there are loaded instead of trained (a resumed sweep trains only what was not finished).

    Returns ``(rows, curve_rows, timing, params)`` with params id → (normalizer, policy,
    value) numpy trees (for the best policy) when ``keep_params``.
    """
    patch_jax()
    gs = groups(spec, configs)
    mb = spec.max_batch
    total = sum(math.ceil(len(g) / mb) * g[0].ppo_cfg.num_evals for g in gs)
    bar = tqdm(total=total, desc=f"sweep p{process}", unit="eval", disable=not progress)
    rows, curve_rows, timing, params = [], [], [], {}
    for gi, g in enumerate(gs):
        t0 = time.perf_counter()
        prog = batched.program(spec.env, g[0].env_cfg, g[0].ppo_cfg)
        t_build = time.perf_counter() - t0
        size = min(mb, len(g))
        for start in range(0, len(g), size):
            chunk = g[start:start + size]
            path = None if chunk_dir is None else _chunk_file(chunk_dir, process, gi, start)
            done = None if path is None else _load_chunk(path)
            if done is not None:
                rows += done["rows"]
                curve_rows += done["curve_rows"]
                timing.append(dict(done["timing"], resumed=True))
                params.update({int(k): v for k, v in done["params"].items()})
                bar.update(g[0].ppo_cfg.num_evals)
                continue
            padded = chunk + [chunk[-1]] * (size - len(chunk))
            hps = [batched.hypers_of(spec.env, c.env_cfg, c.ppo_cfg) for c in padded]
            hp = {k: np.asarray([h[k] for h in hps], np.float32) for k in hps[0]}
            bar.set_postfix(group=gi, configs=f"{start}+{len(chunk)}/{len(g)}")
            t1 = time.perf_counter()
            curves, ts = prog.run([c.seed for c in padded], hp,
                                  on_eval=lambda *_: bar.update(1))
            wall = time.perf_counter() - t1
            diverged = np.asarray(ts.diverged)
            mine = {"rows": [], "curve_rows": [], "params": {}}
            for k, c in enumerate(chunk):
                mine["rows"].append(_row(spec, c, gi, curves, k, process, bool(diverged[k])))
                mine["curve_rows"] += _curve_rows(c, curves, k)
                if keep_params:
                    mine["params"][str(c.id)] = jax.tree_util.tree_map(
                        np.asarray, serialization.to_state_dict(prog.policy_params(ts, k)))
            mine["timing"] = {"group": gi, "configs": len(chunk), "batch": size,
                              "wall_s": round(wall, 2), "env_build_s": round(t_build, 2),
                              "env_steps_per_config": int(curves["env_steps"][-1, 0]),
                              "traces": dict(prog.traces)}
            if path is not None:
                _save_chunk(path, mine)
            rows += mine["rows"]
            curve_rows += mine["curve_rows"]
            timing.append(mine["timing"])
            params.update({int(k): v for k, v in mine["params"].items()})
    bar.close()
    return rows, curve_rows, timing, params


def assign(configs: list[Config], process: int, count: int) -> list[Config]:
    """The share of process ``process`` of ``count``: configurations with id % count ==
    process."""
    if not 0 <= process < count:
        raise SweepError(f"process index {process} outside 0..{count - 1}")
    return [c for c in configs if c.id % count == process]


def _write_csv(path: Path, rows: list[dict]) -> None:
    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)


def _spec_json(spec: Spec, configs: list[Config]) -> dict:
    return {"spec": dataclasses.asdict(spec),
            "configs": [{"id": c.id, "values": c.values, "seed": c.seed,
                         "env_config": as_dict(c.env_cfg), "ppo": as_dict(c.ppo_cfg)}
                        for c in configs]}


def run(spec_or_path, out="runs", run_dir=None, progress: bool = True, process: int = 0,
        count: int = 1, merge_timeout_s: float = 7200.0, resume=None) -> Path:
    """Run a sweep (or this process's share of it) and, on process 0, write the results.

    Returns the run folder. With ``count > 1`` every process must get the same ``run_dir``.
    ``resume``: a sweep run folder to finish (its own ``sweep.json``; ``spec_or_path`` None):
    finished chunks are loaded, the others trained, and the merged results are those of the
    sweep never stopped.
    """
    if resume is not None:
        run_dir = Path(resume)
        if not (run_dir / "sweep.json").is_file():
            raise SweepError(f"cannot resume {run_dir}: no sweep.json (not a sweep run folder)")
        spec = parse_spec(json.loads((run_dir / "sweep.json").read_text())["spec"],
                          source=str(run_dir / "sweep.json"))
    else:
        spec = load_spec(spec_or_path) if not isinstance(spec_or_path, Spec) else spec_or_path
    configs = expand(spec)
    run_dir = Path(run_dir) if run_dir else Path(out) / (
        f"sweep-{spec.name}-{time.strftime('%Y%m%d-%H%M%S')}")
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "chunks").mkdir(exist_ok=True)
    if resume is None and any((run_dir / "chunks").glob(f"chunk-p{process}-*")):
        raise SweepError(f"{run_dir} holds results of an earlier sweep: resume it with "
                         f"--resume {run_dir}, or choose another run folder")
    if process == 0 and resume is None:
        (run_dir / "sweep.json").write_text(json.dumps(_spec_json(spec, configs), indent=1,
                                                       default=str))
        print(f"tripod.sweep: {len(configs)} configurations of {spec.env} in "
              f"{len(groups(spec, configs))} group(s), {count} process(es) → {run_dir}",
              flush=True)
    mine = assign(configs, process, count)
    t0 = time.perf_counter()
    rows, curve_rows, timing, params = run_configs(spec, mine, progress, process,
                                                   chunk_dir=run_dir / "chunks")
    part = {"process": process, "rows": rows, "curves": curve_rows, "timing": timing,
            "wall_s": round(time.perf_counter() - t0, 2)}
    (run_dir / "parts").mkdir(exist_ok=True)
    if params:
        _save_param_shard(run_dir, process, rows, params, spec)
    tmp = run_dir / "parts" / f".part-{process}.json"
    tmp.write_text(json.dumps(part))
    tmp.rename(run_dir / "parts" / f"part-{process}.json")  # last: marks the part complete
    if count == 1:
        return merge(run_dir)
    if process != 0:
        return run_dir
    _wait_parts(run_dir, count, merge_timeout_s)
    # orbax refuses host-local arrays in a multi-process job: merge in a fresh process

    rc = subprocess.run([sys.executable, "-m", "tripod.sweep", "--merge", str(run_dir)]
                        ).returncode
    if rc:
        raise SweepError(f"sweep merge of {run_dir} failed (exit {rc}); rerun "
                         f"python -m tripod.sweep --merge {run_dir}")
    return run_dir


def _score(spec: Spec, row: dict) -> float:
    v = row.get(f"final/{spec.metric}", float("nan"))
    if row.get("status") != "ok" or not np.isfinite(v):
        return -math.inf
    return v if spec.mode == "max" else -v


def _save_param_shard(run_dir: Path, process: int, rows, params, spec: Spec) -> None:
    """This process's best policy as plain numpy (``parts/best-<p>.npz``); the merge writes
    the overall best to ``best/`` with orbax."""
    best = max(rows, key=lambda r: _score(spec, r))
    flat = {}

    def walk(prefix, d):
        if isinstance(d, dict):
            for k, v in d.items():
                walk(f"{prefix}/{k}" if prefix else str(k), v)
        else:
            flat[prefix] = np.asarray(d)

    walk("", serialization.to_state_dict(params[best["id"]]))
    np.savez(run_dir / "parts" / f"best-{process}.npz", __id__=np.asarray(best["id"]), **flat)


def _load_param_shard(path: Path):
    """(config id, [normalizer, policy, value] nested dicts) from ``_save_param_shard``."""
    with np.load(path) as z:
        cid = int(z["__id__"])
        tree: dict = {}
        for k in z.files:
            if k == "__id__":
                continue
            node = tree
            parts = k.split("/")
            for q in parts[:-1]:
                node = node.setdefault(q, {})
            node[parts[-1]] = z[k]
    return cid, [tree[k] for k in sorted(tree, key=int)]


def _wait_parts(run_dir: Path, count: int, timeout_s: float) -> list[dict]:
    t0 = time.perf_counter()
    paths = [run_dir / "parts" / f"part-{p}.json" for p in range(count)]
    while not all(p.exists() for p in paths):
        if time.perf_counter() - t0 > timeout_s:
            missing = [p.name for p in paths if not p.exists()]
            raise TimeoutError(f"sweep merge: {missing} did not appear within {timeout_s} s")
        time.sleep(1.0)
    return [json.loads(p.read_text()) for p in paths]


def merge(run_dir) -> Path:
    """Merge a sweep's ``parts/`` (every process's results) into the run folder: results
    table, curves, plots, timing, best config and best policy. Needs ``sweep.json`` and all
    parts; runs in a single (non-distributed) process."""
    run_dir = Path(run_dir)
    if not (run_dir / "sweep.json").is_file():
        raise SweepError(f"{run_dir} has no sweep.json: not a sweep run folder")
    meta = json.loads((run_dir / "sweep.json").read_text())
    spec = parse_spec(meta["spec"], source=str(run_dir / "sweep.json"))
    configs = expand(spec)
    paths = sorted((run_dir / "parts").glob("part-*.json"))
    if not paths:
        raise SweepError(f"{run_dir}/parts has no results")
    parts = [json.loads(p.read_text()) for p in paths]
    return write_results(run_dir, spec, configs, parts)


def write_results(run_dir: Path, spec: Spec, configs: list[Config], parts: list[dict]) -> Path:
    """Write the merged results (see :func:`merge`)."""
    rows = sorted((r for p in parts for r in p["rows"]), key=lambda r: r["id"])
    curve_rows = sorted((r for p in parts for r in p["curves"]), key=lambda r: (r["id"],
                                                                                r["eval"]))
    if [r["id"] for r in rows] != list(range(len(configs))):
        raise SweepError(f"sweep merge: results for ids {[r['id'] for r in rows]} do not match "
                         f"the {len(configs)} configurations (stale or missing parts?)")
    _write_csv(run_dir / "results.csv", rows)
    (run_dir / "results.json").write_text(json.dumps(rows, indent=1))
    _write_csv(run_dir / "curves.csv", curve_rows)
    timing = {"processes": [{"process": p["process"], "wall_s": p["wall_s"],
                             "chunks": p["timing"]} for p in parts]}
    (run_dir / "timing.json").write_text(json.dumps(timing, indent=1))
    best = max(rows, key=lambda r: _score(spec, r))
    c = configs[best["id"]]
    best_cfg = {"env": spec.env, "env_config": as_dict(c.env_cfg), "ppo": as_dict(c.ppo_cfg),
                "preset": spec.preset, "from_sweep": str(run_dir), "config_id": c.id,
                "values": c.values, "score": {spec.metric: best.get(f"final/{spec.metric}")}}
    (run_dir / "best_config.json").write_text(json.dumps(best_cfg, indent=1, default=str))
    shard = run_dir / "parts" / f"best-{best['process']}.npz"
    if shard.is_file():
        cid, params = _load_param_shard(shard)
        if cid != c.id:
            raise SweepError(f"{shard} holds config {cid}, expected the best {c.id}")
        dst = run_dir / "best"
        dst.mkdir(exist_ok=True)
        save_params(dst / "final", params)
        env = make_env(spec.env, c.env_cfg)
        rc = dict(best_cfg, observation_size=env.observation_size,
                  action_size=env.action_size)
        (dst / "config.json").write_text(json.dumps(rc, indent=1, default=str))
    _plot(run_dir, spec, rows, curve_rows, best["id"])
    _print_table(spec, rows, best["id"])
    return run_dir


def _plot(run_dir: Path, spec: Spec, rows, curve_rows, best_id: int) -> None:
    group_of = {r["id"]: r["group"] for r in rows}
    cmap = plt.get_cmap("tab10")
    metrics = [spec.metric] + [m for m in ("eval/episode_success", "eval/final_distance")
                               if m != spec.metric and curve_rows and m in curve_rows[0]]
    fig, axes = plt.subplots(1, len(metrics), figsize=(4.6 * len(metrics), 3.6), squeeze=False)
    for ax, m in zip(axes[0], metrics, strict=True):
        for cid in sorted(group_of):
            pts = [(r["env_steps"], r.get(m, np.nan)) for r in curve_rows if r["id"] == cid]
            if not pts:
                continue
            x, y = zip(*pts, strict=True)
            ax.plot(x, y, "-", color=cmap(group_of[cid] % 10),
                    lw=2.5 if cid == best_id else 0.9, alpha=1.0 if cid == best_id else 0.6,
                    label=f"best: config {cid}" if cid == best_id else None)
        ax.set_xlabel("env steps")
        ax.set_ylabel(m)
        ax.legend(loc="best", fontsize=8)
    fig.suptitle(f"sweep {spec.name}: {len(rows)} configurations of {spec.env} "
                 f"(colour = group)", fontsize=10)
    fig.tight_layout()
    fig.savefig(run_dir / "curves.png", dpi=100)
    plt.close(fig)


def _print_table(spec: Spec, rows, best_id: int) -> None:
    m = f"final/{spec.metric}"
    names = sorted({k for r in rows for k in r if k.startswith("hp/")})
    print(f"{'id':>3} {'grp':>3} {'seed':>4} " + " ".join(f"{n[3:]:>14}" for n in names)
          + f" {spec.metric:>22}")
    for r in rows:
        vals = " ".join(f"{r.get(n, ''):>14.4g}" if isinstance(r.get(n), float)
                        else f"{r.get(n, '')!s:>14}" for n in names)
        mark = " *best" if r["id"] == best_id else ""
        print(f"{r['id']:>3} {r['group']:>3} {r['seed']:>4} {vals} {r.get(m, float('nan')):>22.4f}"
              f"{mark}")
