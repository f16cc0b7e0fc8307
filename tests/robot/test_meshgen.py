"""Robot meshes: the parametric generator, the committed meshes, and the study's own files."""

import json

import numpy as np
import pytest

from tripod import fem
from tripod.paths import data_dir
from tripod.robot import geometry as geo
from tripod.robot.meshgen import STANDARD_MESHES, generate_leg, generate_tripod


def test_generated_leg_matches_its_parameters():
    g = geo.LegGeometry(radius=20.0, length=120.0, element_size=20.0, cable_offset=15.0,
                        cable_stations=tuple(np.linspace(10.0, 120.0, 8)))
    m = generate_leg(g, circle_points=8)
    lo, hi = m.nodes.min(0), m.nodes.max(0)
    np.testing.assert_allclose([lo[2], hi[2]], [-120.0, 0.0], atol=1e-9)
    assert abs(np.hypot(m.nodes[:, 0], m.nodes[:, 1]).max() - 20.0) < 1e-6
    # polygonal cross-section: volume between the inscribed 8-gon and the circle
    assert 0.85 * np.pi * 20**2 * 120 < m.volume <= np.pi * 20**2 * 120
    assert sorted(m.cables) == ["c090", "c210", "c330"]
    assert len(m.node_set("leg_top")) >= 4 and len(m.node_set("leg_tip")) >= 4


@pytest.mark.parametrize("name", sorted(STANDARD_MESHES))
def test_committed_meshes_load_with_node_sets_and_cables(name):
    m = fem.load_mesh(name)
    kind = STANDARD_MESHES[name][0]
    assert m.report.n_components == 1 and m.report.n_reoriented == 0
    meta = json.loads((data_dir("meshes") / f"{name}.json").read_text())
    assert meta["n_tets"] == m.n_tets and meta["n_nodes"] == m.n_nodes
    if kind == "leg":
        assert 0.9 * np.pi * 25**2 * 175 < m.volume < np.pi * 25**2 * 175 * 1.0001
        assert len(m.cables) == 3
    else:
        assert len(m.cables) == 9
        assert {f"leg{i}_tip" for i in range(3)} <= set(m.node_sets)
        assert len(m.node_set("platform_top")) >= 10
        top = m.nodes[m.node_set("platform_top")]
        np.testing.assert_allclose(top[:, 2], 44.0, atol=1e-6)
        # trefoil outline + legs: 4.46e6 mm³ for the exact solid; meshes are faceted
        assert 0.92 * 4.457e6 < m.volume < 1.0001 * 4.457e6
    surf = fem.load_surface(data_dir("meshes") / f"{name}.stl")
    assert abs(surf.volume / m.volume - 1) < 1e-6


def test_tripod_generator_is_parametric():
    leg = geo.LegGeometry(length=100.0, cable_stations=tuple(np.linspace(10.0, 100.0, 7)))
    g = geo.TripodGeometry(leg=leg, leg_circle_radius=100.0,
                           lobe_radius=60.0, fillet_radius=60.0, element_size=60.0)
    m = generate_tripod(g, circle_points=6)
    np.testing.assert_allclose(m.nodes[:, 2].min(), -106.0, atol=1e-6)
    for i, axis in enumerate(g.leg_axes()):
        tip = m.nodes[m.node_set(f"leg{i}_tip")]
        assert np.hypot(*(tip[:, :2].mean(0) - axis)) < 5.0


# --------------------------------------------------------------- the study's own assets


def test_study_robot_mesh_loads_with_named_sets(reference_dir):
    m = fem.load_mesh(reference_dir / "robot_50mm.vtk", geometry=geo.TripodGeometry())
    assert (m.n_nodes, m.n_tets) == (1324, 4808)
    assert abs(m.volume - 4.159e6) < 0.001 * 4.159e6
    assert len(m.node_set("platform_top")) >= 3
    for i in range(3):
        assert len(m.node_set(f"leg{i}_tip")) >= 3


def test_study_cables_are_placed_as_in_the_scene(reference_dir):
    g = geo.TripodGeometry()
    cables = geo.study_tripod_cables(reference_dir / "string.json", g)
    assert len(cables) == 9
    ours = g.cables()
    assert sorted(cables) == sorted(ours)
    for name, pts in cables.items():
        np.testing.assert_allclose(pts, ours[name], atol=1e-9)


def test_study_leg_mesh_simulates_through_the_same_path(reference_dir):
    """leg_coarse.vtk (along +y) rotated into our leg frame (along −z), our cables, one step."""
    import jax.numpy as jnp

    rot = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # +y → −z
    m = fem.load_mesh(reference_dir / "leg_coarse.vtk").transformed(rotation=rot)
    g = geo.LegGeometry()
    m = m.with_node_sets(**g.node_sets(m.nodes)).with_cables(**g.cables())
    assert (m.n_nodes, m.n_tets) == (128, 302)
    body = fem.make_body(m, fixed="leg_top", params=fem.Params.create(mass=0.165))
    p = fem.Params.create(mass=0.165)
    fin, _ = fem.rollout(body, p, fem.init_state(body), jnp.tile(jnp.asarray([3.0, 0, 0]),
                                                                 (40, 1)))
    tip = np.asarray(fin.x)[m.node_set("leg_tip")].mean(0) - m.nodes[m.node_set("leg_tip")].mean(0)
    assert tip[1] > 3.0  # bends toward the +y cable
