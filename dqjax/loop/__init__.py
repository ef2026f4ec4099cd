"""The closed loop: one step, its accumulators, and the scans built on it (``docs/evaluator.md``).

- :mod:`dqjax.loop.step`: THE step (kinematics → goal → law → Jacobian conversion → damped solve
  → plant → metric sample) on structure-of-arrays state; :class:`StepConfig` (static) and
  :class:`StepParams` (traced).
- :mod:`dqjax.loop.accumulate`: the per-trial accumulators and their finish: one definition of
  every metric and of every term of the tuning objective.
- :mod:`dqjax.loop.rollout`: :func:`rollout` (the scan, recording, device split, gradients) and
  :func:`run_objective` (the same scan, differentiable, with the objective's terms).
- :mod:`dqjax.loop.objective`: :class:`Objective`, the weights of the tuning objective.
- :mod:`dqjax.loop.kernel`: the fused multi-step GPU kernel (Pallas, Triton) that
  ``rollout(kernel="pallas")`` runs instead of the scan of XLA fusions; :class:`Pallas` its
  options. :mod:`dqjax.loop.rows` evaluates the step with joint vectors as rows (for Triton).
"""

from dqjax.loop.accumulate import METRIC_NAMES, metric_names
from dqjax.loop.kernel import Pallas
from dqjax.loop.objective import TERMS, Objective
from dqjax.loop.rollout import TOLERANCE, Rollout, rollout, run_objective, split_plant_options
from dqjax.loop.step import StepConfig, StepParams, step

__all__ = [
    "METRIC_NAMES",
    "TERMS",
    "TOLERANCE",
    "Objective",
    "Pallas",
    "Rollout",
    "StepConfig",
    "StepParams",
    "metric_names",
    "rollout",
    "run_objective",
    "split_plant_options",
    "step",
]
