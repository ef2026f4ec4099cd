"""Damped least squares for batched 6×n systems: ``q̇ = Jᵀ (J Jᵀ + z I₆)⁻¹ ξ`` (math.md §6).

The 6×6 matrix ``A = J Jᵀ + z I`` is symmetric positive definite for ``z > 0``, so it is factored
by an unrolled Cholesky decomposition ``A = L Lᵀ`` written element-wise over the batch (21 entries
of ``A``, 21 of ``L``, then one forward and one backward substitution). There are no small matmuls
(no TF32 on GPU) and no batched LU: this is several times faster than ``jnp.linalg.solve`` on CPU
and GPU (``benchmarks/bench_kinematics.py`` measures it).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from dqjax._numerics import as_float

__all__ = ["damped_solve", "DEFAULT_DAMPING"]

DEFAULT_DAMPING = 1e-3


def damped_solve(
    J: Float[ArrayLike, "*b 6 n"],
    xi: Float[ArrayLike, "*b 6"],
    damping: Float[ArrayLike, "*b"] = DEFAULT_DAMPING,
) -> Float[Array, "*b n"]:
    """Joint velocities ``q̇ = Jᵀ (J Jᵀ + z I₆)⁻¹ ξ`` (damped pseudo-inverse, math.md §6).

    Args:
        J: Jacobians ``(..., 6, n)`` (spatial, rows ``(ω, v_O)``, or geometric, rows ``(ω, ṗ)``).
        xi: the twists ``(..., 6)`` to realise, in the same row convention as ``J``.
        damping: ``z ≥ 0`` (scalar or broadcastable to the batch shape; a pytree leaf, so
            ``jax.grad`` reaches it). ``z > 0`` keeps the result finite at singular ``J``; with
            ``z = 0`` a rank-deficient ``J`` gives non-finite values.

    Returns:
        ``q̇`` of shape ``(..., n)``; the leading shapes of ``J``, ``xi`` and ``damping`` broadcast.
    """
    J = as_float(J, "J")
    xi = as_float(xi, "xi")
    if J.ndim < 2 or J.shape[-2] != 6:
        raise ValueError(f"J must have shape (..., 6, n), got shape {tuple(J.shape)}")
    if xi.ndim < 1 or xi.shape[-1] != 6:
        raise ValueError(f"xi must have shape (..., 6), got shape {tuple(xi.shape)}")
    dtype = jnp.result_type(J.dtype, xi.dtype)
    J, xi = J.astype(dtype), xi.astype(dtype)
    z = jnp.asarray(damping, dtype=dtype)
    try:
        batch = jnp.broadcast_shapes(J.shape[:-2], xi.shape[:-1], z.shape)
    except ValueError as e:
        raise ValueError(
            f"batch shapes of J {tuple(J.shape[:-2])}, xi {tuple(xi.shape[:-1])} and damping "
            f"{tuple(z.shape)} do not broadcast"
        ) from e

    J = jnp.broadcast_to(J, (*batch, 6, J.shape[-1]))
    xi = jnp.broadcast_to(xi, (*batch, 6))
    z = jnp.broadcast_to(z, batch)
    return _solve_jit(J, xi, z)


def _gram(rows, z):
    """Lower triangle of ``A = J Jᵀ + z I`` (dict keyed ``(j, k)``) from rows ``(..., n)``."""
    A = {}
    for j in range(6):
        for k in range(j + 1):
            a = jnp.sum(rows[j] * rows[k], axis=-1)
            A[j, k] = a + z if j == k else a
    return A


def _cholesky(A):
    """Unrolled ``A = L Lᵀ``; returns the strict lower ``L`` and ``1 / L_jj``."""
    L, inv_d = {}, [None] * 6
    for j in range(6):
        for k in range(j):
            acc = A[j, k]
            for p in range(k):
                acc = acc - L[j, p] * L[k, p]
            L[j, k] = acc * inv_d[k]
        acc = A[j, j]
        for p in range(j):
            acc = acc - L[j, p] * L[j, p]
        inv_d[j] = jax.lax.rsqrt(acc)
    return L, inv_d


def _cho_solve(L, inv_d, b):
    """``A⁻¹ b`` for a list of six right-hand sides (linear in ``b``)."""
    y = [None] * 6
    for j in range(6):
        acc = b[j]
        for p in range(j):
            acc = acc - L[j, p] * y[p]
        y[j] = acc * inv_d[j]
    w = [None] * 6
    for j in reversed(range(6)):
        acc = y[j]
        for p in range(j + 1, 6):
            acc = acc - L[p, j] * w[p]
        w[j] = acc * inv_d[j]
    return w


def _primal(J, xi, z):
    rows = [J[..., j, :] for j in range(6)]  # each (..., n)
    L, inv_d = _cholesky(_gram(rows, z))
    w = _cho_solve(L, inv_d, [xi[..., j] for j in range(6)])
    q_dot = sum(rows[j] * w[j][..., None] for j in range(6))
    return q_dot, (rows, L, inv_d, w)


@jax.custom_jvp
def _solve(J, xi, z):
    return _primal(J, xi, z)[0]


@_solve.defjvp
def _solve_jvp(primals, tangents):
    # q̇ = Jᵀ w, A w = ξ, A = J Jᵀ + z I:
    #   dw = A⁻¹ (dξ − dA w),  dA w = dJ q̇ + J (dJᵀ w) + dz w,  dq̇ = dJᵀ w + Jᵀ dw.
    # The factor L is reused, so the tangent (and, transposed, the gradient) costs two
    # substitutions instead of differentiating through the Cholesky factorisation.
    J, xi, z = primals
    dJ, dxi, dz = tangents
    q_dot, (rows, L, inv_d, w) = _primal(J, xi, z)
    drows = [dJ[..., j, :] for j in range(6)]
    dJt_w = sum(drows[j] * w[j][..., None] for j in range(6))  # (..., n)
    rhs = [
        dxi[..., j]
        - jnp.sum(drows[j] * q_dot, axis=-1)
        - jnp.sum(rows[j] * dJt_w, axis=-1)
        - dz * w[j]
        for j in range(6)
    ]
    dw = _cho_solve(L, inv_d, rhs)
    dq_dot = dJt_w + sum(rows[j] * dw[j][..., None] for j in range(6))
    return q_dot, dq_dot


_solve_jit = jax.jit(_solve)
