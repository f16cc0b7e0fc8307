"""Batched PPO sweeps: one compile per group, same curve as a single run, reproducible,
several jax.distributed processes, bad sweep files."""

import csv
import dataclasses
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tripod.cli.sweep import run as sweep_cli
from tripod.envs import leg
from tripod.train import batched, sweep

#: a tiny TripodLeg sweep: 2 learning rates × 2 randomisation spreads of E, one seed
TINY = {
    "name": "tiny", "env": "TripodLeg", "preset": "smoke",
    "ppo": {"num_timesteps": 1600, "num_evals": 3, "num_envs": 8, "batch_size": 8,
            "unroll_length": 5, "episode_length": 20, "num_eval_envs": 4},
    "seeds": [0],
    "grid": {"learning_rate": [3e-4, 1e-3], "randomize_E": [0.0, 0.3]},
    "max_batch": 2,  # two chunks of two, one compile
}


@pytest.fixture(autouse=True, scope="module")
def float32_jax():
    """Brax's PPO parts run in float32, as ``python -m tripod.sweep`` does."""
    jax.config.update("jax_enable_x64", False)
    yield
    jax.config.update("jax_enable_x64", True)


@pytest.fixture(autouse=True, scope="module")
def default_code_generator(default_codegen):
    """The programs of a sweep (the batched trainer's and the leg env's target table) compile on
    XLA's default code generator, as in the processes of the two-process test, not on the
    suite's cheaper one (tests/conftest.py): the sweep and a single run, PPO programs of
    different batch shapes, agree to rounding on both, but on the legacy emitters
    configuration 3's last evaluation lands 0.45 % apart (an evaluation episode that ends on
    another step), 3.6e-6 on the default."""
    with pytest.MonkeyPatch.context() as mp:
        for module in (batched, leg):
            mp.setattr(module, "jax", default_codegen)
        yield default_codegen.options


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    spec = sweep.parse_spec(TINY)
    run = sweep.run(spec, run_dir=tmp_path_factory.mktemp("sweep") / "run", progress=False)
    return spec, run


def _rows(run):
    return json.loads((run / "results.json").read_text())


def _curve(run, cid, metric="eval/episode_reward"):
    import csv

    with open(run / "curves.csv") as f:
        return np.array([float(r[metric]) for r in csv.DictReader(f) if int(r["id"]) == cid])


def test_sweep_compiles_once_and_matches_single_runs(tiny_run):
    spec, run = tiny_run
    rows = _rows(run)
    assert [r["id"] for r in rows] == [0, 1, 2, 3] and all(r["status"] == "ok" for r in rows)
    timing = json.loads((run / "timing.json").read_text())["processes"][0]["chunks"]
    assert len(timing) == 2  # chunks of max_batch, one compile for both
    assert [t["traces"] for t in timing] == [{"init": 1, "epoch": 1, "evaluate": 1}] * 2
    for f in ("results.csv", "curves.csv", "curves.png", "sweep.json", "best_config.json"):
        assert (run / f).is_file(), f
    # the configurations really differ: learning rates and E randomisation change the curves
    finals = [r["final/eval/episode_reward"] for r in rows]
    assert len(set(np.round(finals, 4))) == 4
    # a single run of configuration 3 through the same code gives the same learning curve
    cfg = sweep.expand(spec)[3]
    assert cfg.values == {"learning_rate": 1e-3, "randomize_E": 0.3}
    single, prog, _ = batched.train_one(spec.env, cfg.env_cfg, cfg.ppo_cfg)
    np.testing.assert_allclose(single["eval/episode_reward"], _curve(run, 3), rtol=2e-3)
    np.testing.assert_allclose(single["env_steps"], _curve(run, 3, "env_steps"))
    assert single["env_steps"][-1] >= spec.ppo["num_timesteps"]


def test_best_config_trains_and_best_policy_loads(tiny_run, tmp_path):
    from tripod.cli.train import _read_config
    from tripod.train.checkpoints import load_policy
    from tripod.train.config import resolve

    spec, run = tiny_run
    rows = _rows(run)
    best = json.loads((run / "best_config.json").read_text())
    top = max(rows, key=lambda r: r["final/eval/episode_reward"])
    assert best["config_id"] == top["id"]
    # python -m tripod.train --config accepts it and resolves to the same settings
    env, env_cfg, ppo_cfg, preset = _read_config(run / "best_config.json", None)
    name, ecfg, pcfg = resolve(preset, env, env_cfg, ppo_cfg)
    want = sweep.expand(spec)[top["id"]]
    assert name == "TripodLeg" and pcfg == want.ppo_cfg and ecfg == want.env_cfg
    # the best policy is saved and loads with the run loader; it acts as in training
    policy, rc = load_policy(run / "best")
    obs = jnp.zeros((2, rc["observation_size"]), jnp.float32)
    act, _ = policy(obs, jax.random.PRNGKey(0))
    assert act.shape == (2, 3) and np.all(np.isfinite(np.asarray(act)))


def test_sweep_is_reproducible_from_its_file_and_seed(tiny_run, tmp_path):
    spec, run = tiny_run
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(TINY))
    again = sweep.run(sweep.load_spec(path), run_dir=tmp_path / "again", progress=False)
    for a, b in zip(_rows(run), _rows(again), strict=True):
        assert a["final/eval/episode_reward"] == b["final/eval/episode_reward"]
    # random search: the same seed gives the same configurations, another seed others
    rnd = dict(TINY, grid=None, random={"num_samples": 3, "seed": 4, "space": {
        "learning_rate": {"log_uniform": [1e-4, 1e-2]}, "num_envs": {"choice": [8, 16]}}})
    v1 = [c.values for c in sweep.expand(sweep.parse_spec(rnd))]
    v2 = [c.values for c in sweep.expand(sweep.parse_spec(rnd))]
    v3 = [c.values for c in sweep.expand(sweep.parse_spec(dict(rnd, random=dict(
        rnd["random"], seed=5))))]
    assert v1 == v2 and v1 != v3
    assert all(1e-4 <= v["learning_rate"] <= 1e-2 for v in v1)


def test_shape_settings_form_groups():
    spec = sweep.parse_spec(dict(TINY, grid={"learning_rate": [1e-3, 2e-3],
                                             "num_envs": [8, 16], "w_distance": [1.0, 2.0]}))
    gs = sweep.groups(spec, sweep.expand(spec))
    # num_envs changes shapes (2 groups); learning rate and the reward scale are vmapped
    assert [len(g) for g in gs] == [4, 4]
    assert {c.ppo_cfg.num_envs for c in gs[0]} == {8}
    shares = [sweep.assign(sweep.expand(spec), p, 3) for p in range(3)]
    assert sorted(c.id for s in shares for c in s) == list(range(8))


@pytest.mark.slow
def test_two_jax_distributed_processes_share_a_sweep(tiny_run, tmp_path, default_code_generator):
    """``--local-processes 2``: each process runs half the configurations, process 0 merges;
    the results equal the single-process sweep's."""
    spec, run = tiny_run
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(TINY))
    out = tmp_path / "dist"
    # the processes read this session's compilation cache (tests/conftest.py): the chunks of
    # two configurations they compile are the ones the single-process sweep compiled
    cache = dict(JAX_COMPILATION_CACHE_DIR=jax.config.jax_compilation_cache_dir,
                 JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=str(
                     jax.config.jax_persistent_cache_min_compile_time_secs))
    res = subprocess.run([sys.executable, "-m", "tripod.sweep", str(path), "--run-dir",
                          str(out), "--local-processes", "2", "--no-progress"],
                         capture_output=True, text=True, timeout=600,
                         env=dict(os.environ, **cache, XLA_FLAGS=" ".join(
                             f"--{k}={str(v).lower()}" for k, v in default_code_generator.items())))
    assert res.returncode == 0, res.stderr[-3000:]
    rows = _rows(out)
    assert [r["process"] for r in rows] == [0, 1, 0, 1]
    for a, b in zip(_rows(run), rows, strict=True):
        assert a["final/eval/episode_reward"] == pytest.approx(b["final/eval/episode_reward"],
                                                               rel=1e-3)
    assert (out / "best" / "final").is_dir() and (out / "curves.png").is_file()


@pytest.mark.parametrize("text,suffix,match", [
    ('{"grid": {"learning_rte": [0.001]}}', ".json", "unknown hyperparameter 'learning_rte'"),
    ('{"grid": {}}', ".json", "empty grid"),
    ('{"grid": {"learning_rate": []}}', ".json", "non-empty list"),
    ('{"grid": {"learning_rate": [0.001]', ".json", "malformed sweep file"),
    ("grid: [learning_rate: 1\n  - x", ".yaml", "malformed sweep file"),
    ('{"grdi": {}}', ".json", "unknown sweep keys"),
    ('{"random": {"space": {"learning_rate": {"normal": [0, 1]}}}}', ".json", "must be one of"),
    ('{"grid": {"learning_rate": [-1.0]}}', ".json", "learning_rate must be positive"),
    ('{"seeds": []}', ".json", "seeds must be a non-empty list"),
])
def test_bad_sweep_files_raise_clear_errors(tmp_path, text, suffix, match):
    path = tmp_path / f"bad{suffix}"
    path.write_text(text)
    with pytest.raises(sweep.SweepError, match=match):
        sweep.expand(sweep.load_spec(path))


def test_sweep_cli_reports_bad_input(tmp_path, capsys):
    from tripod.cli.sweep import main

    with pytest.raises(SystemExit) as e:
        main([str(tmp_path / "missing.yaml")])
    assert e.value.code == 2 and "not found" in capsys.readouterr().err
    path = tmp_path / "s.json"
    path.write_text(json.dumps(dict(TINY, grid={"learning_rate": [1e-3], "nope": [1]})))
    with pytest.raises(SystemExit):
        main([str(path), "--dry-run"])
    assert "unknown hyperparameter 'nope'" in capsys.readouterr().err


def test_example_sweep_files_parse_and_expand():
    from pathlib import Path

    files = sorted(f for f in (Path(__file__).parents[2] / "experiments" / "sweeps").iterdir()
                   if f.suffix in (".yaml", ".json") and not f.name.startswith("bench-"))
    assert {f.name for f in files} >= {"leg_lr_entropy.yaml", "leg_random.json",
                                       "walk_rewards.yaml"}
    for f in files:
        spec = sweep.load_spec(f)
        configs = sweep.expand(spec)
        assert configs and sweep.groups(spec, configs)
    assert "raw_ablation.yaml" in {f.name for f in files}
    for name in ("walk_rewards.yaml", "raw_ablation.yaml"):
        walk = sweep.load_spec(files[[f.name for f in files].index(name)])
        assert len(sweep.groups(walk, sweep.expand(walk))) == 1  # all vmapped: one compile


def test_a_stopped_sweep_resumes_and_trains_only_what_was_left(tiny_run, tmp_path, monkeypatch):
    """The sweep is stopped after its first chunk of two is saved (as a killed process would
    leave it). ``--resume`` loads that chunk, trains the other, and the merged results equal
    the sweep never stopped."""
    spec, run = tiny_run
    saves = []
    real = sweep._save_chunk

    def save_then_die(path, result):
        real(path, result)
        saves.append(path)
        if len(saves) == 1:
            raise KeyboardInterrupt

    monkeypatch.setattr(sweep, "_save_chunk", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        sweep.run(spec, run_dir=tmp_path / "s", progress=False)
    assert not (tmp_path / "s" / "results.json").exists()
    with pytest.raises(sweep.SweepError, match="--resume"):
        sweep.run(spec, run_dir=tmp_path / "s", progress=False)  # no silent mixing
    sweep_cli(["--resume", str(tmp_path / "s"), "--no-progress"])
    assert len(saves) == 2  # the first chunk was not trained again
    timing = json.loads((tmp_path / "s" / "timing.json").read_text())
    assert [c.get("resumed", False) for c in timing["processes"][0]["chunks"]] == [True, False]
    assert _rows(tmp_path / "s") == _rows(run)
    with open(tmp_path / "s" / "curves.csv") as f, open(run / "curves.csv") as g:
        assert list(csv.DictReader(f)) == list(csv.DictReader(g))


def test_a_diverging_configuration_is_frozen_and_the_others_carry_on(tiny_run, tmp_path):
    """An absurd learning rate (1e38) beside a sane one in each batch of two: the absurd
    ones are marked diverged (frozen at their last finite parameters, still evaluated) and
    the sane ones give the curves they have in the sweep without them."""
    spec, run = tiny_run
    bad = dict(TINY, grid={"randomize_E": [0.0, 0.3], "learning_rate": [3e-4, 1e38]})
    res = sweep.run(sweep.parse_spec(bad), run_dir=tmp_path / "bad", progress=False)
    rows = _rows(res)
    assert [r["group"] for r in rows] == [0] * 4
    ref = {(r["hp/learning_rate"], r["hp/randomize_E"]): r for r in _rows(run)}
    for r in rows:
        key = (r["hp/learning_rate"], r["hp/randomize_E"])
        assert r["status"] == ("diverged" if key[0] == 1e38 else "ok"), r
        assert np.isfinite(r["final/eval/episode_reward"])  # frozen, still evaluated
        if key in ref:
            np.testing.assert_allclose(r["final/eval/episode_reward"],
                                       ref[key]["final/eval/episode_reward"], rtol=1e-3)


def test_critic_warmup_holds_the_policy_while_the_value_learns(tiny_run):
    """``critic_warmup_steps`` (a vmapped hyperparameter: the sweep's program serves it) over
    the whole run: the policy stays as initialised whatever the learning rate, the value
    network learns (and with another learning rate learns otherwise)."""
    spec, _ = tiny_run
    cfg = sweep.expand(spec)[0]
    hold = spec.ppo["num_timesteps"] - 1

    def final(**kw):
        ppo = dataclasses.replace(cfg.ppo_cfg, critic_warmup_steps=hold, **kw)
        _, prog, ts = batched.train_one(spec.env, cfg.env_cfg, ppo)
        return prog.policy_params(ts, 0)

    _, pol_a, val_a = final()
    _, pol_b, val_b = final(learning_rate=3 * cfg.ppo_cfg.learning_rate)
    for a, b in zip(jax.tree_util.tree_leaves(pol_a), jax.tree_util.tree_leaves(pol_b),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    diff = [float(np.abs(np.asarray(a) - np.asarray(b)).max()) for a, b in
            zip(jax.tree_util.tree_leaves(val_a), jax.tree_util.tree_leaves(val_b), strict=True)]
    assert max(diff) > 1e-4
