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
from dqjax._numerics import check_last_dim, cross_c, dot_c, on_components, safe_sqrt, stack, unstack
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
    "Controller",
    "CONTROLLERS",
    "get_controller",
    "validate_gains",
    "gain_union",
    "gain_table",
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


@dataclasses.dataclass(frozen=True)
class Controller:
    """A twist law with its metadata (hashable: usable as a static argument of ``jit``).

    Attributes:
        name: registry name.
        law: ``law(gains, pose, goal) -> (..., 6)``.
        jacobian: ``"spatial"`` (the law returns ``(ω, v_O)``, solve with ``J_s``) or
            ``"geometric"`` (``(ω, ṗ)``, solve with ``J_g``).
        default_gains: the gains used when a name is missing (a dict of plain floats; do not
            mutate it).
        gain_names: the names the law reads, in a fixed order.
        equation: the paper's equation number(s).
        doc: one line on the law.
        components: the law in component form, ``(gains, pose, goal) -> 6-tuple`` with ``pose``
            and ``goal`` 8-tuples of arrays of the batch shape (structure of arrays; the rollout
            calls it). ``None`` for a user law: :meth:`law_components` then wraps ``law``.
    """

    name: str
    law: Callable[[Gains, ArrayLike, ArrayLike], Array]
    jacobian: Literal["spatial", "geometric"]
    default_gains: dict[str, float] = dataclasses.field(compare=False)
    gain_names: tuple[str, ...]
    equation: str = ""
    doc: str = ""
    components: Callable | None = None

    def __call__(self, gains: Gains, pose: ArrayLike, goal: ArrayLike) -> Array:
        return self.law(gains, pose, goal)

    def law_components(self, gains: Gains, pose: tuple, goal: tuple) -> tuple:
        """The law on component tuples (``components``, or ``law`` on stacked arrays)."""
        if self.components is not None:
            return self.components(gains, pose, goal)
        return tuple(unstack(self.law(gains, stack(pose), stack(goal))))


def _make(name, law, jacobian, defaults, equation, doc) -> Controller:
    return Controller(
        name=name,
        law=law,
        jacobian=jacobian,
        default_gains=dict(defaults),
        gain_names=tuple(defaults),
        equation=equation,
        doc=doc,
        components=_COMPONENTS[name],
    )


_COMPONENTS = {
    "proportional": proportional_c,
    "bounded": bounded_c,
    "bounded_ratio": bounded_ratio_c,
    "bounded_ratio_origin": bounded_ratio_origin_c,
    "sjoberg": sjoberg_c,
    "cosine": cosine_c,
    "decoupled": decoupled_c,
}


_KT = {"k_r": 1.0, "k_t": 1.0}
_BOUNDS = {"k_r": 1.0, "k_t": 1.0, "theta_mu": 0.1, "d_mu": 0.1}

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
        ]
    }
)
"""The registered controllers by name."""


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
