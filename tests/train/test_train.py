"""Training (smoke on TripodLeg), exact resume, checkpoints, the eval CLI on the shipped policy."""

import dataclasses
import hashlib
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization
from orbax import checkpoint as ocp

from tripod.cli import eval as eval_cli
from tripod.train import batched, checkpoints, config, ppo
from tripod.train import evaluate as ev


@pytest.fixture(autouse=True, scope="module")
def float32_jax():
    """Brax's PPO is not float64-safe (its wrappers mix float64 and float32 carries under
    x64); training runs in float32, as ``python -m tripod.train`` does."""
    jax.config.update("jax_enable_x64", False)
    yield
    jax.config.update("jax_enable_x64", True)


def _rewards(run):
    return [json.loads(x)["eval/episode_reward"]
            for x in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """The smoke preset trained on its defaults (seed 0), with its final evaluation."""
    return ppo.train("smoke", out=tmp_path_factory.mktemp("runs"), run_name="smoke",
                     progress=False)


def test_ppo_smoke_on_the_leg_improves_reward_and_writes_the_run(smoke_run):
    """The project's trainer (Brax's parts, vmapped; K = 1) learns the smoke task and writes
    its run folder: config, metrics, curve, final evaluation, checkpoints."""
    run = smoke_run
    curve = _rewards(run)
    assert curve[-1] > curve[0] + 0.3 * abs(curve[0]), curve
    for f in ("config.json", "metrics.csv", "learning_curve.png", "eval.json"):
        assert (run / f).exists(), f
    assert (run / "final").is_dir() and any((run / "checkpoints").iterdir())
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["env"] == "TripodLeg" and cfg["ppo"]["num_timesteps"] == 20_000
    # the final parameters and the last eval checkpoint are the same policy
    pol_final, _ = checkpoints.load_policy(run)
    last_ckpt = sorted((run / "checkpoints").iterdir())[-1]
    pol_ckpt, _ = checkpoints.load_policy(last_ckpt)
    obs = jnp.asarray(np.random.default_rng(0).normal(size=(5, 12)), jnp.float32)
    k = jax.random.PRNGKey(0)
    np.testing.assert_array_equal(np.asarray(pol_final(obs, k)[0]),
                                  np.asarray(pol_ckpt(obs, k)[0]))
    res = json.loads((run / "eval.json").read_text())
    assert res["mean_final_distance_mm"] < 40.0


@pytest.mark.slow
def test_ppo_smoke_learns_like_brax_ppo(smoke_run, tmp_path):
    """The trainer learns the smoke task as Brax's own ``ppo.train`` does with the same
    settings: over seeds 0 and 1 both improve the eval reward by far more than they differ
    (measured when the preset evaluated twice, 3 seeds each: final −60, −61, −95 for Brax
    against −66, −64, −106, from about −210; it passes with today's 9 evaluations)."""
    ours = [_rewards(smoke_run), _rewards(ppo.train("smoke", ppo_overrides={"seed": 1},
                                                    out=tmp_path, run_name="s1",
                                                    progress=False, evaluate=False))]
    ref = [_rewards(ppo.train_brax("smoke", ppo_overrides={"seed": s}, out=tmp_path,
                                   run_name=f"brax{s}", progress=False, evaluate=False))
           for s in (0, 1)]
    for curve in ours + ref:
        assert curve[-1] > curve[0] + 0.3 * abs(curve[0]), curve
    gain = np.mean([c[-1] - c[0] for c in ref])
    assert abs(np.mean([c[-1] for c in ours]) - np.mean([c[-1] for c in ref])) < 0.35 * gain


@pytest.mark.slow
def test_raw_action_ppo_learns_the_study_tilt_terms(tmp_path):
    """PPO from the study's raw cable commands (the ``raw`` preset: absolute shortenings held
    0.05 s, no gait prior), scaled down to seconds, on the study's tilt terms alone
    (−|roll°| − |pitch°|): the deterministic eval reward over 1 s episodes rises from the
    untrained policy's. Measured, seeds 0, 1, 2: −20.0, −23.0, −20.7 → −1.7 after 2,048
    actions (and still −1.7 after 4,096). (The goal terms are not learnable at this budget:
    with them the same runs went 286 → 356, 845 → 381, 169 → 146, noise of the success
    bonus.)"""
    run = ppo.train("raw", env_overrides=dict(w_distance=0.0, w_velocity=0.0, w_progress=0.0,
                                              success_bonus=0.0),
                    ppo_overrides=dict(num_timesteps=2048, num_envs=16, batch_size=16,
                                       num_minibatches=4, unroll_length=8, episode_length=20,
                                       num_evals=2, num_eval_envs=16, learning_rate=1e-3),
                    out=tmp_path, run_name="raw", progress=False, evaluate=False)
    curve = _rewards(run)
    assert len(curve) == 2 and curve[0] < -10.0 and curve[-1] > 0.3 * curve[0], curve


class _Killed(Exception):
    pass


def _stop_after(n):
    def hook(i):
        if i == n:
            raise _Killed
    return hook


def _leaves(path):
    return [np.asarray(a) for a in jax.tree_util.tree_leaves(
        ocp.PyTreeCheckpointer().restore(path))]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """A 4-evaluation smoke run never stopped (the reference of the resume tests)."""
    out = tmp_path_factory.mktemp("runs")
    return ppo.train("smoke", ppo_overrides=SHORT, out=out, run_name="full", progress=False,
                     evaluate=False)


#: Three epochs of two training steps each: the epoch of the smoke preset (eight of two), so the
#: resume tests run the smoke run's compiled programs.
SHORT = dict(num_evals=4, num_timesteps=6000)


@pytest.mark.parametrize("stop, corrupt", [(1, False), (2, True)])
def test_killed_run_resumes_to_the_same_parameters_bit_for_bit(uninterrupted, tmp_path, capsys,
                                                               stop, corrupt):
    """Stopped right after its checkpoint at evaluation ``stop`` (as ``kill -9`` would leave
    it), resumed with the run folder alone: the same final parameters and metrics as the run
    never stopped. With ``corrupt``, the newest checkpoint is truncated first: detected,
    reported, and the previous one used (at most one more evaluation interval lost). Without
    it, the state is also tampered as another version would have saved it: a field the step
    reads missing or of another shape is refused in one line; diagnostics it predates are
    filled with zeros and the run still ends as the one never stopped."""
    with pytest.raises(_Killed):
        ppo.train("smoke", ppo_overrides=SHORT, out=tmp_path, run_name="run", progress=False,
                  evaluate=False, _after_checkpoint=_stop_after(stop))
    run = tmp_path / "run"
    assert not (run / "final").exists()
    if not corrupt:  # trainer states saved by another version of tripod
        old = shutil.copytree(run, tmp_path / "old")
        ckpt = sorted((old / "checkpoints").iterdir())[-1]
        state = serialization.msgpack_restore((ckpt / checkpoints.STATE_FILE).read_bytes())

        def save(state):
            data = serialization.msgpack_serialize(state)
            (ckpt / checkpoints.STATE_FILE).write_bytes(data)
            (ckpt / checkpoints.STATE_SUM).write_text(hashlib.sha256(data).hexdigest())

        env_state = state["state"]["env_state"]
        tension = env_state["pipeline_state"].pop("tension")  # a field the step reads
        save(state)
        with pytest.raises(ValueError, match="another version of tripod.*tension"):
            ppo.train(resume=old, progress=False, evaluate=False)
        # every field there, one of other shape (a state of another env or network size)
        env_state["pipeline_state"]["tension"] = np.zeros(3)
        save(state)
        with pytest.raises(ValueError, match="other shapes than its config builds"):
            ppo.train(resume=old, progress=False, evaluate=False)
        # only step outputs missing (diagnostics added since): they start at zero, and the
        # run ends as the one never stopped
        env_state["pipeline_state"]["tension"] = tension
        del env_state["pipeline_state"]["diag"]["cg_iterations"]
        del env_state["metrics"]["solver_iterations"]
        del env_state["info"]["episode_metrics"]["solver_iterations"]
        save(state)
        capsys.readouterr()
        ppo.train(resume=old, progress=False, evaluate=False)
        said = capsys.readouterr().out
        assert ("predates the step outputs pipeline_state/diag/cg_iterations, "
                "metrics/solver_iterations, info/episode_metrics/solver_iterations") in said
        for a, b in zip(_leaves(uninterrupted / "final"), _leaves(old / "final"), strict=True):
            np.testing.assert_array_equal(a, b)
    if corrupt:
        newest = sorted((run / "checkpoints").iterdir())[-1] / "trainer_state.msgpack"
        newest.write_bytes(newest.read_bytes()[:1000])
    capsys.readouterr()
    assert ppo.train(resume=run, progress=False, evaluate=False) == run
    said = capsys.readouterr().out
    assert ("truncated or corrupt" in said) == corrupt, said
    for a, b in zip(_leaves(uninterrupted / "final"), _leaves(run / "final"), strict=True):
        np.testing.assert_array_equal(a, b)
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    ref = [json.loads(x) for x in (uninterrupted / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [r["step"] for r in ref]  # each evaluation once
    assert [r["eval/episode_reward"] for r in rows] == [r["eval/episode_reward"] for r in ref]
    # the training time counts the killed part's too (up to the checkpoint resumed from)
    assert json.loads((run / "config.json").read_text())["train_seconds"] >= rows[-1]["wall_s"]
    with pytest.raises(ValueError, match="finished"):
        ppo.train(resume=run, progress=False)
    with pytest.raises(ValueError, match="own config"):
        ppo.train(resume=run, ppo_overrides={"seed": 1})


def test_a_run_trained_further_has_the_parameters_of_one_trained_that_long(uninterrupted,
                                                                            tmp_path, capsys):
    """``extend``: a finished two-epoch run trained further to three epochs, in a new folder,
    ends with the parameters, bit for bit, of the three-epoch run trained from the start, and
    its last evaluation is that run's (the same evaluation key); the source is untouched."""
    short = ppo.train("smoke", ppo_overrides=dict(num_evals=3, num_timesteps=4000),
                      out=tmp_path, run_name="short", progress=False, evaluate=False)
    files = {p: p.read_bytes() for p in short.rglob("*") if p.is_file()}
    with pytest.raises(ValueError, match="has trained 5,120"):  # two epochs of 2,560
        ppo.extend(short, 5000, progress=False)
    capsys.readouterr()
    run = ppo.extend(short, 6000, progress=False, evaluate=False)
    assert run == tmp_path / "short-7k"
    assert "7,680 env steps, resumed at 5,120" in capsys.readouterr().out  # one epoch trained
    for a, b in zip(_leaves(uninterrupted / "final"), _leaves(run / "final"), strict=True):
        np.testing.assert_array_equal(a, b)
    cfg = json.loads((run / "config.json").read_text())
    assert (cfg["ppo"]["num_timesteps"], cfg["ppo"]["num_evals"]) == (7680, 4)
    assert cfg["extended_from"] == str((short / "checkpoints" / f"{5120:012d}").absolute())
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    ref = [json.loads(x) for x in (uninterrupted / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [r["step"] for r in ref] == [0, 2560, 5120, 7680]
    assert rows[:3] == [json.loads(x) for x in (short / "metrics.jsonl").read_text()
                        .splitlines()]
    assert rows[-1]["eval/episode_reward"] == ref[-1]["eval/episode_reward"]
    assert cfg["train_seconds"] >= rows[-1]["wall_s"] > rows[2]["wall_s"]
    assert {p: p.read_bytes() for p in short.rglob("*") if p.is_file()} == files
    with pytest.raises(FileExistsError):
        ppo.extend(short, 6000, progress=False)


def test_the_progress_bar_moves_between_evaluations_and_only_with_a_bar(tmp_path, monkeypatch):
    """With a bar, the epoch program tells the host the env steps of every unroll (a
    ``jax.debug.callback``), so the bar moves between evaluations: in all, exactly the env
    steps trained. Without one the trainer runs the quiet program (no host callback, which
    JAX's persistent compilation cache cannot keep): no ticks, and the same parameters."""
    ticks = []
    monkeypatch.setattr(ppo._Logger, "tick", lambda self, n: ticks.append(n))
    name, env_cfg, cfg = config.resolve("smoke", ppo_overrides=SHORT)
    prog = batched.program(name, env_cfg, cfg)
    bar = ppo.train("smoke", ppo_overrides=SHORT, out=tmp_path, run_name="bar", progress=True,
                    evaluate=False)
    per_unroll = cfg.num_envs * cfg.unroll_length
    unrolls = (cfg.num_evals - 1) * prog.training_steps_per_epoch * (
        cfg.batch_size * cfg.num_minibatches // cfg.num_envs)
    assert ticks == [per_unroll] * unrolls
    assert sum(ticks) == (cfg.num_evals - 1) * prog.training_steps_per_epoch \
        * prog.steps_per_training_step
    quiet = ppo.train("smoke", ppo_overrides=SHORT, out=tmp_path, run_name="quiet",
                      progress=False, evaluate=False)
    assert len(ticks) == unrolls
    for a, b in zip(_leaves(bar / "final"), _leaves(quiet / "final"), strict=True):
        np.testing.assert_array_equal(a, b)
    # the quiet epoch program is in this session's persistent cache (tests/conftest.py)
    assert any(Path(jax.config.jax_compilation_cache_dir).glob("jit__epoch_one-*"))


@pytest.mark.compile_bound
def test_checkpoint_save_load_gives_identical_actions(tmp_path):
    from brax.training.acme import running_statistics, specs
    from brax.training.agents.ppo import networks as ppo_networks

    cfg = config.PPOConfig()
    nets = config.network_factory(cfg)(
        8, 9, preprocess_observations_fn=running_statistics.normalize)
    k1, k2 = jax.random.split(jax.random.PRNGKey(3))
    norm = running_statistics.init_state(specs.Array((8,), jnp.float32))
    norm = running_statistics.update(norm, jax.random.normal(k2, (64, 8)) * 30 + 5)
    params = (norm, nets.policy_network.init(k1), nets.value_network.init(k2))
    policy = ppo_networks.make_inference_fn(nets)(params[:2], deterministic=True)
    run = tmp_path / "run"
    checkpoints.save_params(run / "final", params)
    (run / "config.json").write_text(json.dumps(dict(
        env="TripodWalk", env_config={}, ppo=json.loads(json.dumps(
            __import__("dataclasses").asdict(cfg))), observation_size=8, action_size=9)))
    loaded, rc = checkpoints.load_policy(run)
    obs = jax.random.normal(jax.random.PRNGKey(9), (7, 8)) * 40
    np.testing.assert_array_equal(np.asarray(loaded(obs, k1)[0]),
                                  np.asarray(policy(obs, k1)[0]))
    # bad input: missing run, corrupt checkpoint, missing config
    with pytest.raises(FileNotFoundError, match="no run or checkpoint"):
        checkpoints.load_policy(tmp_path / "nothing")
    bad = tmp_path / "bad"
    shutil.copytree(run, bad)
    for f in (bad / "final").rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    with pytest.raises(ValueError, match="corrupt"):
        checkpoints.load_policy(bad)
    (run / "config.json").unlink()
    with pytest.raises(FileNotFoundError, match="config.json"):
        checkpoints.load_policy(run)


def test_bad_training_config_is_rejected(tmp_path):
    name, ecfg, pcfg = config.resolve("residual")
    assert name == "TripodWalk" and ecfg.action_mode == "residual"
    assert pcfg.num_timesteps == 400_000
    with pytest.raises(ValueError, match="control_steps"):
        config.resolve("residual", env_overrides={"control_steps": 2})
    with pytest.raises(ValueError, match="unknown preset"):
        config.resolve("huge")
    with pytest.raises(ValueError, match="unknown env"):
        config.resolve("cpu", env="TripodSwim")
    with pytest.raises(ValueError, match="unknown PPOConfig keys"):
        config.resolve("cpu", ppo_overrides={"lr": 1e-3})
    with pytest.raises(ValueError, match="multiple of num_envs"):
        config.resolve("cpu", ppo_overrides={"num_envs": 100})
    for bad in (-1, 2.5, 10**9):
        with pytest.raises(ValueError, match="critic_warmup_steps"):
            config.resolve("cpu", ppo_overrides={"critic_warmup_steps": bad})
    with pytest.raises(FileNotFoundError):
        ppo.train(out=tmp_path, resume=tmp_path / "missing", progress=False)


@pytest.mark.compile_bound
def test_eval_cli_runs_on_the_shipped_policy(tmp_path, capsys):
    if not (ev.SHIPPED / "final").is_dir():
        pytest.fail(f"the shipped policy is missing at {ev.SHIPPED}")
    shipped = json.loads((ev.SHIPPED / "eval.json").read_text())
    assert 0.0 <= shipped["goals"]["success_rate"] <= 1.0
    res = eval_cli.run([str(ev.SHIPPED), "--goals", "3", "--max-steps", "40", "--path-steps", "40",
                   "--out", str(tmp_path), "--no-progress"])
    g = res["goals"]
    assert g["n_goals"] == 3 and len(g["episodes"]) == 3
    assert 1 <= g["mean_steps"] <= 40
    assert (tmp_path / "goals_map.png").exists() and (tmp_path / "path.png").exists()
    assert res["path"]["max_deviation_mm"] >= res["path"]["mean_deviation_mm"] >= 0
    with pytest.raises(SystemExit) as e:
        eval_cli.main([str(tmp_path / "none"), "--no-progress"])
    assert e.value.code == 2 and "no run or checkpoint" in capsys.readouterr().err


def _as_recorded(recorded: dict, cfg) -> dict:
    """A resolved config as JSON, less the fields a recorded run predates, which must then
    hold their defaults (the run used them: e.g. ``WalkConfig.tangent``, added later)."""
    now = json.loads(json.dumps(dataclasses.asdict(cfg)))
    default = json.loads(json.dumps(dataclasses.asdict(type(cfg)())))
    for k in set(now) - set(recorded):
        assert now[k] == default[k], f"{k}: {now[k]!r}, not the default the recording used"
        del now[k]
    return now


def test_the_raw_policy_is_the_raw_preset_and_is_evaluated_on_the_studys_goals():
    """``policies/tripod_walk_raw`` is what ``--preset raw --seed 1`` trains (its env and PPO
    settings, the goal curriculum included), and evaluation gives it the study's uniform
    goals."""
    rc = json.loads((ev.SHIPPED.parent / "tripod_walk_raw" / "config.json").read_text())
    _, env_cfg, ppo_cfg = config.resolve("raw", ppo_overrides={"seed": 1})
    assert rc["env_config"] == _as_recorded(rc["env_config"], env_cfg)
    assert rc["ppo"] == json.loads(json.dumps(dataclasses.asdict(ppo_cfg)))
    assert tuple(rc["env_config"]["goal_quadrant_weights"]) == (1.0, 1.0, 1.0, 2.0)
    cfg = ev.protocol_env_config("TripodWalk", rc["env_config"])
    assert tuple(cfg["goal_quadrant_weights"]) == (1.0, 1.0, 1.0, 1.0)
    assert {k: v for k, v in cfg.items() if k != "goal_quadrant_weights"} == \
        {k: v for k, v in rc["env_config"].items() if k != "goal_quadrant_weights"}
    mine = ev.protocol_env_config("TripodWalk", rc["env_config"],
                                  {"goal_quadrant_weights": (0, 0, 0, 1)})
    assert mine["goal_quadrant_weights"] == (0, 0, 0, 1)
    assert ev.protocol_env_config("TripodLeg", {"n_targets": 16}) == {"n_targets": 16}


def test_the_residual_smooth_preset_is_the_recorded_smooth_run():
    """``--preset residual-smooth`` resolves, field by field, to the env and PPO settings of the
    run recorded in experiments/ (100 % of the 50 goals on the smooth contact; 96 % when re-run
    after the momentum correction's fade, experiments/README.md), and differs from the default
    preset only in what that run changed."""
    rec = json.loads((Path(__file__).resolve().parents[2] / "experiments" / "train"
                      / "residual-smooth" / "residual-smooth-zi-warm100k-lr1e-4-config.json")
                     .read_text())
    _, env_cfg, ppo_cfg = config.resolve("residual-smooth", ppo_overrides={"seed": 0})
    assert rec["env_config"] == _as_recorded(rec["env_config"], env_cfg)
    assert rec["ppo"] == json.loads(json.dumps(dataclasses.asdict(ppo_cfg)))
    assert env_cfg.friction_model == "smooth" and env_cfg.action_mode == "residual"
    _, env_d, ppo_d = config.resolve("residual", ppo_overrides={"seed": 0})
    env_diff = {k for k, v in dataclasses.asdict(env_cfg).items()
                if dataclasses.asdict(env_d)[k] != v}
    ppo_diff = {k for k, v in dataclasses.asdict(ppo_cfg).items()
                if dataclasses.asdict(ppo_d)[k] != v}
    assert env_diff == {"friction_model"}
    assert ppo_diff == {"init_action_std", "critic_warmup_steps", "learning_rate"}


@pytest.mark.compile_bound
def test_eval_cli_runs_the_gait_controller(tmp_path):
    """The scripted steering baseline goes through the same protocol and files; it moves the
    robot toward its goals (closest distance below the start distance)."""
    res = eval_cli.run(["--controller", "gait", "--goals", "2", "--max-steps", "150", "--no-path",
                   "--out", str(tmp_path), "--no-progress"])
    assert res["controller"] == "gait" and len(res["gaits"]) == 12
    for e in res["goals"]["episodes"]:
        assert e["closest_mm"] < np.hypot(*e["goal"]) - 10.0
    assert (tmp_path / "goals_map.png").exists() and (tmp_path / "eval.json").exists()
    with pytest.raises(ValueError, match="action_mode"):
        ev.evaluate_controller(tmp_path, env_overrides={"action_mode": "delta"})


def test_zero_mean_initial_policy_plays_the_base_controller_and_still_learns():
    """``init_action_std``: the initial policy's mean action is 0 for any observation (a
    residual policy starts as its base controller) and its pre-tanh std is the one asked; the
    output layer's gradient is not zero, so training moves it."""
    from brax.training.acme import running_statistics

    obs_size, act = 12, 9
    cfg = config.PPOConfig(init_action_std=0.3)
    net = config.network_factory(cfg)(obs_size, act,
                                      preprocess_observations_fn=running_statistics.normalize)
    pol = config.zero_mean_policy(net.policy_network.init(jax.random.PRNGKey(0)), act, 0.3)
    norm = running_statistics.init_state(jax.ShapeDtypeStruct((obs_size,), jnp.float32))
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, obs_size)) * 10.0
    out = net.policy_network.apply(norm, pol, obs)
    np.testing.assert_array_equal(out[:, :act], 0.0)
    np.testing.assert_allclose(jax.nn.softplus(out[:, act:]) + config.MIN_STD, 0.3, rtol=1e-6)
    dist = net.parametric_action_distribution
    np.testing.assert_array_equal(dist.mode(out), 0.0)  # the deterministic action
    np.testing.assert_allclose(dist.create_dist(out).scale, 0.3, rtol=1e-6)  # Brax's own std

    def pull(p):  # a loss linear in the mean action
        return jnp.sum(net.policy_network.apply(norm, p, obs)[:, :act] * obs[:, :act])

    g = jax.grad(pull)(pol)["params"]
    last = max(g, key=lambda n: int(n.rsplit("_", 1)[-1]))
    assert float(jnp.abs(g[last]["kernel"]).max()) > 0
    with pytest.raises(ValueError, match="init_action_std"):
        config.PPOConfig(init_action_std=0.0)
    with pytest.raises(ValueError, match="outputs"):
        config.zero_mean_policy(pol, act + 1, 0.3)
