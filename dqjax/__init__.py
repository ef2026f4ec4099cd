"""dqjax: dual-quaternion screw controllers and batched, differentiable robot-arm trials in JAX.

Modules:
    dqjax.dual         dual numbers and dual vectors (eqs. 2–10)
    dqjax.quat         rotation quaternions (w, x, y, z)
    dqjax.dq           unit dual quaternions: poses, screws, exp/log, ScLERP, error (eqs. 11–25)
    dqjax.kinematics   the shipped arms (Panda, KUKA LWR 4, Barrett WAM) or any serial hinge chain
                       from MuJoCo: FK, Jacobians, damped solve
    dqjax.controllers  the paper's twist laws (eqs. 31, 33/34, 40, 46, 47) and their registry
    dqjax.plants       ideal and lagging joint plants, velocity saturation, joint limits
    dqjax.goals        goal sequences of section 4.4.3
    dqjax.trials       random, reproducible pose-to-pose trials and the paper's tasks
    dqjax.loop         the closed-loop step, its accumulators, rollouts and the tuning objective
    dqjax.defaults     default numbers (dt, damping, tolerances), each defined once
    dqjax.metrics      reference paths and deviations
    dqjax.results      result tables, summaries, Parquet (``evaluate``)
    dqjax.tuning       gradient-based gain tuning through the closed loop
    dqjax.rendering    pictures and videos of trials (MuJoCo's offscreen renderer)

Top level: ``panda()``, ``robot(name)`` (a shipped arm: ``dqjax.kinematics.ROBOTS``),
``rollout(...)`` (``dqjax.loop.rollout``), ``evaluate(...)``,
``render(...)`` (``dqjax.rendering.render``) and the
most used names below.
"""

import importlib.abc as _abc
import sys as _sys

from dqjax import (
    controllers,
    defaults,
    dq,
    dual,
    goals,
    kinematics,
    loop,
    metrics,
    plants,
    quat,
    trials,
)
from dqjax.controllers import CONTROLLERS, get_controller
from dqjax.kinematics import (
    Chain,
    chain_from_mujoco,
    damped_solve,
    forward_kinematics,
    geometric_jacobian,
    panda,
    robot,
    sample_configurations,
    spatial_jacobian,
)
from dqjax.loop import METRIC_NAMES, Rollout, metric_names, rollout
from dqjax.plants import get_plant


class _MovedModule(_abc.MetaPathFinder):
    """``import dqjax.rollout`` (a module until version 0.1) says where its contents went."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname == "dqjax.rollout":
            raise ImportError(
                "the module dqjax.rollout is now dqjax.loop (dqjax.rollout is the function "
                "dqjax.loop.rollout): use `from dqjax import rollout` or `from dqjax.loop import "
                "rollout, metric_names, Rollout`"
            )
        return None


if not any(isinstance(f, _MovedModule) for f in _sys.meta_path):
    _sys.meta_path.insert(0, _MovedModule())

__all__ = [
    "CONTROLLERS",
    "METRIC_NAMES",
    "Chain",
    "Rollout",
    "chain_from_mujoco",
    "controllers",
    "damped_solve",
    "defaults",
    "dq",
    "dual",
    "evaluate",
    "forward_kinematics",
    "geometric_jacobian",
    "get_controller",
    "get_plant",
    "goals",
    "kinematics",
    "loop",
    "metric_names",
    "metrics",
    "panda",
    "plants",
    "quat",
    "render",
    "rendering",
    "results",
    "robot",
    "rollout",
    "sample_configurations",
    "spatial_jacobian",
    "trials",
    "tuning",
]
__version__ = "0.1.0"

_LAZY = {"results", "tuning", "sweep", "plotting", "config", "rendering"}


def __getattr__(name):
    # pandas, pyarrow, optax and matplotlib are imported only when their modules are used.
    import importlib

    if name in _LAZY:
        return importlib.import_module(f"dqjax.{name}")
    if name == "evaluate":
        return importlib.import_module("dqjax.results").evaluate
    if name == "render":
        return importlib.import_module("dqjax.rendering").render
    raise AttributeError(f"module 'dqjax' has no attribute {name!r}")
