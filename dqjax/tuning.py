"""Gradient-based gain tuning through the batched closed loop.

Every step of a dqjax trial (kinematics, controller, damped solve, plant) is a differentiable JAX
function, so the gradient of an objective over thousands of simulated trials with respect to the
controller's gains is available. This module provides:

- :class:`Objective`: weights of differentiable terms (time-weighted integrated error, terminal
  error, path deviation from the screw reference or the straight line, joint travel, penalties for
  exceeding the joint velocity limits or a twist bound);
- :func:`objective`: its value over a batch of trials, by a rematerialised ``lax.scan`` (every
  step a checkpoint while the stored carries are small, else memory ``O(steps/chunk + chunk)``
  steps, not ``O(steps)``);
- :func:`tune`: Adam (optax) over mini-batches of random trials, with a log per iteration and a
  held-out comparison of tuned against initial gains;
- :func:`grid_search`: the same objective on a grid of gains, for comparison.

Parameterisation: gains are kept positive by construction, ``gain = exp(p)`` with ``p`` the
optimised parameter (so steps are relative, which suits gains spanning decades). The damping ``z``
of the constant damping scheme can be tuned under the name ``"damping"`` (with
``solve=Solve(damping="constant")``). The bounds ``theta_mu``, ``d_mu`` of the bounded laws are the
task's speed limits, not gains: they stay fixed unless named in ``tunable``.

Plants. The default plant is ``"panda"`` (libfranka's rate limits). Its limiter is piecewise smooth:
where a joint's (``"clip"``) or the whole command's (``"scale"``) velocity, acceleration or jerk
bound is active, the output is the bound, a function of the limiter's state only, so the gradient
with respect to the command (and through it the gains) is zero on that step; it flows again through
the state on later steps. A joint stopped at a position limit has zero gradient on that step too.

Smooth surrogates. The objective uses only smooth functions: squared errors instead of a converged
flag (the integrated, time-weighted squared error is the usual differentiable stand-in for
"converges fast"), mean squared deviation instead of the maximum deviation, ``sqrt(x² + δ²) − δ``
for ``|q̇|`` in the joint travel, and squared hinges ``max(0, x − limit)²`` for limit penalties.
Quantities reported by :func:`dqjax.rollout` (converged flag, maxima) are not differentiable; use
them to judge the tuned gains, not to tune them.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from dqjax import defaults
from dqjax.controllers import Controller, get_controller
from dqjax.errors import InputError, InputTypeError, check_int
from dqjax.loop import TERMS, Objective, run_objective, split_plant_options
from dqjax.loop.rollout import as_solve

__all__ = [
    "Objective",
    "objective",
    "value_and_grad",
    "to_params",
    "to_gains",
    "TuneResult",
    "tune",
    "grid_search",
    "BOUND_GAINS",
]

BOUND_GAINS = ("theta_mu", "d_mu")
"""The bounds of the bounded laws: fixed by :func:`tune` unless named in ``tunable``."""


def to_params(gains: Mapping[str, Any]) -> dict[str, Array]:
    """Unconstrained parameters ``log(gain)`` of positive gains (raises on a gain ≤ 0)."""
    params = {}
    for name, value in gains.items():
        arr = np.asarray(value, dtype=float)
        if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
            raise InputError(f"gain {name!r} must be finite and > 0 to be tuned, got {value!r}")
        params[name] = jnp.log(jnp.asarray(arr))
    return params


def to_gains(params: Mapping[str, Array]) -> dict[str, Array]:
    """Gains ``exp(p)`` of unconstrained parameters: positive by construction."""
    return {name: jnp.exp(p) for name, p in params.items()}


def _check_batch(q0, goal, chain):
    from dqjax._numerics import check_last_dim

    q0 = check_last_dim(q0, chain.n_joints, "q0")
    goal = check_last_dim(goal, 8, "goal")
    batch = jnp.broadcast_shapes(q0.shape[:-1], goal.shape[:-1])
    q0 = jnp.broadcast_to(q0, (*batch, chain.n_joints)).reshape(-1, chain.n_joints)
    goal = jnp.broadcast_to(goal, (*batch, 8)).reshape(-1, 8).astype(q0.dtype)
    return q0, goal


def _weighted_sums(params, fixed, chain, q0, goal, plant_params, weight, *, static):
    """``(Σ_term w_term S_term, {term: S_term})`` with ``S_term = Σ_trials weight · term``: the
    rollout's own differentiable scan (:func:`dqjax.loop.run_objective`) with the objective's
    accumulators, summed over the trials with a per-trial ``weight`` (1, or 0 for the rows that
    pad a batch to a multiple of the device count). The objective is these sums over the weights'
    sum (:func:`_mean_objective`): one formula, on one device or sharded over several."""
    controller, plant, dt, steps, chunk, weights, backend, solve = static
    gains = {**fixed, **to_gains(params)}
    gains = {k: jnp.asarray(v, q0.dtype) for k, v in gains.items()}
    damping = gains.pop("damping", jnp.asarray(defaults.DAMPING, q0.dtype))
    _, terms = run_objective(
        chain,
        controller,
        gains,
        q0,
        goal,
        weights,
        plant=plant,
        plant_options=plant_params,
        dt=dt,
        steps=steps,
        damping=damping,
        backend=backend,
        chunk=chunk,
        solve=solve,
    )
    sums = {k: jnp.sum(v if weight is None else weight * v) for k, v in terms.items()}
    total = sum(getattr(weights, k) * sums[k] for k in TERMS if getattr(weights, k))
    return jnp.asarray(total, q0.dtype), sums


def _mean_objective(
    params, fixed, chain, q0, goal, plant_params, weight, *, static, with_grad, axis=None
):
    """The objective (the weighted mean over trials), its per-term means and (``with_grad``) its
    gradient with respect to ``params``. With ``axis`` (inside ``shard_map``) the trials are this
    device's shard: sums, weights and gradients are added over the devices (``psum``), so the
    result is the mean over every trial of the batch."""
    n = jnp.asarray(q0.shape[0], q0.dtype) if weight is None else jnp.sum(weight)
    if with_grad:
        (total, sums), grads = jax.value_and_grad(_weighted_sums, has_aux=True)(
            params, fixed, chain, q0, goal, plant_params, weight, static=static
        )
    else:
        total, sums = _weighted_sums(
            params, fixed, chain, q0, goal, plant_params, weight, static=static
        )
        grads = None
    if axis is not None:
        n, total, sums, grads = jax.lax.psum((n, total, sums, grads), axis)
    means = {k: v / n for k, v in sums.items()}
    grads = None if grads is None else jax.tree.map(lambda g: g / n, grads)
    return total / n, means, grads


def _objective_impl(params, fixed, chain, q0, goal, plant_params, *, static):
    """The scalar objective and its per-term means (one device)."""
    total, means, _ = _mean_objective(
        params, fixed, chain, q0, goal, plant_params, None, static=static, with_grad=False
    )
    return total, means


# Module-level jitted functions: a second call with the same configuration (and new gains, trials
# or fixed-gain values) reuses the compiled code. The configuration ``static`` is hashable (the
# plant compares by value), so no cache of plants is needed.
_objective_jit = jax.jit(_objective_impl, static_argnames=("static",))
_value_and_grad_jit = jax.jit(
    jax.value_and_grad(_objective_impl, has_aux=True), static_argnames=("static",)
)


@functools.partial(jax.jit, static_argnames=("static", "devices", "with_grad"))
def _sharded(params, fixed, chain, q0, goal, plant_params, weight, *, static, devices, with_grad):
    """:func:`_mean_objective` with the trials sharded over ``devices`` (a 1-D mesh, one shard
    per device, as :func:`dqjax.parallel.split_over_devices` shards a rollout); everything else
    replicated. The only communication is the final sum of the shards' sums and gradients."""
    from dqjax.parallel import shard_map_batch  # noqa: PLC0415

    def local(params, fixed, chain, q0, goal, plant_params, weight):
        return _mean_objective(
            params, fixed, chain, q0, goal, plant_params, weight, static=static,
            with_grad=with_grad, axis="batch",
        )  # fmt: skip

    args = (params, fixed, chain, q0, goal, plant_params, weight)
    batch = (False, False, False, True, True, False, True)
    return shard_map_batch(local, devices, batch)(*args)


def _run(args, static, devices, with_grad: bool):
    """``(objective, term means, gradient or None)`` of the resolved arguments: sharded over
    ``devices`` (``dqjax.parallel.batch_devices``) when there are several and at least as many
    trials, the batch padded to a multiple of their count with rows of weight 0."""
    from dqjax.parallel import batch_devices, is_traced  # noqa: PLC0415

    params, fixed, chain, q0, goal, plant_params = args
    found = batch_devices(devices)
    size = q0.shape[0]
    if len(found) < 2 or size < len(found) or is_traced(args):  # traced: in the caller's transform
        if with_grad:
            (total, means), grads = _value_and_grad_jit(*args, static=static)
            return total, means, grads
        total, means = _objective_jit(*args, static=static)
        return total, means, None
    k = len(found)
    padded = -(-size // k) * k
    weight = jnp.concatenate([jnp.ones(size, q0.dtype), jnp.zeros(padded - size, q0.dtype)])

    def pad(x):
        tail = jnp.broadcast_to(x[-1:], (padded - size, *x.shape[1:]))
        return jnp.concatenate([x, tail]) if padded != size else x

    return _sharded(
        params, fixed, chain, pad(q0), pad(goal), plant_params, weight, static=static,
        devices=tuple(found), with_grad=with_grad,
    )  # fmt: skip


def _resolve(
    params, chain, controller, q0, goal, fixed_gains, plant, plant_options, steps, chunk, dt,
    weights, backend, solve=None,
):  # fmt: skip
    """Check and normalise the arguments: ``((params, fixed, chain, q0, goal, plant params),
    static)``."""
    controller = get_controller(controller)
    solve = as_solve(solve)
    if "damping" in params and solve.damping != "constant":
        raise InputError(
            "'damping' (z) is a setting of the constant damping scheme: tune it with "
            "solve=Solve(damping='constant')"
        )
    q0, goal = _check_batch(q0, goal, chain)
    if steps < 1:
        raise InputError(f"steps must be >= 1, got {steps}")
    if not dt > 0:
        raise InputError(f"dt must be > 0 (seconds), got {dt}")
    if not isinstance(weights, Objective):
        raise InputTypeError(
            f"weights must be a dqjax.tuning.Objective, got {type(weights).__name__}"
        )
    fixed = {**controller.default_gains, **dict(fixed_gains or {})}
    # Gains that are tuned are dropped from the fixed ones, so that the compiled function depends
    # only on which gains are tuned (a second call with other values does not recompile).
    fixed = {k: jnp.asarray(v, q0.dtype) for k, v in fixed.items() if k not in params}
    # Cast to the trials' dtype (strongly typed), so that Python floats and arrays of the same
    # values hit the same compiled function.
    params = {k: jnp.asarray(v, q0.dtype) for k, v in params.items()}
    plant_obj, plant_params = split_plant_options(chain, plant, dict(plant_options or {}))
    plant_params = {k: jnp.asarray(v, q0.dtype) for k, v in plant_params.items()}
    chunk = check_int(chunk, "chunk", allow_none=True)
    static = (controller, plant_obj, float(dt), int(steps), chunk, weights, backend, solve)
    return (params, fixed, chain, q0, goal, plant_params), static


def objective(
    params: Mapping[str, Array],
    chain,
    controller: str | Controller,
    q0,
    goal,
    *,
    fixed_gains: Mapping[str, Any] | None = None,
    plant: str = "panda",
    plant_options: Mapping[str, Any] | None = None,
    dt: float = defaults.DT,
    steps: int = 2000,
    chunk: int | None = None,
    weights: Objective = Objective(),
    backend: str = "dq",
    return_terms: bool = False,
    solve=None,
    devices=None,
):
    """Tuning objective of a batch of trials, differentiable with respect to ``params``.

    The terms are accumulated by the closed loop that :func:`dqjax.rollout` runs (the same step,
    divergence freeze and goal handling; ``dqjax.loop.run_objective``), so tuning optimises the
    loop that is evaluated.

    Args:
        params: unconstrained parameters, ``{name: log(gain)}`` (see :func:`to_params`); may
            include ``"damping"`` (the pseudo-inverse's ``z``).
        chain: kinematic chain (``dqjax.panda()``).
        controller: name or :class:`~dqjax.controllers.Controller`.
        q0: ``(..., n)`` start configurations; goal: ``(..., 8)`` goal poses (broadcast).
        fixed_gains: gains that are not tuned (defaults of the controller fill the rest).
        plant, plant_options: as for :func:`dqjax.rollout` (``"panda"``, the default,
            ``"ideal"`` or ``"lag"``); numeric options (``tau``) are traced.
        solve: as for :func:`dqjax.rollout` (default: flange frame, variable damping).
        dt, steps: time step (s) and number of steps.
        chunk: iterations per rematerialised chunk (default: 1 while the stored carries take at
            most ``dqjax.loop.rollout.REMAT_STEP_BYTES``, else ``≈ √steps``).
        weights: the :class:`Objective`.
        return_terms: also return the dict of per-term means.
        devices: the local devices the trials are sharded over (default: every local device;
            a number ``N``: the first ``N``; :func:`dqjax.parallel.batch_devices`): each device
            sums its shard, the sums are added once at the end. The value does not depend on it
            (to float rounding: the order of the sum).

    Returns:
        The scalar objective ``Σ_term weight · mean_trials(term)`` (and the terms).
    """
    args, static = _resolve(
        params, chain, controller, q0, goal, fixed_gains, plant, plant_options, steps, chunk, dt,
        weights, backend, solve,
    )  # fmt: skip
    total, means, _ = _run(args, static, devices, with_grad=False)
    return (total, means) if return_terms else total


def value_and_grad(
    params: Mapping[str, Array],
    chain,
    controller: str | Controller,
    q0,
    goal,
    *,
    fixed_gains: Mapping[str, Any] | None = None,
    plant: str = "panda",
    plant_options: Mapping[str, Any] | None = None,
    dt: float = defaults.DT,
    steps: int = 2000,
    chunk: int | None = None,
    weights: Objective = Objective(),
    backend: str = "dq",
    solve=None,
    devices=None,
):
    """``(objective, gradient with respect to params)`` with the arguments of :func:`objective`.

    Uses one compiled function per configuration (cached), the one :func:`tune` calls; equal to
    ``jax.value_and_grad(objective)`` (which compiles a separate, differentiated copy). With
    several devices the gradient is averaged over trials sharded as in :func:`objective`: each
    device differentiates the sum over its shard, and the sums are added (no communication
    inside the rollout).
    """
    args, static = _resolve(
        params, chain, controller, q0, goal, fixed_gains, plant, plant_options, steps, chunk, dt,
        weights, backend, solve,
    )  # fmt: skip
    total, _, grads = _run(args, static, devices, with_grad=True)
    return total, grads


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """The outcome of :func:`tune`.

    Attributes:
        gains: the tuned gains (floats), tuned and fixed together.
        initial_gains: the gains the optimisation started from.
        history: one row per iteration: ``iteration``, ``objective`` (mini-batch), the gains,
            ``grad_norm``, ``seconds``.
        held_out: one row per gain set (``"initial"``, ``"tuned"``): objective and terms on the
            held-out trials (no rows after ``tune(..., held_out=0)``).
        n_rollouts: trial rollouts used by the optimisation (iterations × batch size; each one
            forward and backward).
        params: the final unconstrained parameters; opt_state: the optimiser state.
    """

    gains: dict[str, float]
    initial_gains: dict[str, float]
    history: Any
    held_out: Any
    n_rollouts: int
    params: dict[str, Array]
    opt_state: Any


def _sample(sampler, chain, key, n):
    trials = sampler(chain, key, n)
    q0, goal = jnp.asarray(trials.q0), jnp.asarray(trials.goal)
    valid = np.asarray(getattr(trials, "valid", np.ones(q0.shape[0], bool)))
    if not valid.all():
        q0, goal = q0[valid], goal[valid]
    return q0, goal


def tune(
    chain,
    controller: str | Controller,
    *,
    tunable: Sequence[str] | None = None,
    initial_gains: Mapping[str, float] | None = None,
    sampler: Callable | None = None,
    plant: str = "panda",
    plant_options: Mapping[str, Any] | None = None,
    dt: float = defaults.DT,
    steps: int = 2000,
    weights: Objective = Objective(),
    iterations: int = 100,
    batch_size: int = 256,
    learning_rate: float = 0.05,
    optimizer=None,
    held_out: int = 512,
    seed: int = 0,
    dtype=jnp.float32,
    backend: str = "dq",
    progress: bool = True,
    callback: Callable[[int, dict], None] | None = None,
    solve=None,
    devices=None,
) -> TuneResult:
    """Tune a controller's gains by gradient descent on :func:`objective` over random trials.

    Each iteration draws a fresh mini-batch of ``batch_size`` trials from ``sampler`` (default:
    random screw goals, ``dqjax.trials.screw_goals``) with a key derived from ``seed`` and the
    iteration, evaluates the objective and its gradient, and takes an optimiser step (default
    ``optax.adam(learning_rate)`` on the log-gains). A fixed held-out set of ``held_out`` trials,
    drawn from another key, compares the initial and the tuned gains at the end (``held_out=0``:
    none, ``TuneResult.held_out`` is empty; for a caller that evaluates its own trials, it saves
    compiling the objective for another batch size). The training draws do not depend on
    ``held_out``. Everything is reproducible from ``seed``.

    Args:
        tunable: names of the gains to tune (default: the controller's gains except the bounds
            ``theta_mu`` and ``d_mu``, which are the task's speed limits: tuning would raise
            them and remove the bound's purpose; name them here to tune them anyway).
        initial_gains: starting values (default: the controller's defaults).
        sampler: ``sampler(chain, key, n) -> Trials`` (with ``q0``, ``goal``, ``valid``).
        devices: the local devices each mini-batch is sharded over (default: all; the gradient
            is the average over the whole mini-batch either way, :func:`value_and_grad`).
        Other arguments as for :func:`objective`.
    """
    import optax
    import pandas as pd

    controller = get_controller(controller)
    if sampler is None:
        from dqjax.trials import screw_goals

        sampler = screw_goals
    iterations = check_int(iterations, "iterations")
    batch_size = check_int(batch_size, "batch_size")
    held_out = check_int(held_out, "held_out", 0, note="0: no held-out set")
    start = {**controller.default_gains, **dict(initial_gains or {})}
    if tunable is None:
        tunable = tuple(n for n in controller.gain_names if n not in BOUND_GAINS)
    tunable = tuple(tunable)
    if not tunable:
        raise InputError(f"controller {controller.name!r} has no gain to tune by default")
    allowed = set(controller.gain_names) | {"damping"}
    unknown = [n for n in tunable if n not in allowed]
    if unknown:
        raise InputError(
            f"cannot tune {unknown} for controller {controller.name!r}; "
            f"its gains are {sorted(allowed)}"
        )
    if "damping" in tunable and "damping" not in start:
        start["damping"] = defaults.DAMPING
    fixed = {k: v for k, v in start.items() if k not in tunable}
    params = {
        k: jnp.asarray(v, dtype) for k, v in to_params({n: start[n] for n in tunable}).items()
    }
    opt = optimizer if optimizer is not None else optax.adam(learning_rate)
    opt_state = opt.init(params)
    common: dict[str, Any] = dict(
        fixed_gains=fixed,
        plant=plant,
        plant_options=plant_options,
        dt=dt,
        steps=steps,
        weights=weights,
        backend=backend,
        solve=solve,
        devices=devices,
    )

    def loss_and_grad(p, q0, goal):
        return value_and_grad(p, chain, controller, q0, goal, **common)

    @jax.jit
    def update(p, s, g):
        updates, s = opt.update(g, s, p)
        return optax.apply_updates(p, updates), s

    key = jax.random.PRNGKey(seed)
    key_train, key_held = jax.random.split(key)
    rows = []
    iterator: Any = range(iterations)
    if progress:
        from dqjax._progress import progress_bar

        iterator = progress_bar(iterator, desc=f"tune {controller.name}", unit="it")
    n_rollouts = 0
    for it in iterator:
        q0, goal = _sample(sampler, chain, jax.random.fold_in(key_train, it), batch_size)
        q0 = q0.astype(dtype)
        tic = time.perf_counter()
        value, grads = loss_and_grad(params, q0, goal.astype(dtype))
        value = float(value)
        if not math.isfinite(value):
            raise FloatingPointError(f"the objective became {value} at iteration {it}")
        grad_norm = float(jnp.sqrt(sum(jnp.sum(g * g) for g in jax.tree.leaves(grads))))
        row = {"iteration": it, "objective": value, "grad_norm": grad_norm}
        row.update({k: float(v) for k, v in to_gains(params).items()})
        params, opt_state = update(params, opt_state, grads)
        row["seconds"] = time.perf_counter() - tic
        n_rollouts += int(q0.shape[0])
        rows.append(row)
        if progress:
            iterator.set_postfix(objective=f"{value:.4g}")
        if callback is not None:
            callback(it, row)
    history = pd.DataFrame(rows)

    tuned = {**fixed, **{k: float(v) for k, v in to_gains(params).items()}}
    # the held-out table: one row per gain set; no rows (and nothing compiled) when held_out=0
    held = pd.DataFrame(columns=["gains", "objective"])
    if held_out:
        q0_h, goal_h = _sample(sampler, chain, key_held, held_out)
        held_rows = []
        for label, g in (("initial", start), ("tuned", tuned)):
            p = {k: jnp.asarray(np.log(g[k]), dtype) for k in tunable}
            fixed_g = {k: v for k, v in g.items() if k not in tunable}
            total, terms = objective(
                p,
                chain,
                controller,
                q0_h.astype(dtype),
                goal_h.astype(dtype),
                **{**common, "fixed_gains": fixed_g},
                return_terms=True,
            )
            held_rows.append(
                {
                    "gains": label,
                    "objective": float(total),
                    **{k: float(v) for k, v in terms.items()},
                    **{f"gain_{k}": float(v) for k, v in g.items()},
                }
            )
        held = pd.DataFrame(held_rows)
    return TuneResult(
        gains=tuned,
        initial_gains={k: float(v) for k, v in start.items()},
        history=history,
        held_out=held,
        n_rollouts=n_rollouts,
        params=params,
        opt_state=opt_state,
    )


def grid_search(
    chain,
    controller: str | Controller,
    grid: Mapping[str, Sequence[float]],
    q0,
    goal,
    *,
    fixed_gains: Mapping[str, Any] | None = None,
    **kwargs,
):
    """Evaluate :func:`objective` (forward only) at every point of a grid of gains.

    Args:
        grid: ``{gain: values}``; the grid is their Cartesian product.
        q0, goal: the trials (all points use the same ones).
        kwargs: as for :func:`objective`.

    Returns:
        A DataFrame with one row per grid point: the gains, ``objective`` and the terms, sorted by
        objective; ``df.attrs["n_rollouts"]`` counts trial rollouts (points × trials).
    """
    import itertools

    import pandas as pd

    controller = get_controller(controller)
    names = list(grid)
    if not names or any(len(grid[n]) == 0 for n in names):
        raise InputError("grid must have at least one value per gain")
    points = list(itertools.product(*(list(grid[n]) for n in names)))
    rows = []
    for point in points:
        gains = dict(zip(names, point, strict=True))
        # Every point reuses one compiled function: the grid's gains are passed as parameters.
        total, terms = objective(
            to_params(gains),
            chain,
            controller,
            q0,
            goal,
            fixed_gains=fixed_gains,
            return_terms=True,
            **kwargs,
        )
        rows.append({**gains, "objective": float(total), **{k: float(v) for k, v in terms.items()}})
    df = pd.DataFrame(rows).sort_values("objective", ignore_index=True)
    n_trials = int(np.prod(jnp.broadcast_shapes(jnp.shape(q0)[:-1], jnp.shape(goal)[:-1])))
    df.attrs["n_rollouts"] = len(points) * n_trials
    return df
