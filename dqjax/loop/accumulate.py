"""Per-trial metric accumulators of the closed loop: one definition of every metric.

The scan of :mod:`dqjax.loop.rollout` carries an :class:`Acc` (structure of arrays, every field
``(B,)`` unless noted) and updates it once per sample with :func:`sample` (path and convergence)
and once per command with :func:`command` (speeds, joint motion, plant flags; the smooth terms
of the tuning objective when an :class:`~dqjax.loop.objective.Objective` is given).
:func:`finish` turns the accumulators into the rollout's metrics, :func:`objective_terms` into the
tuning objective's terms: both read the same sums, so the objective's ``screw_deviation`` is the
rollout's ``rms_dev_screw²``, its ``terminal_error`` (ρ = 1) the rollout's ``final_err_norm²``.
Definitions: ``docs/evaluator.md`` (metrics) and ``docs/tuning.md`` (objective).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from dqjax import dq, metrics
from dqjax._numerics import dot_c, materialize, safe_sqrt
from dqjax.errors import InputError
from dqjax.loop.objective import TERMS, Objective

__all__ = [
    "Acc",
    "References",
    "init",
    "references",
    "sample",
    "command",
    "finish",
    "objective_terms",
    "metric_names",
    "METRIC_NAMES",
]

MIN_PATH = 1e-6
"""m: relative deviations of shorter paths (rounding noise) are reported as 0."""


def metric_names(n_joints: int = 7, goal_sequence: bool = False) -> tuple[str, ...]:
    """The metric names of a rollout, in table order (``docs/evaluator.md`` defines each)."""
    names = [
        "diverged",
        "converged",
        "t_converge",
        "final_pos_err",
        "final_rot_err",
        "final_err_norm",
        "rms_dev_screw",
        "max_dev_screw",
        "rms_dev_line",
        "max_dev_line",
        "rms_dev_screw_motion",
        "rms_dev_line_motion",
        "rms_dev_screw_rel",
        "max_dev_screw_rel",
        "rms_dev_line_rel",
        "max_dev_line_rel",
        "path_length",
        "joint_travel",
        *[f"joint_travel_{i + 1}" for i in range(n_joints)],
        "peak_omega",
        "peak_v",
        "peak_v_origin",
        "peak_v_axial",
        "bound_violations",
        "velocity_saturated",
        "joint_limit_hits",
        "rate_limited",
        *[f"final_q_{i + 1}" for i in range(n_joints)],
    ]
    if goal_sequence:
        names.append("goal_index")
    return tuple(names)


METRIC_NAMES = metric_names()
"""Metric names of a Panda rollout with a single goal (the result table's metric columns)."""


class References(NamedTuple):
    """The trial's reference paths (math.md §7), set from the first sample (component tuples)."""

    screw: metrics.ScrewReference
    line: metrics.LineReference


class Acc(NamedTuple):
    """Per-trial accumulators, structure of arrays: each ``(B,)`` unless noted.

    The ``obj_*`` fields are ``None`` unless the loop accumulates the tuning objective.
    """

    diverged: Array  # bool
    reached: Array  # bool: the tolerance was met at some sample
    t_converge: Array  # first time within tolerance (horizon if never)
    n: Array  # number of samples accumulated
    sum_dev_screw2: Array
    max_dev_screw: Array
    sum_dev_line2: Array
    max_dev_line: Array
    path_length: Array
    p_prev: tuple  # 3 × (B,)
    joint_travel: Array  # (n, B)
    peak_omega: Array
    peak_v: Array
    peak_v_origin: Array
    peak_v_axial: Array
    bound_violations: Array  # int32
    velocity_saturated: Array  # int32
    joint_limit_hits: Array  # int32
    rate_limited: Array  # int32: joint-steps whose command the plant's rate limiter changed
    pos_err: Array  # errors of the latest sample (the final pose after the last iteration)
    rot_err: Array
    err_norm: Array
    within: Array  # bool: the latest sample is within tolerance
    # the samples of the motion: until (and including) the first one within tolerance
    n_motion: Any = None
    sum_dev_screw2_motion: Any = None
    sum_dev_line2_motion: Any = None
    obj_err2: Any = None  # ρ-weighted ‖ε‖² of the latest sample
    obj_integrated: Any = None
    obj_travel: Any = None
    obj_velocity: Any = None
    obj_twist: Any = None


def init(q0_t: Array, diverged: Array, horizon: Array, objective: Objective | None) -> Acc:
    """Empty accumulators for joints-first start angles ``q0_t (n, B)``."""
    B = q0_t.shape[1]
    dtype = q0_t.dtype
    zeros = jnp.zeros((B,), dtype)
    izeros = jnp.zeros((B,), jnp.int32)
    obj = (zeros,) * 5 if objective is not None else (None,) * 5
    motion = (izeros, zeros, zeros)
    return Acc(
        diverged,
        jnp.zeros((B,), bool),
        jnp.broadcast_to(horizon, (B,)),
        izeros,
        zeros,
        zeros,
        zeros,
        zeros,
        zeros,
        (zeros, zeros, zeros),
        jnp.zeros_like(q0_t),
        zeros,
        zeros,
        zeros,
        zeros,
        izeros,
        izeros,
        izeros,
        izeros,
        zeros,
        zeros,
        zeros,
        jnp.zeros((B,), bool),
        *motion,
        *obj,
    )


def references(pose0: tuple, goal_final: tuple) -> References:
    """The screw and line references of a trial that starts at ``pose0`` (component tuples)."""
    screw = metrics.screw_reference_c(pose0, goal_final)
    line = metrics.line_reference_c(dq.translation_c(pose0), dq.translation_c(goal_final))
    return References(screw, line)


def _error2(pose: tuple, goal: tuple, rho) -> Array:
    """``‖(ρ θ_e ℓ_e, d_e ℓ_e + θ_e m_e)‖²`` of the error screw ``2 ln(goal ∘ pose*)``."""
    log = dq.log_c(dq.error_c(goal, pose))
    return rho * rho * dot_c(log[:3], log[:3]) + dot_c(log[3:], log[3:])


def sample(
    acc: Acc,
    pose: tuple,
    goal_final: tuple,
    refs: References,
    t_k: Array,
    tol: tuple,
    objective: Objective | None,
) -> tuple[Acc, metrics.PoseErrors, Array]:
    """Add the path/convergence sample of ``pose`` (components) at time ``t_k``.

    Returns the new accumulators, the pose errors and a per-trial flag: all sampled values finite.
    """
    err = metrics.pose_errors_c(pose, goal_final)
    p = materialize(dq.translation_c(pose))
    # computed once: each has several consumers below (sums, maxima, the finiteness flag), into
    # each of which XLA:CPU would otherwise fuse its whole expression again
    dev_s, dev_l = materialize(
        (metrics.screw_deviation_c(refs.screw, p, err), metrics.line_deviation_c(refs.line, p))
    )
    within = (err.pos <= tol[0]) & (err.rot <= tol[1])
    first = within & ~acc.reached
    moving = ~acc.reached  # this sample is part of the motion (the entering one included)
    step = tuple(a - b for a, b in zip(p, acc.p_prev, strict=True))
    step_len = jnp.where(acc.n > 0, safe_sqrt(dot_c(step, step)), 0.0)
    acc = acc._replace(
        reached=acc.reached | within,
        t_converge=jnp.where(first, t_k, acc.t_converge),
        n=acc.n + 1,
        sum_dev_screw2=acc.sum_dev_screw2 + dev_s * dev_s,
        max_dev_screw=jnp.maximum(acc.max_dev_screw, dev_s),
        sum_dev_line2=acc.sum_dev_line2 + dev_l * dev_l,
        max_dev_line=jnp.maximum(acc.max_dev_line, dev_l),
        path_length=acc.path_length + step_len,
        p_prev=p,
        pos_err=err.pos,
        rot_err=err.rot,
        err_norm=err.screw,
        within=within,
        n_motion=acc.n_motion + moving.astype(jnp.int32),
        sum_dev_screw2_motion=acc.sum_dev_screw2_motion + jnp.where(moving, dev_s * dev_s, 0.0),
        sum_dev_line2_motion=acc.sum_dev_line2_motion + jnp.where(moving, dev_l * dev_l, 0.0),
    )
    if objective is not None:
        acc = acc._replace(obj_err2=_error2(pose, goal_final, objective.rotation_scale))
    finite = jnp.isfinite(err.screw) & jnp.isfinite(dev_s) & jnp.isfinite(dev_l)
    return acc, err, finite


def _softabs(x: Array, delta: float) -> Array:
    return jnp.sqrt(x * x + delta * delta) - delta


def _hinge2(x: Array) -> Array:
    h = jnp.maximum(x, 0.0)
    return h * h


class Command(NamedTuple):
    """What one command step did, for :func:`command` (components ``(B,)``, joints ``(n, B)``)."""

    omega: tuple  # ω of the command (3-tuple)
    v_origin: tuple  # v_O
    v_flange: tuple  # ṗ
    q: Array  # (n, B) joint angles before the step
    q_new: Array  # (n, B) after the step
    q_dot_cmd: Array  # (n, B) the solved joint velocities (before the plant)
    velocity_saturated: Array  # (B,) int32: joints flagged this step
    limit_hit: Array  # (B,) int32
    rate_limited: Any = None  # (B,) int32 (plants without a rate limiter: None)


def command(
    acc: Acc,
    cmd: Command,
    active: Array,
    bounds: tuple | None,
    k: Array,
    dt: Array,
    horizon: Array,
    velocity_limit: Array,
    objective: Objective | None,
) -> Acc:
    """Add one command step (``active``: a scalar bool, False on the sampling-only last
    iteration); ``bounds = (ω_bound, v_bound)`` counts violations of the bounded laws."""
    w_norm = safe_sqrt(dot_c(cmd.omega, cmd.omega))
    v_norm = safe_sqrt(dot_c(cmd.v_flange, cmd.v_flange))
    vo_norm = safe_sqrt(dot_c(cmd.v_origin, cmd.v_origin))
    rotating = w_norm > 0
    # Translation rate along the command's screw axis: |ω·v|/‖ω‖ (the same for v_O and ṗ).
    axial = jnp.where(
        rotating,
        jnp.abs(dot_c(cmd.omega, cmd.v_origin)) / jnp.where(rotating, w_norm, 1.0),
        vo_norm,
    )

    def peak(old, new):
        return jnp.where(active, jnp.maximum(old, new), old)

    zero = jnp.int32(0)
    acc = acc._replace(
        joint_travel=acc.joint_travel + jnp.where(active, jnp.abs(cmd.q_new - cmd.q), 0.0),
        peak_omega=peak(acc.peak_omega, w_norm),
        peak_v=peak(acc.peak_v, v_norm),
        peak_v_origin=peak(acc.peak_v_origin, vo_norm),
        peak_v_axial=peak(acc.peak_v_axial, axial),
        velocity_saturated=acc.velocity_saturated + jnp.where(active, cmd.velocity_saturated, zero),
        joint_limit_hits=acc.joint_limit_hits + jnp.where(active, cmd.limit_hit, zero),
    )
    if cmd.rate_limited is not None:
        acc = acc._replace(
            rate_limited=acc.rate_limited + jnp.where(active, cmd.rate_limited, zero)
        )
    if bounds is not None:
        violated = active & ((w_norm > bounds[0]) | (axial > bounds[1]))
        acc = acc._replace(bound_violations=acc.bound_violations + violated.astype(jnp.int32))
    if objective is not None:
        dtype = horizon.dtype
        w_max, v_max = objective.twist_limits
        t_mid = (k.astype(dtype) + 0.5) * dt
        weight = (t_mid / horizon) ** objective.time_power if objective.time_power else 1.0
        frac = jnp.where(active, dt / horizon, 0.0)
        travel = jnp.sum(_softabs(cmd.q_new - cmd.q, objective.smooth_abs), axis=0)
        v_lim = velocity_limit.reshape(-1, 1)
        over = jnp.sum(_hinge2(jnp.abs(cmd.q_dot_cmd) - v_lim), axis=0)
        twist = _hinge2(w_norm - w_max) + _hinge2(v_norm - v_max)
        acc = acc._replace(
            obj_integrated=acc.obj_integrated + weight * acc.obj_err2 * frac,
            obj_travel=acc.obj_travel + jnp.where(active, travel, 0.0),
            obj_velocity=acc.obj_velocity + over * frac,
            obj_twist=acc.obj_twist + twist * frac,
        )
    return acc


def _nan_to_zero(x: Array) -> Array:
    return jnp.where(jnp.isfinite(x), x, 0.0)


def finish(acc: Acc) -> dict[str, Array]:
    """The rollout's metrics (``metric_names`` order, without ``goal_index``) from the
    accumulators after the last sample. Non-finite values (a diverged trial) are reported as 0."""
    n = jnp.maximum(acc.n, 1).astype(acc.path_length.dtype)
    rms_s = safe_sqrt(acc.sum_dev_screw2 / n)
    rms_l = safe_sqrt(acc.sum_dev_line2 / n)
    n_motion = jnp.maximum(acc.n_motion, 1).astype(acc.path_length.dtype)
    length = acc.path_length
    has_len = length > MIN_PATH
    safe_len = jnp.where(has_len, length, 1.0)

    def rel(x):
        return jnp.where(has_len, x / safe_len, 0.0)

    div = acc.diverged
    out = {
        "diverged": div,
        "converged": acc.reached & acc.within & ~div,
        "t_converge": acc.t_converge,
        "final_pos_err": acc.pos_err,
        "final_rot_err": acc.rot_err,
        "final_err_norm": acc.err_norm,
        "rms_dev_screw": rms_s,
        "max_dev_screw": acc.max_dev_screw,
        "rms_dev_line": rms_l,
        "max_dev_line": acc.max_dev_line,
        "rms_dev_screw_motion": safe_sqrt(acc.sum_dev_screw2_motion / n_motion),
        "rms_dev_line_motion": safe_sqrt(acc.sum_dev_line2_motion / n_motion),
        "rms_dev_screw_rel": rel(rms_s),
        "max_dev_screw_rel": rel(acc.max_dev_screw),
        "rms_dev_line_rel": rel(rms_l),
        "max_dev_line_rel": rel(acc.max_dev_line),
        "path_length": length,
        "joint_travel": jnp.sum(acc.joint_travel, axis=0),
    }
    for i in range(acc.joint_travel.shape[0]):
        out[f"joint_travel_{i + 1}"] = acc.joint_travel[i]
    out.update(
        peak_omega=acc.peak_omega,
        peak_v=acc.peak_v,
        peak_v_origin=acc.peak_v_origin,
        peak_v_axial=acc.peak_v_axial,
        bound_violations=acc.bound_violations,
        velocity_saturated=acc.velocity_saturated,
        joint_limit_hits=acc.joint_limit_hits,
        rate_limited=acc.rate_limited,
    )
    return {
        k: (_nan_to_zero(v) if jnp.issubdtype(v.dtype, jnp.floating) else v) for k, v in out.items()
    }


def objective_terms(acc: Acc) -> dict[str, Array]:
    """The tuning objective's per-trial terms (``TERMS`` order) from the accumulators after the
    last sample; differentiable (no flags, no maxima)."""
    if acc.obj_err2 is None:
        raise InputError("the loop did not accumulate the objective (StepConfig.objective is None)")
    n = jnp.maximum(acc.n, 1).astype(acc.path_length.dtype)
    terms = {
        "integrated_error": acc.obj_integrated,
        "terminal_error": acc.obj_err2,
        "screw_deviation": acc.sum_dev_screw2 / n,
        "line_deviation": acc.sum_dev_line2 / n,
        "joint_travel": acc.obj_travel,
        "velocity_penalty": acc.obj_velocity,
        "twist_penalty": acc.obj_twist,
    }
    assert tuple(terms) == TERMS
    return terms


def freeze(bad: Array, old, new):
    """Per trial: keep ``old`` where ``bad`` ``(B,)``, else ``new`` (leaves ``(..., B)``)."""
    return jax.tree.map(lambda o, n: jnp.where(bad, o, n), old, new)
