"""Unit dual quaternions: poses, screws, exponential and logarithm, ScLERP, pose error.

A dual quaternion ``q̂ = r + ε s`` is an array of shape ``(..., 8)`` ordered
``(r_w, r_x, r_y, r_z, s_w, s_x, s_y, s_z)``. A pose with position ``t`` and rotation ``r`` (both
in the base frame) is ``q̂ = r + ε ½ t ∘ r`` (translation after rotation), so ``t = 2 s ∘ r*``.
``q̂`` and ``−q̂`` are the same pose. A twist is the spatial (base-frame) twist ``ξ = (ω, v_O)``,
``v_O`` the velocity of the body point at the base origin, with ``q̂̇ = ½ ξ ∘ q̂``; 6-vectors are
ordered rotation first. See ``docs/conventions.md``.

Every function broadcasts over leading axes and works under ``jit``, ``vmap`` and ``grad`` in
float32 and float64, with finite gradients at zero rotation, pure translation, zero motion and
θ = π (Taylor branches with the double-where trick, thresholds chosen by dtype).

Equation numbers refer to the paper (Abaunza et al., Control Eng. Practice 128, 2022) as
corrected by the project's math reference.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.experimental import checkify
from jaxtyping import ArrayLike, Bool, Float

from dqjax import dual, quat
from dqjax._numerics import (
    as_float,
    atan2_q1,
    check_last_dim,
    cross_c,
    dot,
    dot_c,
    on_components,
    sadd,
    safe_sqrt,
    smallest_normal,
    stack,
    tiny,
    unstack,
)
from dqjax.errors import InputError

__all__ = [
    "identity",
    "multiply",
    "conjugate",
    "inverse",
    "norm",
    "normalize",
    "is_unit",
    "unit_tolerance",
    "check_unit",
    "from_translation_rotation",
    "translation",
    "rotation",
    "from_matrix",
    "to_matrix",
    "apply",
    "from_twist",
    "to_twist",
    "spatial_twist",
    "integrate",
    "log",
    "exp",
    "ScrewParameters",
    "screw_parameters",
    "from_screw_parameters",
    "power",
    "sclerp",
    "error",
    "shortest",
]


def identity(batch_shape: tuple[int, ...] = (), dtype=None) -> Float[Array, "*b 8"]:
    """The identity pose ``1 + ε0`` with the given batch shape."""
    q = jnp.zeros((*batch_shape, 8), dtype=dtype)
    return q.at[..., 0].set(1.0)


def _parts(q: Array) -> tuple[Array, Array]:
    return q[..., :4], q[..., 4:]


# The component layer (docs/components.md): a dual quaternion as an 8-tuple of arrays of one batch
# shape (see ``_numerics.unstack``), a 6-vector as a 6-tuple. Each ``<op>_c`` backs the array
# function ``<op>``, which checks its inputs, unpacks once, calls it and packs once.

COMPONENTS = (
    "mul_c",
    "conj_c",
    "translation_c",
    "shortest_c",
    "log_c",
    "exp_c",
    "error_c",
)
"""The component kernels of this module (package-internal API, not in ``__all__``)."""


def mul_c(p: tuple, q: tuple, conj: bool = False) -> tuple:
    """Dual-quaternion product ``p̂ ∘ q̂`` on 8-tuples (eqs. 2, 5), ``p̂ ∘ q̂*`` with ``conj=True``
    (``q̂* = r* + ε s*``; as ``quat.mul_c``, without negations). Structural values allowed."""
    r = quat.mul_c(p[:4], q[:4], conj)
    s1, s2 = quat.mul_c(p[:4], q[4:], conj), quat.mul_c(p[4:], q[:4], conj)
    return (*r, *(sadd(a, b) for a, b in zip(s1, s2, strict=True)))


def conj_c(q: tuple) -> tuple:
    """Conjugate ``q̂* = r* + ε s*`` on an 8-tuple."""
    return (*quat.conj_c(q[:4]), *quat.conj_c(q[4:]))


def translation_c(q: tuple) -> tuple:
    """Position ``t = 2 s ∘ r*`` (vector part), as a 3-tuple."""
    _, tx, ty, tz = quat.mul_c(q[4:], quat.conj_c(q[:4]))
    return (2.0 * tx, 2.0 * ty, 2.0 * tz)


def shortest_c(q: tuple) -> tuple:
    """``q̂`` or ``−q̂`` (8-tuples), whichever has ``r_w ≥ 0`` (ties as ``quat.shortest_c``)."""
    return quat.flip_c(quat.negative_hemisphere_c(q[:4]), q)


def _materialize(x: Array) -> Array:
    """``x`` behind an ``optimization_barrier`` (the heavy functions ``log``, ``exp`` and
    ``screw_parameters`` start with it), meant to stop XLA from fusing a cheap producer (the
    product in ``error``) into every consumer of every component.

    Measured 2026-12-15 on the 2-core CPU (``error`` → ``screw_parameters`` and ``log`` jitted
    together, 262,144 float32 dual quaternions): the same 167 fusions and the same time (±5 %)
    with and without it, because XLA:CPU removes the barrier before fusion (docs/performance.md);
    the 5–20× it was once credited with is not reproduced by the component code. It changes no
    value or derivative; the closed loop uses ``_numerics.materialize`` instead.
    """
    return jax.lax.optimization_barrier(x)


def multiply(p: Float[ArrayLike, "*b 8"], q: Float[ArrayLike, "*b 8"]) -> Float[Array, "*b 8"]:
    """Dual-quaternion product ``p̂ ∘ q̂ = p_r q_r + ε(p_r q_s + p_s q_r)`` (eqs. 2, 5).

    For poses, ``multiply(T_a_b, T_b_c) = T_a_c``.
    """
    return on_components(mul_c, check_last_dim(p, 8, "p"), check_last_dim(q, 8, "q"))


def conjugate(q: Float[ArrayLike, "*b 8"]) -> Float[Array, "*b 8"]:
    """Conjugate ``q̂* = r* + ε s*`` (quaternion conjugate of both parts).

    For a unit dual quaternion this is the inverse: the pose of the base in the frame.
    """
    return on_components(conj_c, check_last_dim(q, 8, "q"))


def inverse(q: Float[ArrayLike, "*b 8"]) -> Float[Array, "*b 8"]:
    """Multiplicative inverse of any dual quaternion with ``r ≠ 0``:
    ``(r + εs)⁻¹ = r⁻¹ − ε r⁻¹ s r⁻¹`` with ``r⁻¹ = r*/‖r‖²``.

    Equals ``conjugate`` for unit dual quaternions.
    """
    q = check_last_dim(q, 8, "q")
    r, s = _parts(q)
    r_inv = quat.conjugate(r) / dot(r, r, keepdims=True)
    return jnp.concatenate([r_inv, -quat.multiply(quat.multiply(r_inv, s), r_inv)], axis=-1)


def norm(q: Float[ArrayLike, "*b 8"]) -> Float[Array, "*b 2"]:
    """Dual norm ``‖q̂‖ = ‖r‖ + ε ⟨r, s⟩/‖r‖`` (eq. 6) as a dual number ``(..., 2)``.

    A unit dual quaternion has norm ``1 + ε0``.
    """
    return dual.vector_norm(check_last_dim(q, 8, "q"))


def normalize(q: Float[ArrayLike, "*b 8"]) -> Float[Array, "*b 8"]:
    """The nearest unit dual quaternion in the sense of eq. 10: ``q̂/‖q̂‖``.

    The real part is scaled to unit length and the dual part's component along it removed.
    """
    return dual.normalize(check_last_dim(q, 8, "q"))


def unit_tolerance(dtype) -> float:
    """The default tolerance of :func:`is_unit` for ``dtype`` (``eps^(2/3)``)."""
    return _default_atol(dtype)


def _default_atol(dtype) -> float:
    # eps^(2/3): 2.4e-5 in float32, 3.7e-11 in float64. Loose enough for values produced by
    # chains of products, tight enough that a typed-in, unnormalized quaternion fails.
    return float(np.finfo(np.dtype(dtype)).eps ** (2.0 / 3.0))


def is_unit(q: Float[ArrayLike, "*b 8"], atol: float | None = None) -> Bool[Array, "*b"]:
    """Whether each ``q̂`` is a finite unit dual quaternion.

    Unit means ``|‖r‖² − 1| ≤ atol`` and ``|⟨r, s⟩| ≤ atol`` (``‖q̂‖ = 1 + ε0``, eq. 6).

    ``atol`` defaults to ``eps^(2/3)`` of the dtype (2.4e-5 in float32, 3.7e-11 in float64).
    """
    q = check_last_dim(q, 8, "q")
    atol = _default_atol(q.dtype) if atol is None else atol
    r, s = _parts(q)
    finite = jnp.all(jnp.isfinite(q), axis=-1)
    return finite & (jnp.abs(dot(r, r) - 1.0) <= atol) & (jnp.abs(dot(r, s)) <= atol)


def check_unit(q: Float[ArrayLike, "*b 8"], name: str = "q", atol: float | None = None) -> Array:
    """Return ``q`` after checking that every element is a finite unit dual quaternion.

    Outside ``jit`` a failure raises ``ValueError`` naming ``name``, the number of bad elements and
    the first one. Inside a traced function it adds a ``checkify`` check: wrap the function with
    ``jax.experimental.checkify.checkify`` to get the error as a value (``err.throw()`` raises it);
    under a plain ``jit`` without ``checkify`` JAX rejects the traced check.
    """
    q = check_last_dim(q, 8, name)
    ok = is_unit(q, atol)
    if isinstance(ok, jax.core.Tracer):  # under jit/vmap/grad: defer the check to checkify
        checkify.check(jnp.all(ok), f"{name} must contain unit dual quaternions (‖r‖=1, ⟨r,s⟩=0)")
        return q
    if not bool(jnp.all(ok)):
        bad = np.argwhere(~np.asarray(ok))
        first = tuple(int(i) for i in bad[0])
        r, s = np.asarray(q[first][:4]), np.asarray(q[first][4:])
        raise InputError(
            f"{name} must contain finite unit dual quaternions (|r|=1, <r,s>=0): "
            f"{len(bad)} of {ok.size} are not; the first, at index {first}, has "
            f"|r|^2={float(r @ r):.6g}, <r,s>={float(r @ s):.3g}. Use dqjax.dq.normalize."
        )
    return q


def shortest(q: Float[ArrayLike, "*b 8"]) -> Float[Array, "*b 8"]:
    """Return ``q̂`` or ``−q̂``, whichever has ``r_w ≥ 0`` (same pose; screw angle θ ≤ π).

    At ``r_w = 0`` exactly (θ = π) the sign making the first non-zero of ``r_x, r_y, r_z``
    positive is taken, so ``q̂`` and ``−q̂`` give bit-identical logs, screws and errors.
    """
    return on_components(shortest_c, check_last_dim(q, 8, "q"))


def from_translation_rotation(
    t: Float[ArrayLike, "*b 3"], r: Float[ArrayLike, "*b 4"]
) -> Float[Array, "*b 8"]:
    """Pose from position ``t`` and unit rotation quaternion ``r``: ``q̂ = r + ε ½ t ∘ r``."""
    t = check_last_dim(t, 3, "t")
    r = check_last_dim(r, 4, "r")
    tc, rc = unstack(t), unstack(r)
    s = quat.mul_c((None, *tc), rc)  # (0, t) ∘ r
    return stack([*rc, *(0.5 * c for c in s)])


def translation(q: Float[ArrayLike, "*b 8"]) -> Float[Array, "*b 3"]:
    """Position ``t = 2 s ∘ r*`` (vector part) of a unit dual quaternion (eq. 15, corrected)."""
    return on_components(translation_c, check_last_dim(q, 8, "q"))


def rotation(q: Float[ArrayLike, "*b 8"]) -> Float[Array, "*b 4"]:
    """Rotation quaternion ``r`` (the real part) of a unit dual quaternion."""
    return check_last_dim(q, 8, "q")[..., :4]


def to_matrix(q: Float[ArrayLike, "*b 8"]) -> Float[Array, "*b 4 4"]:
    """4×4 homogeneous matrix ``[[R, t], [0, 1]]`` of a unit dual quaternion."""
    q = check_last_dim(q, 8, "q")
    R = quat.to_matrix(q[..., :4])
    t = translation(q)
    top = jnp.concatenate([R, t[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(
        jnp.asarray([0.0, 0.0, 0.0, 1.0], dtype=q.dtype), (*q.shape[:-1], 1, 4)
    )
    return jnp.concatenate([top, bottom], axis=-2)


def from_matrix(T: Float[ArrayLike, "*b 4 4"]) -> Float[Array, "*b 8"]:
    """Unit dual quaternion (``r_w ≥ 0``) of a 4×4 homogeneous matrix (rotation must be proper)."""
    T = as_float(T, "T")
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise InputError(f"T must have shape (..., 4, 4), got shape {tuple(T.shape)}")
    return from_translation_rotation(T[..., :3, 3], quat.from_matrix(T[..., :3, :3]))


def apply(q: Float[ArrayLike, "*b 8"], p: Float[ArrayLike, "*b 3"]) -> Float[Array, "*b 3"]:
    """Apply poses to points: ``R p + t`` (points given in the frame, returned in the base)."""
    qc = unstack(check_last_dim(q, 8, "q"))
    pc = unstack(check_last_dim(p, 3, "p"))
    rotated = quat.rotate_c(qc[:4], pc)
    return stack([a + b for a, b in zip(rotated, translation_c(qc), strict=True)])


def from_twist(xi: Float[ArrayLike, "*b 6"]) -> Float[Array, "*b 8"]:
    """Pure dual quaternion ``(0, ω) + ε(0, v)`` of a twist ``ξ = (ω, v)``."""
    xi = check_last_dim(xi, 6, "xi")
    z = jnp.zeros_like(xi[..., :1])
    return jnp.concatenate([z, xi[..., :3], z, xi[..., 3:]], axis=-1)


def to_twist(q: Float[ArrayLike, "*b 8"]) -> Float[Array, "*b 6"]:
    """Twist ``(ω, v)`` of a pure dual quaternion (its scalar parts are dropped)."""
    q = check_last_dim(q, 8, "q")
    return jnp.concatenate([q[..., 1:4], q[..., 5:8]], axis=-1)


def spatial_twist(
    q: Float[ArrayLike, "*b 8"], q_dot: Float[ArrayLike, "*b 8"]
) -> Float[Array, "*b 6"]:
    """Spatial twist ``ξ = (ω, v_O)`` of a moving pose, from ``q̂̇ = ½ ξ ∘ q̂``: ``ξ = 2 q̂̇ ∘ q̂*``.

    The base-frame form of eq. 18 (the paper writes the body-frame ``q̂̇ = ½ q̂ ∘ ξ``).
    ``q, q_dot``: ``(..., 8)``; returns ``(..., 6)`` ordered ``(ω, v_O)``.
    """
    q = check_last_dim(q, 8, "q")
    q_dot = check_last_dim(q_dot, 8, "q_dot")
    xi = mul_c(unstack(q_dot), conj_c(unstack(q)))
    return stack([2.0 * xi[i] for i in (1, 2, 3, 5, 6, 7)])


def integrate(
    q: Float[ArrayLike, "*b 8"], xi: Float[ArrayLike, "*b 6"], dt: Float[ArrayLike, "*b"]
) -> Float[Array, "*b 8"]:
    """Pose after moving with the constant spatial twist ``ξ`` for ``dt``: ``exp(dt ξ) ∘ q̂``."""
    q = check_last_dim(q, 8, "q")
    xi = check_last_dim(xi, 6, "xi")
    dt = jnp.asarray(dt, dtype=xi.dtype)
    return multiply(exp(dt[..., None] * xi), q)


def log_c(q: tuple) -> tuple:
    """Screw logarithm ``(θℓ, dℓ + θm)`` (6-tuple) of a unit dual quaternion (8-tuple) (eq. 12)."""
    q = shortest_c(q)
    w, rv = q[0], q[1:4]
    t = translation_c(q)
    c1, k, g, _ = quat.log_coefficients(w, dot_c(rv, rv))
    om = tuple(c1 * x for x in rv)
    # v = dℓ + θm written without ℓ or m (smooth at θ = 0; math.md §3):
    # v = (θ/2)cot(θ/2) t + (1 − (θ/2)cot(θ/2))/θ² (t·ω) ω − ½ ω × t.
    gt = g * dot_c(t, om)
    wt = cross_c(om, t)
    v = tuple(k * ti + gt * oi - 0.5 * ci for ti, oi, ci in zip(t, om, wt, strict=True))
    return (*om, *v)


def log(q: Float[ArrayLike, "*b 8"]) -> Float[Array, "*b 6"]:
    """Screw logarithm ``2 ln q̂ = θℓ + ε(dℓ + θm)`` (eq. 12) as the 6-vector ``(θℓ, dℓ + θm)``.

    Shortest path (θ ∈ [0, π]; ``q̂`` and ``−q̂`` give the same result). Equals the se(3) matrix
    logarithm of the pose: ``ω`` and the velocity ``v`` of the point at the origin that reach it in
    unit time. Pure translation gives ``(0, t)``; zero motion gives 0. Input must be unit.
    Its dual-vector norm is ``θ + ε d`` (eq. 16, Remark 1).
    """
    return on_components(log_c, _materialize(check_last_dim(q, 8, "q")))


def exp_c(xi: tuple) -> tuple:
    """Unit dual quaternion (8-tuple) of a screw ``(θℓ, dℓ + θm)`` (6-tuple) (eqs. 11–12)."""
    om, v = xi[:3], xi[3:]
    c, a, b = quat.exp_coefficients(dot_c(om, om))
    wv = dot_c(om, v)
    # r = cos(θ/2) + ℓ sin(θ/2); s = −(d/2)sin(θ/2) + ℓ(d/2)cos(θ/2) + m sin(θ/2) (eq. 11),
    # in terms of ω = θℓ, v = dℓ + θm: a = sin(θ/2)/θ, b = (½cos(θ/2) − a)/θ².
    bwv = b * wv
    return (
        c,
        *(a * o for o in om),
        -0.5 * a * wv,
        *(a * vi + bwv * o for vi, o in zip(v, om, strict=True)),
    )


def exp(xi: Float[ArrayLike, "*b 6"]) -> Float[Array, "*b 8"]:
    """Inverse of ``log``: the unit dual quaternion ``exp(½(θℓ + ε(dℓ + θm)))`` (eqs. 11–12).

    ``xi = (θℓ, dℓ + θm)``; equivalently the pose reached from the identity by moving with the
    constant spatial twist ``xi`` for unit time.
    """
    return on_components(exp_c, _materialize(check_last_dim(xi, 6, "xi")))


class ScrewParameters(NamedTuple):
    """Screw parameters of a displacement (Chasles): rotate by ``theta`` about and translate by
    ``d`` along the line with Plücker coordinates ``(l, m)``.

    Attributes:
        theta: ``(...)`` angle in ``[0, π]``.
        d: ``(...)`` translation along the axis (any sign).
        l: ``(..., 3)`` unit axis direction ℓ.
        m: ``(..., 3)`` moment ``m = c × ℓ`` for any point ``c`` on the axis.
    """

    theta: Array
    d: Array
    l: Array
    m: Array


def screw_parameters(q: Float[ArrayLike, "*b 8"]) -> ScrewParameters:
    """Screw parameters ``(θ, d, ℓ, m)`` of a unit dual quaternion, shortest path (eqs. 13–15).

    Rotations (``θ > 0``): ``θ = 2 atan2(‖r_v‖, r_w)``, ``ℓ = r_v/‖r_v‖``, ``d = t·ℓ`` and
    ``m = ½ cot(θ/2) (t − dℓ) − ½ ℓ × t`` (the corrected eq. 15 with ``t = 2 s ∘ r*``).
    Pure translation (``r_v = 0`` to the dtype's precision): ``d = ‖t‖``, ``ℓ = t/‖t‖``, ``m = 0``.
    Zero motion: ``θ = d = 0``, ``m = 0`` and ``ℓ = (0, 0, 1)`` by convention.

    The moment grows like ``1/θ`` as a rotation vanishes about an offset axis (the axis moves to
    infinity); quantities that stay smooth there, such as ``θ m``, are better taken from ``log``.
    """
    qc = shortest_c(unstack(_materialize(check_last_dim(q, 8, "q"))))
    w, rv = qc[0], qc[1:4]
    t = translation_c(qc)
    n2 = dot_c(rv, rv)
    rotating = n2 > tiny(n2.dtype)
    n = jnp.sqrt(jnp.where(rotating, n2, 1.0))
    theta = 2.0 * atan2_q1(jnp.where(rotating, n, 0.0), w)
    # Rotation branch.
    inv_n = 1.0 / n
    l_rot = tuple(x * inv_n for x in rv)
    d_rot = dot_c(t, l_rot)
    half_cot = 0.5 * w * inv_n
    lt = cross_c(l_rot, t)
    m_rot = tuple(
        half_cot * (ti - d_rot * li) - 0.5 * ci for ti, li, ci in zip(t, l_rot, lt, strict=True)
    )
    # Pure-translation branch (and zero motion).
    t2 = dot_c(t, t)
    moving = t2 > smallest_normal(t2.dtype)
    d_tr = safe_sqrt(t2)
    inv_d = 1.0 / jnp.where(moving, d_tr, 1.0)
    l_tr = (
        jnp.where(moving, t[0] * inv_d, 0.0),
        jnp.where(moving, t[1] * inv_d, 0.0),
        jnp.where(moving, t[2] * inv_d, 1.0),  # zero motion: ℓ = (0, 0, 1)
    )
    return ScrewParameters(
        theta=theta,
        d=jnp.where(rotating, d_rot, d_tr),
        l=stack([jnp.where(rotating, a, b) for a, b in zip(l_rot, l_tr, strict=True)]),
        m=stack([jnp.where(rotating, mi, 0.0) for mi in m_rot]),
    )


def from_screw_parameters(
    theta: Float[ArrayLike, "*b"],
    d: Float[ArrayLike, "*b"],
    l: Float[ArrayLike, "*b 3"],
    m: Float[ArrayLike, "*b 3"],
) -> Float[Array, "*b 8"]:
    """Unit dual quaternion of a screw motion (eq. 11): ``cos(θ̂/2) + ℓ̂ sin(θ̂/2)``, i.e.
    ``r = (cos(θ/2), ℓ sin(θ/2))``, ``s = (−(d/2) sin(θ/2), (d/2) cos(θ/2) ℓ + sin(θ/2) m)``.

    ``l`` must be a unit vector and ``m ⊥ l`` for the result to be unit.
    """
    l = check_last_dim(l, 3, "l")
    m = check_last_dim(m, 3, "m")
    theta, d = as_float(theta, "theta"), as_float(d, "d")
    dtype = jnp.result_type(l, m, theta, d)
    batch = jnp.broadcast_shapes(theta.shape, d.shape, l.shape[:-1], m.shape[:-1])
    half = jnp.broadcast_to(0.5 * theta.astype(dtype), batch)[..., None]
    hd = jnp.broadcast_to(0.5 * d.astype(dtype), batch)[..., None]
    l = jnp.broadcast_to(l.astype(dtype), (*batch, 3))
    m = jnp.broadcast_to(m.astype(dtype), (*batch, 3))
    c, s = jnp.cos(half), jnp.sin(half)
    return jnp.concatenate([c, s * l, -hd * s, hd * c * l + s * m], axis=-1)


def power(q: Float[ArrayLike, "*b 8"], tau: Float[ArrayLike, "*b"]) -> Float[Array, "*b 8"]:
    """``q̂^τ = exp(τ ln q̂)``: the screw motion scaled to a fraction τ (shortest path)."""
    q = check_last_dim(q, 8, "q")
    tau = jnp.asarray(tau, dtype=q.dtype)
    return exp(tau[..., None] * log(q))


def sclerp(
    q0: Float[ArrayLike, "*b 8"], q1: Float[ArrayLike, "*b 8"], tau: Float[ArrayLike, "*b"]
) -> Float[Array, "*b 8"]:
    """Screw linear interpolation ``q̂(τ) = (q̂₁ ∘ q̂₀*)^τ ∘ q̂₀``: q̂₀ at τ = 0, ±q̂₁ at τ = 1, and
    a constant spatial twist (a single screw motion) in between."""
    q0 = check_last_dim(q0, 8, "q0")
    q1 = check_last_dim(q1, 8, "q1")
    return multiply(power(multiply(q1, conjugate(q0)), tau), q0)


def error(q_desired: Float[ArrayLike, "*b 8"], q: Float[ArrayLike, "*b 8"]) -> Float[Array, "*b 8"]:
    """Pose error ``q̂_e = q̂_d ∘ q̂*`` (eq. 20), flipped to the shortest path (``r_w ≥ 0``).

    It is the base-frame displacement that takes the current pose to the desired one.
    """
    q_desired = check_last_dim(q_desired, 8, "q_desired")
    q = check_last_dim(q, 8, "q")
    return on_components(error_c, q_desired, q)


def error_c(q_desired: tuple, q: tuple) -> tuple:
    """Pose error ``q̂_d ∘ q̂*`` (8-tuples), shortest path (eq. 20)."""
    return shortest_c(mul_c(q_desired, conj_c(q)))
