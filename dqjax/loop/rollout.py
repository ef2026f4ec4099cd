"""Batched closed-loop rollouts: one ``lax.scan`` of :func:`dqjax.loop.step.step` with metric
accumulators in the carry, optional recording, the trials split over local devices.

The scan runs ``N + 1`` iterations (``N = steps``): iteration ``k`` samples the pose at ``q_k``, and
the last one only samples, so the metrics see ``t_0 … t_N`` and the compiled program holds a
single copy of the step. No trajectory is stored unless ``record_every = r`` is given: then ``q``,
the pose and the error-screw norm are written every ``r`` iterations into a buffer in the carry
(``N/r + 1`` samples, ``t = 0`` and ``t = N dt`` included). See ``docs/evaluator.md``.

Gradients. ``jax.grad`` of any metric of :func:`rollout` with respect to the gains, the trials,
``dt``, the damping, the lag's ``tau`` or a traced chain is supported (reverse mode only): the
forward pass runs the fast program, and the backward pass differentiates the same scan in its
differentiable configuration (``StepConfig.differentiable``: kinematics as a loop over joints, no
CPU fusion boundaries) with the scan rematerialised (``jax.checkpoint``): every step a checkpoint
while the stored carries are small (:data:`REMAT_STEP_BYTES`), else chunks of about ``√N`` steps,
so memory grows like ``√N``. The tuning objective (:func:`run_objective`) is that same
differentiable scan with the objective's accumulators switched on.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array, lax
from jaxtyping import ArrayLike, Float

from dqjax import defaults, dq
from dqjax.controllers import Controller, gain_table, gain_union, get_controller, validate_gains
from dqjax.errors import InputError, InputTypeError, check_int
from dqjax.kinematics.chain import is_concrete
from dqjax.kinematics.solve import Solve
from dqjax.loop import accumulate as A
from dqjax.loop.kernel import Pallas, as_kernel, check_config, kernel_scan
from dqjax.loop.objective import Objective
from dqjax.loop.step import StepConfig, StepParams, init_carry, step
from dqjax.parallel import split_over_devices
from dqjax.plants import Plant, get_plant

__all__ = [
    "Rollout",
    "rollout",
    "run_objective",
    "split_plant_options",
    "remat_chunk",
    "REMAT_STEP_BYTES",
    "as_solve",
    "TOLERANCE",
]

TOLERANCE = defaults.TOLERANCE
"""Default convergence tolerance: (position error in m, rotation error in rad)."""


class Rollout(NamedTuple):
    """The result of :func:`rollout` (a pytree; leading axes ``...`` are the batch shape).

    Attributes:
        t: ``(T,)`` recorded times (s), ``T = steps/record_every + 1``; ``None`` without recording.
        q: ``(..., T, n)`` recorded joint angles (rad), or ``None``.
        pose: ``(..., T, 8)`` recorded flange poses, or ``None``.
        error_norm: ``(..., T)`` recorded error-screw norms ``‖2 ln q̂_e‖``, or ``None``.
        metrics: dict of per-trial arrays of shape ``(...)`` (see ``metric_names``).
    """

    t: Array | None
    q: Array | None
    pose: Array | None
    error_norm: Array | None
    metrics: dict[str, Array]


class _Static(NamedTuple):
    """Static arguments of the compiled rollout: the step's configuration and the scan's."""

    cfg: StepConfig
    steps: int
    record_every: int | None
    unroll: int
    chunk: int | None  # steps per rematerialised chunk (differentiable scan); None: automatic
    kernel: Pallas | None = None  # the fused Pallas kernel (None: the XLA scan)


def remat_chunk(iterations: int) -> int:
    """Iterations per rematerialised chunk: a divisor of ``iterations`` near ``√iterations`` when
    there is one (no padding iterations), else ``round(√iterations)``."""
    root = max(1, round(math.sqrt(iterations)))
    for c in range(root, max(1, root // 2) - 1, -1):
        if iterations % c == 0:
            return c
    return root


# The differentiable scan stores the carry of every step (one loop, each step a checkpoint) while
# those copies take at most this many bytes, and chunks of ≈ √N steps beyond. Measured on the
# 2-core CPU (gradient of the default loop, float32, 352 carry bytes per trial, docs/tuning.md):
# every-step checkpoints compile in 60-85 % of the time of √N chunks and run as fast or faster up
# to 64 trials × 2,000 steps (45 MB stored); at 256 × 2,000 (180 MB) they compile in the same time
# and run 1.35x slower, the chunks' working set (22 MiB) being the one that fits the caches.
REMAT_STEP_BYTES = 64 * 2**20


def _scan(body, carry, length: int, static: _Static):
    """``length`` iterations of ``body``; rematerialised in the differentiable configuration.

    ``static.chunk`` steps per checkpoint; ``None`` picks 1 (the carry of every step stored, one
    loop) while ``length`` carries take at most :data:`REMAT_STEP_BYTES`, else ≈ ``√length``
    (:func:`remat_chunk`: only chunk boundaries are stored, and a chunk's steps are recomputed in
    the backward pass). When ``chunk`` does not divide ``length``, the last chunk is padded with
    iterations that leave the carry unchanged (``k ≥ length``), so the program holds one copy of
    the step (a second scan body for the remainder would double the gradient's compile time)."""
    if not static.cfg.differentiable:
        carry, _ = lax.scan(lambda c, _: (body(c), None), carry, None, length, unroll=static.unroll)
        return carry
    chunk = static.chunk
    if chunk is None:
        stored = length * sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(carry))
        chunk = 1 if stored <= REMAT_STEP_BYTES else remat_chunk(length)
    chunk = max(1, min(chunk, length))
    if chunk == 1:  # chunks of one step, as one loop (a nested loop of length 1 compiles slower)
        step = jax.checkpoint(body)
        return lax.scan(lambda c, _: (step(c), None), carry, None, length)[0]
    n_chunks = -(-length // chunk)
    if n_chunks * chunk != length:
        unguarded = body

        def body(c):
            new = unguarded(c)
            done = c[0].k >= length  # a padding iteration: nothing changes
            return jax.tree.map(lambda old, x: jnp.where(done, old, x), c, new)

    def run(c):
        return lax.scan(lambda c, _: (body(c), None), c, None, chunk)[0]

    carry, _ = lax.scan(lambda c, _: (jax.checkpoint(run)(c), None), carry, None, n_chunks)
    return carry


def _core(chain, gains, q0, goal, scalars, plant_params, law, *, static: _Static):
    """The traced rollout over a flat batch ``q0 (B, n)``, ``goal (B, 8)`` or ``(B, K, 8)``
    (``law``: the ``(B,)`` law index of each row, ``None`` for a single law).

    Returns ``(metrics, records, objective_terms)``; ``records`` is ``None`` without recording and
    ``objective_terms`` ``None`` unless the configuration accumulates the objective.
    """
    cfg = static.cfg
    with cfg.trace_context():
        dt, tol_pos, tol_rot, damping, goal_tol, epsilon, lambda2_max = scalars
        params = StepParams(
            gains, plant_params, dt, tol_pos, tol_rot, damping, goal_tol, epsilon, lambda2_max, law
        )
        N = static.steps
        carry, goal_final = init_carry(cfg, chain, q0, goal, params, N)
        B, n = q0.shape
        r = static.record_every
        rec0 = None
        if r is not None:
            T = N // r + 1
            dtype = q0.dtype
            rec0 = (
                jnp.zeros((T, n, B), dtype),
                jnp.zeros((T, 8, B), dtype),
                jnp.zeros((T, B), dtype),
            )

        if static.kernel is not None:
            loop, rec = kernel_scan(cfg, chain, params, carry, goal_final, N, r, static.kernel)
            return _finish(cfg, loop, rec, n)

        def body(c):
            loop, rec = c
            k = loop.k
            loop, out = step(cfg, chain, params, goal, goal_final, N, loop)
            if rec is not None:
                slot, write = k // r, (k % r) == 0

                def put(buf, value):
                    current = lax.dynamic_index_in_dim(buf, slot, keepdims=False)
                    value = jnp.where(write, value.astype(buf.dtype), current)
                    return lax.dynamic_update_index_in_dim(buf, value, slot, axis=0)

                rec = (
                    put(rec[0], out.q),
                    put(rec[1], jnp.stack(out.pose)),
                    put(rec[2], out.err_norm),
                )
            return loop, rec

        loop, rec = _scan(body, (carry, rec0), N + 1, static)
        return _finish(cfg, loop, rec, n)


def _finish(cfg: StepConfig, loop, rec, n: int):
    """The metrics, records and objective terms from the carry after the last iteration."""
    out = A.finish(loop.acc)  # the last iteration sampled the final pose at t_N
    if cfg.plant.metrics is not None:  # a plant's own metrics (the "mjx" plant's torques)
        out.update(cfg.plant.metrics(loop.state, joint_axis=0))
    for i in range(n):  # where the arm ended (a diverged trial: its last good configuration)
        q_end = loop.state.q[i]
        out[f"final_q_{i + 1}"] = jnp.where(jnp.isfinite(q_end), q_end, 0.0)  # NaN start: 0
    if cfg.sequence:
        out["goal_index"] = loop.goal_index
    terms = A.objective_terms(loop.acc) if cfg.objective is not None else None
    if rec is not None:
        # (T, n, B) -> (B, T, n); (T, 8, B) -> (B, T, 8); (T, B) -> (B, T)
        rec = (rec[0].transpose(2, 0, 1), rec[1].transpose(2, 0, 1), rec[2].T)
    return out, rec, terms


def _differentiable(static: _Static) -> _Static:
    return static._replace(
        cfg=static.cfg._replace(differentiable=True),
        chunk=None,  # automatic (_scan)
        kernel=None,  # gradients: always through the XLA path (the kernel has no VJP)
    )


# The public rollout as a custom VJP: the primal is the fast program, the backward pass the VJP of
# the same scan in the differentiable configuration (recomputed, rematerialised in chunks).
@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _run(static: _Static, chain_static, args):
    chain = chain_static if chain_static is not None else args[0]
    gains, q0, goal, scalars, plant_params, law = args[1:]
    return _core(chain, gains, q0, goal, scalars, plant_params, law, static=static)


def _run_fwd(static, chain_static, args):
    return _run(static, chain_static, args), args


def _run_bwd(static, chain_static, args, cotangent):
    slow = _differentiable(static)

    def f(a):
        chain = chain_static if chain_static is not None else a[0]
        gains, q0, goal, scalars, plant_params, law = a[1:]
        return _core(chain, gains, q0, goal, scalars, plant_params, law, static=slow)

    _, vjp = jax.vjp(f, args)
    return vjp(cotangent)


_run.defvjp(_run_fwd, _run_bwd)


def _core_static(chain, *args, static):
    return _run(static, chain, (None, *args))


class _Bound(NamedTuple):
    """The fast rollout bound to its chain and static arguments: hashable by value, so that it
    is a static argument of the sharded program (``dqjax.parallel.split_over_devices``)."""

    chain: Any
    static: _Static

    def __call__(self, *args):
        return _core_static(self.chain, *args, static=self.static)


def _core_traced(chain, *args, static):
    return _run(static, None, (chain, *args))


# A chain with concrete (numpy) data is static, so that its zeros and ones fold into the program;
# a traced one (gradients with respect to the model) is an ordinary argument.
_core_jit = jax.jit(_core_static, static_argnums=(0,), static_argnames=("static",))
_core_traced_jit = jax.jit(_core_traced, static_argnames=("static",))


def split_plant_options(chain, name: str | Plant, options: Mapping[str, Any]):
    """Split plant options into the static plant and its traced numeric parameters.

    Options named in the plant's ``default_params`` (e.g. the lag's ``tau``) become traced
    parameters, so changing them does not recompile; the rest (flags) build the plant. Returns
    ``(plant, params)``.
    """
    if isinstance(name, Plant):
        params = dict(name.params)
        unknown = set(options) - set(params)
        if unknown:
            raise InputError(f"options {sorted(unknown)} cannot be applied to a built Plant")
        params.update(options)
        return name, params
    param_names = {k for k, _ in get_plant(name, chain).default_params}
    static = {k: v for k, v in options.items() if k not in param_names}
    plant = get_plant(name, chain, **static)  # validates the static options
    params = dict(plant.params)
    params.update({k: v for k, v in options.items() if k in param_names})
    return plant, params


def _controllers(controller) -> tuple[Controller, ...]:
    """The laws of a rollout: one name or ``Controller``, or a sequence of them."""
    if isinstance(controller, (str, Controller)):
        return (get_controller(controller),)
    try:
        ctrls = tuple(get_controller(c) for c in controller)
    except TypeError:
        raise InputError(
            f"controller must be a name, a Controller or a sequence of them, got {controller!r}"
        ) from None
    if not ctrls:
        raise InputError("controller: expected at least one controller")
    names = [c.name for c in ctrls]
    if len(set(names)) != len(names):
        raise InputError(f"controller: each controller may appear once, got {names}")
    return ctrls


def _validate_gains(ctrls: tuple[Controller, ...], gains) -> dict[str, Any]:
    """The gains of a single law (``validate_gains``: defaults filled), or of several: every
    given gain checked (a name no law reads is an error), missing ones ``None`` (per-row
    defaults, :func:`_flat_gains`)."""
    if len(ctrls) == 1:
        return validate_gains(ctrls[0], gains)
    gains = {} if gains is None else gains
    if not isinstance(gains, Mapping):
        raise InputTypeError(f"gains must be a dict of arrays, got {type(gains).__name__}")
    names = gain_union(ctrls)
    unknown = sorted(set(gains) - set(names))
    if unknown:
        raise InputError(
            f"unknown gain(s) {unknown} for controllers {[c.name for c in ctrls]}; "
            f"expected {list(names)}"
        )
    out: dict[str, Any] = {}
    for name in names:
        if name in gains:  # checked (finite, >= 0) by the first law that reads it
            reader = next(c for c in ctrls if name in c.gain_names)
            out[name] = validate_gains(reader, {name: gains[name]})[name]
        else:
            out[name] = None
    return out


def _controller_index(ctrls, index):
    """The ``(...)`` int32 law index of each trial (``None`` for a single law)."""
    if len(ctrls) == 1:
        if index is None:
            return None
        value = _concrete(index)
        if value is None or np.any(np.asarray(value) != 0):
            raise InputError("controller_index: with a single controller every index must be 0")
        return None
    if index is None:
        raise InputError(
            f"controller_index is required with several controllers "
            f"({[c.name for c in ctrls]}): the index of each trial's controller"
        )
    index = jnp.asarray(index)
    if not jnp.issubdtype(index.dtype, jnp.integer):
        raise InputTypeError(f"controller_index must be integers, got dtype {index.dtype}")
    value = _concrete(index)
    if value is not None and value.size and (value.min() < 0 or value.max() >= len(ctrls)):
        raise InputError(
            f"controller_index must lie in [0, {len(ctrls) - 1}] (one of "
            f"{[c.name for c in ctrls]}), got values in [{value.min()}, {value.max()}]"
        )
    return index.astype(jnp.int32)


def _flat_gains(ctrls, merged, law, dtype, batch: tuple[int, ...]):
    """The gains as scalars or flat ``(size,)`` arrays; a gain missing from a mixed batch takes
    each row's own law's default (:func:`dqjax.controllers.gain_table`)."""
    flat = {}
    size = int(np.prod(batch, dtype=np.int64))
    table = gain_table(ctrls) if len(ctrls) > 1 else {}
    for name, value in merged.items():
        if value is None:  # each row's own default; ``law`` is already flat
            flat[name] = jnp.asarray(table[name], dtype)[law]
            continue
        v = jnp.asarray(value, dtype)
        if v.ndim == 0:
            flat[name] = v
        else:
            try:
                flat[name] = jnp.broadcast_to(v, batch).reshape(size)
            except ValueError as e:
                raise InputError(
                    f"gain {name!r} of shape {tuple(v.shape)} does not broadcast against the "
                    f"batch shape {batch}"
                ) from e
    return flat


def _concrete(x) -> np.ndarray | None:
    try:
        return np.asarray(x)
    except Exception:  # a tracer: nothing to inspect
        return None


@jax.jit
def _unit_violations(goal, atol):
    """How many finite goals are not unit dual quaternions, and the first of them: ``(count,
    flat index, |r|², ⟨r, s⟩)`` (scalars: only they leave the device)."""
    g = goal.reshape(-1, 8)
    r, s = g[:, :4], g[:, 4:]
    r2, rs = jnp.sum(r * r, axis=-1), jnp.sum(r * s, axis=-1)
    finite = jnp.all(jnp.isfinite(g), axis=-1)
    bad = finite & ~((jnp.abs(r2 - 1.0) <= atol) & (jnp.abs(rs) <= atol))
    first = jnp.argmax(bad)
    return jnp.sum(bad), first, r2[first], rs[first]


def _check_unit_goals(goal) -> None:
    """A finite goal must be a unit dual quaternion (to ``dq.is_unit``'s dtype-aware tolerance):
    anything else is not a pose, and the loop would silently report errors of metres. Non-finite
    goals are let through (the trial is flagged ``diverged``); traced goals cannot be inspected.
    Checked where the goals are, by a small reduction: copying a million goals to the host and
    checking them in numpy took ~0.1 s per call, as long as 200 steps of the loop on an H100."""
    if isinstance(goal, jax.core.Tracer):
        return
    atol = dq.unit_tolerance(goal.dtype)
    count, first, r2, rs = jax.device_get(_unit_violations(goal, atol))  # one transfer
    if count:
        index = tuple(int(i) for i in np.unravel_index(int(first), goal.shape[:-1]))
        raise InputError(
            f"goal must hold unit dual quaternions (|r|^2 = 1, <r, s> = 0): {int(count)} of "
            f"{int(np.prod(goal.shape[:-1]))} are not; the first, at index {index}, has "
            f"|r|^2 = {float(r2):.6g}, <r, s> = {float(rs):.3g} (pass normalize_goal=True to "
            "normalise them)"
        )


class _Prepared(NamedTuple):
    static: _Static
    args: tuple  # (gains, q0, goal, scalars, plant_params, law), flat batch
    batch: tuple[int, ...]
    size: int
    n: int
    dtype: Any


FUSION_BOUNDARIES = (True, False, "everywhere")
"""The values of ``rollout(fusion_boundaries=...)``: on the CPU (default), none, or everywhere."""


def as_fusion_boundaries(value) -> tuple[bool, bool]:
    """``(boundaries, accelerator_boundaries)`` of :class:`StepConfig` from a value of
    :data:`FUSION_BOUNDARIES`: ``True`` the CPU's boundaries, ``False`` none, ``"everywhere"``
    also ``optimization_barrier`` boundaries on an accelerator."""
    if isinstance(value, bool | np.bool_):
        return bool(value), False
    if value == "everywhere":
        return True, True
    raise InputError(f"fusion_boundaries must be one of {FUSION_BOUNDARIES}, got {value!r}")


def as_solve(solve) -> Solve:
    """A validated :class:`~dqjax.kinematics.solve.Solve` from ``None`` (the default: flange
    frame, variable damping), a ``Solve``, or a mapping of its fields."""
    if solve is None:
        return Solve()
    if isinstance(solve, Mapping):
        unknown = set(solve) - set(Solve._fields)
        if unknown:
            raise InputError(f"unknown solve settings {sorted(unknown)}; valid: {Solve._fields}")
        solve = Solve(**solve)
    if not isinstance(solve, Solve):
        raise InputError(f"solve must be a dqjax.kinematics.solve.Solve, got {solve!r}")
    return solve.validate()


def _prepare(
    model,
    controller,
    gains,
    q0,
    goal,
    *,
    plant,
    plant_options,
    dt,
    steps,
    record_every,
    tolerance,
    damping,
    backend,
    goal_tolerance,
    unroll,
    objective,
    fusion_boundaries,
    normalize_goal=False,
    solve=None,
    controller_index=None,
    kernel=None,
    steps_per_kernel=None,
) -> _Prepared:
    """Check and flatten the arguments of :func:`rollout` (and :func:`run_objective`)."""
    ctrls = _controllers(controller)
    law = _controller_index(ctrls, controller_index)
    solve = as_solve(solve)
    boundaries, accelerator_boundaries = as_fusion_boundaries(fusion_boundaries)
    q0 = jnp.asarray(q0)
    if not jnp.issubdtype(q0.dtype, jnp.floating):
        q0 = q0.astype(jnp.result_type(float))
    dtype = q0.dtype
    n = int(model.n_joints)
    if q0.ndim == 0 or q0.shape[-1] != n:
        raise InputError(f"q0 must have shape (..., {n}), got shape {tuple(q0.shape)}")
    goal = jnp.asarray(goal, dtype)
    if goal.ndim == 0 or goal.shape[-1] != 8:
        raise InputError(
            f"goal must have shape (..., 8) or (..., K, 8), got shape {tuple(goal.shape)}"
        )
    if normalize_goal:
        goal = dq.normalize(goal)
    _check_unit_goals(goal)
    sequence = goal.ndim > q0.ndim
    if sequence and goal.shape[-2] < 1:
        raise InputError(f"goal sequence must hold at least one goal, got shape {goal.shape}")
    goal_batch = goal.shape[:-2] if sequence else goal.shape[:-1]
    steps = check_int(steps, "steps")
    record_every = check_int(record_every, "record_every", allow_none=True)
    if record_every is not None and steps % record_every:
        raise InputError(f"record_every={record_every} must divide steps={steps}")
    if len(tolerance) != 2:
        raise InputError(f"tolerance must be (position m, rotation rad), got {tolerance!r}")
    unroll = check_int(unroll, "unroll")
    if backend not in ("dq", "mjx"):
        raise InputError(f"backend must be 'dq' or 'mjx', got {backend!r}")
    dt_value = _concrete(dt)
    if dt_value is not None and not (np.all(np.isfinite(dt_value)) and np.all(dt_value > 0)):
        raise InputError(f"dt must be a finite time step > 0 (seconds), got {dt!r}")
    plant_obj, plant_params = split_plant_options(model, plant, dict(plant_options or {}))
    plant_params = {k: jnp.asarray(v, dtype) for k, v in plant_params.items()}
    merged = _validate_gains(ctrls, gains)
    gain_batch = {k: jnp.shape(v) for k, v in merged.items() if v is not None}
    law_batch = () if law is None else law.shape
    try:
        batch = jnp.broadcast_shapes(q0.shape[:-1], goal_batch, law_batch, *gain_batch.values())
    except ValueError as e:
        extra = "" if law is None else f", controller_index {law_batch}"
        raise InputError(
            f"batch shapes of q0 {q0.shape[:-1]}, goal {goal_batch}{extra} and gains "
            f"{gain_batch} do not broadcast"
        ) from e
    size = int(np.prod(batch, dtype=np.int64))
    q0_flat = jnp.broadcast_to(q0, (*batch, n)).reshape(size, n)
    tail = goal.shape[-2:] if sequence else (8,)
    goal_flat = jnp.broadcast_to(goal, (*batch, *tail)).reshape(size, *tail)
    if law is not None:
        law = jnp.broadcast_to(law, batch).reshape(size)
    flat_gains = _flat_gains(ctrls, merged, law, dtype, batch)
    # Bound violations are counted for the laws that read both bounds (the bounded laws).
    bounded = tuple({"theta_mu", "d_mu"} <= set(c.gain_names) for c in ctrls)
    cfg = StepConfig(
        controllers=ctrls,
        plant=plant_obj,
        backend=backend,
        sequence=sequence,
        bounded=bounded,
        objective=objective,
        differentiable=False,
        boundaries=boundaries,
        solve_frame=solve.frame,
        damping_scheme=solve.damping,
        accelerator_boundaries=accelerator_boundaries,
    )
    kernel_opts = as_kernel(kernel, steps_per_kernel)
    if kernel_opts is not None:
        check_config(cfg, is_concrete(model))
        if record_every is not None and record_every % kernel_opts.steps:
            raise InputError(
                f"with kernel='pallas', record_every={record_every} must be a multiple of "
                f"steps_per_kernel={kernel_opts.steps}"
            )
    static = _Static(cfg, steps, record_every, unroll, None, kernel_opts)
    g_tol = defaults.GOAL_TOLERANCE if goal_tolerance is None else goal_tolerance
    numbers = (dt, tolerance[0], tolerance[1], damping, g_tol, solve.epsilon, solve.lambda2_max)
    scalars = tuple(jnp.asarray(x, dtype) for x in numbers)
    for k, v in plant_params.items():
        if v.ndim:
            try:
                plant_params[k] = jnp.broadcast_to(v, batch).reshape(size)
            except ValueError as e:
                raise InputError(
                    f"plant option {k!r} of shape {v.shape} does not broadcast against the batch "
                    f"shape {batch}"
                ) from e
    args = (flat_gains, q0_flat, goal_flat, scalars, plant_params, law)
    return _Prepared(static, args, batch, size, n, dtype)


def _execute(model, prep: _Prepared, devices=None, compile_only: bool = False):
    """Run the compiled rollout of ``prep``, its trials split over ``devices`` (default: every
    local device; ``dqjax.parallel.batch_devices``). ``compile_only``: compile it into JAX's
    caches, run nothing, return ``None``."""
    static, args = prep.static, prep.args
    if is_concrete(model):
        result = split_over_devices(
            _Bound(model, static), args, prep.size, devices=devices, compile_only=compile_only
        )
        if result is None:
            if compile_only:
                _core_jit.lower(model, *args, static=static).compile()
                return None
            result = _core_jit(model, *args, static=static)
        return None if compile_only else result
    if compile_only:
        _core_traced_jit.lower(model, *args, static=static).compile()
        return None
    return _core_traced_jit(model, *args, static=static)


def rollout(
    model,
    controller: str | Controller | Sequence[str | Controller],
    gains: Mapping[str, ArrayLike] | None,
    q0: Float[ArrayLike, "*b n"],
    goal: Float[ArrayLike, "*b 8"] | Float[ArrayLike, "*b K 8"],
    *,
    plant: str | Plant = "panda",
    plant_options: Mapping[str, Any] | None = None,
    dt: float = defaults.DT,
    steps: int = 2000,
    record_every: int | None = None,
    tolerance: tuple[float, float] = TOLERANCE,
    damping: float = defaults.DAMPING,
    backend: str = "dq",
    goal_tolerance: float | None = None,
    unroll: int = 1,
    fusion_boundaries: bool | str = True,
    normalize_goal: bool = False,
    solve: Solve | Mapping[str, Any] | None = None,
    controller_index: ArrayLike | None = None,
    devices=None,
    compile_only: bool = False,
    kernel: str | Pallas = "xla",
    steps_per_kernel: int | None = None,
) -> Rollout | None:
    """Run a batch of closed-loop pose-to-pose trials and return their metrics (and recordings).

    Args:
        model: the kinematic chain (``dqjax.kinematics.panda()`` or ``chain_from_mujoco``).
        controller: a registered name (``"proportional"``, ``"bounded"``, ``"bounded_ratio"``,
            ``"sjoberg"``, ``"cosine"``, ``"decoupled"``; the baselines ``"dqr_pose"``,
            ``"dqr_pose_filtered"``, ``"sclerp_track"``) or a ``Controller``; or a sequence of
            them, with ``controller_index`` saying which one each trial runs: one compiled
            program for all of them (``dqjax.loop.step``, "Several laws in one program").
        gains: dict of gains (missing ones take the controller's defaults); each value a scalar or
            an array broadcasting against the batch shape. Changing values never recompiles.
            With several controllers: any gain that one of them reads; a row's law ignores the
            others, and a gain not given takes each row's own controller's default.
        q0: start joint angles ``(..., n)`` (rad); its dtype (float32/float64) is the run's dtype.
        goal: the goal flange pose, a unit dual quaternion ``(..., 8)``, or a goal sequence
            ``(..., K, 8)`` (it has more axes than ``q0``) visited in order, switching when the
            error-screw norm falls below ``goal_tolerance``; the metrics refer to the last goal.
        plant: plant name for ``dqjax.plants.get_plant`` (``"panda"``, the default: libfranka's
            rate limits and the joint limits; ``"ideal"``; ``"lag"``; ``"mjx"``: rigid-body
            dynamics behind a velocity servo, ``dqjax.mjx_plant``) or a ``Plant``.
        plant_options: options of the plant (e.g. ``{"tau": 0.02}``, ``{"mode": "clip"}``);
            numeric parameters such as ``tau`` are traced (a new value does not recompile), flags
            and modes are static.
        dt: control period (s), default ``dqjax.defaults.DT`` (the paper's 1/970 s).
        steps: number of control steps ``N``; the run covers ``[0, N dt]``.
        record_every: record ``q``, pose and error norm every this many steps (must divide
            ``steps``); ``None`` records nothing.
        tolerance: ``(position m, rotation rad)`` for ``converged`` and ``t_converge``.
        damping: ``z`` of the constant damping scheme (eq. 41), default ``dqjax.defaults.DAMPING``
            (used only with ``solve=Solve(damping="constant")``).
        backend: kinematics backend (``"dq"`` or ``"mjx"``).
        goal_tolerance: switching tolerance of goal sequences (default
            ``dqjax.defaults.GOAL_TOLERANCE``).
        unroll: time steps per scan iteration (speed only).
        fusion_boundaries: CPU fusion boundaries in the compiled step (speed only: the numbers
            are the same without them; ``docs/performance.md``); ``False``: none;
            ``"everywhere"``: also on a GPU, as ``optimization_barrier`` — the default loop then
            compiles ~3× faster there and runs ~1.5× slower (H200, batch 65,536: 11.6 → 3.5 s,
            16.9 → 26.0 ms for 200 steps), for interactive work on small batches.
        normalize_goal: normalise the goals (``dq.normalize``) instead of rejecting a goal that is
            not a unit dual quaternion.
        solve: how twists become joint velocities, a ``dqjax.kinematics.solve.Solve`` (or a dict
            of its fields); default ``Solve()``: every law's twist in flange coordinates
            ``(ω, ṗ)`` solved with ``J_g``, variable damping (zero unless ``σ_min(J) < ε``).
            ``dqjax.kinematics.solve.PAPER_SOLVE`` is the paper's (``J_s``, constant ``z``).
        controller_index: with several controllers, the index (into ``controller``) of each
            trial's law, integers broadcasting against the batch shape; traced (new values never
            recompile). ``bound_violations`` counts only for rows of bounded laws.
        devices: the local devices the trials are sharded over (``jax.sharding`` mesh, one shard
            per device, no communication): ``None``/``"all"`` every local device of the platform
            in use, a number ``N`` the first ``N``, or a sequence of devices
            (``dqjax.parallel.batch_devices``). Speed only: the numbers do not depend on it.
        compile_only: compile the program these arguments run (into JAX's caches: a later call
            with arguments of the same shapes runs at once) and return ``None`` without running
            it; for compiling while something else runs (``dqjax sweep`` compiles its rollout
            while it samples the trials).
        kernel: ``"xla"`` (default: the step as a ``lax.scan`` of XLA fusions, the reference) or
            ``"pallas"`` (GPU: the fused multi-step Pallas kernel of :mod:`dqjax.loop.kernel`,
            ``steps_per_kernel`` steps per call with the carry on chip; the same numbers to float
            rounding; 3.8-4.4x the XLA path's throughput on an H100 for the default loop at batch
            1,048,576, but its first call there compiles for ~3.5 minutes, against ~10-16 s for
            the XLA path: for large sweeps and benchmarks, not for notebooks;
            ``docs/performance.md``), or a
            :class:`dqjax.loop.kernel.Pallas` with its options (block size,
            ``num_warps``, ``interpret=True`` to run it on CPU). Not for goal sequences, the
            ``"mjx"`` backend or a traced chain; ``record_every`` must be a multiple of
            ``steps_per_kernel``. ``jax.grad`` works: its backward pass runs the XLA path.
        steps_per_kernel: ``K`` of the pallas kernel (default ``Pallas.steps``).

    Returns:
        A :class:`Rollout`; ``metrics`` maps each name of ``metric_names`` to a ``(...)`` array,
        then the plant's own (``Plant.metric_names``: the ``"mjx"`` plant's peak torques).
        ``jax.grad`` (reverse mode) of a floating metric is supported; see the module docstring.

    Raises:
        dqjax.errors.InputError (a ``ValueError``; ``InputTypeError`` also a ``TypeError``): bad
            shapes, unknown names, bad options, ``dt`` ≤ 0 or non-finite, a finite goal that is
            not a unit dual quaternion (checked outside ``jit`` only).
    """
    prep = _prepare(
        model,
        controller,
        gains,
        q0,
        goal,
        plant=plant,
        plant_options=plant_options,
        dt=dt,
        steps=steps,
        record_every=record_every,
        tolerance=tolerance,
        damping=damping,
        backend=backend,
        goal_tolerance=goal_tolerance,
        unroll=unroll,
        objective=None,
        fusion_boundaries=fusion_boundaries,
        normalize_goal=normalize_goal,
        solve=solve,
        controller_index=controller_index,
        kernel=kernel,
        steps_per_kernel=steps_per_kernel,
    )
    _check_kernel_platform(prep.static.kernel, devices)
    if compile_only:
        return _execute(model, prep, devices, compile_only=True)
    out, records, _ = _execute(model, prep, devices)
    batch, n, dtype = prep.batch, prep.n, prep.dtype
    # in table order (a compiled function returns its dict sorted by key)
    names = (*A.metric_names(n, prep.static.cfg.sequence), *prep.static.cfg.plant.metric_names)
    out = {k: out[k] if out[k].shape == batch else out[k].reshape(batch) for k in names}
    if records is None:
        return Rollout(t=None, q=None, pose=None, error_norm=None, metrics=out)
    q_rec, pose_rec, err_rec = records
    assert record_every is not None  # records exist only when recording
    T = q_rec.shape[1]
    t = jnp.arange(T, dtype=dtype) * (jnp.asarray(dt, dtype) * record_every)
    return Rollout(
        t=t,
        q=q_rec.reshape(*batch, T, n),
        pose=pose_rec.reshape(*batch, T, 8),
        error_norm=err_rec.reshape(*batch, T),
        metrics=out,
    )


def _check_kernel_platform(kernel: Pallas | None, devices) -> None:
    """The pallas kernel lowers to Triton (GPU); on CPU only its interpret mode runs."""
    if kernel is None or kernel.interpret:
        return
    if devices is None or isinstance(devices, str | int):
        platform = jax.default_backend()
    else:
        platform = next(iter(devices)).platform
    if platform not in ("gpu", "cuda", "rocm"):
        raise InputError(
            f"kernel='pallas' runs on a GPU (Triton); the platform here is {platform!r}: use "
            "kernel='xla', or kernel=dqjax.loop.kernel.Pallas(interpret=True) (slow; for tests)"
        )


def _objective_core(chain, gains, q0, goal, scalars, plant_params, law, static: _Static):
    metrics, _, terms = _core(chain, gains, q0, goal, scalars, plant_params, law, static=static)
    return metrics, terms


# The objective is always traced in the differentiable configuration: it exists to be
# differentiated, by jax.grad or jax.value_and_grad around this function.
_objective_jit = jax.jit(_objective_core, static_argnums=(0,), static_argnames=("static",))
_objective_traced_jit = jax.jit(_objective_core, static_argnames=("static",))


def run_objective(
    model,
    controller: str | Controller,
    gains: Mapping[str, ArrayLike] | None,
    q0,
    goal,
    objective: Objective,
    *,
    plant: str | Plant = "panda",
    plant_options: Mapping[str, Any] | None = None,
    dt: float = defaults.DT,
    steps: int = 2000,
    tolerance: tuple[float, float] = TOLERANCE,
    damping: ArrayLike = defaults.DAMPING,
    backend: str = "dq",
    goal_tolerance: float | None = None,
    chunk: int | None = None,
    solve: Solve | Mapping[str, Any] | None = None,
) -> tuple[dict[str, Array], dict[str, Array]]:
    """The rollout's metrics and the tuning objective's per-trial terms of a batch, from one
    differentiable scan (the same step as :func:`rollout`; arguments as there).

    Meant to be differentiated (``jax.grad`` / ``jax.value_and_grad`` of a function of the terms):
    it runs in the differentiable configuration, rematerialised in chunks of ``chunk`` steps
    (default: every step a checkpoint while the stored carries take at most
    :data:`REMAT_STEP_BYTES`, else ≈ ``√steps``; ``chunk=1`` is the former). Returns
    ``(metrics, terms)``, each a dict of ``(...)`` arrays; the terms are those of
    :data:`dqjax.loop.objective.TERMS`.
    """
    prep = _prepare(
        model,
        controller,
        gains,
        q0,
        goal,
        plant=plant,
        plant_options=plant_options,
        dt=dt,
        steps=steps,
        record_every=None,
        tolerance=tolerance,
        damping=damping,
        backend=backend,
        goal_tolerance=goal_tolerance,
        unroll=1,
        objective=objective,
        fusion_boundaries=False,
        solve=solve,
    )
    static = _differentiable(prep.static)._replace(
        chunk=check_int(chunk, "chunk", allow_none=True)  # None: automatic (_scan)
    )
    if is_concrete(model):
        metrics, terms = _objective_jit(model, *prep.args, static=static)
    else:
        metrics, terms = _objective_traced_jit(model, *prep.args, static=static)
    batch = prep.batch
    return (
        {k: v.reshape(batch) for k, v in metrics.items()},
        {k: v.reshape(batch) for k, v in terms.items()},
    )
