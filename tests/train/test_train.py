"""Training with Brax PPO (smoke on TripodLeg), checkpoints, the eval CLI on the shipped policy."""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tripod.cli import eval as eval_cli
from tripod.train import checkpoints, config, ppo
from tripod.train import evaluate as ev


@pytest.fixture(autouse=True, scope="module")
def float32_jax():
    """Brax's PPO is not float64-safe (its wrappers mix float64 and float32 carries under
    x64); training runs in float32, as ``python -m tripod.train`` does."""
    jax.config.update("jax_enable_x64", False)
    yield
    jax.config.update("jax_enable_x64", True)


def test_ppo_smoke_on_the_leg_improves_reward_and_writes_the_run(tmp_path):
    run = ppo.train("smoke", out=tmp_path, run_name="smoke", progress=False)
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    first, last = rows[0]["eval/episode_reward"], rows[-1]["eval/episode_reward"]
    assert last > first + 0.3 * abs(first), (first, last)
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
    # --resume starts from the trained parameters: its first eval is the trained policy's
    run2 = ppo.train("smoke", ppo_overrides={"num_timesteps": 2000}, out=tmp_path,
                     run_name="resumed", resume=run, progress=False, evaluate=False)
    rows2 = [json.loads(line) for line in (run2 / "metrics.jsonl").read_text().splitlines()]
    assert rows2[0]["eval/episode_reward"] > first + 0.3 * abs(first)
    assert json.loads((run2 / "config.json").read_text())["resumed_from"].endswith("final")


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
    with pytest.raises(FileNotFoundError):
        ppo.train("smoke", out=tmp_path, resume=tmp_path / "missing", progress=False)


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
