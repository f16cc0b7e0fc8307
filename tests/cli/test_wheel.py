"""``pip install .`` (not editable) works from anywhere: the wheel carries the committed
meshes, the tuned gaits and the shipped policies, and its console scripts run."""

import os
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPTS = ("tripod-train", "tripod-eval", "tripod-sim", "tripod-bench", "tripod-sweep",
           "tripod-sysid", "tripod-mesh")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    out = tmp_path_factory.mktemp("wheel")
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out),
                        str(ROOT)], capture_output=True, text=True, timeout=600)
    if r.returncode and "Could not find a version" in r.stderr + r.stdout:
        pytest.skip("no package index to fetch the build backend from")
    assert r.returncode == 0, r.stderr[-2000:]
    (path,) = out.glob("tripod-*.whl")
    return path


def test_wheel_holds_the_package_data(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for m in ("leg_coarse", "leg_fine", "tripod_coarse", "tripod_fine"):
        assert {f"tripod/_data/meshes/{m}.{e}" for e in ("msh", "json", "stl")} <= names
    assert {f"tripod/robot/gaits/dir{d:03d}.json" for d in (0, 90, 180, 270)} <= names
    assert {f"tripod/robot/gaits/smooth/{f}.json"
            for f in ("dir000", "dir090", "check-robust")} <= names
    # the C++ kernels' sources and their shared header (compiled on first use)
    assert {f"tripod/fem/kernels/{f}" for f in ("corot.cc", "dense.cc", "cables.cc",
                                                "blocks.h")} <= names
    for p in ("tripod_walk", "tripod_walk_raw"):
        assert f"tripod/_data/policies/{p}/config.json" in names
        assert any(n.startswith(f"tripod/_data/policies/{p}/final/") for n in names)
    entry = [n for n in names if n.endswith("entry_points.txt")]
    text = zipfile.ZipFile(wheel).read(entry[0]).decode()
    assert all(f"{s} = tripod.cli." in text for s in SCRIPTS)


def test_installed_wheel_finds_its_data_from_another_directory(wheel, tmp_path):
    env_dir = tmp_path / "venv"
    venv.create(env_dir, system_site_packages=True, with_pip=False)
    py = env_dir / "bin" / "python"
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps",
                    "-q", str(wheel)], check=True, capture_output=True, timeout=300)
    code = ("import tripod, tripod.paths as p; from tripod.fem import load_mesh; "
            "from tripod.robot.gait import tuned_gait, GAIT_DIR; "
            "m = load_mesh('tripod_coarse'); g = tuned_gait(90.0); "
            "print(tripod.__file__, p.data_dir('meshes'), p.data_dir('policies'), GAIT_DIR, "
            "m.n_tets, g.direction_deg)")
    clean = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([str(py), "-c", code], cwd=tmp_path, capture_output=True, text=True,
                       timeout=300, env=clean)
    assert r.returncode == 0, r.stderr[-2000:]
    words = r.stdout.split()
    site = str(env_dir)
    assert all(w.startswith(site) for w in words[:4]), words  # not the source tree
    assert int(words[4]) > 0 and float(words[5]) == 90.0
    r = subprocess.run([str(env_dir / "bin" / "tripod-mesh"), "--size", "-1", "--kind", "leg"],
                       cwd=tmp_path, capture_output=True, text=True, timeout=300, env=clean)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--size" in r.stderr
