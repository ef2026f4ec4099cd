"""Damped least squares for batched 6×n systems: ``q̇ = Jᵀ (J Jᵀ + z I₆)⁻¹ ξ`` (math.md §6).

The 6×6 matrix ``A = J Jᵀ + z I`` is symmetric positive definite for ``z > 0``, so it is factored
by an unrolled Cholesky decomposition ``A = L Lᵀ`` written element-wise over the batch (21 entries
of ``A``, 21 of ``L``, then one forward and one backward substitution). There are no small matmuls
(no TF32 on GPU) and no batched LU: this is several times faster than ``jnp.linalg.solve`` on CPU
and GPU (``benchmarks/bench_kinematics.py`` measures it).
"""

from __future__ import annotations

import functools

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

    return _solve(J, xi, z, batch)


@functools.partial(jax.jit, static_argnames=("batch",))
def _solve(J, xi, z, batch):
    rows = [J[..., j, :] for j in range(6)]  # each (..., n)
    # A = J Jᵀ + z I (lower triangle), element-wise products summed over the joints.
    A = {}
    for j in range(6):
        for k in range(j + 1):
            a = jnp.sum(rows[j] * rows[k], axis=-1)
            A[j, k] = a + z if j == k else a
    # Cholesky A = L Lᵀ, unrolled; inv_d[j] = 1 / L[j, j].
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
        inv_d[j] = 1.0 / jnp.sqrt(acc)
    # Solve L y = ξ, then Lᵀ w = y.
    y = [None] * 6
    for j in range(6):
        acc = xi[..., j]
        for p in range(j):
            acc = acc - L[j, p] * y[p]
        y[j] = acc * inv_d[j]
    w = [None] * 6
    for j in reversed(range(6)):
        acc = y[j]
        for p in range(j + 1, 6):
            acc = acc - L[p, j] * w[p]
        w[j] = acc * inv_d[j]
    # q̇ = Jᵀ w
    q_dot = sum(rows[j] * w[j][..., None] for j in range(6))
    return jnp.broadcast_to(q_dot, (*batch, J.shape[-1]))
