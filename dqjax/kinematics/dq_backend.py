"""The ``"dq"`` backend: product-of-exponentials kinematics in dual quaternions.

Forward kinematics (math.md §6; the paper's eq. 39 as corrected there)::

    q̂(q) = exp(½ q_1 Ŝ_1) ∘ … ∘ exp(½ q_n Ŝ_n) ∘ q̂_home

with ``Ŝ_i = (u_i, m_i)``, ``m_i = p_i × u_i``, the joint screws at ``q = 0``. A hinge has no pitch,
so each factor is ``E_i = (c_i, s_i u_i) + ε(0, s_i m_i)``, ``c_i, s_i = cos, sin(q_i/2)``
(eq. 11 with d = 0). Column ``i`` of the spatial Jacobian is the screw carried to the current
configuration, ``Ŝ_i' = P_{i-1} ∘ Ŝ_i ∘ P_{i-1}*`` with ``P_{i-1} = E_1 ∘ … ∘ E_{i-1}``, rows
``(ω, v_O)`` with ``ξ = J_s q̇``.

Layout for speed: inside the kernel every quaternion is a tuple of four arrays of the batch shape
(structure of arrays), the joints are an unrolled Python loop, sin/cos is evaluated once per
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

__all__ = ["kinematics", "forward_kinematics", "spatial_jacobian"]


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


@functools.partial(jax.jit, static_argnames=("want_pose", "want_jac"))
def _kernel(screws: Array, home: Array, q: Array, want_pose: bool, want_jac: bool):
    """Pose ``(..., 8)`` and/or spatial Jacobian ``(..., 6, n)`` from joint angles ``(..., n)``."""
    n = q.shape[-1]
    dtype = q.dtype
    screws = jnp.asarray(screws, dtype=dtype)
    home = jnp.asarray(home, dtype=dtype)
    half = 0.5 * jnp.moveaxis(q, -1, 0)  # (n, ...)
    cos_h, sin_h = jnp.cos(half), jnp.sin(half)
    batch = q.shape[:-1]
    zero = jnp.zeros(batch, dtype)
    one = jnp.ones(batch, dtype)

    pr = (one, zero, zero, zero)
    ps = (zero, zero, zero, zero)
    cols = []
    for i in range(n):
        u = (screws[i, 0], screws[i, 1], screws[i, 2])
        m = (screws[i, 3], screws[i, 4], screws[i, 5])
        if i == 0:
            # P_0 = identity: the first column is the screw itself, the first factor is E_1.
            if want_jac:
                cols.append(tuple(jnp.broadcast_to(screws[0, k], batch) for k in range(6)))
            c, s = cos_h[0], sin_h[0]
            pr = (c, s * u[0], s * u[1], s * u[2])
            ps = (zero, s * m[0], s * m[1], s * m[2])
            continue
        a = _qmul_pure(pr, u)  # P_r ∘ u
        # P_r ∘ m + P_s ∘ u
        b = tuple(x + y for x, y in zip(_qmul_pure(pr, m), _qmul_pure(ps, u), strict=True))
        if want_jac:
            w = _qmul_conj_vec(a, pr)
            v1 = _qmul_conj_vec(b, pr)
            v2 = _qmul_conj_vec(a, ps)
            cols.append((*w, *(x + y for x, y in zip(v1, v2, strict=True))))
        if i < n - 1 or want_pose:
            c, s = cos_h[i], sin_h[i]
            pr = tuple(c * x + s * y for x, y in zip(pr, a, strict=True))
            ps = tuple(c * x + s * y for x, y in zip(ps, b, strict=True))

    out_pose = out_jac = None
    if want_pose:
        hr = tuple(home[k] for k in range(4))
        hs = tuple(home[k] for k in range(4, 8))
        rr = _qmul(pr, hr)
        rs = tuple(x + y for x, y in zip(_qmul(pr, hs), _qmul(ps, hr), strict=True))
        out_pose = jnp.stack([*rr, *rs], axis=-1)
    if want_jac:
        out_jac = jnp.stack([jnp.stack([col[k] for col in cols], axis=-1) for k in range(6)], -2)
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
