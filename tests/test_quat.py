"""Tests of dqjax.quat against scipy.spatial.transform.Rotation (scalar-last quaternions)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import strategies as S
from conftest import TOL
from scipy.spatial.transform import Rotation

from dqjax import quat

J = {n: jax.jit(getattr(quat, n)) for n in quat.__all__ if n != "identity"}


def rng(i=0):
    return np.random.default_rng(77 + i)


def f64(x):
    return np.asarray(x, dtype=np.float64)


def scipy_rot(q):
    return Rotation.from_quat(f64(q)[..., [1, 2, 3, 0]])


def sample(n=40, seed=0):
    """Unit quaternions of every kind (generic, near 0, exactly 0, near π, π), random sign."""
    return S.mixed_poses(
        rng(seed), n // 5 or 1, ("generic", "near_identity", "zero", "near_pi", "pi")
    )[:, :4]


def same_rotation(a, b, atol):
    a, b = f64(a), f64(b)
    err = np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1))
    assert err.max() <= atol, err.max()


def test_multiply_matches_scipy_composition(dtype):
    p, q = (jnp.asarray(sample(seed=i), dtype) for i in (0, 1))
    pq = J["multiply"](p, q)
    same_rotation(pq, (scipy_rot(p) * scipy_rot(q)).as_quat()[:, [3, 0, 1, 2]], 4 * TOL[dtype])
    np.testing.assert_allclose(pq, S.quat_mul(f64(p), f64(q)), atol=4 * TOL[dtype])


def test_rotate_and_matrix_match_scipy(dtype):
    q = jnp.asarray(sample(), dtype)
    v = rng(2).normal(size=(len(q), 3))
    R = scipy_rot(q)
    np.testing.assert_allclose(
        J["rotate"](q, jnp.asarray(v, dtype)), R.apply(v), atol=8 * TOL[dtype]
    )
    np.testing.assert_allclose(J["to_matrix"](q), R.as_matrix(), atol=4 * TOL[dtype])
    # conjugate rotates back
    np.testing.assert_allclose(
        J["rotate"](J["conjugate"](q), J["rotate"](q, jnp.asarray(v, dtype))),
        v,
        atol=8 * TOL[dtype],
    )


def test_from_matrix_matches_scipy(dtype):
    q = sample()
    Rm = scipy_rot(q).as_matrix()
    extra = [Rotation.from_rotvec(np.pi * a).as_matrix() for a in np.eye(3)]
    extra += [Rotation.from_rotvec(np.pi * np.array([1.0, 1, 0]) / np.sqrt(2)).as_matrix()]
    Rm = np.concatenate([Rm, np.stack(extra)])
    out = J["from_matrix"](jnp.asarray(Rm, dtype))
    assert bool(jnp.all(out[:, 0] >= 0))
    same_rotation(out, Rotation.from_matrix(Rm).as_quat()[:, [3, 0, 1, 2]], 4 * TOL[dtype])
    np.testing.assert_allclose(jnp.linalg.norm(out, axis=-1), 1.0, atol=2 * TOL[dtype])
    with pytest.raises(ValueError, match=r"R must have shape \(\.\.\., 3, 3\)"):
        quat.from_matrix(jnp.zeros((3, 4)))


def test_log_matches_scipy_rotvec(dtype):
    q = jnp.asarray(sample(), dtype)
    ref = scipy_rot(f64(q)).as_rotvec()
    out = f64(J["log"](q))
    np.testing.assert_allclose(
        np.linalg.norm(out, axis=-1), np.linalg.norm(ref, axis=-1), atol=4 * TOL[dtype]
    )
    # at exactly π the sign of the axis is a convention: compare as rotations
    same_rotation(J["exp"](jnp.asarray(out, dtype)), q, 4 * TOL[dtype])
    away = np.linalg.norm(ref, axis=-1) < np.pi - 1e-6
    np.testing.assert_allclose(out[away], ref[away], atol=4 * TOL[dtype])
    np.testing.assert_array_equal(J["log"](q), J["log"](-q))


def test_exp_matches_scipy_and_round_trips(dtype):
    w = rng(3).normal(size=(30, 3))
    w[:5] *= 1e-7
    w[5] = 0.0
    w[6] *= 3 * np.pi / np.linalg.norm(w[6])
    x = jnp.asarray(w, dtype)
    out = J["exp"](x)
    same_rotation(
        out,
        Rotation.from_rotvec(np.array(x, np.float64)).as_quat()[:, [3, 0, 1, 2]],
        4 * TOL[dtype],
    )
    inside = np.linalg.norm(w, axis=-1) < np.pi
    np.testing.assert_allclose(f64(J["log"](out))[inside], f64(x)[inside], atol=4 * TOL[dtype])
    q = jnp.asarray(sample(), dtype)
    same_rotation(J["exp"](J["log"](q)), q, 2 * TOL[dtype])


def test_from_axis_angle_and_identity(dtype):
    ax = S.unit_vectors(rng(4), 10)
    ang = rng(5).uniform(-7, 7, 10)
    out = J["from_axis_angle"](jnp.asarray(ax, dtype), jnp.asarray(ang, dtype))
    same_rotation(
        out, Rotation.from_rotvec(ax * ang[:, None]).as_quat()[:, [3, 0, 1, 2]], 4 * TOL[dtype]
    )
    e = quat.identity((2, 3), dtype)
    assert e.shape == (2, 3, 4) and e.dtype == jnp.dtype(dtype)
    np.testing.assert_array_equal(J["multiply"](e[0, 0], out), out)


def test_shortest_is_canonical():
    q = sample(50)
    s, s_neg = J["shortest"](q), J["shortest"](-q)
    np.testing.assert_array_equal(s, s_neg)
    assert bool(jnp.all(s[:, 0] >= 0))
    # at w = 0 the first non-zero vector component is positive
    pi = jnp.asarray([[0.0, 0.0, -0.6, 0.8], [-0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, -1.0]])
    np.testing.assert_array_equal(
        J["shortest"](pi), [[0, 0, 0.6, -0.8], [0, 1, 0, 0], [0, 0, 0, 1]]
    )


def test_shapes_dtypes_and_errors():
    for name, args in {
        "multiply": (jnp.zeros(4), jnp.zeros(3)),
        "rotate": (jnp.zeros(4), jnp.zeros(4)),
        "log": (jnp.zeros(3),),
        "exp": (jnp.zeros(4),),
        "to_matrix": (jnp.zeros(5),),
        "conjugate": (jnp.zeros(()),),
        "shortest": (jnp.zeros(8),),
    }.items():
        with pytest.raises(ValueError, match=r"must have shape \(\.\.\., [34]\)"):
            getattr(quat, name)(*args)
    with pytest.raises(ValueError, match=r"v must have shape \(\.\.\., 3\)"):
        quat.rotate(jnp.zeros(4), jnp.zeros(4))
    q = jnp.asarray(sample(), jnp.float32).reshape(2, -1, 4)
    with jax.numpy_dtype_promotion("strict"):
        for name in ("multiply", "conjugate", "log", "to_matrix", "from_matrix", "shortest"):
            args = {"multiply": (q, q[:1]), "from_matrix": (quat.to_matrix(q),)}.get(name, (q,))
            out = J[name](*args)
            assert out.dtype == jnp.float32, name
            assert out.shape[:2] == q.shape[:2], name
        assert J["exp"](q[..., 1:]).dtype == jnp.float32
        assert J["rotate"](q, q[..., 1:]).shape == (*q.shape[:2], 3)
    # integers are promoted to float
    np.testing.assert_allclose(quat.log(np.array([1, 0, 0, 0])), 0.0)
    np.testing.assert_allclose(quat.exp(np.array([0, 0, 0])), [1, 0, 0, 0])


def test_log_exp_gradients(dtype):
    """Finite at identity, tiny, near-π and π; equal to central differences in float64."""
    ax = np.array([0.0, 0.6, 0.8])
    pts = np.stack([S.axis_angle_quat(ax, a) for a in (0.0, 1e-9, 0.05, 1.0, np.pi - 1e-3)])
    pts = np.concatenate([pts, [[0.0, 0.0, 0.6, 0.8]]])
    x = jnp.asarray(pts, dtype)
    for f, xs in ((quat.log, x), (quat.exp, x[:, 1:] * 3.0)):
        jf = jax.jit(jax.vmap(jax.jacfwd(f)))(xs)
        jr = jax.jit(jax.vmap(jax.jacrev(f)))(xs)
        assert bool(jnp.all(jnp.isfinite(jf))) and bool(jnp.all(jnp.isfinite(jr)))
        np.testing.assert_allclose(jf, jr, atol=4 * TOL[dtype])
    if dtype == "float64":
        h = 1e-6
        for f, xs in ((quat.log, x[:-1]), (quat.exp, x[:, 1:] * 3.0)):
            jf = f64(jax.jit(jax.vmap(jax.jacfwd(f)))(xs))
            eye = h * np.eye(xs.shape[-1])
            fj = jax.jit(f)
            fd = (f64(fj(xs[:, None] + eye)) - f64(fj(xs[:, None] - eye))) / (2 * h)
            np.testing.assert_allclose(jf, np.swapaxes(fd, -1, -2), atol=1e-7)
