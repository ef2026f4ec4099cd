"""Shared code of the paper experiments: arguments, recorded rollouts, reference paths, output.

Every experiment module has ``main(argv) -> dict`` and accepts ``--out DIR`` (default
``runs/<name>``), ``--quick`` (tiny sizes, for the tests) and ``--no-progress``. Run one with
``python -m experiments.<name>`` from the repository root, or all with ``dqjax figures``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from dqjax import defaults, dq, metrics
from dqjax.controllers import gain_table
from dqjax.kinematics.solve import PAPER_SOLVE
from dqjax.loop import rollout

__all__ = [
    "parse_args",
    "Recorded",
    "record",
    "record_runs",
    "rollout_laws",
    "screw_path",
    "line_path",
    "write_json",
    "write_csv",
    "scalar_metrics",
]

DT = defaults.DT  # the paper's control period [s] (dqjax.defaults)


def parse_args(name: str, argv: Sequence[str] | None, description: str, extra=None):
    """Parse the common experiment options (``--out``, ``--quick``, ``--no-progress``)."""
    parser = argparse.ArgumentParser(prog=f"experiments.{name}", description=description)
    parser.add_argument("--out", default=f"runs/{name}", help="output folder")
    parser.add_argument("--quick", action="store_true", help="tiny sizes (smoke test)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    if extra is not None:
        extra(parser)
    args = parser.parse_args(argv)
    args.out = Path(args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    return args


def enable_x64() -> None:
    """The trajectory experiments run in float64 (a handful of trials; accuracy over speed)."""
    jax.config.update("jax_enable_x64", True)


@dataclass
class Recorded:
    """A recorded rollout as numpy arrays (batch axes first).

    ``t (T,)`` s, ``q (..., T, n)`` rad, ``pose (..., T, 8)``, ``p (..., T, 3)`` m,
    ``pos_err``/``rot_err``/``error_norm (..., T)`` (m, rad, ‖2 ln q̂_e‖) to the final goal,
    ``metrics`` the rollout's per-trial metrics.
    """

    t: np.ndarray
    q: np.ndarray
    pose: np.ndarray
    p: np.ndarray
    pos_err: np.ndarray
    rot_err: np.ndarray
    error_norm: np.ndarray
    metrics: dict[str, np.ndarray]

    def rows(self, index) -> Recorded:
        """The trials ``index`` (an integer, a slice or an index array into the batch axes)."""
        return Recorded(
            t=self.t,
            q=self.q[index],
            pose=self.pose[index],
            p=self.p[index],
            pos_err=self.pos_err[index],
            rot_err=self.rot_err[index],
            error_norm=self.error_norm[index],
            metrics={k: v[index] for k, v in self.metrics.items()},
        )


def record(
    chain,
    controller: str,
    gains: Mapping[str, Any],
    q0,
    goal,
    *,
    duration: float,
    samples: int = 400,
    dt: float = DT,
    plant: str = "ideal",
    plant_options: Mapping[str, Any] | None = None,
    solve=PAPER_SOLVE,
    **kwargs,
) -> Recorded:
    """Run :func:`dqjax.rollout` for ``duration`` seconds and record about ``samples`` points.

    The paper's experiments run the paper's loop: the ideal plant and the paper's solve (the
    spatial Jacobian with the constant damping ``z``, ``PAPER_SOLVE``), unless told otherwise.

    ``goal`` may be a goal sequence ``(..., K, 8)``; the errors are measured to its last goal.
    """
    steps = max(1, int(round(duration / dt)))
    every = max(1, steps // samples)
    steps = every * max(1, steps // every)
    res = rollout(
        chain,
        controller,
        dict(gains),
        q0,
        goal,
        plant=plant,
        plant_options=plant_options,
        dt=dt,
        steps=steps,
        record_every=every,
        solve=solve,
        **kwargs,
    )
    pose = jnp.asarray(res.pose)
    goal = jnp.asarray(goal, pose.dtype)
    final = goal[..., -1, :] if goal.ndim > jnp.asarray(q0).ndim else goal
    err = metrics.pose_errors(pose, final[..., None, :])
    return Recorded(
        t=np.asarray(res.t),
        q=np.asarray(res.q),
        pose=np.asarray(pose),
        p=np.asarray(dq.translation(pose)),
        pos_err=np.asarray(err.pos),
        rot_err=np.asarray(err.rot),
        error_norm=np.asarray(err.screw),
        metrics={k: np.asarray(v) for k, v in res.metrics.items()},
    )


def record_runs(
    chain, runs: Mapping[str, tuple[str, Mapping[str, float]]], q0, goal, **kwargs
) -> dict[str, Recorded]:
    """:func:`record` of several ``label: (controller, gains)`` runs from one trial ``q0 (n,)``,
    ``goal (8,)`` (or a goal sequence ``(K, 8)``), as one batch of rows with ``controller_index``:
    one compiled program for all of them instead of one per law. A row's numbers are those of its
    law run alone, to float rounding (tests/test_controllers_as_data.py).

    ``kwargs`` are :func:`record`'s (``duration``, ``samples``, ``plant``, ``solve``, ...). A gain
    that a run does not name takes its law's default, as in a run alone
    (:func:`dqjax.controllers.gain_table`; a gain its law does not read is ignored); a gain that
    no law of the batch reads is refused by the rollout.
    """
    q0, goal = jnp.asarray(q0), jnp.asarray(goal)
    if q0.ndim != 1:
        raise ValueError(f"record_runs takes one trial: q0 must be (n,), got shape {q0.shape}")
    labels = list(runs)
    laws = tuple(dict.fromkeys(ctrl for ctrl, _ in runs.values()))
    index = np.asarray([laws.index(runs[lb][0]) for lb in labels])
    defaults = gain_table(laws)
    names = dict.fromkeys([*defaults, *(k for _, g in runs.values() for k in g)])
    gains = {
        k: np.asarray(
            [
                runs[lb][1].get(k, defaults[k][i] if k in defaults else np.nan)
                for lb, i in zip(labels, index, strict=True)
            ]
        )  # fmt: skip
        for k in names
    }
    n_runs = len(labels)
    rec = record(
        chain,
        laws,
        {k: jnp.asarray(v, q0.dtype) for k, v in gains.items()},
        jnp.broadcast_to(q0, (n_runs, *q0.shape)),
        jnp.broadcast_to(goal, (n_runs, *goal.shape)),
        controller_index=index,
        **kwargs,
    )
    return {lb: rec.rows(i) for i, lb in enumerate(labels)}


def rollout_laws(chain, laws: Sequence, gains: Mapping[str, Any], q0, goal, **kwargs):
    """:func:`dqjax.rollout` of every law in ``laws`` on every trial of ``q0 (..., n)``,
    ``goal (..., 8)``, as one mixed batch (``controller_index``: one compiled program for all
    the laws; a row's numbers are those of its law run alone, to float rounding). The result's
    batch axes are ``(len(laws), ...)``; ``gains`` broadcast against them."""
    q0, goal = jnp.asarray(q0), jnp.asarray(goal)
    C = len(laws)
    return rollout(
        chain,
        tuple(laws),
        gains,
        jnp.broadcast_to(q0, (C, *q0.shape)),
        jnp.broadcast_to(goal, (C, *goal.shape)),
        controller_index=np.arange(C).reshape(C, *[1] * (q0.ndim - 1)),
        **kwargs,
    )


def screw_path(pose0, goal, n: int = 200) -> np.ndarray:
    """Flange positions ``(n, 3)`` along the ScLERP (screw motion) from ``pose0`` to ``goal``."""
    tau = jnp.linspace(0.0, 1.0, n, dtype=jnp.asarray(pose0).dtype)
    return np.asarray(dq.translation(dq.sclerp(jnp.asarray(pose0), jnp.asarray(goal), tau)))


def line_path(pose0, goal, n: int = 2) -> np.ndarray:
    """Flange positions ``(n, 3)`` on the straight segment from ``pose0`` to ``goal``."""
    p0 = np.asarray(dq.translation(jnp.asarray(pose0)))
    p1 = np.asarray(dq.translation(jnp.asarray(goal)))
    s = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - s) * p0 + s * p1


def screw_deviation_over_time(pose: np.ndarray, goal) -> np.ndarray:
    """``‖p(t) − p_ref(t)‖`` of a recorded ``pose (T, 8)`` from its screw reference (math.md §7)."""
    pose = jnp.asarray(pose)
    goal = jnp.asarray(goal, pose.dtype)
    err = metrics.pose_errors(pose, goal[None])
    ref = metrics.screw_reference(pose[:1], goal[None])
    return np.asarray(metrics.screw_deviation(ref, pose, err))


def scalar_metrics(m: Mapping[str, np.ndarray], index=()) -> dict[str, float]:
    """The metrics of one trial (``index`` into the batch) as plain floats/bools."""
    out = {}
    for k, v in m.items():
        x = np.asarray(v)[index]
        out[k] = bool(x) if x.dtype == bool else float(x)
    return out


def _jsonable(obj):
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def write_json(out: Path, name: str, obj) -> Path:
    path = Path(out) / name
    path.write_text(json.dumps(_jsonable(obj), indent=2) + "\n")
    return path


def write_csv(out: Path, name: str, frame: pd.DataFrame) -> Path:
    path = Path(out) / name
    frame.to_csv(path, index=False)
    return path
