"""Joint-level plants: how a commanded joint velocity moves the arm over one time step.

Pure functions over explicit state, optax style::

    plant = get_plant("lag", chain, tau=0.02, saturate_velocity=True)
    state = plant.init(q0)
    state, info = plant.step(plant.params, state, q_dot_cmd, dt)

``step`` takes ``joint_axis=-1`` (arrays ``(..., n)``, the default) or ``joint_axis=0`` (arrays
``(n, ...)``, joints first: the rollout's structure-of-arrays layout); per-trial parameters
``(...)`` broadcast accordingly.

- ``ideal``: perfect velocity tracking, ``q ← q + dt q̇_cmd`` (explicit Euler, math.md §6). With it,
  a gain only rescales time.
- ``first_order_lag``: the actual joint velocity follows the command with a first-order lag of
  time constant ``τ``, ``τ q̈ = q̇_cmd − q̇``, discretised exactly for a command held over the step
  (zero-order hold). With a lag the path depends on the gain, as in the paper's experiments
  (math.md errata).

Options of both: velocity saturation at ``chain.velocity_limit`` (the command is clipped per joint,
``"clip"``, or scaled as a whole so that every joint is within its limit, ``"scale"``, which keeps
the direction of the joint motion) and joint-limit clamping (``q`` clipped into
``[chain.lower, chain.upper]``; the actual velocity of a clamped joint is set to 0).

``info`` holds per-step flags ``(..., n)`` that are computed whether or not the option is on:

- ``velocity_saturated``: ``|q̇_cmd| > velocity_limit`` (clipped or scaled when saturation is on);
- ``limit_hit``: the step would take the joint outside its limits (clamped when clamping is on;
  on ``panda`` the last-resort hard stop);
- ``rate_limited`` (``panda`` only): the rate limiter (position braking included) changed the
  joint's command.

- ``panda`` (the default of ``dqjax.evaluate``, ``dqjax sweep`` and ``make demo``): a motion a Panda
  could make. The command first passes a joint-velocity rate limiter like libfranka's
  ``franka::limitRate`` (:func:`rate_limit`: velocity, acceleration and jerk limits of
  ``chain.velocity_limit``, ``acceleration_limit``, ``jerk_limit``, given the last commanded
  velocity and acceleration, finite differences over ``dt``), whose velocity bounds also brake
  each joint before its position limits: ``|q̇|`` toward a limit at distance ``d`` is bounded by
  ``v(d) = sqrt(2 a_b d + c²) − c`` with ``a_b = BRAKE_FRACTION·a_max`` (½) and ``c = 4 a_b/g_p``,
  approached at the gain ``g_p = j_max/(a_max + a_b)`` (:func:`position_velocity_bounds` says
  why: so that the jerk limit holds from any state, and the joint stops at the limit without
  crossing it). libfranka's ``limitRate`` for the Panda has no position part (libfranka ≥ 0.9
  feeds position-dependent bounds of the same ``sqrt`` form to it for the FR3); this is an
  extra layer. The joints then follow the limited command exactly (``tau = 0``, default) or
  through the first-order lag ``τ``. A joint whose step would still cross a position limit (a
  last resort that random trials do not reach) is stopped there (its position clipped, its
  velocity and acceleration set to 0) and the step flagged ``limit_hit``. Mode ``"scale"``
  (default) scales the whole command by one factor so that every joint is within its limits,
  the position bounds included (the joint-space direction, hence the commanded path, is kept: a
  path that leads through a position limit stops on the path where the first joint reaches it);
  ``"clip"`` limits each joint on its own, as ``limitRate`` (a joint at its limit stops there,
  the others go on).

- ``mjx``: the Panda's rigid-body dynamics (the MJCF's published inertias, armature, damping,
  torque limits) stepped with MuJoCo MJX behind a joint-velocity servo with bias compensation,
  ``τ = qfrc_bias + K_v (q̇_cmd − q̇)`` clipped at the torque limits (:mod:`dqjax.mjx_plant`,
  imported on first use; ``docs/plants.md``).

Parameters (``params``, a dict pytree so ``jax.grad`` reaches them): ``{}`` for ``ideal``,
``{"tau": τ}`` for ``first_order_lag`` and ``panda``, ``{"kv": K_v}`` for ``mjx``.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Any

import jax
import jax.numpy as jnp
from jax import Array
from jaxtyping import ArrayLike, Float

from dqjax import defaults as _defaults
from dqjax._numerics import as_float, check_last_dim, materialize
from dqjax.errors import InputError, InputTypeError
from dqjax.kinematics.limits import clip_to_limits, clip_velocity

__all__ = [
    "PlantState",
    "Plant",
    "ideal",
    "first_order_lag",
    "panda",
    "mjx",
    "PandaState",
    "rate_limit",
    "RATE_LIMIT_MODES",
    "position_velocity_bounds",
    "BRAKE_FRACTION",
    "get_plant",
    "PLANTS",
    "DEFAULT_DT",
]

DEFAULT_DT = _defaults.DT
"""The paper's control-loop period (≈ 970 Hz, section 4.3); ``dqjax.defaults.DT``."""


@functools.partial(jax.tree_util.register_dataclass, data_fields=["q", "q_dot"], meta_fields=[])
@dataclasses.dataclass(frozen=True)
class PlantState:
    """State of a plant (a pytree).

    Attributes:
        q: ``(..., n)`` joint angles (rad).
        q_dot: ``(..., n)`` actual joint velocities (rad/s) over the last step (for ``ideal``, the
            velocity that was applied; for the lag, the velocity at the end of the step).
    """

    q: Array
    q_dot: Array


@dataclasses.dataclass(frozen=True)
class Plant:
    """A plant: ``init(q0) -> PlantState``; ``step(params, state, q_dot_cmd, dt) -> (state, info)``.

    ``params`` is a dict of arrays; ``plant.params`` returns a fresh dict of the defaults, ``None``
    uses them and missing names are filled from them. ``options`` records the constructor's options
    (for result tables).

    Hashable and compared by value — name, options, default parameters and the chain (by
    identity) — not by its functions, so two plants built with the same arguments are equal and
    share one compiled program as a static argument of ``jit``.
    """

    name: str
    init: Callable[..., Any] = dataclasses.field(compare=False)
    step: Callable[..., tuple[Any, dict[str, Array]]] = dataclasses.field(compare=False)
    default_params: tuple[tuple[str, float], ...] = ()
    options: tuple[tuple[str, Any], ...] = ()
    chain: Any = None  # the Chain whose limits the plant uses (compared by identity)
    # per-trial metrics the plant adds to a rollout from its final state (``"mjx"``: peak
    # torques), ``metrics(state, joint_axis=0) -> {name: (B,)}``, named by ``metric_names``
    metrics: Callable[..., dict[str, Array]] | None = dataclasses.field(default=None, compare=False)
    metric_names: tuple[str, ...] = ()

    @property
    def params(self) -> dict[str, float]:
        """The default parameters as a new dict (a pytree)."""
        return dict(self.default_params)


_SATURATION = ("clip", "scale")


def _check_options(chain, saturate_velocity, clamp_limits, saturation):
    if saturation not in _SATURATION:
        raise InputError(f"saturation must be one of {_SATURATION}, got {saturation!r}")
    if chain is None and (saturate_velocity or clamp_limits):
        raise InputError("a chain (with limits) is needed for saturate_velocity or clamp_limits")
    if chain is not None:
        for attr in ("lower", "upper", "velocity_limit", "n_joints"):
            if not hasattr(chain, attr):
                raise InputTypeError(
                    f"chain must have a {attr!r} attribute (a dqjax.kinematics.Chain)"
                )


def init_state(chain, q0, *, joint_axis: int = -1) -> PlantState:
    q0 = as_float(q0, "q0")
    if chain is not None:
        if joint_axis == 0:
            if q0.ndim == 0 or q0.shape[0] != chain.n_joints:
                raise InputError(
                    f"q0 must have shape ({chain.n_joints}, ...), got shape {tuple(q0.shape)}"
                )
        else:
            q0 = check_last_dim(q0, chain.n_joints, "q0")
    elif q0.ndim == 0:
        raise InputError(f"q0 must have shape (..., n), got shape {tuple(q0.shape)}")
    return PlantState(q=q0, q_dot=jnp.zeros_like(q0))


def per_joint(values, dtype, axis: int, ndim: int) -> Array:
    """A per-joint vector ``(n,)`` shaped to broadcast along ``axis`` of an ``ndim`` array."""
    v = jnp.asarray(values, dtype)
    if axis in (-1, ndim - 1):
        return v
    return v.reshape((v.shape[0],) + (1,) * (ndim - 1 - (axis % ndim)))


def _saturate(chain, q_dot_cmd, enabled: bool, mode: str, axis: int = -1):
    """Return the (possibly saturated) command and the ``velocity_saturated`` flags."""
    if chain is None:
        return q_dot_cmd, jnp.zeros(q_dot_cmd.shape, bool)
    v_max = per_joint(chain.velocity_limit, q_dot_cmd.dtype, axis, q_dot_cmd.ndim)
    flags = jnp.abs(q_dot_cmd) > v_max
    if not enabled:
        return q_dot_cmd, flags
    if mode == "clip":
        return clip_velocity(chain, q_dot_cmd, axis=axis), flags
    # "scale": one factor s = min(1, min_i v_max_i/|q̇_i|) for the whole vector (double where).
    over = jnp.max(jnp.where(flags, jnp.abs(q_dot_cmd) / v_max, 1.0), axis=axis, keepdims=True)
    return q_dot_cmd / over, flags


def _limits(chain, q_new, q_dot_new, enabled: bool, axis: int = -1):
    """Clamp ``q_new`` into the limits (if enabled); return ``(q, q_dot, limit_hit)``."""
    if chain is None:
        return q_new, q_dot_new, jnp.zeros(q_new.shape, bool)
    lo = per_joint(chain.lower, q_new.dtype, axis, q_new.ndim)
    hi = per_joint(chain.upper, q_new.dtype, axis, q_new.ndim)
    hit = (q_new < lo) | (q_new > hi)
    if not enabled:
        return q_new, q_dot_new, hit
    return clip_to_limits(chain, q_new, axis=axis), jnp.where(hit, 0.0, q_dot_new), hit


def check_command(state: Any, q_dot_cmd, dt, axis: int = -1):
    q_dot_cmd = as_float(q_dot_cmd, "q_dot_cmd")
    if axis not in (0, -1):
        raise InputError(f"joint_axis must be -1 (joints last) or 0 (joints first), got {axis}")
    if q_dot_cmd.shape != state.q.shape and (
        q_dot_cmd.ndim == 0 or q_dot_cmd.shape[axis] != state.q.shape[axis]
    ):
        shape = f"(..., {state.q.shape[-1]})" if axis == -1 else f"({state.q.shape[0]}, ...)"
        raise InputError(f"q_dot_cmd must have shape {shape}, got {tuple(q_dot_cmd.shape)}")
    dtype = jnp.result_type(state.q, q_dot_cmd)
    return q_dot_cmd.astype(dtype), _batch_param(dt, dtype, axis)


def _batch_param(x, dtype, axis: int) -> Array:
    """A per-trial parameter ``(...)`` shaped to broadcast against joint arrays."""
    return jnp.expand_dims(jnp.asarray(x, dtype), 0 if axis == 0 else -1)


def ideal(
    chain=None,
    *,
    saturate_velocity: bool = False,
    clamp_limits: bool = False,
    saturation: str = "clip",
) -> Plant:
    """Perfect velocity tracking: ``q ← q + dt q̇_cmd`` (math.md §6), optional saturation/clamp.

    Args:
        chain: a :class:`dqjax.kinematics.Chain` (its ``lower``, ``upper``, ``velocity_limit``);
            may be ``None`` when neither option is on (the flags are then all ``False``).
        saturate_velocity: clip (or scale) the command at ``chain.velocity_limit``.
        clamp_limits: clip ``q`` into the joint limits and zero the velocity of a clamped joint.
        saturation: ``"clip"`` (per joint) or ``"scale"`` (whole vector, direction kept).
    """
    _check_options(chain, saturate_velocity, clamp_limits, saturation)

    def step(params, state: PlantState, q_dot_cmd, dt=DEFAULT_DT, *, joint_axis: int = -1):
        q_dot_cmd, dt = check_command(state, q_dot_cmd, dt, joint_axis)
        q_dot, sat = _saturate(chain, q_dot_cmd, saturate_velocity, saturation, joint_axis)
        q, q_dot, hit = _limits(chain, state.q + dt * q_dot, q_dot, clamp_limits, joint_axis)
        return PlantState(q=q, q_dot=q_dot), {"velocity_saturated": sat, "limit_hit": hit}

    return Plant(
        name="ideal",
        init=functools.partial(init_state, chain),
        step=step,
        chain=chain,
        options=(
            ("saturate_velocity", saturate_velocity),
            ("clamp_limits", clamp_limits),
            ("saturation", saturation),
        ),
    )


def lag_coefficients(tau: ArrayLike, dt: ArrayLike) -> tuple[Array, Array]:
    """``(α, β)`` of the exact zero-order-hold discretisation of ``τ q̈ = u − q̇`` over ``dt``:

    ``q̇' = q̇ + α (u − q̇)`` and ``q' = q + dt u + β (q̇ − u)``, with ``α = 1 − exp(−dt/τ)`` and
    ``β = τ α`` (computed with ``expm1``). ``τ = 0`` gives the ideal plant (``α = 1``, ``β = 0``)
    with finite gradients (double where).
    """
    tau = as_float(tau, "tau")
    dt = jnp.asarray(dt, tau.dtype)
    positive = tau > 0
    tau_safe = jnp.where(positive, tau, 1.0)
    alpha = -jnp.expm1(-dt / tau_safe)
    return jnp.where(positive, alpha, 1.0), jnp.where(positive, tau_safe * alpha, 0.0)


def first_order_lag(
    chain=None,
    *,
    tau: float = 0.02,
    saturate_velocity: bool = False,
    clamp_limits: bool = False,
    saturation: str = "clip",
) -> Plant:
    """The actual joint velocity lags the command: ``τ q̈ = q̇_cmd − q̇`` (exact discretisation).

    Per step, with the (saturated) command ``u`` held constant and ``α = 1 − exp(−dt/τ)``:
    ``q̇ ← q̇ + α (u − q̇)`` and ``q ← q + dt u + τ α (q̇_old − u)`` (the exact integral of the
    velocity over the step). ``τ → 0`` gives :func:`ideal`. Saturation acts on the command (the
    actual velocity, a convex combination of past commands, then stays within the limits).

    Args:
        chain, saturate_velocity, clamp_limits, saturation: as for :func:`ideal`.
        tau: default time constant (s), stored in ``plant.params["tau"]``; pass another value (an
            array broadcasting against the batch, differentiable) in ``params`` to ``step``.
    """
    _check_options(chain, saturate_velocity, clamp_limits, saturation)
    if not (isinstance(tau, int | float) and tau >= 0):
        raise InputError(f"tau must be a number >= 0 (seconds), got {tau!r}")
    defaults = {"tau": float(tau)}

    def step(params, state: PlantState, q_dot_cmd, dt=DEFAULT_DT, *, joint_axis: int = -1):
        params = defaults if params is None else {**defaults, **params}
        q_dot_cmd, dt = check_command(state, q_dot_cmd, dt, joint_axis)
        u, sat = _saturate(chain, q_dot_cmd, saturate_velocity, saturation, joint_axis)
        tau_ = _batch_param(params["tau"], u.dtype, joint_axis)
        alpha, beta = lag_coefficients(tau_, dt)
        q_new = state.q + dt * u + beta * (state.q_dot - u)
        q_dot_new = state.q_dot + alpha * (u - state.q_dot)
        q, q_dot, hit = _limits(chain, q_new, q_dot_new, clamp_limits, joint_axis)
        return PlantState(q=q, q_dot=q_dot), {"velocity_saturated": sat, "limit_hit": hit}

    return Plant(
        name="lag",
        init=functools.partial(init_state, chain),
        step=step,
        chain=chain,
        default_params=tuple(defaults.items()),
        options=(
            ("saturate_velocity", saturate_velocity),
            ("clamp_limits", clamp_limits),
            ("saturation", saturation),
        ),
    )


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["q", "q_dot", "v_cmd", "a_cmd"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class PandaState:
    """State of the ``panda`` plant (a pytree): joint angles ``q``, actual velocities ``q_dot``,
    and the last commanded (rate-limited) velocity ``v_cmd`` and acceleration ``a_cmd`` that the
    rate limiter differentiates against (all ``(..., n)``)."""

    q: Array
    q_dot: Array
    v_cmd: Array
    a_cmd: Array


RATE_LIMIT_MODES = ("scale", "clip")

BRAKE_FRACTION = 0.5
"""``f``: the ``panda`` plant brakes before a position limit at ``a_b = f·a_max`` (at most).

The rest, ``(1 − f) a_max``, is the margin that lets the jerk-limited limiter follow the braking
bound from any state (see :func:`position_velocity_bounds`)."""


def position_velocity_bounds(q, lower, upper, a_max, j_max, fraction: float = BRAKE_FRACTION):
    """The joint-velocity bounds ``(v_lo(q), v_hi(q))`` that brake a joint before its position
    limits, and the gain ``g_p`` with which the rate limiter approaches them.

    With ``d = max(upper − q, 0)`` the distance to the upper limit, ``a_b = f a_max`` and
    ``c = 4 a_b / g_p``::

        v_hi(q) = sqrt(2 a_b d + c²) − c,      g_p = j_max / (a_max + a_b)

    (and ``v_lo(q) = −(sqrt(2 a_b d_lo + c²) − c)``, ``d_lo = max(q − lower, 0)``). A joint that
    moves at ``v_hi`` decelerates at ``a_b v/(v + c) ≤ a_b`` and stops at the limit: far from it
    the bound is the constant-deceleration profile ``sqrt(2 a_b d)``; near it (``d ≪ c²/a_b``) it
    is linear, ``v_hi ≈ (g_p/4) d``, so that the limiter's first-order approach (gain ``g_p``)
    to it is critically damped, ``d̈ + g_p ḋ + (g_p²/4) d = 0``: the joint creeps to the limit
    without crossing it. ``c > 0`` also keeps the square root away from 0 (finite gradients at
    ``d = 0`` without a double where).

    The gain: libfranka's safe interval approaches a velocity bound ``V`` with the acceleration
    ``(j_max/a_max)(V − v)``, whose jerk is ``(j_max/a_max)(V̇ − a)``. For a constant ``V``
    (libfranka's velocity limit) that is at most ``j_max`` for ``|a| ≤ a_max``; for a bound that
    falls at up to ``a_b`` while the joint still accelerates at ``a_max`` it would be
    ``j_max (1 + f)``. With ``g_p = j_max/(a_max + a_b)`` it is at most ``j_max`` again (``|V̇| ≤
    a_b`` along the motion, since ``v`` stays below ``v_hi + c/4``). The plant hands the bounds
    to :func:`rate_limit` as the velocity limits ``v + (g_p a_max/j_max)(v_hi(q) − v)`` (capped
    at ``±v_max``), which the limiter's gain ``j_max/a_max`` turns into ``g_p (v_hi(q) − v)``.

    Args:
        q: joint angles, broadcasting against the per-joint ``lower``, ``upper``, ``a_max``,
            ``j_max``.
        fraction: ``f`` (0 < f ≤ 1).

    Returns:
        ``(v_lo, v_hi, g_p)``.
    """
    a_b = fraction * a_max
    g_p = j_max / (a_max + a_b)
    c = 4.0 * a_b / g_p
    c2, two_ab = c * c, 2.0 * a_b
    v_hi = jnp.sqrt(two_ab * jnp.maximum(upper - q, 0.0) + c2) - c
    v_lo = c - jnp.sqrt(two_ab * jnp.maximum(q - lower, 0.0) + c2)
    return v_lo, v_hi, g_p


def _accel_bounds(v_last, v_lo, v_hi, a_max, j_max, dt):
    """libfranka's "safe" acceleration interval of the next step: ``(j_max/a_max)(V − v_last)``
    for the velocity bounds ``V = v_lo, v_hi``, clipped to ``±a_max``. Where a model has no
    acceleration or jerk limit (``inf``) the gain ``j_max/a_max`` is replaced by ``1/dt`` (the
    velocity limit reached in one step)."""
    finite = jnp.isfinite(a_max) & jnp.isfinite(j_max)
    gain = jnp.where(finite, j_max / jnp.where(finite, a_max, 1.0), 1.0 / dt)
    safe_max = jnp.minimum(gain * (v_hi - v_last), a_max)
    safe_min = jnp.maximum(gain * (v_lo - v_last), -a_max)
    return safe_min, safe_max


def _limit(q_dot_cmd, v_last, a_last, safe_min, safe_max, j_dt, dt, mode: str, axis: int):
    """The rate limiter of :func:`rate_limit` given the safe acceleration interval and
    ``j_dt = j_max·dt``, written on velocities (``v_last + a·dt`` for each acceleration bound ``a``)
    so that it needs no division by ``dt``: where no bound binds the output is the command itself.
    """
    w = v_last + a_last * dt  # the velocity at the last acceleration
    jerk_lo, jerk_hi = w - j_dt * dt, w + j_dt * dt
    safe_lo, safe_hi = v_last + safe_min * dt, v_last + safe_max * dt
    if mode == "clip":
        # libfranka's order: the jerk limit, then the safe interval, its lower bound last
        v_j = jnp.maximum(jnp.minimum(q_dot_cmd, jerk_hi), jerk_lo)
        v_out = jnp.maximum(jnp.minimum(v_j, safe_hi), safe_lo)
        return v_out, v_out != q_dot_cmd
    if mode != "scale":
        raise InputError(f"rate-limit mode must be one of {RATE_LIMIT_MODES}, got {mode!r}")
    # computed once (XLA:CPU would otherwise recompute them in the factor and in the output)
    lo_v, hi_v = materialize((jnp.maximum(jerk_lo, safe_lo), jnp.minimum(jerk_hi, safe_hi)))
    pos, neg = q_dot_cmd > 0, q_dot_cmd < 0
    r = 1.0 / jnp.where(pos | neg, q_dot_cmd, 1.0)  # one division per joint, two products
    lo_s, hi_s = lo_v * r, hi_v * r
    big = jnp.asarray(jnp.inf, q_dot_cmd.dtype)
    s_up = jnp.where(pos, hi_s, jnp.where(neg, lo_s, big))
    zero_ok = (lo_v <= 0) & (hi_v >= 0)
    s_dn = jnp.where(pos, lo_s, jnp.where(neg, hi_s, jnp.where(zero_ok, -big, big)))
    s_hi = jnp.min(s_up, axis=axis, keepdims=True)
    s_lo = jnp.maximum(jnp.max(s_dn, axis=axis, keepdims=True), 0.0)
    feasible = (s_lo <= s_hi) & jnp.all(lo_v <= hi_v, axis=axis, keepdims=True)
    # the feasible factor closest to 1 (s > 1 where the arm cannot decelerate as fast as the
    # command does); infeasible: the value between the two bounds closest to 1
    s = materialize(jnp.where(feasible, jnp.clip(1.0, s_lo, s_hi), jnp.clip(1.0, s_hi, s_lo)))
    # Feasible: s q̇_cmd is within [lo_v, hi_v] (the clip only removes rounding). Infeasible: the
    # joints that cannot follow ``s q̇_cmd`` within one step are limited on their own (the others
    # follow it), so the direction is kept as closely as the jerk allows.
    v_out = jnp.clip(s * q_dot_cmd, lo_v, hi_v)
    return v_out, v_out != q_dot_cmd


def rate_limit(
    q_dot_cmd: Array,
    v_last: Array,
    a_last: Array,
    v_max,
    a_max,
    j_max,
    dt,
    mode: str = "scale",
    axis: int = -1,
    *,
    v_min=None,
) -> tuple[Array, Array]:
    """Rate-limit a joint-velocity command like libfranka's ``limitRate`` (rate_limiting.cpp).

    Per joint, with ``a = (q̇_cmd − v_last)/dt`` and jerk ``(a − a_last)/dt``:

    1. the jerk is clipped to ``±j_max``: ``a_j = a_last + clip(jerk) dt``;
    2. ``a_j`` is clipped to the safe interval ``[max((j/a)(v_min − v_last), −a_max),
       min((j/a)(v_max − v_last), a_max)]`` (upper bound first, then the lower one), which brakes
       the approach to the velocity limit within the jerk limit;
    3. the output is ``v_last + a_out dt`` (the command itself where nothing was clipped).

    ``v_min`` defaults to ``−v_max``; asymmetric bounds (libfranka ≥ 0.9's
    ``limitRate(upper, lower, ...)``) are how the ``panda`` plant brakes before a position limit
    (:func:`position_velocity_bounds`). The computation is done on velocities (step 3 applied to
    each bound), so it needs no division by ``dt``; the result is libfranka's up to rounding.

    ``mode="clip"`` is that, joint by joint. ``mode="scale"`` keeps the direction: the output is
    ``s q̇_cmd`` with the ``s ≥ 0`` closest to 1 for which every joint's ``s q̇_cmd`` passes steps
    1–2 unchanged (each joint allows an interval of ``s``; their intersection): ``s < 1`` slows the
    motion down, ``s > 1`` where the arm cannot decelerate as fast as the command does. Where no
    such ``s`` exists (the joints cannot turn to the command's direction within one step's jerk),
    ``s`` is the value between the bounds closest to 1 and the joints that cannot follow
    ``s q̇_cmd`` are limited on their own. Piecewise smooth: a clipped joint's output in ``"clip"``
    mode depends on the state only (zero gradient with respect to its command).

    Args:
        q_dot_cmd, v_last, a_last: the command and the last commanded velocity and acceleration,
            joints along ``axis``.
        v_max, a_max, j_max: per-joint limits broadcasting against them (``v_max``: the upper
            velocity bound).
        dt: the period (s), broadcasting.
        v_min: the lower velocity bound (default ``−v_max``), broadcasting.

    Returns:
        ``(v_out, rate_limited)``: the limited command and the per-joint flag "changed".
    """
    if mode not in RATE_LIMIT_MODES:
        raise InputError(f"rate-limit mode must be one of {RATE_LIMIT_MODES}, got {mode!r}")
    v_lo = -v_max if v_min is None else v_min
    safe_min, safe_max = _accel_bounds(v_last, v_lo, v_max, a_max, j_max, dt)
    return _limit(q_dot_cmd, v_last, a_last, safe_min, safe_max, j_max * dt, dt, mode, axis)


def _init_panda(chain, q0, *, joint_axis: int = -1) -> PandaState:
    base = init_state(chain, q0, joint_axis=joint_axis)
    zeros = jnp.zeros_like(base.q)
    return PandaState(q=base.q, q_dot=zeros, v_cmd=zeros, a_cmd=zeros)


def panda(chain=None, *, mode: str = "scale", tau: float = 0.0) -> Plant:
    """A Panda that could really make the motion (see the module docstring).

    Per step: the position-dependent velocity bounds ``[v_lo(q), v_hi(q)]`` that brake each joint
    before its position limits (:func:`position_velocity_bounds`); ``u, a = rate_limit(q̇_cmd,
    v_cmd, a_cmd)`` (libfranka's ``limitRate`` with those bounds, ``mode`` ``"scale"``: direction
    kept, default; ``"clip"``: per joint); the joints follow ``u`` exactly (``τ = 0``) or through
    the first-order lag ``τ q̈ = u − q̇`` (as :func:`first_order_lag`); a joint that would still
    cross a position limit is stopped at the limit (``limit_hit``, a last resort). The state
    (:class:`PandaState`) carries the last commanded velocity and acceleration.

    Args:
        chain: a :class:`dqjax.kinematics.Chain` with position, velocity, acceleration and jerk
            limits (default: the shipped Panda, ``dqjax.kinematics.panda()``). ``inf`` is no
            limit: without a finite speed limit the command is not scaled; without finite
            acceleration and jerk limits (the shipped KUKA LWR 4 and Barrett WAM) the speed limit
            is reached within one step, the jerk is free and the joint is not braked before its
            position limits (only the hard stop acts there; docs/kinematics.md, "More arms").
        mode: ``"scale"`` (default: the whole command scaled, so the commanded joint-space
            direction and the path stay those of the law) or ``"clip"`` (per joint, as libfranka).
        tau: default lag time constant (s, ≥ 0; traced, ``params["tau"]``); 0: exact tracking.
    """
    if chain is None:
        from dqjax.kinematics import panda as panda_chain  # noqa: PLC0415

        chain = panda_chain()
    _check_options(chain, True, True, "clip")
    for attr in ("acceleration_limit", "jerk_limit"):
        if not hasattr(chain, attr):
            raise InputTypeError(f"chain must have a {attr!r} attribute (a dqjax.kinematics.Chain)")
    if mode not in RATE_LIMIT_MODES:
        raise InputError(f"mode must be one of {RATE_LIMIT_MODES}, got {mode!r}")
    if not (isinstance(tau, int | float) and tau >= 0):
        raise InputError(f"tau must be a number >= 0 (seconds), got {tau!r}")
    defaults = {"tau": float(tau)}

    def step(params, state: PandaState, q_dot_cmd, dt=DEFAULT_DT, *, joint_axis: int = -1):
        params = defaults if params is None else {**defaults, **params}
        q_dot_cmd, dt = check_command(state, q_dot_cmd, dt, joint_axis)
        dtype, ndim = q_dot_cmd.dtype, q_dot_cmd.ndim

        def lim(values):
            return per_joint(values, dtype, joint_axis, ndim)

        v_max, a_max, j_max = (
            lim(chain.velocity_limit),
            lim(chain.acceleration_limit),
            lim(chain.jerk_limit),
        )
        lower, upper = lim(chain.lower), lim(chain.upper)
        # constants of the model (folded while tracing a concrete chain); a joint without a finite
        # acceleration or jerk limit is not braked (its hard stop remains)
        finite = jnp.isfinite(a_max) & jnp.isfinite(j_max)
        a_safe, j_safe = jnp.where(finite, a_max, 1.0), jnp.where(finite, j_max, 1.0)
        gain = jnp.where(finite, j_safe / a_safe, 1.0 / dt)
        v, q = state.v_cmd, state.q
        v_lo, v_hi, g_p = position_velocity_bounds(q, lower, upper, a_safe, j_safe)
        inf = jnp.asarray(jnp.inf, dtype)
        g_p = jnp.where(finite, g_p, 0.0)
        # the safe interval: libfranka's for ±v_max, and the position bounds at the gain g_p
        safe_max = jnp.minimum(
            jnp.minimum(gain * (v_max - v), jnp.where(finite, g_p * (v_hi - v), inf)), a_max
        )
        safe_min = jnp.maximum(
            jnp.maximum(gain * (-v_max - v), jnp.where(finite, g_p * (v_lo - v), -inf)), -a_max
        )
        u, limited = materialize(  # once, not again in each of the outputs
            _limit(q_dot_cmd, v, state.a_cmd, safe_min, safe_max, j_max * dt, dt, mode, joint_axis)
        )
        sat = jnp.abs(q_dot_cmd) > v_max
        a_new = (u - v) * (1.0 / dt)
        tau_ = _batch_param(params["tau"], dtype, joint_axis)
        # once per step (XLA:CPU would otherwise evaluate expm1 once per joint and trial)
        alpha, beta = materialize(lag_coefficients(tau_, dt))
        q_new = q + dt * u + beta * (state.q_dot - u)
        q_dot_new = state.q_dot + alpha * (u - state.q_dot)
        # the last resort: a joint that would still cross a position limit is stopped there
        hit = (q_new < lower) | (q_new > upper)
        new = PandaState(
            q=jnp.clip(q_new, lower, upper),
            q_dot=jnp.where(hit, 0.0, q_dot_new),
            v_cmd=jnp.where(hit, 0.0, u),
            a_cmd=jnp.where(hit, 0.0, a_new),
        )
        return new, {"velocity_saturated": sat, "limit_hit": hit, "rate_limited": limited}

    return Plant(
        name="panda",
        init=functools.partial(_init_panda, chain),
        step=step,
        chain=chain,
        default_params=tuple(defaults.items()),
        options=(("mode", mode),),
    )


def mjx(chain=None, **options) -> Plant:
    """The Panda's rigid-body dynamics stepped with MuJoCo MJX behind a joint-velocity servo with
    gravity compensation (:func:`dqjax.mjx_plant.mjx_plant`, imported on first use)."""
    from dqjax.mjx_plant import mjx_plant  # noqa: PLC0415

    return mjx_plant(chain, **options)


PLANTS: Mapping[str, Callable[..., Plant]] = MappingProxyType(
    {"ideal": ideal, "lag": first_order_lag, "panda": panda, "mjx": mjx}
)
"""Plant constructors by name."""


def get_plant(name: str | Plant, chain=None, **options) -> Plant:
    """Build the plant called ``name`` (``"ideal"``, ``"lag"``, ``"panda"``, ``"mjx"``) for
    ``chain``.

    A :class:`Plant` is returned unchanged (``options`` must then be empty).

    Raises:
        ValueError: unknown name (listing the valid ones) or options given with a Plant.
    """
    if isinstance(name, Plant):
        if options:
            raise InputError("options cannot be applied to an already built Plant")
        return name
    if name not in PLANTS:
        raise InputError(f"unknown plant {name!r}; valid names: {', '.join(PLANTS)}")
    return PLANTS[name](chain, **options)


def step_response(
    tau: Float[ArrayLike, "*b"], t: Float[ArrayLike, "*b"]
) -> tuple[Float[Array, "*b"], Float[Array, "*b"]]:
    """Closed form of the lag's unit step response from rest: ``(q(t), q̇(t))`` with
    ``q̇ = 1 − e^{−t/τ}`` and ``q = t − τ (1 − e^{−t/τ})`` (for tests and docs)."""
    tau = as_float(tau, "tau")
    t = jnp.asarray(t, tau.dtype)
    return t + tau * jnp.expm1(-t / tau), -jnp.expm1(-t / tau)
