"""Pure-JAX finite-element core: meshes, corotational/neo-Hookean tetrahedra, implicit stepping,
embedded cables. Units mm, kg, s. See the README for a scripting example.

Public API::

    from tripod import fem
    mesh  = fem.load_mesh("leg_coarse")                  # or fem.Mesh.from_arrays(nodes, tets)
    body  = fem.make_body(mesh, fixed="leg_top", config=fem.SimConfig())
    p     = fem.Params.create(E=15997.6, nu=0.0822, mass=0.165)
    state = fem.init_state(body)
    state = fem.step(body, p, state, u)                  # u: (C,) cable shortenings (mm)
    final, traj = fem.rollout(body, p, state, controls)  # controls: (T, C)
"""

from tripod.fem.body import Body, make_body
from tripod.fem.contact import Floor
from tripod.fem.mesh import Mesh, MeshError, load_mesh, load_surface
from tripod.fem.pipeline import (
    SimulationError,
    check_finite,
    elastic_forces,
    init_state,
    kinetic_energy,
    min_volume_ratio,
    potential_energy,
    rollout,
    step,
    step_batch,
)
from tripod.fem.types import Diagnostics, Params, SimConfig, State

__all__ = [
    "Body", "Diagnostics", "Floor", "Mesh", "MeshError", "Params", "SimConfig",
    "SimulationError", "State",
    "check_finite", "elastic_forces", "init_state", "kinetic_energy", "load_mesh",
    "load_surface", "make_body", "min_volume_ratio",
    "potential_energy", "rollout", "step", "step_batch",
]
