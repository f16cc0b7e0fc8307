"""Every command on bad arguments and bad files: exit code 2, one line on stderr naming the
problem, no traceback, and no run folder left looking complete."""

import json

import numpy as np
import pytest

from tripod.cli import bench, mesh, sim, sweep, sysid, train
from tripod.cli import eval as eval_cli


def _files(tmp):
    (tmp / "empty.json").write_text("")
    (tmp / "broken.json").write_text("{not json")
    (tmp / "noppo.json").write_text(json.dumps({"env": "TripodLeg"}))
    np.save(tmp / "nan.npy", np.full((5, 3), np.nan))
    np.save(tmp / "wide.npy", np.zeros((5, 4)))
    np.save(tmp / "flat.npy", np.zeros(5))
    (tmp / "u.txt").write_text("1 2 3\n")
    (tmp / "short.csv").write_text("c090,c210\n1,2\n")
    (tmp / "bad.yaml").write_text("env: [unclosed\n")
    (tmp / "unknown.json").write_text(json.dumps(
        {"env": "TripodLeg", "preset": "smoke", "grid": {"nope": [1]}}))
    (tmp / "trunc.npz").write_bytes(b"PK\x03\x04 truncated")
    (tmp / "run").mkdir()
    (tmp / "run" / "final").mkdir()  # an empty checkpoint folder
    (tmp / "run" / "config.json").write_text(json.dumps({"env": "TripodWalk"}))
    np.save(tmp / "wp.npy", np.zeros((4, 3)))


#: (command, argv with {tmp} for the scratch folder, words the message must contain)
CASES = [
    (train, ["--preset", "nope"], "invalid choice"),
    (train, ["--env-set", "noequals"], "KEY=VALUE"),
    (train, ["--config", "{tmp}/missing.json"], "not found"),
    (train, ["--config", "{tmp}/empty.json"], "not valid JSON"),
    (train, ["--config", "{tmp}/broken.json"], "not valid JSON"),
    (train, ["--config", "{tmp}/noppo.json"], "'ppo'"),
    (train, ["--preset", "smoke", "--ppo-set", "num_envs=7"], "multiple of num_envs"),
    (train, ["--preset", "smoke", "--ppo-set", "lr=1"], "lr"),
    (train, ["--preset", "smoke", "--env-set", "goal_radius=abc"], "goal_radius"),
    (train, ["--preset", "raw", "--env-set", "friction_model=sticky"], "friction_model"),
    (train, ["--preset", "raw", "--env-set", "goal_quadrant_weights=[1,2]"],
     "goal_quadrant_weights"),
    (train, ["--steps", "many"], "invalid int"),
    (train, ["--resume", "{tmp}/run", "--preset", "smoke"], "own config"),
    (train, ["--resume", "{tmp}/no_run"], "no config.json"),
    (train, ["--resume", "{tmp}/run"], "not a run's config"),
    (train, ["--extend", "{tmp}/run", "--preset", "smoke", "--steps", "9"], "own config"),
    (train, ["--extend", "{tmp}/run"], "needs --steps"),
    (train, ["--extend", "{tmp}/no_run", "--steps", "9"], "no config.json"),
    (train, ["--extend", "{tmp}/run", "--steps", "9"], "not a run's config"),
    (train, ["--resume", "{tmp}/run", "--extend", "{tmp}/run"], "own config"),
    (eval_cli, ["{tmp}/no_run"], "no run or checkpoint"),
    (eval_cli, ["{tmp}/run"], "checkpoint"),
    (eval_cli, ["--goals", "0"], "--goals"),
    (eval_cli, ["--env-set", "noequals"], "KEY=VALUE"),
    (eval_cli, ["--env-set", "goal_radius=1", "--no-progress"], "goal_radius"),
    (eval_cli, ["--waypoints", "{tmp}/missing.npy"], "not found"),
    (eval_cli, ["--waypoints", "{tmp}/wp.npy", "--no-progress"], "(K, 2)"),
    (sim, ["--commands", "{tmp}/missing.npy"], "not found"),
    (sim, ["--commands", "{tmp}/nan.npy"], "NaN"),
    (sim, ["--commands", "{tmp}/wide.npy"], "(T, 3)"),
    (sim, ["--commands", "{tmp}/flat.npy"], "(T, 3)"),
    (sim, ["--commands", "{tmp}/u.txt"], "unsupported"),
    (sim, ["--commands", "{tmp}/short.csv"], "c330"),
    (sim, ["--steps", "0"], "--steps"),
    (sim, ["--mesh", "{tmp}/nothing.msh"], "nothing.msh"),
    (sim, ["--scene", "plane"], "invalid choice"),
    (bench, ["--copies", "0"], "--copies"),
    (bench, ["--meshes", "{tmp}/nothing.msh", "--copies", "1"], "nothing.msh"),
    (bench, ["--friction-model", "sticky"], "invalid choice"),
    (bench, ["--roaming-slots", "-1"], "--roaming-slots"),
    (bench, ["--roaming-share", "0"], "--roaming-share"),
    (sweep, ["{tmp}/missing.yaml"], "not found"),
    (sweep, ["{tmp}/bad.yaml"], "bad.yaml"),
    (sweep, ["{tmp}/unknown.json", "--dry-run"], "nope"),
    (sweep, [], "sweep file"),
    (sysid, ["fit", "{tmp}/missing.npz"], "not found"),
    (sysid, ["fit", "{tmp}/trunc.npz"], "trunc.npz"),
    (sysid, ["fit", "{tmp}/empty.json"], "empty"),
    (sysid, ["generate", "--kind", "static"], "--out"),
    (sysid, ["generate", "--out", "{tmp}/x.npz", "--E", "-5"], "E"),
    (sysid, ["generate", "--out", "{tmp}/x.npz", "--nu", "0.7"], "nu"),
    (sysid, ["fit", "{tmp}/x.npz", "--init", "E"], "=VALUE"),
    (sysid, ["fit", "{tmp}/x.npz", "--fit", "bogus"], "bogus"),
    (sysid, ["design", "--fit", "bogus"], "bogus"),
    (sysid, ["design", "--budget", "0.02"], "budget"),
    (sysid, ["design", "--guess", "nu=0.8"], "nu"),
    (sysid, ["generate", "--design", "{tmp}/missing.json", "--out", "{tmp}/x.npz"], "not found"),
    (sysid, ["generate", "--design", "{tmp}/empty.json", "--out", "{tmp}/x.npz"], "empty.json"),
    (sysid, ["generate", "--kind", "static", "--out", "{tmp}/labdir"], "lab files"),
    (sysid, ["generate", "--kind", "dynamic", "--out", "{tmp}/labdir", "--marker-error", "-1"],
     "--marker-error"),
    (sysid, ["fit", "{tmp}/nolab"], "not found"),
    (mesh, ["--size", "-1", "--kind", "leg"], "--size"),
    (mesh, ["--kind", "sphere"], "invalid choice"),
]


@pytest.mark.parametrize("cmd, argv, words", CASES,
                         ids=[f"{c.__name__.split('.')[-1]}-{i}" for i, (c, _, _) in
                              enumerate(CASES)])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, monkeypatch, cmd, argv, words):
    _files(tmp_path)
    monkeypatch.chdir(tmp_path)  # any default output lands in the scratch folder
    before = set(tmp_path.rglob("*"))
    with pytest.raises(SystemExit) as e:
        cmd.main([a.format(tmp=tmp_path) for a in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2, err
    assert len(err) == 1 and "Traceback" not in err[0], err
    assert err[0].startswith("python -m tripod.") and "error:" in err[0], err
    assert words in err[0], err
    made = {p for p in set(tmp_path.rglob("*")) - before if p.is_file()}
    assert not [p for p in made if p.name in ("eval.json", "summary.json", "fit.json",
                                              "results.csv")], made


def test_a_command_that_succeeds_exits_0(tmp_path, capsys):
    """The installed scripts run ``sys.exit(main())``: ``main`` must return None (0) after a
    job that worked, whatever ``run`` returns (a run folder or a JSON path would exit 1)."""
    from importlib.metadata import entry_points

    from tripod.cli.common import guard

    assert guard("x")(lambda argv: tmp_path)([]) is None
    spec = tmp_path / "s.json"
    spec.write_text(json.dumps({"name": "tiny", "env": "TripodLeg", "preset": "smoke",
                                "grid": {"learning_rate": [3e-4, 1e-3]}}))
    scripts = {e.name: e for e in entry_points(group="console_scripts")
               if e.name.startswith("tripod-")}
    assert set(scripts) >= {"tripod-train", "tripod-eval", "tripod-sim", "tripod-bench",
                            "tripod-sweep", "tripod-sysid", "tripod-mesh"}
    with pytest.raises(SystemExit) as e:  # what the generated script does
        raise SystemExit(scripts["tripod-sweep"].load()([str(spec), "--dry-run"]))
    out = capsys.readouterr()
    assert e.value.code is None and "learning_rate" in out.out + out.err, out
