"""dqjax: dual-quaternion screw controllers and batched, differentiable robot-arm trials in JAX.

Modules:
    dqjax.dual         dual numbers and dual vectors (eqs. 2–10)
    dqjax.quat         rotation quaternions (w, x, y, z)
    dqjax.dq           unit dual quaternions: poses, screws, exp/log, ScLERP, error (eqs. 11–25)
    dqjax.kinematics   Panda (or any serial hinge chain) from MuJoCo: FK, Jacobians, damped solve
    dqjax.controllers  the paper's twist laws (eqs. 31, 33/34, 40, 46, 47) and their registry
    dqjax.plants       ideal and lagging joint plants, velocity saturation, joint limits
    dqjax.goals        goal sequences of section 4.4.3
    dqjax.trials       random, reproducible pose-to-pose trials and the paper's tasks
    dqjax.rollout      the batched closed loop (lax.scan) with metric accumulators
    dqjax.metrics      reference paths and deviations
    dqjax.results      result tables, summaries, Parquet (``evaluate``)
    dqjax.tuning       gradient-based gain tuning through the closed loop

Top level: ``panda()``, ``rollout(...)``, ``evaluate(...)`` and the most used names below.
"""

import types as _types

from dqjax import controllers, dq, dual, goals, kinematics, metrics, plants, quat, rollout, trials
from dqjax.controllers import CONTROLLERS, get_controller
from dqjax.kinematics import (
    Chain,
    chain_from_mujoco,
    damped_solve,
    forward_kinematics,
    geometric_jacobian,
    panda,
    sample_configurations,
    spatial_jacobian,
)
from dqjax.plants import get_plant
from dqjax.rollout import Rollout


class _CallableModule(_types.ModuleType):
    """``dqjax.rollout`` is both the module and, called, its function ``dqjax.rollout.rollout``."""

    def __call__(self, *args, **kwargs):
        return self.rollout(*args, **kwargs)


rollout.__class__ = _CallableModule

__all__ = [
    "CONTROLLERS",
    "Chain",
    "Rollout",
    "chain_from_mujoco",
    "controllers",
    "damped_solve",
    "dq",
    "dual",
    "evaluate",
    "forward_kinematics",
    "geometric_jacobian",
    "get_controller",
    "get_plant",
    "goals",
    "kinematics",
    "metrics",
    "panda",
    "plants",
    "quat",
    "results",
    "rollout",
    "sample_configurations",
    "spatial_jacobian",
    "trials",
    "tuning",
]
__version__ = "0.1.0"

_LAZY = {"results", "tuning", "sweep", "plotting", "config"}


def __getattr__(name):
    # pandas, pyarrow, optax and matplotlib are imported only when their modules are used.
    import importlib

    if name in _LAZY:
        return importlib.import_module(f"dqjax.{name}")
    if name == "evaluate":
        return importlib.import_module("dqjax.results").evaluate
    raise AttributeError(f"module 'dqjax' has no attribute {name!r}")
