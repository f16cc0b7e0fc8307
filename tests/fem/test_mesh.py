"""Meshes: validation (orientation, degenerate and unused elements) and boundary faces."""


import numpy as np
import pytest

from tripod import fem
from tripod.fem.mesh import MeshError, boundary_faces, box_mesh, validate
from tripod.robot import geometry as geo


def test_validation_reorients_inverted_and_drops_unused():
    m = box_mesh(cells=(2, 1, 1))
    tets = m.tets.copy()
    tets[0] = tets[0][[1, 0, 2, 3]]
    nodes = np.vstack([m.nodes, [[1e3, 1e3, 1e3]]])  # unused node
    sets = {"far": [len(nodes) - 1, 0]}
    m2 = fem.Mesh.from_arrays(nodes, tets, node_sets=sets)
    assert m2.report.n_reoriented == 1 and m2.report.n_unused_dropped == 1
    assert np.all(m2.volumes() > 0)
    assert m2.node_set("far").tolist() == [0]


def test_validation_rejects_bad_meshes():
    m = box_mesh(cells=(2, 1, 1))
    flat = m.nodes.copy()
    t0 = m.tets[3]
    flat[t0[3]] = flat[t0[:3]].mean(0)  # collapse one tet onto a face
    with pytest.raises(MeshError, match="zero-volume"):
        validate(flat, m.tets)
    with pytest.raises(MeshError, match="shape"):
        validate(m.nodes[:, :2], m.tets)
    with pytest.raises(MeshError, match="indices"):
        validate(m.nodes, m.tets + 1000)
    with pytest.raises(MeshError, match="repeat"):
        validate(m.nodes, np.array([[0, 0, 1, 2]]))
    nan = m.nodes.copy()
    nan[5, 1] = np.nan
    with pytest.raises(MeshError, match="non-finite"):
        validate(nan, m.tets)
    two = np.vstack([m.nodes, m.nodes + [500.0, 0, 0]])
    with pytest.raises(MeshError, match="disconnected"):
        validate(two, np.vstack([m.tets, m.tets + m.n_nodes]))
    with pytest.raises(KeyError, match="x0"):
        m.node_set("nope")
    with pytest.raises(FileNotFoundError):
        fem.load_mesh("/no/such/mesh.msh")
    with pytest.raises(ValueError, match="cable stations"):
        geo.LegGeometry(length=100.0).validate()


def test_boundary_faces_are_closed_and_outward():
    m = box_mesh(size=(3.0, 2.0, 1.0), cells=(3, 2, 1))
    f = boundary_faces(m.tets)
    x = m.nodes[f]
    area_vec = 0.5 * np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    np.testing.assert_allclose(area_vec.sum(0), 0.0, atol=1e-12)  # closed surface
    vol = np.einsum("ij,ij->i", x.mean(1), area_vec).sum() / 3.0  # divergence theorem
    assert abs(vol - 6.0) < 1e-9
