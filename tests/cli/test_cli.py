"""Command-line jobs: the simulation run folder and the benchmark's JSON (no timing asserts)."""

import json

import numpy as np
import pytest

from tripod.cli import bench, sim


@pytest.mark.compile_bound
def test_sim_writes_a_complete_run_folder(tmp_path):
    run = sim.run(["--steps", "100", "--amplitude", "6", "--vtk-every", "50",
                    "--out", str(tmp_path)])
    for name in ("config.json", "summary.json", "trajectory.npz", "leg.png",
                 "vtk/series.vtu.series", "vtk/step_00000.vtu"):
        assert (run / name).exists(), name
    summary = json.loads((run / "summary.json").read_text())
    assert summary["max_tip_lateral_mm"] > 5.0
    assert max(abs(e) for e in summary["final_cable_length_error_mm"]) < 1e-3
    with np.load(run / "trajectory.npz") as z:
        assert z["commands"].shape == (100, 3) and z["tip"].shape == (100, 3)
        assert np.all(np.isfinite(z["positions"]))
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["sim_config"]["dt"] == 0.01 and cfg["cables"] == ["c090", "c210", "c330"]


def test_sim_replays_recorded_commands_and_rejects_bad_files(tmp_path):
    cmds = np.zeros((60, 3))
    cmds[:, 1] = np.linspace(0, 5, 60)
    np.save(tmp_path / "u.npy", cmds)
    run = sim.run(["--commands", str(tmp_path / "u.npy"), "--vtk-every", "0",
                    "--out", str(tmp_path)])
    with np.load(run / "trajectory.npz") as z:
        np.testing.assert_allclose(z["commands"], cmds)
    (tmp_path / "bad.csv").write_text("c090,c210\n1,2\n")
    with pytest.raises(ValueError, match="c330"):
        sim.run(["--commands", str(tmp_path / "bad.csv"), "--out", str(tmp_path)])
    np.save(tmp_path / "nan.npy", np.full((5, 3), np.nan))
    with pytest.raises(ValueError, match="NaN"):
        sim.run(["--commands", str(tmp_path / "nan.npy"), "--out", str(tmp_path)])
    with pytest.raises(FileNotFoundError):
        sim.run(["--commands", str(tmp_path / "missing.npy"), "--out", str(tmp_path)])


@pytest.mark.compile_bound
def test_bench_reports_consistent_rates(tmp_path):
    out = tmp_path / "b.json"
    bench.run(["--meshes", "leg_coarse", "--copies", "2", "--tangents", "element",
                "--steps", "3", "--out", str(out)])
    data = json.loads(out.read_text())
    (row,) = data["results"]
    assert row["finite"] and row["copies"] == 2 and row["n_tets"] == 374
    np.testing.assert_allclose(row["element_iterations_per_s"],
                               row["env_steps_per_s"] * row["n_tets"] * row["cg_iters"],
                               rtol=1e-9)
    assert "device" in data["machine"]


@pytest.mark.compile_bound
def test_sim_tripod_gait_writes_pose_video_frames_and_summary(tmp_path):
    from tripod.cli import sim

    run = sim.run(["--scene", "tripod", "--steps", "60", "--vtk-every", "30",
                    "--out", str(tmp_path)])
    for f in ("config.json", "trajectory.npz", "summary.json", "walk.png",
              "vtk/series.vtu.series"):
        assert (run / f).exists(), f
    z = np.load(run / "trajectory.npz")
    assert z["platform_position"].shape == (60, 3) and z["platform_rpy"].shape == (60, 3)
    assert z["commands"].shape == (60, 9)
    summary = json.loads((run / "summary.json").read_text())
    # transient penetration while walking (a foot landing within a step, pushed out at most
    # 200 mm/s; measured 3.5 mm on this gait); at rest it is < 0.5 (tests/test_contact.py)
    assert summary["max_penetration_mm"] < 5.0 and not summary["fell"]
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["sim_config"]["floor"]["distance"] == 5.0
