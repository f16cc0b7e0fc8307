"""Differentiable system identification: fit physical parameters of a scene to measured data.

An :class:`Experiment` is what a bench produces: cable commands over time and measured marker
positions (points of the body, e.g. a tracked leg tip or platform points), optionally measured
cable tensions (load cells or motor current). Two kinds:

* ``static`` (quasi-static): every row is an independent equilibrium. From the scene's reset
  state the command is ramped in over ``ramp_steps`` and held for ``hold_steps``; markers and
  tensions are read at the end.
* ``dynamic``: rows are consecutive time steps (``dt``) from the reset state; markers and
  tensions are read after every step.

The fit minimises ``½ mean(r²)`` of the residuals ``r`` in units of the stated measurement
noise (markers ``marker_noise`` mm, tensions ``tension_noise`` mN, each times a user weight),
differentiating through the whole simulation (``lax.scan`` with per-step rematerialisation).
Parameters live in a bounded transform space (log-space for positive quantities), several random
starts run together under ``vmap``, optimised by Levenberg–Marquardt on the residuals (default;
forward-mode Jacobians: a handful of parameters converge in ~5 iterations) or by optax's L-BFGS
or Adam on the loss (reverse mode), stopping early on convergence. The uncertainty is the
Gauss–Newton covariance ``s² (JᵀJ)⁻¹`` with
``s² = Σr² / (n − p)`` at the best start (``J`` by forward-mode autodiff in physical units).

What is identifiable (measured with :func:`sensitivities`, leg scene): with displacement
commands (SOFA's cable mode) the leg's shape is nearly independent of E — the cable length fixes
the curvature — so E shows in the tensions (∝ E) and in the dynamics; ν shows in the shape
(≈ 1.4 mm of tip motion per unit ν). From markers alone the excitation decides what can be
known: :func:`design` picks it by the Fisher information and predicts each 1σ before any data
is taken (:mod:`tripod.sysid.experiment_design`).

Several experiments fit together (:func:`fit` with a list of models) share the physical
parameters; each has its own nuisance parameters (:data:`NUISANCE`: cable offsets, a camera
frame, a clock offset, marker placement errors). Lab data as motion capture exports it
(long-format tracks on their own clock, missing samples, a command log at any rate) is read by
:func:`load_lab` (:mod:`tripod.sysid.lab`).
"""

from tripod.fem.types import PARAM_NAMES, load_params, params_config
from tripod.sysid.data import (
    CABLE_MODES,
    DATA_VERSION,
    KINDS,
    SCENES,
    DataError,
    Experiment,
    default_markers,
    load_experiment,
    save_experiment,
    validate_experiment,
)
from tripod.sysid.experiment_design import Design, design, fisher, load_design, tilt_gravity
from tripod.sysid.fitting import OPTIMIZERS, FitConfig, FitResult, fit
from tripod.sysid.lab import generate_lab, load_lab, read_data
from tripod.sysid.model import (
    NUISANCE,
    PARAM_SPACE,
    Model,
    build_model,
    compile_fn,
    generate,
    nominal_values,
    physical_params,
    residuals,
    sensitivities,
    simulate,
    synthetic_commands,
)

__all__ = [
    "CABLE_MODES", "DATA_VERSION", "KINDS", "NUISANCE", "OPTIMIZERS", "PARAM_NAMES",
    "PARAM_SPACE", "SCENES", "DataError", "Design", "Experiment", "FitConfig", "FitResult",
    "Model", "build_model", "compile_fn", "default_markers", "design", "fisher", "fit", "generate",
    "generate_lab", "load_design", "load_experiment", "load_lab", "load_params",
    "nominal_values", "params_config", "physical_params", "read_data", "residuals",
    "save_experiment", "sensitivities", "simulate", "synthetic_commands", "tilt_gravity",
    "validate_experiment",
]
