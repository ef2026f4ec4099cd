"""Tests of dqjax.dual (eqs. 2–10) against closed forms and the derivative interpretation.

A dual number ``x + ε`` carries a derivative: ``f(x + ε) = f(x) + ε f'(x)`` for any polynomial
or rational ``f`` built from products and quotients, which gives independent references.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TOL

from dqjax import dq, dual


class _Jitted:
    """``M.f`` is ``jax.jit(module.f)`` (eager dispatch compiles every primitive: slow)."""

    def __init__(self, module):
        self._module = module

    def __getattr__(self, name):
        f = jax.jit(getattr(self._module, name))
        setattr(self, name, f)
        return f


DU, DQ = _Jitted(dual), _Jitted(dq)


def rng(i=0):
    return np.random.default_rng(99 + i)


def f64(x):
    return np.asarray(x, dtype=np.float64)


def test_number_parts_and_shapes(dtype):
    a = DU.number(jnp.asarray([1.0, 2.0], dtype), 3.0)
    assert a.shape == (2, 2) and a.dtype == jnp.dtype(dtype)
    np.testing.assert_array_equal(DU.real(a), [1, 2])
    np.testing.assert_array_equal(DU.dual_part(a), [3, 3])
    with pytest.raises(ValueError, match=r"a must have shape \(\.\.\., 2\)"):
        DU.real(jnp.zeros(3))
    with pytest.raises(ValueError, match=r"b must have shape \(\.\.\., 2\)"):
        DU.multiply(jnp.zeros(2), jnp.zeros(4))
    with pytest.raises(ValueError, match=r"dual vector must have shape \(\.\.\., 2n\)"):
        DU.inner(jnp.zeros(5), jnp.zeros(5))


def test_product_and_quotient_carry_derivatives(dtype):
    x = rng().uniform(0.5, 2.0, 20)
    X = jnp.asarray(np.stack([x, np.ones_like(x)], -1), dtype)  # x + ε
    one = jnp.asarray([1.0, 0.0], dtype)
    # p(x) = 3x³ − 2x + 1 → p'(x) = 9x² − 2
    x2 = DU.multiply(X, X)
    p = 3.0 * DU.multiply(x2, X) - 2.0 * X + one
    np.testing.assert_allclose(
        p, np.stack([3 * x**3 - 2 * x + 1, 9 * x**2 - 2], -1), rtol=4 * TOL[dtype]
    )
    # r(x) = (x² + 1)/x → r'(x) = 1 − 1/x²
    r = DU.divide(x2 + one, X)
    np.testing.assert_allclose(r, np.stack([x + 1 / x, 1 - 1 / x**2], -1), rtol=8 * TOL[dtype])
    assert p.dtype == r.dtype == jnp.dtype(dtype)


def test_division_inverts_product(dtype):
    a = jnp.asarray(rng(1).normal(size=(30, 2)), dtype)
    b = jnp.asarray(rng(2).normal(size=(30, 2)) + [3.0, 0.0], dtype)
    np.testing.assert_allclose(DU.divide(DU.multiply(a, b), b), a, atol=20 * TOL[dtype])
    np.testing.assert_allclose(DU.multiply(DU.divide(a, b), b), a, atol=20 * TOL[dtype])
    # commutative, and b/b = 1
    np.testing.assert_allclose(DU.multiply(a, b), DU.multiply(b, a), atol=TOL[dtype])
    np.testing.assert_allclose(DU.divide(b, b), np.tile([1.0, 0.0], (30, 1)), atol=4 * TOL[dtype])
    # zero real part: documented result 0, finite gradient
    z = jnp.asarray([0.0, 1.0], dtype)
    np.testing.assert_array_equal(DU.divide(a[0], z), 0.0)
    g = jax.grad(lambda b: jnp.sum(DU.divide(a[0], b)))(z)
    assert bool(jnp.all(jnp.isfinite(g)))
    # a small but non-zero real part is not treated as zero (no dimensional threshold)
    tiny = jnp.asarray([1e-20, 0.0], dtype)
    np.testing.assert_allclose(DU.divide(jnp.asarray([1.0, 0.0], dtype), tiny)[0], 1e20, rtol=1e-6)


def test_scale_inner_odot_cross(dtype):
    g = rng(3)
    s = jnp.asarray(g.normal(size=(10, 2)), dtype)
    a = jnp.asarray(g.normal(size=(10, 6)), dtype)
    b = jnp.asarray(g.normal(size=(10, 6)), dtype)
    S_, A, B = f64(s), f64(a), f64(b)
    tol = 8 * TOL[dtype]
    ar, at, br, bt = A[:, :3], A[:, 3:], B[:, :3], B[:, 3:]
    np.testing.assert_allclose(
        DU.scale(s, a),
        np.concatenate([S_[:, :1] * ar, S_[:, :1] * at + S_[:, 1:] * ar], -1),
        atol=tol,
    )
    np.testing.assert_allclose(
        DU.inner(a, b),
        np.stack([np.sum(ar * br, -1), np.sum(ar * bt + at * br, -1)], -1),
        atol=tol,
    )
    np.testing.assert_allclose(DU.odot(a, b), A * B, atol=tol)
    np.testing.assert_allclose(
        DU.cross_product(a, b),
        np.concatenate([np.cross(ar, br), np.cross(ar, bt) + np.cross(at, br)], -1),
        atol=tol,
    )
    # derivative interpretation of the cross product: d/dh (a_r + h a_t) × (b_r + h b_t) at 0
    h = 1e-6
    fd = (np.cross(ar + h * at, br + h * bt) - np.cross(ar - h * at, br - h * bt)) / (2 * h)
    np.testing.assert_allclose(f64(DU.cross_product(a, b))[:, 3:], fd, atol=1e-5)
    # scaling by dual numbers is the dual product on each component (n = 1)
    np.testing.assert_allclose(DU.scale(s, a[:, [0, 3]]), DU.multiply(s, a[:, [0, 3]]), atol=tol)


def test_norm_and_normalize(dtype):
    g = rng(4)
    a = jnp.asarray(g.normal(size=(20, 8)), dtype)
    A = f64(a)
    ar, at = A[:, :4], A[:, 4:]
    nr = np.linalg.norm(ar, axis=-1)
    tol = 8 * TOL[dtype]
    n = DU.vector_norm(a)
    np.testing.assert_allclose(n, np.stack([nr, np.sum(ar * at, -1) / nr], -1), rtol=tol, atol=tol)
    # dual part = d/dh ‖a_r + h a_t‖
    h = 1e-6
    fd = (np.linalg.norm(ar + h * at, axis=-1) - np.linalg.norm(ar - h * at, axis=-1)) / (2 * h)
    np.testing.assert_allclose(f64(n)[:, 1], fd, atol=1e-5)
    # ‖â‖² = ⟨â, â⟩ as dual numbers
    np.testing.assert_allclose(DU.multiply(n, n), DU.inner(a, a), rtol=tol, atol=tol)
    u = DU.normalize(a)
    np.testing.assert_allclose(DU.vector_norm(u), np.tile([1.0, 0.0], (20, 1)), atol=tol)
    np.testing.assert_allclose(u, DQ.normalize(a), atol=tol)
    # invariant under multiplication by a dual scalar with positive real part
    s = jnp.asarray(np.stack([g.uniform(0.3, 3, 20), g.normal(size=20)], -1), dtype)
    np.testing.assert_allclose(DU.normalize(DU.scale(s, a)), u, atol=4 * tol)
    # â = ‖â‖ (â/‖â‖)
    np.testing.assert_allclose(DU.scale(n, u), a, atol=4 * tol)


def test_norm_of_dual_quaternion_product():
    """‖p̂ ∘ q̂‖ = ‖p̂‖ ‖q̂‖ (dual-number product) for arbitrary, non-unit dual quaternions."""
    g = rng(5)
    p, q = g.normal(size=(20, 8)), g.normal(size=(20, 8))
    np.testing.assert_allclose(
        DU.vector_norm(DQ.multiply(p, q)),
        DU.multiply(DU.vector_norm(p), DU.vector_norm(q)),
        rtol=1e-13,
        atol=1e-13,
    )


def test_greater():
    a = jnp.asarray([[2.0, 1.0], [2.0, 0.0], [0.0, 5.0], [1.0, 1.0]])
    b = jnp.asarray([1.0, 0.0])
    np.testing.assert_array_equal(DU.greater(a, b)[:, 0], [True, False, False, False])
    va = jnp.asarray([1.0, 2.0, 3.0, 1.0, 0.0, 1.0])
    vb = jnp.zeros(6)
    np.testing.assert_array_equal(DU.greater(va, vb), [True, False, True])
    g = rng(6)
    x, y = g.normal(size=(50, 6)), g.normal(size=(50, 6))
    np.testing.assert_array_equal(DU.greater(x, y), (x[:, :3] > y[:, :3]) & (x[:, 3:] > y[:, 3:]))


def test_zero_real_part_gradients_finite(dtype):
    z = jnp.asarray([0.0, 0.0, 0.0, 0.5, -0.2, 0.1], dtype)
    for f in (DU.vector_norm, DU.normalize):
        for jac in (jax.jacfwd, jax.jacrev):
            J = jax.jit(jac(f))(z)
            assert bool(jnp.all(jnp.isfinite(J))), f.__name__
    np.testing.assert_array_equal(DU.vector_norm(z), [0.0, 0.0])


def test_batch_broadcasting_and_dtypes():
    a = jnp.asarray(rng(7).normal(size=(3, 1, 2)), jnp.float32)
    b = jnp.asarray(rng(8).normal(size=(4, 2)) + [2.0, 0.0], jnp.float32)
    with jax.numpy_dtype_promotion("strict"):
        for f in (DU.multiply, DU.divide, DU.odot):
            out = f(a, b)
            assert out.shape == (3, 4, 2) and out.dtype == jnp.float32
            np.testing.assert_allclose(out[2, 3], f(a[2, 0], b[3]), rtol=1e-6)
        assert DU.inner(a, b).shape == (3, 4, 2)
        assert DU.vector_norm(b).dtype == jnp.float32
    # integers are promoted to float
    out = DU.multiply(np.array([2, 1]), np.array([3, 4]))
    assert jnp.issubdtype(out.dtype, jnp.floating)
    np.testing.assert_array_equal(out, [6, 11])
