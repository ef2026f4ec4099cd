"""The evaluator: trials × controllers × gain settings × plants -> one table, one summary.

    res = evaluate(chain, trials, controllers=("proportional", "decoupled"),
                   gains={"k_r": [1.0, 2.0], "k_t": 1.0}, plant="ideal", steps=2000)
    res.table     # one row per trial × controller × gain setting × plant (pandas DataFrame)
    res.summary   # one row per controller × gain setting × plant: medians with 95 % intervals,
                  # quartiles, success rates with Wilson intervals

``dqjax sweep`` (``dqjax.sweep``) is chunking, storage and resume around this same
:func:`evaluate`, so a sweep's table and summary are those of ``evaluate`` for the same settings
(a test checks it). The table's columns are listed once, in :data:`TABLE_COLUMNS` and
``docs/evaluator.md``; the summary is :func:`summarize`.

Success has one definition: ``converged`` and ``valid`` and not ``diverged``, over **all** trials
of a group — invalid (unreachable) and diverged trials are failures, counted in the denominator.
"""

from __future__ import annotations

import contextlib
import functools
import itertools
import math
import statistics
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from dqjax import defaults, dq
from dqjax._numerics import fusion_boundaries, in_blocks
from dqjax.controllers import CONTROLLERS, Controller, gain_table, get_controller
from dqjax.errors import InputError, InputTypeError
from dqjax.loop import metric_names, rollout, split_plant_options

__all__ = [
    "Results",
    "evaluate",
    "gain_settings",
    "summarize",
    "format_summary",
    "wilson_interval",
    "median_ci",
    "write_parquet",
    "read_parquet",
    "SUMMARY_METRICS",
    "GAIN_COLUMNS",
    "TABLE_COLUMNS",
]

GAIN_COLUMNS = tuple(dict.fromkeys(g for c in CONTROLLERS.values() for g in c.gain_names))
"""One table column per gain: the union of the registered controllers' gain names (a gain that a
row's controller does not read is NaN in that row)."""

SUMMARY_METRICS = (
    "t_converge",
    "final_pos_err",
    "final_rot_err",
    "final_err_norm",
    "max_dev_screw",
    "max_dev_line",
    "rms_dev_screw_motion",
    "rms_dev_line_motion",
    "max_dev_screw_rel_bulge",
    "max_dev_line_rel_bulge",
    "rms_dev_screw",
    "rms_dev_line",
    "rms_dev_screw_rel",
    "rms_dev_line_rel",
    "path_length",
    "joint_travel",
    "peak_omega",
    "peak_v",
    "screw_bulge",
)
"""Metrics summarised by :func:`summarize` (``t_converge`` over converged trials only; the
Kaplan–Meier time over all trials is computed separately). The horizon-free ones come first:
``max_dev_*``, ``rms_dev_*_motion`` and the deviations relative to the screw's bulge; the RMS
over the whole horizon (``rms_dev_screw``, ``rms_dev_line``) is kept as a labelled extra."""

DERIVED_COLUMNS = (
    "max_dev_screw_rel_bulge", "max_dev_line_rel_bulge", "sigma_min_final", "limit_margin_final",
    "failure",
)  # fmt: skip
"""Per-trial columns computed from a trial's metrics and descriptors, after the metrics."""

FAILURES = ("none", "unreachable", "diverged", "joint_limit", "singular", "timeout")
"""The values of the ``failure`` column (decided as :func:`failure_causes` says)."""
SINGULAR_SIGMA = 0.02
"""``σ_min(J_g)`` below which a trial that did not converge is said to have ended singular."""
LIMIT_MARGIN = 1e-3
"""rad: a trial that did not converge and ended this close to (or beyond) a joint limit ended at
the limit."""
CONFIG_COLUMNS = (
    "dt",
    "steps",
    "seed",
    "backend",
    "tol_pos",
    "tol_rot",
    "damping",
    "solve_frame",
    "damping_scheme",
    "epsilon",
    "lambda2_max",
)
DESCRIPTOR_COLUMNS = (
    "kind", "valid", "reason", "theta_0", "d_0", "dist_0", "axis_distance", "pitch", "screw_bulge",
)  # fmt: skip


def table_columns(
    n_joints: int = 7,
    plant_columns: Sequence[str] = ("plant_mode", "plant_tau"),
    info: Sequence[str] = (),
    goal_sequence: bool = False,
) -> list[str]:
    """The columns of an :func:`evaluate` table, in order (``docs/evaluator.md`` defines each):

    ``trial``, ``controller``, ``setting_index``, ``setting``, the gains (:data:`GAIN_COLUMNS`),
    ``plant`` and its ``plant_<option>`` columns, :data:`CONFIG_COLUMNS`, the trial descriptors
    (``kind``, ``valid``, ``reason``, ``q0_1`` … ``q0_n``, ``theta_0``, ``d_0``, ``dist_0``,
    ``trial_<info>``), then the metrics of :func:`dqjax.loop.metric_names`. A sweep adds ``chunk``.
    """
    return [
        "trial",
        "controller",
        "setting_index",
        "setting",
        *GAIN_COLUMNS,
        "plant",
        *plant_columns,
        *CONFIG_COLUMNS,
        "kind",
        "valid",
        "reason",
        *[f"q0_{i + 1}" for i in range(n_joints)],
        "theta_0",
        "d_0",
        "dist_0",
        "axis_distance",
        "pitch",
        "screw_bulge",
        *[f"trial_{k}" for k in info],
        *metric_names(n_joints, goal_sequence),
        *DERIVED_COLUMNS,
    ]


TABLE_COLUMNS = tuple(table_columns())
"""The columns of a Panda table with single goals on the ``"panda"`` plant
(:func:`table_columns`)."""


class Results(NamedTuple):
    """What :func:`evaluate` returns: the per-trial ``table`` and its per-group ``summary``."""

    table: pd.DataFrame
    summary: pd.DataFrame | None


# ----------------------------------------------------------------------------- gain settings


def _is_list(v) -> bool:
    return isinstance(v, (list, tuple)) or (isinstance(v, np.ndarray) and v.ndim == 1)


def _grid(spec: Mapping[str, Any]) -> list[dict[str, float]]:
    names = list(spec)
    values = [
        list(np.asarray(spec[n], float).ravel()) if _is_list(spec[n]) else [spec[n]] for n in names
    ]
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*values)]


def gain_settings(controller: str | Controller, gains=None) -> list[dict[str, float]]:
    """The gain settings a sweep runs for ``controller``, each a complete dict of floats.

    ``gains`` may be ``None`` (the controller's defaults), a dict (a grid: list values are
    expanded as a Cartesian product), a list of such dicts, or a dict keyed by controller name
    whose values are any of these. Names the controller does not read are dropped (so one grid
    over ``k_r, k_t, theta_mu, d_mu`` serves every law) and duplicates removed, order kept.
    """
    c = get_controller(controller)
    if (
        isinstance(gains, Mapping)
        and gains
        and all(
            isinstance(k, str) and k in _controller_names() and k not in c.gain_names for k in gains
        )
    ):
        gains = gains.get(c.name)
    if gains is None:
        specs: list[Mapping[str, Any]] = [{}]
    elif isinstance(gains, Mapping):
        specs = [gains]
    elif isinstance(gains, Sequence) and not isinstance(gains, str):
        specs = list(gains)
        for s in specs:
            if not isinstance(s, Mapping):
                raise InputTypeError(f"gains must be a dict or a list of dicts, got an item {s!r}")
    else:
        raise InputTypeError(f"gains must be None, a dict or a list of dicts, got {type(gains)}")
    out: list[dict[str, float]] = []
    for spec in specs:
        for setting in _grid(spec):
            full = {n: float(setting.get(n, c.default_gains[n])) for n in c.gain_names}
            for n, v in full.items():
                if not math.isfinite(v) or v < 0:
                    raise InputError(f"gain {n!r} of {c.name!r} must be finite and >= 0, got {v}")
            if full not in out:
                out.append(full)
    return out


def _controller_names() -> set[str]:
    return set(CONTROLLERS)


def _plant_specs(plant, plant_options) -> list[tuple[str, dict[str, Any]]]:
    if isinstance(plant, str):
        return [(plant, dict(plant_options or {}))]
    if plant_options:
        raise InputError("plant_options applies to a single plant name; pass (name, options) pairs")
    specs: list[tuple[str, dict[str, Any]]] = []
    for p in plant:
        if isinstance(p, str):
            specs.append((p, {}))
        elif isinstance(p, Sequence) and len(p) == 2 and isinstance(p[0], str):
            specs.append((p[0], dict(p[1] or {})))
        else:
            raise InputTypeError(
                f"plant must be a name, or a list of names or (name, options) pairs; got {p!r}"
            )
    return specs


def _plant_columns(model, name: str, options: Mapping[str, Any]) -> dict[str, Any]:
    plant, params = split_plant_options(model, name, dict(options))
    cols = {f"plant_{k}": v for k, v in plant.options}
    cols.update({f"plant_{k}": float(v) for k, v in params.items()})
    return cols


# ----------------------------------------------------------------------------- evaluation


def _descriptors(model, trials, dtype, block: int | None = None) -> dict[str, np.ndarray]:
    """The per-trial descriptor columns. The geometry (initial error screw, distance, axis
    distance, pitch, bulge) is one jitted program run on blocks of ``block`` trials (default:
    all at once; ``dqjax._numerics.in_blocks``), so a sweep's chunks share one compilation."""
    q0 = np.asarray(trials.q0, dtype)
    goal = np.asarray(trials.goal, dtype)
    goal_final = goal[..., -1, :] if goal.ndim == 3 else goal
    n = q0.shape[0]
    geometry = in_blocks(functools.partial(_trial_geometry, model), block or n, q0, goal_final)
    cols: dict[str, np.ndarray] = {
        "kind": _constant(n, str(getattr(trials, "kind", ""))),
        "valid": np.asarray(getattr(trials, "valid", np.ones(n, bool)), bool),
        "reason": np.asarray(getattr(trials, "reason", np.zeros(n, np.int32)), np.int32),
    }
    for i in range(q0.shape[-1]):
        cols[f"q0_{i + 1}"] = q0[:, i]
    cols.update({k: geometry[k] for k in DESCRIPTOR_GEOMETRY})
    for k, v in dict(getattr(trials, "info", {}) or {}).items():
        v = np.asarray(v)
        if v.shape == (n,):
            cols[f"trial_{k}"] = v
    return cols


DESCRIPTOR_GEOMETRY = ("theta_0", "d_0", "dist_0", "axis_distance", "pitch", "screw_bulge")


@functools.partial(jax.jit, static_argnums=(0,))
@fusion_boundaries(True, accelerator=True)  # once per chunk: a faster GPU compile matters more
def _trial_geometry(model, q0, goal_final) -> dict:
    """The initial error screw ``q̂_d ∘ q̂_0*`` of the trials and its geometry
    (:func:`_screw_descriptors`). Traced with fusion boundaries on accelerators too, as the
    sampler's IK (``dqjax.trials._ik_loop``): XLA:GPU's fusion pass is most of a GPU compile."""
    from dqjax.kinematics import forward_kinematics  # noqa: PLC0415

    pose0 = forward_kinematics(model, q0)
    sp = dq.screw_parameters(dq.error(goal_final, pose0))
    dist = jnp.linalg.norm(dq.translation(goal_final) - dq.translation(pose0), axis=-1)
    return {"theta_0": sp.theta, "d_0": sp.d, "dist_0": dist,
            **_screw_descriptors(pose0, goal_final, sp)}  # fmt: skip


BULGE_SAMPLES = 64
"""Points of the screw reference at which its bulge from the chord is measured."""


def _screw_descriptors(pose0, goal_final, sp) -> dict:
    """Per trial, of the initial error screw ``q̂_d ∘ q̂_0*`` (math.md §7):

    - ``axis_distance``: distance of the screw axis from the start flange position (m; 0 for a
      pure translation, whose axis is any line along it);
    - ``pitch``: ``d_0/θ_0`` (m/rad; NaN for a pure translation, whose pitch is infinite);
    - ``screw_bulge``: the largest distance of the screw reference path from the straight chord
      start → goal (m), from :data:`BULGE_SAMPLES` points of the path: how far apart the
      coupled and the decoupled laws' ideal paths are.
    """
    from dqjax import metrics  # noqa: PLC0415

    p0 = dq.translation(pose0)
    c = jnp.cross(sp.l, sp.m)  # the axis point closest to the base origin (unit ℓ)
    w = p0 - c
    perp = w - jnp.sum(w * sp.l, axis=-1, keepdims=True) * sp.l
    rotating = sp.theta > 1e-9
    axis_distance = jnp.where(rotating, jnp.linalg.norm(perp, axis=-1), 0.0)
    pitch = jnp.where(rotating, sp.d / jnp.where(rotating, sp.theta, 1.0), jnp.nan)
    xi0 = dq.log(dq.error(goal_final, pose0))
    tau = jnp.linspace(0.0, 1.0, BULGE_SAMPLES + 1, dtype=xi0.dtype)[:, None, None]
    path = dq.translation(dq.multiply(dq.exp(tau * xi0), pose0))  # (S + 1, N, 3)
    line = metrics.line_reference(p0, dq.translation(goal_final))
    bulge = jnp.max(metrics.line_deviation(line, path), axis=0)
    return {"axis_distance": axis_distance, "pitch": pitch, "screw_bulge": bulge}


def _strings(values, codes) -> pd.Series:
    """The string column ``values[codes]``, built by pandas' own take: a numpy array of Python
    strings converted to pandas' string dtype cost ≈ 0.9 s a million rows per column (most of a
    million-goal sweep's table time), the take ≈ 0.05 s."""
    return pd.Series(list(values), dtype="str").take(np.asarray(codes)).reset_index(drop=True)


def _constant(n: int, value):
    """A column of ``n`` copies of ``value`` (a string column through :func:`_strings`)."""
    if isinstance(value, str):
        return _strings([value], np.zeros(n, np.intp))
    return np.full(n, value)


def _per_bulge(table: pd.DataFrame) -> pd.DataFrame:
    """``max_dev_screw_rel_bulge``, ``max_dev_line_rel_bulge``: the largest deviations divided
    by the trial's ``screw_bulge`` (0 where the bulge is under 1 µm: screw and line coincide)."""
    bulge = table["screw_bulge"].to_numpy(float)
    has = bulge > 1e-6
    safe = np.where(has, bulge, 1.0)
    for name in ("max_dev_screw", "max_dev_line"):
        table[f"{name}_rel_bulge"] = np.where(has, table[name].to_numpy(float) / safe, 0.0)
    return table


def failure_causes(model, table: pd.DataFrame, block: int | None = None) -> pd.DataFrame:
    """Add ``sigma_min_final``, ``limit_margin_final`` and ``failure`` to a table, decided from
    recorded facts of each trial, in this order (the first that applies):

    1. ``unreachable``: the sampler's reachability check failed (``valid`` false);
    2. ``diverged``: the trial was flagged diverged;
    3. ``none``: it converged (reached the tolerance and held it at the end);
    4. ``joint_limit``: it ended within :data:`LIMIT_MARGIN` of a joint limit, or beyond one
       (``limit_margin_final = min_i min(q_i − lower_i, upper_i − q_i)`` at the end, rad);
    5. ``singular``: it ended where the smallest singular value of the geometric Jacobian
       ``sigma_min_final`` is below :data:`SINGULAR_SIGMA` (e.g. the Panda's stretched elbow,
       q4 ≈ −0.47 rad with its offsets, σ_min ≈ 1e-3);
    6. ``timeout``: none of these: it was still on its way at the horizon.

    The Jacobians are computed in blocks of ``block`` rows (default: all at once), so that the
    chunks of a sweep share one compiled program.
    """
    n = int(model.n_joints)
    q = table[[f"final_q_{i + 1}" for i in range(n)]].to_numpy(float)
    finite = np.all(np.isfinite(q), axis=-1)  # a diverged trial may have none
    q_safe = np.where(finite[:, None], q, 0.0)
    sigma = _sigma_min(model, q_safe, block or len(q)) if len(q) else np.zeros(0)
    lower, upper = np.asarray(model.lower, float), np.asarray(model.upper, float)
    margin = np.min(np.minimum(q_safe - lower, upper - q_safe), axis=-1) if len(q) else np.zeros(0)
    sigma, margin = np.where(finite, sigma, np.nan), np.where(finite, margin, np.nan)
    valid = table["valid"].to_numpy(bool) if "valid" in table else np.ones(len(table), bool)
    diverged = table["diverged"].to_numpy(bool)
    converged = table["converged"].to_numpy(bool)
    causes = [*FAILURES[1:3], "none", "joint_limit", "singular", "timeout"]
    code = np.select(
        [~valid, diverged, converged, margin <= LIMIT_MARGIN, sigma < SINGULAR_SIGMA],
        range(5),
        5,
    )
    cause = _strings(causes, code).set_axis(table.index)
    return table.assign(sigma_min_final=sigma, limit_margin_final=margin, failure=cause)


def _sigma_min(model, q: np.ndarray, block: int) -> np.ndarray:
    """``σ_min(J_g(q))`` of joint rows ``q (N, n)``, in blocks of ``block`` rows (one compiled
    shape). The singular values are computed on an accelerator where there is one: numpy's SVD
    takes ≈ 3 µs a row on the host (half a minute for a million-goal sweep of 9 settings),
    while on a CPU it beats XLA's (≈ 30 % faster, and no compilation)."""
    from dqjax.kinematics import geometric_jacobian  # noqa: PLC0415

    q = np.asarray(q, jnp.result_type(float))
    if jax.default_backend() != "cpu":
        return in_blocks(functools.partial(_sigma_min_program, model), block, q)
    J = in_blocks(lambda x: geometric_jacobian(model, x), block, q)
    return np.linalg.svd(np.asarray(J, float), compute_uv=False)[..., -1]


@functools.partial(jax.jit, static_argnums=(0,))
@fusion_boundaries(True, accelerator=True)  # as _trial_geometry
def _sigma_min_program(model, q):
    from dqjax.kinematics import geometric_jacobian  # noqa: PLC0415

    return jnp.linalg.svd(geometric_jacobian(model, q), compute_uv=False)[..., -1]


def _as_trials(model, trials, seed):
    if isinstance(trials, (int, np.integer)) and not isinstance(trials, bool):
        from dqjax import trials as trials_mod

        return trials_mod.configuration_goals(model, jax.random.PRNGKey(seed), int(trials))
    for attr in ("q0", "goal"):
        if not hasattr(trials, attr):
            raise InputTypeError(
                f"trials must be a dqjax.trials.Trials (with q0 and goal) or a number of trials, "
                f"got {type(trials).__name__}"
            )
    return trials


def setting_label(gains: Mapping[str, float]) -> str:
    """A short label of a gain setting, e.g. ``"k_r=1 k_t=1"``."""
    return " ".join(f"{k}={float(v):g}" for k, v in gains.items())


def _chunk_metrics(
    model, laws, rows, q0, goal, run_kwargs, compile_only: bool = False
) -> dict[str, np.ndarray] | None:
    """Metrics of one batch's rollout as numpy arrays: ``rows`` holds the batch's per-row gains,
    law index and plant parameters (:func:`_run_chunks`); ``run_kwargs["plant"]`` is the plant's
    ``(name, static options)`` (picklable, for worker processes; the rollout builds the same
    plant from them). ``compile_only``: compile, return ``None``."""
    gains, law, plant_params = rows
    kwargs = dict(run_kwargs)
    name, static = kwargs.pop("plant")
    res = rollout(
        model, laws, gains, q0, goal, controller_index=law if len(laws) > 1 else None,
        plant=name, plant_options={**static, **plant_params}, compile_only=compile_only,
        **kwargs,
    )  # fmt: skip
    if res is None:
        return None
    return {k: np.asarray(v) for k, v in res.metrics.items()}


# The worker side (dqjax.parallel.CoreWorkers): the model arrives once, at start.
_WORKER_MODEL: list = []


def _worker_init(model) -> None:
    _WORKER_MODEL[:] = [model]


def _worker_chunk_metrics(*args) -> dict[str, np.ndarray] | None:
    return _chunk_metrics(_WORKER_MODEL[0], *args)


def _row_gains(gains: Mapping[str, float], union: Mapping[str, np.ndarray], law: int):
    """A setting's gains completed with the defaults (for law ``law``) of every other gain of
    the batch's laws (``dqjax.controllers.gain_table``)."""
    return {name: float(gains.get(name, defaults_[law])) for name, defaults_ in union.items()}


class _Setting(NamedTuple):
    """One row group of a compiled batch: a law (index into the batch's laws), its complete
    gains (every gain of the batch's laws: the law's own, the others' defaults) and the plant's
    numeric parameters."""

    law: int
    gains: dict[str, float]
    plant_params: dict[str, float]


def _run_chunks(
    model, laws, settings, q0, goal, size, run_kwargs, progress, pool=None, compile_only=False
) -> dict[str, np.ndarray] | None:
    """Run every (setting, trial) pair in batches of ``size`` rows (the last one padded with its
    last row, so every batch has one shape); returns metrics as ``(S·N,)`` arrays.

    Every setting of the batch's laws and plant parameters shares one compiled program: the law
    index, the gains and the plant's numbers are per-row data (``dqjax.rollout`` with several
    controllers). With ``pool`` (a :class:`dqjax.parallel.CoreWorkers` holding ``model``) the
    batches run in its worker processes, as they become free."""
    n = q0.shape[0]
    total = len(settings) * n
    per_row = {
        "law": np.repeat(np.asarray([s.law for s in settings], np.int32), n),
        "gains": {
            name: np.repeat(np.asarray([s.gains[name] for s in settings], float), n)
            for name in settings[0].gains
        },
        "plant": {
            name: np.repeat(np.asarray([s.plant_params[name] for s in settings], float), n)
            for name in settings[0].plant_params
        },
    }
    trial_rows = np.tile(np.arange(n), len(settings))
    dtype = q0.dtype
    starts = list(range(0, total, size))
    bar = None
    if progress:
        from dqjax._progress import progress_bar

        bar = progress_bar(total=len(starts), desc="rollouts", leave=False)

    def task(a):
        b = min(a + size, total)
        idx = np.arange(a, a + size)
        idx = np.where(idx < b, idx, b - 1)  # pad the last batch with its last row: no recompile
        rows = trial_rows[idx]
        batch = (
            {k: np.asarray(v[idx], dtype) for k, v in per_row["gains"].items()},
            per_row["law"][idx],
            {k: np.asarray(v[idx], dtype) for k, v in per_row["plant"].items()},
        )
        return (laws, batch, q0[rows], goal[rows], run_kwargs)  # numpy, gathered on the host

    if compile_only:  # every batch has the first one's shapes
        laws_, rows_, q0_, goal_, kw_ = task(starts[0])
        return _chunk_metrics(model, laws_, rows_, q0_, goal_, kw_, compile_only=True)
    done: dict[int, dict[str, np.ndarray]] = {}
    if pool is None:
        results = ((i, _chunk_metrics(model, *task(a))) for i, a in enumerate(starts))
    else:
        results = pool.imap_unordered(_worker_chunk_metrics, [task(a) for a in starts])
    for i, metrics in results:
        assert metrics is not None  # computed (not compile-only)
        done[i] = {k: v[: min(starts[i] + size, total) - starts[i]] for k, v in metrics.items()}
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return {k: np.concatenate([done[i][k] for i in range(len(starts))]) for k in done[0]}


def _plant_groups(model, plants_) -> list[tuple[Any, list[int], list[dict[str, float]]]]:
    """The plant specifications grouped by structure: ``(plant, spec indices, numeric
    parameters of each)``. Plants that differ only in numbers (the lag's ``tau``) are one
    compiled plant with per-row parameters; their name, flags and mode decide the program."""
    groups: list[tuple[Any, list[int], list[dict[str, float]]]] = []
    for j, (name, options) in enumerate(plants_):
        plant, params = split_plant_options(model, name, dict(options))
        numbers = {k: float(v) for k, v in params.items()}
        for p, members, values in groups:
            if p == plant:
                members.append(j)
                values.append(numbers)
                break
        else:
            groups.append((plant, [j], [numbers]))
    return groups


def _settings_list(controllers, gains, settings) -> list[tuple[Controller, dict[str, float]]]:
    """The (controller, complete gains) pairs of an evaluation, in table order."""
    if settings is not None:
        if gains is not None:
            raise InputError("evaluate: give either gains (a grid) or settings (explicit pairs)")
        out: list[tuple[Controller, dict[str, float]]] = []
        for item in settings:
            if not (isinstance(item, Sequence) and len(item) == 2):
                raise InputTypeError(f"settings must be (controller, gains) pairs, got {item!r}")
            c = get_controller(item[0])
            out.extend((c, g) for g in gain_settings(c, [dict(item[1])]))
        if not out:
            raise InputError("settings: expected at least one (controller, gains) pair")
        return out
    if isinstance(controllers, (str, Controller)):
        controllers = (controllers,)
    ctrls = [get_controller(c) for c in controllers]
    if not ctrls:
        raise InputError("controllers: expected at least one controller")
    return [(c, g) for c in ctrls for g in gain_settings(c, gains)]


def evaluate(
    model,
    trials,
    controllers: Sequence[str | Controller] = ("proportional", "decoupled"),
    gains=None,
    *,
    settings: Sequence[tuple[str | Controller, Mapping[str, float]]] | None = None,
    plant="panda",
    plant_options: Mapping[str, Any] | None = None,
    dt: float = defaults.DT,
    steps: int = 2000,
    chunk_size: int = 4096,
    pad: bool = False,
    seed: int | None = None,
    tolerance: tuple[float, float] = defaults.TOLERANCE,
    damping: float = defaults.DAMPING,
    backend: str = "dq",
    goal_tolerance: float | None = None,
    by: Sequence[str] | None = None,
    progress: bool = False,
    workers: int = 1,
    trial_offset: int = 0,
    summary: bool = True,
    solve=None,
    devices=None,
    compile_only: bool = False,
    fusion_boundaries: bool | str = True,
) -> Results | None:
    """Run ``trials`` for every controller × gain setting × plant and tabulate the metrics.

    Args:
        model: the kinematic chain.
        trials: a ``dqjax.trials.Trials`` (``q0 (N, n)``, ``goal (N, 8)`` or ``(N, K, 8)``,
            ``valid``...), or a number ``N`` of trials drawn with
            ``dqjax.trials.configuration_goals(model, PRNGKey(seed), N)``.
        controllers: names (or ``Controller`` objects).
        gains: see :func:`gain_settings` (``None``: defaults; dict: grid; list of dicts; or a dict
            keyed by controller name).
        settings: instead of ``controllers`` × ``gains``, explicit ``(controller, gains)`` pairs
            (missing gains take the controller's defaults), in table order.
        plant: a plant name, or a list of names / ``(name, options)`` pairs.
        plant_options: options of a single named plant (e.g. ``{"tau": 0.02}``).
        dt, steps, tolerance, damping, backend, goal_tolerance, solve, fusion_boundaries: as
            for :func:`dqjax.rollout` (``plant`` default ``"panda"``, ``solve`` default the
            flange frame with variable damping; ``fusion_boundaries`` speed only).
        chunk_size: rows (trial × setting × plant) per compiled batch; the last batch is padded.
            Every controller, gain setting and plant parameter of one plant structure runs in
            the same batches (per-row data of one program), so one compilation per plant
            structure serves the whole evaluation.
        pad: pad every batch to exactly ``chunk_size`` rows, even when there are fewer (so that
            repeated calls with fewer trials, such as a sweep's last chunk, reuse the program).
        seed: recorded in the ``seed`` column (and used to draw the trials when ``trials`` is a
            number; default 0). ``-1`` in the table when unknown.
        by: grouping of the summary (default: every configuration column).
        progress: show a progress bar over batches.
        workers: worker processes on CPU, one pinned per core (:class:`dqjax.parallel.CoreWorkers`;
            ``0``: one per available core on CPU, none on GPU); ``1`` (default) runs every batch
            in this process. Each worker compiles its own rollouts (seconds per controller and
            plant), so they pay for large evaluations; the model and the controllers travel by
            pickle, so a ``Controller`` must be importable by name (not defined in a notebook).
            The numbers do not depend on it.
        trial_offset: added to the ``trial`` column (a sweep's chunk starting at that trial).
        summary: compute the summary (``False``: ``Results.summary`` is ``None``).
        devices: the local devices each batch's trials are sharded over (``None``/``"all"``:
            every local device; a number ``N``: the first ``N``; see :func:`dqjax.rollout`).
            Speed only. Worker processes (``workers > 1``) use one device each.
        compile_only: compile the programs of this evaluation (rollouts, trial descriptors,
            failure causes) into JAX's caches without running the rollouts, and return ``None``:
            a later evaluation of the same sizes then compiles nothing (``dqjax sweep`` does
            this while it samples its trials).

    Returns:
        :class:`Results` ``(table, summary)``; the table's columns are :func:`table_columns`.
    """
    if not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
        raise InputError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    from dqjax.loop.rollout import as_fusion_boundaries, as_solve  # noqa: PLC0415

    solve = as_solve(solve)
    as_fusion_boundaries(fusion_boundaries)  # checked before any work
    trials = _as_trials(model, trials, 0 if seed is None else seed)
    # numpy on the host: batches are gathered from it without a program per batch shape
    q0 = np.asarray(trials.q0)
    if not np.issubdtype(q0.dtype, np.floating):
        q0 = q0.astype(jnp.result_type(float))
    goal = np.asarray(trials.goal, q0.dtype)
    n = q0.shape[0]
    pairs = _settings_list(controllers, gains, settings)
    plants_ = _plant_specs(plant, plant_options)
    plant_cols = [_plant_columns(model, name, opts) for name, opts in plants_]
    plant_names: list[str] = []
    for pc in plant_cols:
        plant_names += [k for k in pc if k not in plant_names]
    # With ``pad`` every program of the evaluation runs on one shape: rollouts on ``chunk_size``
    # rows, the trial descriptors on the trials those rows hold, the failure causes' Jacobians on
    # ``chunk_size`` table rows (a sweep's chunks, its last one included, then compile once).
    trial_block = max(1, int(chunk_size) // (len(pairs) * len(plants_))) if pad else None
    # compile_only: the programs' compilations, independent of each other, run side by side
    # where there are the cores (dqjax.parallel.run_concurrently)
    compile_jobs: list[Callable[[], Any]] = []
    if compile_only:
        compile_jobs.append(functools.partial(_descriptors, model, trials, q0.dtype, trial_block))
        desc = {}
    else:
        desc = _descriptors(model, trials, q0.dtype, trial_block)
    seed_value = -1 if seed is None else int(seed)
    # compile_only compiles in this process: no worker processes to start and stop
    pool = None if compile_only else _worker_pool(workers, model, q0.dtype)
    # One compiled program per plant structure: every controller, gain setting and plant
    # parameter of it is per-row data of the same batches.
    laws = tuple(dict.fromkeys(c for c, _ in pairs))
    law_of = {c: i for i, c in enumerate(laws)}
    union = gain_table(laws)
    frames: list[pd.DataFrame] = []
    metrics_of: dict[tuple[int, int], dict[str, np.ndarray]] = {}
    run_kwargs = dict(
        dt=dt,
        steps=steps,
        tolerance=tolerance,
        damping=damping,
        backend=backend,
        goal_tolerance=goal_tolerance,
        solve=solve,
        fusion_boundaries=fusion_boundaries,
    )
    if pool is None:
        run_kwargs["devices"] = devices
    groups = _plant_groups(model, plants_)
    with pool if pool is not None else contextlib.nullcontext():  # stops the workers
        for plant_obj, members, numbers in groups:
            keys = [(j, i) for j in members for i in range(len(pairs))]
            rows = [
                _Setting(
                    law=law_of[pairs[i][0]],
                    gains=_row_gains(pairs[i][1], union, law_of[pairs[i][0]]),
                    plant_params=numbers[members.index(j)],
                )
                for j, i in keys
            ]  # fmt: skip
            size = int(chunk_size) if pad else min(int(chunk_size), len(rows) * n)
            kw = dict(run_kwargs, plant=(plant_obj.name, dict(plant_obj.options)))
            if compile_only:
                compile_jobs.append(
                    functools.partial(_run_chunks, model, laws, rows, q0, goal, size, kw, False,
                                      None, compile_only=True)
                )  # fmt: skip
                continue
            m = _run_chunks(model, laws, rows, q0, goal, size, kw, progress, pool)
            assert m is not None  # computed (not compile-only)
            for r, key in enumerate(keys):
                metrics_of[key] = {k: v[r * n : (r + 1) * n] for k, v in m.items()}
    if compile_only:  # and the failure causes' Jacobians, on their block's shape
        block = int(chunk_size) if pad else n * len(pairs) * len(plants_)
        q_any = np.zeros((1, int(model.n_joints)))
        compile_jobs.append(functools.partial(_sigma_min, model, q_any, block))
        from dqjax.parallel import run_concurrently  # noqa: PLC0415

        run_concurrently(compile_jobs)
        return None
    for j, ((pname, _), pcols) in enumerate(zip(plants_, plant_cols, strict=True)):
        for i, (c, g) in enumerate(pairs):
            cols: dict[str, Any] = {
                "trial": np.arange(n) + int(trial_offset),
                "controller": _constant(n, c.name),
                "setting_index": _constant(n, i),
                "setting": _constant(n, setting_label(g)),
            }
            for name in GAIN_COLUMNS:
                cols[name] = _constant(n, float(g[name]) if name in g else np.nan)
            cols["plant"] = _constant(n, pname)
            for k in plant_names:
                v = pcols.get(k, _missing_like(next(pc[k] for pc in plant_cols if k in pc)))
                cols[k] = _constant(n, v)
            cols.update(
                dt=_constant(n, float(dt)),
                steps=_constant(n, int(steps)),
                seed=_constant(n, seed_value),
                backend=_constant(n, backend),
                tol_pos=_constant(n, float(tolerance[0])),
                tol_rot=_constant(n, float(tolerance[1])),
                damping=_constant(n, float(damping)),
                solve_frame=_constant(n, solve.frame),
                damping_scheme=_constant(n, solve.damping),
                epsilon=_constant(n, float(solve.epsilon)),
                lambda2_max=_constant(n, float(solve.lambda2_max)),
            )
            cols.update(desc)
            cols.update(metrics_of[j, i])
            frames.append(pd.DataFrame(cols))
    table = _per_bulge(pd.concat(frames, ignore_index=True))
    # a plant's own metrics (the "mjx" plant's torques) stay NaN in other plants' rows
    own = {name for plant_obj, _, _ in groups for name in plant_obj.metric_names}  # fmt: skip
    table = _nan_free(failure_causes(model, table, int(chunk_size) if pad else None), own)
    return Results(table=table, summary=summarize(table, by=by) if summary else None)


def _worker_pool(workers, model, dtype):
    """The worker processes of an evaluation (``None``: this process)."""
    if not isinstance(workers, (int, np.integer)) or workers < 0:
        raise InputError(f"workers must be a non-negative integer, got {workers!r}")
    from dqjax.parallel import CoreWorkers, available_cores  # noqa: PLC0415

    on_cpu = jax.default_backend() == "cpu"
    if workers == 0:
        workers = len(available_cores()) if on_cpu else 1
    if workers > 1 and not on_cpu:
        raise InputError("workers: worker processes run on the CPU; use workers=1 on a GPU")
    if workers <= 1:
        return None
    return CoreWorkers(
        workers, initializer=_worker_init, initargs=(model,), x64=dtype == jnp.float64
    )


def _missing_like(v):
    if isinstance(v, (bool, np.bool_)):
        return False
    if isinstance(v, str):
        return ""
    return 0.0


def _nan_free(table: pd.DataFrame, plant_metrics=frozenset()) -> pd.DataFrame:
    """Non-finite metric and descriptor values (only a trial with a non-finite start or goal,
    flagged ``diverged``/invalid, has them) written as 0; the gain columns keep their NaN (gain
    not read by the row's controller), ``pitch`` its NaN (a pure translation), and a plant's own
    metrics (``plant_metrics``) theirs in the rows of plants that have none (not "zero torque")."""
    for col in table.columns:
        if col in GAIN_COLUMNS or col == "pitch" or col in plant_metrics:
            continue
        if pd.api.types.is_float_dtype(table[col]):
            values = table[col].to_numpy()
            if not np.all(np.isfinite(values)):
                table[col] = np.where(np.isfinite(values), values, 0.0)
    return table


# ----------------------------------------------------------------------------- summaries


def _z(confidence: float) -> float:
    if not 0 < confidence < 1:
        raise InputError(f"confidence must be in (0, 1), got {confidence}")
    return statistics.NormalDist().inv_cdf(0.5 + confidence / 2)


def wilson_interval(successes, n, confidence: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval of a binomial proportion ``successes/n``.

    ``n = 0`` gives ``[0, 1]``: no trial, no information (the summary's rate is then NaN).
    Array arguments broadcast.
    """
    successes = np.asarray(successes, float)
    n = np.asarray(n, float)
    z = _z(confidence)
    safe_n = np.where(n > 0, n, 1.0)
    p = successes / safe_n
    denom = 1 + z * z / safe_n
    centre = (p + z * z / (2 * safe_n)) / denom
    half = z * np.sqrt(p * (1 - p) / safe_n + z * z / (4 * safe_n * safe_n)) / denom
    # The interval contains p̂ exactly (rounding could put an end a few ulp past it at p̂ = 0, 1).
    lo = np.where(n > 0, np.clip(np.minimum(centre - half, p), 0.0, 1.0), 0.0)
    hi = np.where(n > 0, np.clip(np.maximum(centre + half, p), 0.0, 1.0), 1.0)
    return lo, hi


def median_ci(x, confidence: float = 0.95) -> tuple[float, float, float]:
    """Median and its distribution-free interval at ``confidence`` (order statistics at the
    normal approximation of the binomial ranks ``n/2 ∓ z √n / 2``); NaN for no finite value."""
    x = np.asarray(x, float)
    return _median_ci_sorted(np.sort(x[np.isfinite(x)]), confidence)


def _median_ci_sorted(x: np.ndarray, confidence: float) -> tuple[float, float, float]:
    """:func:`median_ci` of finite values ``x`` already sorted."""
    n = len(x)
    if n == 0:
        return (math.nan, math.nan, math.nan)
    z = _z(confidence)
    lo = int(math.floor(n / 2 - z * math.sqrt(n) / 2))
    hi = int(math.ceil(n / 2 + z * math.sqrt(n) / 2))
    # np.median's value: the middle one, or the mean of the two middle ones
    median = float(x[n // 2]) if n % 2 else float((x[n // 2 - 1] + x[n // 2]) / 2)
    return (median, float(x[max(lo, 0)]), float(x[min(hi, n - 1)]))


def _sorted_quantile(x: np.ndarray, q: float) -> float:
    """``np.quantile(x, q)`` (its default, linear interpolation between order statistics, with
    numpy's rounding: bit for bit where ``(n − 1) q`` is exact, as for the quartiles) of ``x``
    already sorted, without the partition ``np.quantile`` does again: the summary sorts each
    metric once for its median, interval and quartiles."""
    h = (len(x) - 1) * q
    i = int(math.floor(h))
    a, b, t = x[i], x[min(i + 1, len(x) - 1)], h - i
    # numpy's lerp: from the nearer end, so that t = 1 gives b exactly
    return float(b - (b - a) * (1 - t) if t >= 0.5 else a + (b - a) * t)


def kaplan_meier(
    time, event, confidence: float = 0.95
) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """Kaplan–Meier estimate of the survival ``S(t)`` (here: the fraction of trials not yet
    converged) from right-censored times: ``time`` per trial, ``event`` True where it was
    observed (converged at ``time``), False where censored (not converged by ``time``, e.g. the
    horizon).

    Returns ``(t, S, (S_lo, S_hi))``: the step function's times, its values just after each time
    and the pointwise interval at ``confidence`` (log-log transform of Greenwood's variance), from
    ``scipy.stats.ecdf`` — a maintained implementation, so no estimator of our own to get wrong.
    ``t`` is empty when there are no trials.
    """
    from scipy import stats  # noqa: PLC0415

    time = np.asarray(time, float)
    event = np.asarray(event, bool)
    if time.size == 0:
        empty = np.zeros(0)
        return empty, empty, (empty, empty)
    if not event.any():  # nothing observed: S = 1 up to the last censoring time
        t = np.asarray([time.max()])
        return t, np.ones(1), (np.ones(1), np.ones(1))
    data = stats.CensoredData(uncensored=time[event], right=time[~event])
    sf = stats.ecdf(data).sf
    with warnings.catch_warnings():  # undefined (NaN) where S is 0 or 1: the band is [0, 1] there
        warnings.simplefilter("ignore", RuntimeWarning)
        ci = sf.confidence_interval(confidence, method="log-log")
    low = np.nan_to_num(ci.low.probabilities, nan=0.0)
    high = np.nan_to_num(ci.high.probabilities, nan=1.0)
    return sf.quantiles, sf.probabilities, (low, high)


def km_median(time, event, confidence: float = 0.95) -> tuple[float, float, float]:
    """The Kaplan–Meier median time with its interval (Brookmeyer–Crowley: the times where the
    pointwise band crosses 1/2); ``inf`` where the curve (or a band) never falls to 1/2 within
    the observed times — "more than half have not converged by the horizon", not a missing
    value."""
    t, s, (lo, hi) = kaplan_meier(time, event, confidence)

    def first_below_half(values):
        idx = np.flatnonzero(values <= 0.5)
        return float(t[idx[0]]) if idx.size else math.inf

    if t.size == 0:
        return (math.nan, math.nan, math.nan)
    return (first_below_half(s), first_below_half(lo), first_below_half(hi))


def _metric_columns(table: pd.DataFrame) -> set[str]:
    names = set(metric_names(64, goal_sequence=True))
    return {c for c in table.columns if c in names}


def default_grouping(table: pd.DataFrame) -> list[str]:
    """The configuration columns of a table (everything but trial descriptors, metrics, gain
    columns — the ``setting`` label names the gains — and a sweep's ``chunk``)."""
    metric_cols = _metric_columns(table)
    skip = {"trial", "chunk", *DESCRIPTOR_COLUMNS, *GAIN_COLUMNS, *DERIVED_COLUMNS}
    return [
        c
        for c in table.columns
        if c not in metric_cols
        and c not in skip
        and not c.startswith("q0_")
        and not c.startswith("trial_")
    ]


def summarize(
    table: pd.DataFrame,
    by: Sequence[str] | None = None,
    *,
    metrics: Sequence[str] = SUMMARY_METRICS,
    confidence: float = 0.95,
) -> pd.DataFrame:
    """Per-group statistics of a result table (the one summary of ``evaluate`` and the sweep).

    For each group (``by``, default :func:`default_grouping`), in table order:

    - ``n_trials`` (rows), ``n_invalid`` (``valid`` false), ``n_diverged`` (valid and diverged),
      ``n_converged`` (valid, not diverged, converged);
    - ``success_rate = n_converged / n_trials``: **every** trial counts, invalid and diverged ones
      as failures; its Wilson interval ``success_lo``/``success_hi`` at ``confidence``
      (NaN and [0, 1] for an empty group);
    - ``t_converge_km_median`` with ``t_converge_km_lo``/``_hi``: the Kaplan–Meier median time
      to converge over **all** trials of the group, the non-converged ones (invalid and
      diverged included) censored at the horizon ``steps · dt`` (:func:`km_median`; ``inf``:
      fewer than half converged within the horizon). This is the time to compare.
    - ``n_stat``: the valid, non-diverged trials, over which each metric ``m`` of ``metrics`` is
      summarised as ``m_median`` with its distribution-free interval ``m_lo``/``m_hi``,
      ``m_q25``, ``m_q75``, ``m_mean``. ``t_converge`` there is over the converged trials only
      (the survivors): a labelled extra, not the time to compare.
    """
    if by is None:
        by = default_grouping(table)
    by = list(by)
    missing = [c for c in by if c not in table.columns]
    if missing:
        raise InputError(f"summarize: columns {missing} not in the table")
    metrics = [m for m in metrics if m in table.columns]
    n_rows = len(table)

    def flag(name, default):
        return table[name].to_numpy(bool) if name in table else np.full(n_rows, default)

    # Per-row arrays, then each group's rows by index (contiguous groups, as in a sweep's table,
    # by slice): copying the columns and splitting them into group frames was most of the
    # summary's time in a million-goal sweep (7·10⁶ rows), much of it the first touch of the
    # copies' memory.
    valid, diverged = flag("valid", True), flag("diverged", False)
    stat = valid & ~diverged
    converged = stat & flag("converged", False) if "converged" in table else np.zeros(n_rows, bool)
    t_conv = table["t_converge"].to_numpy(float) if "t_converge" in table else None
    steps_dt = None  # the horizon steps · dt per row, where the table has it
    if {"steps", "dt"} <= set(table):
        steps_dt = table["steps"].to_numpy(float) * table["dt"].to_numpy(float)
    fail_codes = fail_names = None
    if "failure" in table:
        fail_codes, fail_names = pd.factorize(table["failure"], use_na_sentinel=True)
    values = {m: table[m].to_numpy(float) for m in metrics}
    rows = []
    for key, idx in _group_rows(table, by):
        row: dict[str, Any] = dict(zip(by, key, strict=True))
        conv_g, stat_g = converged[idx], stat[idx]
        n_all = len(conv_g)
        n_conv = int(conv_g.sum())
        lo, hi = wilson_interval(n_conv, n_all, confidence)
        row.update(
            n_trials=n_all,
            n_invalid=int((~valid[idx]).sum()),
            n_diverged=int((valid[idx] & diverged[idx]).sum()),
            n_converged=n_conv,
            success_rate=n_conv / n_all if n_all else math.nan,
            success_lo=float(lo),
            success_hi=float(hi),
        )
        if t_conv is not None:
            t_g = t_conv[idx]
            converged_t = np.where(
                conv_g, t_g, _horizon(None if steps_dt is None else steps_dt[idx], t_g)
            )
            km = km_median(converged_t, conv_g, confidence)
            row.update(t_converge_km_median=km[0], t_converge_km_lo=km[1], t_converge_km_hi=km[2])
        if fail_codes is not None and fail_names is not None:
            codes = fail_codes[idx]
            counts = np.bincount(codes[codes >= 0], minlength=len(fail_names))
            of = dict(zip(fail_names, counts.tolist(), strict=True))
            row.update({f"n_{c}": int(of.get(c, 0)) for c in FAILURES[1:]})
        row["n_stat"] = int(stat_g.sum())
        for m in metrics:
            x = values[m][idx][conv_g if m == "t_converge" else stat_g]
            finite = np.sort(x[np.isfinite(x)])  # once, for every order statistic below
            med, m_lo, m_hi = _median_ci_sorted(finite, confidence)
            if finite.size == x.size and x.size:
                q25, q75 = _sorted_quantile(finite, 0.25), _sorted_quantile(finite, 0.75)
                mean = float(np.mean(x))
            elif x.size:  # as numpy's, which a non-finite value makes NaN (or ±inf)
                q25, q75 = np.quantile(x, [0.25, 0.75])
                mean = float(np.mean(x))
            else:
                q25 = q75 = mean = math.nan
            row.update(
                {
                    f"{m}_median": med,
                    f"{m}_lo": m_lo,
                    f"{m}_hi": m_hi,
                    f"{m}_q25": float(q25),
                    f"{m}_q75": float(q75),
                    f"{m}_mean": mean,
                }
            )
        rows.append(row)
    return pd.DataFrame(rows)


def _group_rows(table: pd.DataFrame, by: list[str]):
    """``(key tuple, rows)`` of each group of ``table`` by the columns ``by``, in order of first
    appearance (as ``groupby(by, sort=False, dropna=False)``): ``rows`` a slice where the group's
    rows are contiguous, else their indices."""
    if not by:
        yield (), slice(0, len(table))
        return
    if not len(table):
        return
    # a sweep's table holds ~20 configuration columns of which 2-3 vary: grouping by the
    # constant ones too factorised every one of them (most of the grouping's time)
    varying = [c for c in by if not _is_constant(table[c])]
    if not varying:
        yield tuple(table[by].iloc[0]), slice(0, len(table))
        return
    number = table.groupby(varying, sort=False, dropna=False).ngroup().to_numpy()
    order = np.argsort(number, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(number[order]) != 0])
    ends = [*starts[1:].tolist(), len(order)]
    keys = table[by].iloc[order[starts]].itertuples(index=False, name=None)
    for key, a, b in zip(keys, starts.tolist(), ends, strict=True):
        first, last = int(order[a]), int(order[b - 1])
        contiguous = last - first == b - a - 1 and bool(np.all(np.diff(order[a:b]) == 1))
        yield key, slice(first, last + 1) if contiguous else order[a:b]


def _is_constant(column: pd.Series) -> bool:
    """Whether every value of ``column`` equals its first (missing values equal each other, as
    in a ``groupby`` with ``dropna=False``)."""
    first = column.iloc[0]
    if pd.isna(first):
        return bool(column.isna().all())
    return bool((column == first).fillna(False).all())


def _horizon(steps_dt: np.ndarray | None, t_converge: np.ndarray) -> np.ndarray:
    """Per row of a group: the horizon ``steps · dt`` (s), or, for a table without those
    columns, the group's largest ``t_converge`` (NaN where it has none)."""
    if steps_dt is not None:
        return steps_dt
    seen = t_converge[~np.isnan(t_converge)]
    return np.full(len(t_converge), float(seen.max()) if seen.size else math.nan)


def format_summary(summary: pd.DataFrame) -> str:
    """The summary as a fixed-width text table: success over all trials with its Wilson
    interval, the Kaplan–Meier median time to converge (all trials, censored at the horizon), the
    largest deviation from the screw and from the line (horizon-free; each law's own reference
    and the other one), and the joint travel — medians with 95 % intervals."""

    def num(x, scale, fmt):
        if not np.isfinite(x):
            return ">T" if x == math.inf else "-"
        return f"{x * scale:{fmt}}"

    def ci(row, metric, scale, fmt):
        med = row.get(f"{metric}_median", math.nan)
        if not np.isfinite(med):
            return num(med, scale, fmt)
        lo, hi = row.get(f"{metric}_lo", math.nan), row.get(f"{metric}_hi", math.nan)
        return f"{num(med, scale, fmt)} [{num(lo, scale, fmt)}, {num(hi, scale, fmt)}]"

    lines = []
    w = max([14, *(len(str(c)) + 2 for c in summary.get("controller", []))])
    header = (
        f"{'controller':<{w}}{'gains':<34}{'n':>6}  {'success % [95% CI]':<20}"
        f"{'t_conv KM s [CI]':<22}{'max dev screw mm':<24}{'max dev line mm':<24}"
        f"{'joint travel rad':<22}"
    )
    lines.append(header)
    lines.append("-" * len(header))
    for _, row in summary.iterrows():
        rate = row["success_rate"]
        succ = (
            "-"
            if not np.isfinite(rate)
            else f"{100 * rate:.1f} [{100 * row['success_lo']:.1f}, {100 * row['success_hi']:.1f}]"
        )
        lines.append(
            f"{row['controller']:<{w}}{str(row.get('setting', '')):<34}{row['n_trials']:>6}  "
            f"{succ:<20}"
            f"{ci(row, 't_converge_km', 1, '.2f'):<22}{ci(row, 'max_dev_screw', 1e3, '.2f'):<24}"
            f"{ci(row, 'max_dev_line', 1e3, '.2f'):<24}{ci(row, 'joint_travel', 1, '.2f'):<22}"
        )
    lines.append(
        "success: converged (1 mm, 1 mrad reached and held) over all trials; t_conv: "
        "Kaplan-Meier median over all trials, >T: fewer than half converged by the horizon; "
        "max dev: over the trial, from the screw and from the straight line"
    )
    return "\n".join(lines)


# ----------------------------------------------------------------------------- Parquet


def write_parquet(table: pd.DataFrame, path: str | Path) -> Path:
    """Write a result table to a Parquet file (pyarrow); returns the path.

    Only the non-float columns (names, flags, counters: few distinct values) are dictionary
    encoded: pyarrow's default tries a dictionary for every column and falls back for the
    metrics, whose values are all distinct, which made writing ≈ 3× slower for no smaller file
    (measured on a 140,000-row sweep table)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    dictionary = [c for c in table.columns if not pd.api.types.is_float_dtype(table[c].dtype)]
    table.to_parquet(path, index=False, engine="pyarrow", use_dictionary=dictionary)
    return path


def read_parquet(path: str | Path) -> pd.DataFrame:
    """Read a result table written by :func:`write_parquet` (column dtypes preserved)."""
    return pd.read_parquet(Path(path), engine="pyarrow")
