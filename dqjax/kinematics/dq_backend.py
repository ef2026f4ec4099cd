"""The ``"dq"`` backend: product-of-exponentials kinematics in dual quaternions.

Forward kinematics (math.md §6; the paper's eq. 39 as corrected there)::

    q̂(q) = exp(½ q_1 Ŝ_1) ∘ … ∘ exp(½ q_n Ŝ_n) ∘ q̂_home

with ``Ŝ_i = (u_i, m_i)``, ``m_i = p_i × u_i``, the joint screws at ``q = 0``. A hinge has no pitch,
so each factor is ``E_i = (c_i, s_i u_i) + ε(0, s_i m_i)``, ``c_i, s_i = cos, sin(q_i/2)``
(eq. 11 with d = 0). Column ``i`` of the spatial Jacobian is the screw carried to the current
configuration, ``Ŝ_i' = P_{i-1} ∘ Ŝ_i ∘ P_{i-1}*`` with ``P_{i-1} = E_1 ∘ … ∘ E_{i-1}``, rows
``(ω, v_O)`` with ``ξ = J_s q̇``.

Layout for speed: inside the kernel every quaternion is a tuple of four arrays of the batch shape
(structure of arrays, batch last), the joints are a ``lax.scan``, sin/cos is evaluated once per
joint, and every product is element-wise (no small matmuls, so no TF32 on GPU). The products that
the pose update needs (``P_r ∘ u`` and ``P_r ∘ m + P_s ∘ u``) are reused for the Jacobian column:

    ω_i = vec((P_r ∘ u) ∘ P_r*),   v_i = vec((P_r ∘ m + P_s ∘ u) ∘ P_r* + (P_r ∘ u) ∘ P_s*).

Inputs and outputs use the library's layout (batch first, object last) and are converted at the
boundary.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import Array

__all__ = ["kinematics", "forward_kinematics", "spatial_jacobian", "sincos"]

# Cody-Waite splits of π/2 (the leading parts have few bits, so k·C1 is exact) and minimax
# polynomials for sin and cos on [−π/4, π/4], by dtype (Cephes sinf/sin coefficients).
_SINCOS = {
    "float32": (
        (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8),
        (-1.9515295891e-4, 8.3321608736e-3, -1.6666654611e-1),
        (2.443315711809948e-5, -1.388731625493765e-3, 4.166664568298827e-2),
    ),
    "float64": (
        (1.57079625129699707031, 7.54978941586159635336e-8, 5.3903028581581190529e-15),
        (
            1.58962301576546568060e-10,
            -2.50507477628578072866e-8,
            2.75573136213857245213e-6,
            -1.98412698295895385996e-4,
            8.33333333332211858878e-3,
            -1.66666666666666307295e-1,
        ),
        (
            -1.13585365213876817300e-11,
            2.08757008419747316778e-9,
            -2.75573141792967388112e-7,
            2.48015872888517045348e-5,
            -1.38888888888730564116e-3,
            4.16666666666665929218e-2,
        ),
    ),
}


def _horner(coeffs, x):
    acc = coeffs[0]
    for c in coeffs[1:]:
        acc = acc * x + c
    return acc


@jax.custom_jvp
def sincos(x: Array) -> tuple[Array, Array]:
    """``(sin x, cos x)`` with one shared range reduction; element-wise, float32/float64/float16.

    XLA's CPU ``sin`` and ``cos`` are evaluated separately and were half of the kinematics
    kernel's time. Here ``x = k π/2 + r`` (Cody-Waite, three-part π/2), ``|r| ≤ π/4``, then minimax
    polynomials (Cephes) and a quadrant swap: within ~2 ulp of the libm result for
    ``|x| < 1e4`` (accuracy degrades slowly beyond). Derivatives are exact: ``(cos, −sin)``.
    """
    dtype = x.dtype
    key = "float64" if dtype == jnp.float64 else "float32"
    (c1, c2, c3), sin_p, cos_p = _SINCOS[key]
    work = x if key == "float64" or dtype == jnp.float32 else x.astype(jnp.float32)
    k = jnp.round(work * (2.0 / jnp.pi))
    r = ((work - k * c1) - k * c2) - k * c3
    r2 = r * r
    sin_r = r + r * r2 * _horner(sin_p, r2)
    cos_r = 1.0 - 0.5 * r2 + r2 * r2 * _horner(cos_p, r2)
    j = k - 4.0 * jnp.floor(0.25 * k)  # quadrant 0..3
    odd = (j == 1.0) | (j == 3.0)
    s = jnp.where(odd, cos_r, sin_r)
    c = jnp.where(odd, sin_r, cos_r)
    s = jnp.where(j >= 2.0, -s, s)
    c = jnp.where((j == 1.0) | (j == 2.0), -c, c)
    return s.astype(dtype), c.astype(dtype)


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    s, c = sincos(x)
    return (s, c), (c * dx, -s * dx)


def _qmul(p, q):
    """Quaternion product of 4-tuples (eq. 5); entries may be arrays or constants."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def _qmul_pure(p, v):
    """``p ∘ (0, v)``."""
    pw, px, py, pz = p
    vx, vy, vz = v
    return (
        -(px * vx + py * vy + pz * vz),
        pw * vx + py * vz - pz * vy,
        pw * vy - px * vz + pz * vx,
        pw * vz + px * vy - py * vx,
    )


def _qmul_conj_vec(p, q):
    """Vector part of ``p ∘ q*``."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        -pw * qx + px * qw - py * qz + pz * qy,
        -pw * qy + px * qz + py * qw - pz * qx,
        -pw * qz - px * qy + py * qx + pz * qw,
    )


def _step(P, u, m, c, s, want_jac: bool):
    """One joint: ``P ← P ∘ E_i`` and optionally the column ``P ∘ Ŝ_i ∘ P*``.

    ``P`` is an ``(8, ...)`` array, ``u``, ``m`` 3-tuples, ``c``, ``s`` arrays of the batch shape.
    ``a = P_r ∘ u`` and ``b = P_r ∘ m + P_s ∘ u`` feed both outputs; they are stacked and
    materialised once (``optimization_barrier``) so that XLA does not recompute them inside every
    output's fusion.
    """
    pr = tuple(P[k] for k in range(4))
    ps = tuple(P[k] for k in range(4, 8))
    a = _qmul_pure(pr, u)
    b = tuple(x + y for x, y in zip(_qmul_pure(pr, m), _qmul_pure(ps, u), strict=True))
    ab, P = jax.lax.optimization_barrier((jnp.stack([*a, *b]), P))
    a = tuple(ab[k] for k in range(4))
    b = tuple(ab[k] for k in range(4, 8))
    pr = tuple(P[k] for k in range(4))
    ps = tuple(P[k] for k in range(4, 8))
    col = None
    if want_jac:
        w = _qmul_conj_vec(a, pr)
        v1 = _qmul_conj_vec(b, pr)
        v2 = _qmul_conj_vec(a, ps)
        col = jnp.stack([*w, *(x + y for x, y in zip(v1, v2, strict=True))])
    # E_i = (c, s u) + ε(0, s m):  P_r ∘ E_r = c P_r + s a,  P_r ∘ E_s + P_s ∘ E_r = c P_s + s b.
    P = jnp.stack([c * x + s * y for x, y in zip(pr + ps, a + b, strict=True)])
    return P, col


@functools.partial(jax.jit, static_argnames=("want_pose", "want_jac"))
def _kernel(screws: Array, home: Array, q: Array, want_pose: bool, want_jac: bool):
    """Pose ``(..., 8)`` and/or spatial Jacobian ``(..., 6, n)`` from joint angles ``(..., n)``.

    A ``lax.scan`` over joints 2..n carries ``P`` as an ``(8, ...)`` array: each step is one
    small fusion, whereas an unrolled loop lets XLA's CPU fusions recompute the whole product
    (and every sin/cos) once per output element, several times slower and slower to compile.
    """
    dtype = q.dtype
    screws = jnp.asarray(screws, dtype=dtype)
    home = jnp.asarray(home, dtype=dtype)
    # (n, ...): structure of arrays, batch last; transposed once (materialised) before sin/cos.
    half = jax.lax.optimization_barrier(0.5 * jnp.moveaxis(q, -1, 0))
    sin_h, cos_h = sincos(half)
    batch = q.shape[:-1]
    zero = jnp.zeros(batch, dtype)

    # P_1 = E_1 (the product starts at the identity).
    c, s = cos_h[0], sin_h[0]
    u, m = screws[0, :3], screws[0, 3:]
    P = jnp.stack([c, s * u[0], s * u[1], s * u[2], zero, s * m[0], s * m[1], s * m[2]])

    def body(P, x):
        c, s, S = x
        u = tuple(S[k] for k in range(3))
        m = tuple(S[k] for k in range(3, 6))
        return _step(P, u, m, c, s, want_jac)

    P, cols = jax.lax.scan(body, P, (cos_h[1:], sin_h[1:], screws[1:]))

    out_pose = out_jac = None
    if want_pose:
        pr = tuple(P[k] for k in range(4))
        ps = tuple(P[k] for k in range(4, 8))
        hr = tuple(home[k] for k in range(4))
        hs = tuple(home[k] for k in range(4, 8))
        rr = _qmul(pr, hr)
        rs = tuple(x + y for x, y in zip(_qmul(pr, hs), _qmul(ps, hr), strict=True))
        out_pose = jnp.stack([*rr, *rs], axis=-1)
    if want_jac:
        # Column 1 is Ŝ_1 itself (P_0 = identity).
        col0 = jnp.broadcast_to(screws[0].reshape((1, 6) + (1,) * len(batch)), (1, 6, *batch))
        cols = jnp.concatenate([col0, cols], axis=0)  # (n, 6, ...)
        out_jac = jnp.moveaxis(cols, (0, 1), (-1, -2))
    return out_pose, out_jac


def kinematics(screws: Array, home: Array, q: Array) -> tuple[Array, Array]:
    """Flange pose ``(..., 8)`` and spatial Jacobian ``(..., 6, n)`` in one pass."""
    return _kernel(screws, home, q, True, True)


def forward_kinematics(screws: Array, home: Array, q: Array) -> Array:
    """Flange pose ``(..., 8)`` (unit dual quaternion, base frame)."""
    return _kernel(screws, home, q, True, False)[0]


def spatial_jacobian(screws: Array, home: Array, q: Array) -> Array:
    """Spatial Jacobian ``(..., 6, n)``, rows ``(ω, v_O)``."""
    return _kernel(screws, home, q, False, True)[1]
