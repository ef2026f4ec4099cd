"""Kinematic twist controllers of the paper (eqs. 26–47) and a registry by name.

Every law is a pure function ``law(gains, pose, goal) -> twist`` with

- ``pose``, ``goal``: unit dual quaternions ``(..., 8)`` of the flange in the base frame,
- ``gains``: a dict of arrays (a pytree, so ``jax.grad`` and ``vmap`` reach it) whose entries
  broadcast against the batch shape of ``pose`` and ``goal``,
- the result: a 6-vector ``(..., 6)`` ordered rotation first.

The pose error is ``q̂_e = q̂_d ∘ q̂*`` (shortest path, eq. 20) with screw parameters
``(θ_e, d_e, ℓ_e, m_e)``. With a constant goal the error twist is ``ξ̂_e = −ξ`` (math.md §4), so the
*coupled* laws below return the commanded spatial twist ``ξ = (ω, v_O) = −ξ̂_e``,

    ω = λ_r ℓ_e,     v_O = λ_r m_e + λ_t ℓ_e,

which is to be solved with the spatial (screw) Jacobian ``J_s``. The *decoupled* law returns the
angular velocity and the flange velocity ``(ω, ṗ)`` for the geometric Jacobian ``J_g``.

Smoothness. ``ℓ_e`` and ``m_e`` are not smooth (``m_e`` grows like ``1/θ_e`` at small rotations
about an offset axis, ``ℓ_e`` is undefined at zero rotation), so every law is written in terms of
the screw logarithm ``2 ln q̂_e = (θ_e ℓ_e, d_e ℓ_e + θ_e m_e)`` (``dq.log``) and of ratios that stay
bounded, e.g. ``λ_r ℓ_e = (λ_r/θ_e) θ_e ℓ_e``. The only term that cannot be smooth is the split of
the log's dual part into ``d_e ℓ_e`` and ``θ_e m_e``: at ``θ_e = 0`` it depends on the direction of
a vanishing rotation. It appears multiplied by ``k_t − k_r`` (proportional law), so with
``k_r = k_t`` the proportional law is exactly ``k · 2 ln q̂_e``. For ``θ_e² ≤ eps`` of the dtype
(θ_e ≲ 3.5e-4 rad in float32, 1.5e-8 rad in float64: rounding noise of a pure translation) the error
is treated as a pure translation (``d_e ℓ_e`` = the whole dual part); values and gradients are
finite everywhere, including zero error, pure translation and ``θ_e → π`` (where ``ℓ_e`` flips
sign, as the shortest-path error does).

Bounds use ``min`` written as an element-wise ``where``; at the kink (``k_r θ_e = θ_μ``) the
gradient of the unsaturated branch is used.

Baselines (``BASELINES``; ``docs/controllers.md``, "Baselines"): DQ Robotics' pseudo-inverse
controllers with the pose objective, :func:`dqr_pose` and :func:`dqr_pose_filtered`, which return
joint velocities from the 8×n pose Jacobian (``Controller.jacobian == "pose"``; the loop sends them
unchanged), and :func:`sclerp_track`, a ScLERP reference tracked with feed-forward and the
proportional law. They read more than the pose and the goal (``Controller.context``,
:class:`LawContext`): the Jacobian, or the start of the motion and the time.

Equation numbers refer to the paper (Abaunza et al., Control Eng. Practice 128, 2022) as corrected
by ``shared/design/math.md`` (§4–5).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from types import MappingProxyType
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jaxtyping import ArrayLike, Float

from dqjax import dq, quat
from dqjax._numerics import (
    check_last_dim,
    cross_c,
    dot_c,
    on_components,
    safe_sqrt,
    sarray,
    smul,
    stack,
    unstack,
)
from dqjax.errors import InputError, InputTypeError

__all__ = [
    "Gains",
    "ErrorScrew",
    "error_screw",
    "proportional",
    "bounded",
    "bounded_ratio",
    "bounded_ratio_origin",
    "sjoberg",
    "cosine",
    "decoupled",
    "dqr_pose",
    "dqr_pose_filtered",
    "sclerp_track",
    "pose_jacobian",
    "min_jerk",
    "LawContext",
    "Controller",
    "CONTROLLERS",
    "get_controller",
    "own_reference",
    "validate_gains",
    "gain_union",
    "gain_table",
    "PAPER_CONTROLLERS",
    "BASELINES",
]

COMPONENTS = (
    "error_screw_c",
    "proportional_c",
    "bounded_c",
    "bounded_ratio_c",
    "bounded_ratio_origin_c",
    "sjoberg_c",
    "cosine_c",
    "decoupled_c",
    "dqr_pose_c",
    "dqr_pose_filtered_c",
    "sclerp_track_c",
    "pose_jacobian_c",
)
"""The component kernels of this module (package-internal API, not in ``__all__``; see
``docs/components.md``). The laws are also reachable as ``Controller.components``."""

Gains = dict[str, Array]
"""Gains of a law by name, e.g. ``{"k_r": 1.0, "k_t": 1.0}``; leaves broadcast against the batch."""


class ErrorScrew(NamedTuple):
    """The pose error ``q̂_e = q̂_d ∘ q̂*`` split into smooth pieces (all in the base frame).

    Attributes:
        q_e: ``(..., 8)`` the error dual quaternion, shortest path (``r_w ≥ 0``).
        theta: ``(...)`` rotation angle ``θ_e ∈ [0, π]``.
        d: ``(...)`` translation ``d_e`` along the screw axis (``‖t‖ ≥ 0`` for a pure translation).
        theta_l: ``(..., 3)`` ``θ_e ℓ_e`` (the log's real part).
        d_l: ``(..., 3)`` ``d_e ℓ_e``.
        theta_m: ``(..., 3)`` ``θ_e m_e``; ``d_l + theta_m`` is the log's dual part.
    """

    q_e: Array
    theta: Array
    d: Array
    theta_l: Array
    d_l: Array
    theta_m: Array

    @property
    def log(self) -> Array:
        """``2 ln q̂_e = (θ_e ℓ_e, d_e ℓ_e + θ_e m_e)``, shape ``(..., 6)``."""
        return jnp.concatenate([self.theta_l, self.d_l + self.theta_m], axis=-1)


def _pure_translation_threshold(dtype) -> float:
    # θ² below eps: the rotation is rounding noise; its direction carries no information.
    return float(np.finfo(np.dtype(dtype)).eps)


class _Screw(NamedTuple):
    """:class:`ErrorScrew` in component form (tuples of arrays of the batch shape)."""

    q_e: tuple
    theta: Array
    d: Array
    theta_l: tuple
    d_l: tuple
    theta_m: tuple


def error_screw_c(goal: tuple, pose: tuple) -> _Screw:
    q_e = dq.error_c(goal, pose)
    xi = dq.log_c(q_e)
    theta_l, v = xi[:3], xi[3:]
    theta2 = dot_c(theta_l, theta_l)
    rotating = theta2 > _pure_translation_threshold(theta2.dtype)
    theta2_safe = jnp.where(rotating, theta2, 1.0)
    # d ℓ = (v·ℓ) ℓ = (v·θℓ) θℓ / θ² (m ⊥ ℓ); a pure translation has θm = 0 and dℓ = v = t.
    v_dot_l = dot_c(v, theta_l)
    proj = v_dot_l / theta2_safe
    d_l = tuple(jnp.where(rotating, proj * t, vi) for t, vi in zip(theta_l, v, strict=True))
    theta = safe_sqrt(theta2)
    d_rot = v_dot_l * jax.lax.rsqrt(theta2_safe)
    d = jnp.where(rotating, d_rot, safe_sqrt(dot_c(v, v)))
    theta_m = tuple(vi - x for vi, x in zip(v, d_l, strict=True))
    return _Screw(q_e=q_e, theta=theta, d=d, theta_l=theta_l, d_l=d_l, theta_m=theta_m)


def error_screw(pose: Float[ArrayLike, "*b 8"], goal: Float[ArrayLike, "*b 8"]) -> ErrorScrew:
    """Screw decomposition of the pose error ``q̂_e = goal ∘ pose*`` (eqs. 16–20); see
    :class:`ErrorScrew`. Pure translation (``θ_e² ≤ eps``) gives ``d_l = t``, ``theta_m = 0``."""
    pose, goal = _inputs(pose, goal)
    e = error_screw_c(unstack(goal), unstack(pose))
    return ErrorScrew(
        q_e=stack(e.q_e),
        theta=e.theta,
        d=e.d,
        theta_l=stack(e.theta_l),
        d_l=stack(e.d_l),
        theta_m=stack(e.theta_m),
    )


def _gain(gains: Mapping[str, ArrayLike], name: str, dtype, law: str) -> Array:
    if not isinstance(gains, Mapping):
        raise InputTypeError(f"gains must be a dict of arrays, got {type(gains).__name__}")
    if name not in gains:
        raise InputError(
            f"gains for {law!r} must contain {name!r}; got {sorted(gains)} "
            f"(use validate_gains to fill defaults)"
        )
    return jnp.asarray(gains[name], dtype=dtype)


def _inputs(pose, goal) -> tuple[Array, Array]:
    pose = check_last_dim(pose, 8, "pose")
    goal = check_last_dim(goal, 8, "goal")
    dtype = jnp.result_type(pose, goal)
    return pose.astype(dtype), goal.astype(dtype)


def _bounded_scale(value: Array, bound: Array) -> Array:
    """``min(value, bound)/value`` for ``value ≥ 0``: 1 where unsaturated (also at value = 0).

    At the kink ``value = bound`` the unsaturated branch (scale 1, zero gradient) is taken.
    """
    saturated = value > bound
    return jnp.where(saturated, bound / jnp.where(saturated, value, 1.0), 1.0)


def _on_arrays(law_c: Callable):
    """The array form ``law(gains, pose, goal) -> (..., 6)`` of a component law."""

    def law(gains, pose, goal):
        pose, goal = _inputs(pose, goal)
        return on_components(lambda p, g: law_c(gains, p, g), pose, goal)

    return law


# The laws in component form: ``law_c(gains, pose, goal) -> 6-tuple`` with ``pose`` and ``goal``
# 8-tuples of arrays of one batch shape and the gains broadcasting against it. The rollout calls
# these directly (structure of arrays); the public functions below wrap them.


def proportional_c(gains, pose, goal):
    dtype = pose[0].dtype
    k_r = _gain(gains, "k_r", dtype, "proportional")
    k_t = _gain(gains, "k_t", dtype, "proportional")
    e = error_screw_c(goal, pose)
    return (
        *(k_r * x for x in e.theta_l),
        *(k_r * m + k_t * d for m, d in zip(e.theta_m, e.d_l, strict=True)),
    )


def bounded_c(gains, pose, goal):
    dtype = pose[0].dtype
    k_r = _gain(gains, "k_r", dtype, "bounded")
    k_t = _gain(gains, "k_t", dtype, "bounded")
    theta_mu = _gain(gains, "theta_mu", dtype, "bounded")
    d_mu = _gain(gains, "d_mu", dtype, "bounded")
    e = error_screw_c(goal, pose)
    # λ_r ℓ = k_r s_r θℓ with s_r = min(k_r θ, θ_μ)/(k_r θ); likewise λ_t ℓ = k_t s_t dℓ.
    lr = k_r * _bounded_scale(k_r * e.theta, theta_mu)
    lt = k_t * _bounded_scale(k_t * jnp.abs(e.d), d_mu)
    return (
        *(lr * x for x in e.theta_l),
        *(lr * m + lt * d for m, d in zip(e.theta_m, e.d_l, strict=True)),
    )


def _ratio_scale(xi, v, theta_mu, d_mu):
    """``s = min(1, θ_μ/‖ω‖, d_μ/‖v‖)`` (one factor for the whole twist)."""
    return jnp.minimum(
        _bounded_scale(safe_sqrt(dot_c(xi[:3], xi[:3])), theta_mu),
        _bounded_scale(safe_sqrt(dot_c(v, v)), d_mu),
    )


def bounded_ratio_c(gains, pose, goal):
    dtype = pose[0].dtype
    theta_mu = _gain(gains, "theta_mu", dtype, "bounded_ratio")
    d_mu = _gain(gains, "d_mu", dtype, "bounded_ratio")
    xi = proportional_c(gains, pose, goal)
    # ṗ = v_O + ω × p: the velocity of the flange point (math.md §5)
    p = dq.translation_c(pose)
    p_dot = tuple(a + b for a, b in zip(xi[3:], cross_c(xi[:3], p), strict=True))
    s = _ratio_scale(xi, p_dot, theta_mu, d_mu)
    return tuple(s * x for x in xi)


def bounded_ratio_origin_c(gains, pose, goal):
    dtype = pose[0].dtype
    theta_mu = _gain(gains, "theta_mu", dtype, "bounded_ratio_origin")
    d_mu = _gain(gains, "d_mu", dtype, "bounded_ratio_origin")
    xi = proportional_c(gains, pose, goal)
    s = _ratio_scale(xi, xi[3:], theta_mu, d_mu)
    return tuple(s * x for x in xi)


def sjoberg_c(gains, pose, goal):
    k = _gain(gains, "k", pose[0].dtype, "sjoberg")
    q_e = dq.error_c(goal, pose)
    c = 2.0 * k * q_e[0]
    return (*(c * x for x in q_e[1:4]), *(c * x for x in q_e[5:8]))


def cosine_c(gains, pose, goal):
    k = _gain(gains, "k", pose[0].dtype, "cosine")
    q_e = dq.error_c(goal, pose)
    c = k * q_e[0]
    return tuple(c * x for x in dq.log_c(q_e))


def decoupled_c(gains, pose, goal):
    dtype = pose[0].dtype
    k_r = _gain(gains, "k_r", dtype, "decoupled")
    k_t = _gain(gains, "k_t", dtype, "decoupled")
    omega = quat.log_c(quat.mul_c(goal[:4], quat.conj_c(pose[:4])))  # log(r_d ∘ r*)
    p_goal, p = dq.translation_c(goal), dq.translation_c(pose)
    return (*(k_r * x for x in omega), *(k_t * (a - b) for a, b in zip(p_goal, p, strict=True)))


def proportional(
    gains: Gains, pose: Float[ArrayLike, "*b 8"], goal: Float[ArrayLike, "*b 8"]
) -> Float[Array, "*b 6"]:
    """Proportional twist controller (eq. 31): ``λ_r = k_r θ_e``, ``λ_t = k_t d_e``, i.e.

    ``ω = k_r θ_e ℓ_e``, ``v_O = k_r θ_e m_e + k_t d_e ℓ_e`` (spatial twist, for ``J_s``).

    Gains: ``k_r``, ``k_t`` (1/s, ≥ 0). With ``k_r = k_t = k`` this is ``k · 2 ln q̂_e``, a constant
    screw: the closed loop with perfect twist tracking follows ScLERP from start to goal.
    """
    return _on_arrays(proportional_c)(gains, pose, goal)


def bounded(
    gains: Gains, pose: Float[ArrayLike, "*b 8"], goal: Float[ArrayLike, "*b 8"]
) -> Float[Array, "*b 6"]:
    """Bounded proportional twist, bound per part (eqs. 33/34): ``ξ̂_e = −λ̂ (ℓ_e + ε m_e)`` with

    ``λ_r = min(k_r θ_e, θ_μ)``, ``λ_t = sign(d_e) min(k_t |d_e|, d_μ)``, so ``‖ω‖ ≤ θ_μ`` and the
    velocity along the screw axis ``|v_O · ℓ_e| ≤ d_μ``. (``‖v_O‖`` itself also carries ``λ_r m_e``,
    which depends on where the axis is; see :func:`bounded_ratio` for a bound on ``‖v_O‖``.)

    Gains: ``k_r``, ``k_t`` (1/s), ``theta_mu`` (rad/s), ``d_mu`` (m/s), all ≥ 0.
    """
    return _on_arrays(bounded_c)(gains, pose, goal)


def bounded_ratio(
    gains: Gains, pose: Float[ArrayLike, "*b 8"], goal: Float[ArrayLike, "*b 8"]
) -> Float[Array, "*b 6"]:
    """Bounded proportional twist, ratio-preserving, bounded at the flange (math.md §5; the paper's
    "bound applied after computing the control input"): the proportional twist (eq. 31) scaled by

    ``s = min(1, θ_μ/‖ω‖, d_μ/‖ṗ‖)`` with ``ṗ = v_O + ω × p`` the velocity of the flange point, so
    ``‖ω‖ ≤ θ_μ``, ``‖ṗ‖ ≤ d_μ`` and the screw (axis and pitch) of the command is that of the
    proportional law. (:func:`bounded_ratio_origin` bounds ``‖v_O‖`` instead.)

    Gains: ``k_r``, ``k_t`` (1/s), ``theta_mu`` (rad/s), ``d_mu`` (m/s), all ≥ 0.
    """
    return _on_arrays(bounded_ratio_c)(gains, pose, goal)


def bounded_ratio_origin(
    gains: Gains, pose: Float[ArrayLike, "*b 8"], goal: Float[ArrayLike, "*b 8"]
) -> Float[Array, "*b 6"]:
    """The ratio-preserving bound of earlier dqjax versions, kept as a named option: the scale is
    ``s = min(1, θ_μ/‖ω‖, d_μ/‖v_O‖)`` with ``v_O`` the velocity of the body point at the *base
    origin* (math.md §5). ``‖v_O‖`` grows with the flange's distance from the base (``ω × p``), so
    this caps the rotation as well (≈ 0.17 rad/s at ``d_μ = 0.1`` m/s on the Panda) and bounds no
    speed at the tool; :func:`bounded_ratio` is the bound at the flange.
    """
    return _on_arrays(bounded_ratio_origin_c)(gains, pose, goal)


def sjoberg(
    gains: Gains, pose: Float[ArrayLike, "*b 8"], goal: Float[ArrayLike, "*b 8"]
) -> Float[Array, "*b 6"]:
    """Controller 1 of Sjøberg and Egeland (eq. 46): ``ξ̂_e = −2k(η σ + ε η σ')`` with ``η``, ``σ``
    and ``σ'`` the scalar part, the real vector part and the dual vector part of ``q̂_e``
    (``r_w ≥ 0``). Equivalently ``λ_r = k sin θ_e``, ``λ_t = k d_e cos²(θ_e/2)``.

    Returns ``ξ = 2k η (σ, σ')`` (spatial twist, for ``J_s``); a polynomial in ``q̂_e``, smooth
    everywhere. Gain: ``k`` (1/s, ≥ 0). At ``θ_e = π`` the command vanishes (``η = 0``).
    """
    return _on_arrays(sjoberg_c)(gains, pose, goal)


def cosine(
    gains: Gains, pose: Float[ArrayLike, "*b 8"], goal: Float[ArrayLike, "*b 8"]
) -> Float[Array, "*b 6"]:
    """Proportional twist cosine controller (eq. 47):
    ``ξ̂_e = −k η_e (θ_e ℓ_e + ε(θ_e m_e + d_e ℓ_e))`` with ``η_e = cos(θ_e/2)``,
    i.e. ``ξ = k cos(θ_e/2) · 2 ln q̂_e`` (spatial twist, for ``J_s``).

    Gain: ``k`` (1/s, ≥ 0). The proportional law with ``k_r = k_t = k`` times ``cos(θ_e/2)``.
    """
    return _on_arrays(cosine_c)(gains, pose, goal)


def decoupled(
    gains: Gains, pose: Float[ArrayLike, "*b 8"], goal: Float[ArrayLike, "*b 8"]
) -> Float[Array, "*b 6"]:
    """Decoupled controller (eq. 40, corrected in math.md §5): ``ω = k_r θ_e ℓ_e`` from the
    base-frame rotation error ``r_d ∘ r*`` and ``ṗ = k_t (p_d − p)``.

    Returns ``(ω, ṗ)`` (angular velocity and flange velocity, for the geometric Jacobian ``J_g``).
    Ideal path: the straight segment to ``p_d`` with the orientation following SLERP.
    Gains: ``k_r``, ``k_t`` (1/s, ≥ 0).
    """
    return _on_arrays(decoupled_c)(gains, pose, goal)


# Baselines: the controllers of DQ Robotics (Adorno and Marinho, IEEE RAM 2021) and a ScLERP
# trajectory tracker. They read more than (pose, goal): the Jacobian, or the start of the motion
# and the time (``LawContext``). The DQ Robotics laws return joint velocities, not a twist
# (``Controller.jacobian == "pose"``): the closed loop uses them as the command and skips its
# twist solve (dqjax.loop.step).


class LawContext(NamedTuple):
    """What a law may read besides the pose and the goal (component form; a field the law does
    not declare in ``Controller.context`` may be ``None``).

    Attributes:
        cols: the columns of the spatial Jacobian ``J_s`` (``n`` 6-tuples ``(u_i, p_i × u_i)``).
        t: ``(B,)`` time since the current goal's motion began (s): since ``t = 0``, or since the
            switch to the current goal of a goal sequence.
        start: the flange pose (8-tuple) at that time.
    """

    cols: list | None = None
    t: Array | None = None
    start: tuple | None = None


def pose_jacobian_c(cols: list, pose: tuple) -> list:
    """Columns (``n`` 8-tuples) of the pose Jacobian ``J_x = ∂vec8(x̂)/∂q`` from the spatial
    Jacobian's columns: ``x̂̇ = ½ ξ ∘ x̂`` with ``ξ = Σ_i S_i q̇_i``, so column i is
    ``vec8(½ Ŝ_i ∘ x̂)`` with ``Ŝ_i = u_i + ε (p_i × u_i)`` (math.md §1, §6). This is DQ Robotics'
    ``pose_jacobian`` of a chain with the same forward kinematics."""
    out = []
    for c in cols:
        col = dq.mul_c((None, *c[:3], None, *c[3:]), pose)
        out.append(tuple(smul(0.5, x) for x in col))
    return out


def _matrix(cols: list, like: Array) -> Array:
    """``(rows, B, n)`` → ``(B, rows, n)`` from ``n`` tuples of ``(B,)`` arrays or structural
    values (``None`` = 0, a float = a constant)."""
    return jnp.stack([jnp.stack([sarray(x, like) for x in c], -1) for c in cols], -1)


_HI = jax.lax.Precision.HIGHEST  # no TF32 on GPUs (math.md §9)


def _dqr_solve(J: Array, b: Array, lam: Array, lf2_fn) -> Array:
    """``q̇ = V diag(w) Vᵀ Jᵀ b`` from the eigen-decomposition ``JᵀJ = V diag(μ) Vᵀ`` (μ = σ²,
    the squared singular values of J), ``w_i = 1/(μ_i + λ² + λ_f,i²)`` on the directions DQ
    Robotics keeps, 0 on the others (see :func:`dqr_pose_filtered`). ``J (B, 8, n)``, ``b (B, 8)``.

    ``J_x = M(x̂) J_s`` with ``M`` 8×6, so ``rank J_x ≤ 6``: the ``n − 6`` smallest eigenvalues
    are structural zeros (DQ Robotics' ``pinv`` and ``rank`` drop them: σ ≤ max(8, n)·eps·σ_1),
    and so is any μ ≤ max(8, n)·eps·μ_max (numerically zero when read from ``JᵀJ``). On those
    directions ``Jᵀb`` has no component, so dropping them is exact."""
    n = J.shape[-1]
    G = jnp.einsum("...ki,...kj->...ij", J, J, precision=_HI)
    jtb = jnp.einsum("...ki,...k->...i", J, b, precision=_HI)
    mu, V = jnp.linalg.eigh(G)
    floor = max(8, n) * float(np.finfo(np.dtype(mu.dtype)).eps) * mu[..., -1:]
    keep = (jnp.arange(n) >= max(n - 6, 0)) & (mu > floor)
    den = mu + (lam * lam)[..., None] + lf2_fn(mu, keep)
    w = jnp.where(keep, 1.0 / jnp.where(keep, den, 1.0), 0.0)
    y = jnp.einsum("...ji,...j->...i", V, jtb, precision=_HI)
    return jnp.einsum("...ij,...j->...i", V, w * y, precision=_HI)


def _dqr_c(gains, pose, goal, ctx, law: str, filtered: bool):
    dtype = pose[0].dtype
    k = _gain(gains, "k", dtype, law)
    lam = _gain(gains, "dqr_damping", dtype, law)
    if ctx is None or ctx.cols is None:
        raise InputError(f"{law!r} needs the Jacobian (context.cols)")
    cols = ctx.cols
    n = len(cols)
    like = jnp.broadcast_arrays(*pose)[0]
    J = _matrix(pose_jacobian_c(cols, pose), like)
    # DQ Robotics' task error: vec8(x) − vec8(x_d), no double-cover handling (x̂ ≠ −x̂ here)
    e = jnp.stack(jnp.broadcast_arrays(*(a - g for a, g in zip(pose, goal, strict=True))), -1)
    b = -jnp.asarray(k)[..., None] * e
    lam = jnp.broadcast_to(lam, like.shape)
    if filtered and n >= 7:
        eps = _gain(gains, "singular_region_size", dtype, law)
        lmax = _gain(gains, "max_filtered_damping", dtype, law)
        eps2 = jnp.broadcast_to(eps * eps, like.shape)[..., None]
        lmax2 = jnp.broadcast_to(lmax * lmax, like.shape)[..., None]

        def lf2(mu, keep):  # eq. (15) of Chiaverini 1997, per singular value below ε
            active = keep & (mu < eps2)
            return jnp.where(active, (1.0 - mu / jnp.where(active, eps2, 1.0)) * lmax2, 0.0)

    else:  # n ≤ 6: J_x has full rank n, and DQ Robotics then never filters

        def lf2(mu, keep):
            return jnp.zeros_like(mu)

    q_dot = _dqr_solve(J, b, lam, lf2)
    return tuple(q_dot[..., i] for i in range(n))


def dqr_pose_c(gains, pose, goal, ctx):
    return _dqr_c(gains, pose, goal, ctx, "dqr_pose", filtered=False)


def dqr_pose_filtered_c(gains, pose, goal, ctx):
    return _dqr_c(gains, pose, goal, ctx, "dqr_pose_filtered", filtered=True)


def min_jerk(t: Array, duration: Array) -> tuple[Array, Array]:
    """The minimum-jerk time scaling ``s(τ) = 10τ³ − 15τ⁴ + 6τ⁵``, ``τ = t/T`` clipped to [0, 1],
    and its rate ``ṡ = 30τ²(1 − τ)²/T`` (0 for ``t ≥ T``; ``T = 0`` gives ``s = 1``, ``ṡ = 0``)."""
    done = (t >= duration) | (duration <= 0.0)
    T = jnp.where(done, 1.0, duration)
    tau = jnp.where(done, 1.0, jnp.maximum(t, 0.0) / T)
    s = tau * tau * tau * (10.0 + tau * (-15.0 + 6.0 * tau))
    s_dot = jnp.where(done, 0.0, 30.0 * tau * tau * (1.0 - tau) * (1.0 - tau) / T)
    return s, s_dot


def sclerp_track_c(gains, pose, goal, ctx):
    dtype = pose[0].dtype
    T = _gain(gains, "ref_duration", dtype, "sclerp_track")
    if ctx is None or ctx.start is None or ctx.t is None:
        raise InputError("'sclerp_track' needs the start pose and the time (context.start, .t)")
    start = ctx.start
    screw = dq.log_c(dq.error_c(goal, start))  # 2 ln(q̂_d ∘ q̂_0*), shortest path
    s, s_dot = min_jerk(jnp.asarray(ctx.t, dtype), T)
    ref = dq.mul_c(dq.exp_c(tuple(s * x for x in screw)), start)  # ScLERP(q̂_0, q̂_d, s)
    feedback = proportional_c(gains, pose, ref)
    return tuple(s_dot * x + f for x, f in zip(screw, feedback, strict=True))


def _jacobian_cols(jacobian: Array) -> list:
    return [tuple(jacobian[..., j, i] for j in range(6)) for i in range(jacobian.shape[-1])]


def pose_jacobian(
    pose: Float[ArrayLike, "*b 8"], jacobian: Float[ArrayLike, "*b 6 n"]
) -> Float[Array, "*b 8 n"]:
    """The pose Jacobian ``J_x = ∂vec8(x̂)/∂q`` (DQ Robotics' ``pose_jacobian``) from the flange
    pose and the spatial Jacobian ``J_s``: column i is ``vec8(½ (u_i + ε p_i × u_i) ∘ x̂)``."""
    pose = check_last_dim(pose, 8, "pose")
    jacobian = jnp.asarray(jacobian, pose.dtype)
    like = jnp.broadcast_arrays(pose[..., 0], jacobian[..., 0, 0])[0]
    cols = pose_jacobian_c(_jacobian_cols(jacobian), unstack(pose))
    return _matrix(cols, like)


def _with_jacobian(law_c):
    def law(gains, pose, goal, jacobian):
        pose, goal = _inputs(pose, goal)
        jacobian = jnp.asarray(jacobian, pose.dtype)
        if jacobian.ndim < 2 or jacobian.shape[-2] != 6:
            raise InputError(f"jacobian must have shape (..., 6, n), got {jacobian.shape}")
        shape = jnp.broadcast_shapes(pose.shape[:-1], goal.shape[:-1], jacobian.shape[:-2])
        pose = jnp.broadcast_to(pose, (*shape, 8))
        goal = jnp.broadcast_to(goal, (*shape, 8))
        jacobian = jnp.broadcast_to(jacobian, (*shape, *jacobian.shape[-2:]))
        ctx = LawContext(cols=_jacobian_cols(jacobian))
        return stack(law_c(gains, unstack(pose), unstack(goal), ctx))

    return law


def dqr_pose(
    gains: Gains,
    pose: Float[ArrayLike, "*b 8"],
    goal: Float[ArrayLike, "*b 8"],
    jacobian: Float[ArrayLike, "*b 6 n"],
) -> Float[Array, "*b n"]:
    """DQ Robotics' ``DQ_PseudoinverseController`` with ``ControlObjective.Pose``: one control
    step ``compute_setpoint_control_signal(q, vec8(x_d))``,

    ``q̇ = −k J_x⁺ vec8(x̂ − x̂_d)``, with ``J_x⁺ = pinv(J_x)`` (λ = 0) or
    ``(J_xᵀJ_x + λ² I)⁻¹ J_xᵀ`` (λ > 0),

    ``J_x`` the 8×n pose Jacobian (:func:`pose_jacobian`, from ``jacobian`` = ``J_s``). Returns
    joint velocities ``(..., n)``. Gains: ``k`` (1/s), ``dqr_damping`` (λ, DQ Robotics'
    ``set_damping``). The error is a difference of 8-vectors: it does not identify x̂ with −x̂.
    """
    return _with_jacobian(dqr_pose_c)(gains, pose, goal, jacobian)


def dqr_pose_filtered(
    gains: Gains,
    pose: Float[ArrayLike, "*b 8"],
    goal: Float[ArrayLike, "*b 8"],
    jacobian: Float[ArrayLike, "*b 6 n"],
) -> Float[Array, "*b n"]:
    """DQ Robotics' ``DQ_NumericalFilteredPseudoinverseController`` (pose objective; Chiaverini
    1997): with ``J_x = U Σ Vᵀ``,

    ``q̇ = −k J_xᵀ (J_x J_xᵀ + λ² I + Σ_{i<rank, σ_i<ε} λ_i² u_i u_iᵀ)⁻¹ vec8(x̂ − x̂_d)``,
    ``λ_i² = (1 − (σ_i/ε)²) λ_max²``,

    i.e. ``q̇ = −k Σ_i v_i σ_i/(σ_i² + λ² + λ_i²) u_iᵀ e``. Gains: ``k``, ``dqr_damping`` (λ),
    ``singular_region_size`` (ε), ``max_filtered_damping`` (λ_max). As in DQ Robotics, the filter
    is applied only when ``rank J_x < min(8, n)``, which holds always for ``n ≥ 7`` (``rank ≤ 6``)
    and never for a non-singular arm with ``n ≤ 6``; ``ε = 0`` or ``λ_max = 0`` is
    :func:`dqr_pose`.
    """
    return _with_jacobian(dqr_pose_filtered_c)(gains, pose, goal, jacobian)


def sclerp_track(
    gains: Gains,
    pose: Float[ArrayLike, "*b 8"],
    goal: Float[ArrayLike, "*b 8"],
    start: Float[ArrayLike, "*b 8"],
    t: Float[ArrayLike, "*b"],
) -> Float[Array, "*b 6"]:
    """ScLERP trajectory tracking: the reference ``q̂_ref(t) = ScLERP(q̂_0, q̂_d, s(t))`` from the
    start pose ``q̂_0`` to the goal in ``ref_duration`` T seconds (minimum-jerk ``s``,
    :func:`min_jerk`), tracked with its twist as feed-forward and the proportional law (eq. 31) on
    the error to the reference as feedback:

    ``ξ = ṡ(t) · 2 ln(q̂_d ∘ q̂_0*) + proportional(k_r, k_t; q̂, q̂_ref(t))``

    (spatial twist ``(ω, v_O)``, for ``J_s``; the reference's twist is the constant screw scaled by
    ``ṡ``). After T the reference is the goal and the law is the proportional law. Gains: ``k_r``,
    ``k_t`` (1/s), ``ref_duration`` (s, ≥ 0; 0: the proportional law).
    """
    pose, goal = _inputs(pose, goal)
    start = check_last_dim(start, 8, "start").astype(pose.dtype)
    t = jnp.asarray(t, pose.dtype)
    shape = jnp.broadcast_shapes(pose.shape[:-1], goal.shape[:-1], start.shape[:-1], t.shape)
    pose, goal, start = (jnp.broadcast_to(x, (*shape, 8)) for x in (pose, goal, start))
    ctx = LawContext(t=jnp.broadcast_to(t, shape), start=unstack(start))
    return stack(sclerp_track_c(gains, unstack(pose), unstack(goal), ctx))


@dataclasses.dataclass(frozen=True)
class Controller:
    """A control law with its metadata (hashable: usable as a static argument of ``jit``).

    Attributes:
        name: registry name.
        law: ``law(gains, pose, goal, *context) -> (..., 6)`` (a twist) or ``(..., n)`` (joint
            velocities, ``jacobian="pose"``); ``context`` as named in :attr:`context`:
            ``"jacobian"`` the spatial Jacobian ``(..., 6, n)``, ``"start"`` the start pose and
            the time ``t`` (e.g. :func:`sclerp_track`).
        jacobian: ``"spatial"`` (the law returns ``(ω, v_O)``, solve with ``J_s``),
            ``"geometric"`` (``(ω, ṗ)``, solve with ``J_g``) or ``"pose"`` (the law returns the
            joint velocities itself, from the 8×n pose Jacobian; the loop sends them unchanged).
        default_gains: the gains used when a name is missing (a dict of plain floats; do not
            mutate it).
        gain_names: the names the law reads, in a fixed order.
        equation: the paper's equation number(s), or the source of a baseline.
        doc: one line on the law.
        components: the law in component form, ``(gains, pose, goal) -> 6-tuple`` with ``pose``
            and ``goal`` 8-tuples of arrays of the batch shape (structure of arrays; the rollout
            calls it), or ``(gains, pose, goal, context) -> tuple`` (a :class:`LawContext`) for a
            law with a :attr:`context`. ``None`` for a user law: :meth:`law_components` then
            wraps ``law``.
        context: what the law reads besides pose and goal: ``()`` (the paper's laws),
            ``("jacobian",)`` or ``("start",)`` (start pose and time since it).
    """

    name: str
    law: Callable[..., Array]
    jacobian: Literal["spatial", "geometric", "pose"]
    default_gains: dict[str, float] = dataclasses.field(compare=False)
    gain_names: tuple[str, ...]
    equation: str = ""
    doc: str = ""
    components: Callable | None = None
    context: tuple[str, ...] = ()

    def __call__(self, gains: Gains, pose: ArrayLike, goal: ArrayLike, *context) -> Array:
        return self.law(gains, pose, goal, *context)

    def law_components(
        self, gains: Gains, pose: tuple, goal: tuple, context: LawContext | None = None
    ) -> tuple:
        """The law on component tuples (``components``, or ``law`` on stacked arrays); ``context``
        is read by a law with a :attr:`context` only."""
        if self.components is not None:
            if self.context:
                return self.components(gains, pose, goal, context)
            return self.components(gains, pose, goal)
        if not self.context:
            return tuple(unstack(self.law(gains, stack(pose), stack(goal))))
        if context is None:
            raise InputError(f"controller {self.name!r} needs a LawContext ({self.context})")
        extra: list = []
        if "jacobian" in self.context:
            assert context.cols is not None, "the Jacobian columns (context.cols)"
            like = jnp.broadcast_arrays(*pose)[0]
            extra.append(_matrix(context.cols, like))
        if "start" in self.context:
            extra += [stack(context.start), context.t]
        return tuple(unstack(self.law(gains, stack(pose), stack(goal), *extra)))


def _make(name, law, jacobian, defaults, equation, doc, context=()) -> Controller:
    return Controller(
        name=name,
        law=law,
        jacobian=jacobian,
        default_gains=dict(defaults),
        gain_names=tuple(defaults),
        equation=equation,
        doc=doc,
        components=_COMPONENTS[name],
        context=tuple(context),
    )


_COMPONENTS: dict[str, Callable] = {
    "proportional": proportional_c,
    "bounded": bounded_c,
    "bounded_ratio": bounded_ratio_c,
    "bounded_ratio_origin": bounded_ratio_origin_c,
    "sjoberg": sjoberg_c,
    "cosine": cosine_c,
    "decoupled": decoupled_c,
    "dqr_pose": dqr_pose_c,
    "dqr_pose_filtered": dqr_pose_filtered_c,
    "sclerp_track": sclerp_track_c,
}


_KT = {"k_r": 1.0, "k_t": 1.0}
_BOUNDS = {"k_r": 1.0, "k_t": 1.0, "theta_mu": 0.1, "d_mu": 0.1}
# DQ Robotics' own defaults are gain 0 and damping 0 (an unset controller); k = 1 /s like the
# paper's laws, damping 0 (its pseudo-inverse). The filtered controller's values are those of DQ
# Robotics' MATLAB example of it (example_damped_numerical_filtered_controller: β = λ_max = 0.01,
# ε = 0.001).
_DQR = {"k": 1.0, "dqr_damping": 0.0}
_DQR_FILTERED = {
    "k": 1.0,
    "dqr_damping": 0.01,
    "singular_region_size": 0.001,
    "max_filtered_damping": 0.01,
}
_SCLERP = {"k_r": 1.0, "k_t": 1.0, "ref_duration": 3.0}

CONTROLLERS: Mapping[str, Controller] = MappingProxyType(
    {
        c.name: c
        for c in [
            _make("proportional", proportional, "spatial", _KT, "31", "proportional twist"),
            _make("bounded", bounded, "spatial", _BOUNDS, "33/34", "bounded twist, per part"),
            _make(
                "bounded_ratio",
                bounded_ratio,
                "spatial",
                _BOUNDS,
                "33 (variant)",
                "bounded twist, ratio-preserving (flange speed)",
            ),
            _make(
                "bounded_ratio_origin",
                bounded_ratio_origin,
                "spatial",
                _BOUNDS,
                "33 (variant)",
                "bounded twist, ratio-preserving (base-origin speed; earlier versions)",
            ),
            _make(
                "sjoberg", sjoberg, "spatial", {"k": 1.0}, "46", "Controller 1 (Sjøberg–Egeland)"
            ),
            _make("cosine", cosine, "spatial", {"k": 1.0}, "47", "proportional twist cosine"),
            _make("decoupled", decoupled, "geometric", _KT, "40 (corrected)", "decoupled"),
            _make(
                "dqr_pose",
                dqr_pose,
                "pose",
                _DQR,
                "DQ Robotics DQ_PseudoinverseController",
                "baseline: pseudo-inverse of the 8×n pose Jacobian on vec8(x − x_d)",
                ("jacobian",),
            ),
            _make(
                "dqr_pose_filtered",
                dqr_pose_filtered,
                "pose",
                _DQR_FILTERED,
                "DQ Robotics DQ_NumericalFilteredPseudoinverseController",
                "baseline: numerically filtered pseudo-inverse (Chiaverini 1997)",
                ("jacobian",),
            ),
            _make(
                "sclerp_track",
                sclerp_track,
                "spatial",
                _SCLERP,
                "ScLERP reference + feed-forward + eq. 31",
                "baseline: ScLERP trajectory (minimum jerk) tracked, twist feed-forward",
                ("start",),
            ),
        ]
    }
)
"""The registered controllers by name."""

PAPER_CONTROLLERS: tuple[str, ...] = tuple(n for n, c in CONTROLLERS.items() if not c.context)
"""The paper's laws (twist laws of pose and goal only): ``dqjax sweep --controllers all``."""
BASELINES: tuple[str, ...] = tuple(n for n in CONTROLLERS if n not in PAPER_CONTROLLERS)
"""The baselines (``--controllers baselines``): DQ Robotics' two pseudo-inverse controllers and
the ScLERP tracker."""


def own_reference(name: str | Controller) -> str:
    """The reference path a law is judged against: ``"line"`` (the straight flange path) for a law
    solved with the geometric Jacobian (the decoupled law), ``"screw"`` (the ScLERP path) for the
    others (math.md §7)."""
    return "line" if get_controller(name).jacobian == "geometric" else "screw"


def get_controller(name: str | Controller) -> Controller:
    """The registered :class:`Controller` called ``name`` (a Controller is returned unchanged).

    Raises:
        ValueError: for an unknown name, listing the valid ones.
    """
    if isinstance(name, Controller):
        return name
    if not isinstance(name, str):
        raise InputTypeError(f"controller must be a name (str) or a Controller, got {type(name)}")
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise InputError(
            f"unknown controller {name!r}; valid names: {', '.join(CONTROLLERS)}"
        ) from None


def validate_gains(
    controller: str | Controller,
    gains: Mapping[str, ArrayLike] | None = None,
    *,
    fill_defaults: bool = True,
) -> dict[str, Array]:
    """Check ``gains`` against ``controller`` and return a new dict with every gain it reads.

    Unknown names raise; missing names are filled from ``controller.default_gains`` (or raise when
    ``fill_defaults=False``). Concrete values must be finite and ``≥ 0``; traced values (inside
    ``jit``/``grad``) are not inspected. Values are returned as arrays (their dtype kept; Python
    numbers become the default float).

    Raises:
        ValueError: naming the controller, the offending gain and the expected names.
    """
    c = get_controller(controller)
    gains = {} if gains is None else gains
    if not isinstance(gains, Mapping):
        raise InputTypeError(f"gains must be a dict of arrays, got {type(gains).__name__}")
    unknown = sorted(set(gains) - set(c.gain_names))
    if unknown:
        raise InputError(
            f"unknown gain(s) {unknown} for controller {c.name!r}; expected {list(c.gain_names)}"
        )
    missing = [n for n in c.gain_names if n not in gains]
    if missing and not fill_defaults:
        raise InputError(
            f"missing gain(s) {missing} for controller {c.name!r}; expected {list(c.gain_names)}"
        )
    out = {}
    for n in c.gain_names:
        value = gains[n] if n in gains else c.default_gains[n]
        arr = jnp.asarray(value)
        if not jnp.issubdtype(arr.dtype, jnp.floating):
            arr = arr.astype(jnp.result_type(float))
        try:
            concrete = np.asarray(arr)
        except Exception:  # a tracer: nothing to inspect
            concrete = None
        if concrete is not None:
            if not np.all(np.isfinite(concrete)):
                raise InputError(f"gain {n!r} of controller {c.name!r} must be finite")
            if np.any(concrete < 0):
                raise InputError(
                    f"gain {n!r} of controller {c.name!r} must be >= 0, got min "
                    f"{float(concrete.min()):.6g}"
                )
        out[n] = arr
    return out


def gain_union(controllers) -> tuple[str, ...]:
    """Every gain name that one of ``controllers`` reads, in first-seen order: the gains of a
    batch whose rows run different laws (``dqjax.rollout(chain, (c1, c2, ...), ...,
    controller_index=...)``)."""
    return tuple(dict.fromkeys(n for c in controllers for n in get_controller(c).gain_names))


def gain_table(controllers) -> dict[str, np.ndarray]:
    """Per gain name of :func:`gain_union`, the default of each controller ``(L,)``: its own
    default where it reads the gain, else the first reader's (a finite, harmless value that the
    controller ignores: every law is evaluated on every row of a mixed batch, and a NaN there
    would poison gradients through the element-wise selection)."""
    ctrls = [get_controller(c) for c in controllers]
    table = {}
    for name in gain_union(ctrls):
        first = next(c.default_gains[name] for c in ctrls if name in c.gain_names)
        table[name] = np.asarray([float(c.default_gains.get(name, first)) for c in ctrls])
    return table
