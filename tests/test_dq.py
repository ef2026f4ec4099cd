"""Tests of dqjax.dq against independent references.

References: numpy re-implementations of the pose formulas (tests/strategies.py), scipy's rotations
and matrix logarithm/exponential, closed forms, group identities and finite differences. q̂ and
−q̂ are the same pose everywhere: pose comparisons take the nearer sign.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import strategies as S
from conftest import TOL
from hypothesis import given, settings
from jax.experimental import checkify
from scipy.spatial.transform import Rotation

from dqjax import dq, quat

RNG_SEED = 20240601


class _Jitted:
    """``D.f`` is ``jax.jit(dq.f)``: eager dispatch compiles every primitive separately, which
    makes tests slow; one compiled program per function, shape and dtype is much cheaper."""

    def __getattr__(self, name):
        f = jax.jit(getattr(dq, name))
        setattr(self, name, f)
        return f


D = _Jitted()
SETTINGS = settings(max_examples=150, deadline=None, derandomize=True)


def rng(offset: int = 0) -> np.random.Generator:
    return np.random.default_rng(RNG_SEED + offset)


def f64(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def sign_aligned(a, b) -> np.ndarray:
    """``b`` with, per element, the sign that brings it closer to ``a`` (same pose)."""
    a, b = f64(a), f64(b)
    flip = np.sum((a - b) ** 2, -1, keepdims=True) > np.sum((a + b) ** 2, -1, keepdims=True)
    return np.where(flip, -b, b)


def assert_within(actual, desired, atol, msg=""):
    """``|actual − desired| ≤ atol`` element-wise, with an array-valued (broadcast) ``atol``."""
    err = np.abs(f64(actual) - f64(desired))
    bad = err > np.broadcast_to(atol, err.shape)
    assert not bad.any(), f"{msg} {bad.sum()} elements off, worst excess {np.max(err - atol):.3g}"


def assert_same_pose(a, b, atol):
    np.testing.assert_allclose(f64(a), sign_aligned(a, b), rtol=0, atol=atol)


def as_dtype_pair(q64: np.ndarray, dtype: str) -> tuple[jnp.ndarray, np.ndarray]:
    """The input in ``dtype`` and the float64 copy of exactly that input (for references)."""
    q = jnp.asarray(q64, dtype=dtype)
    return q, f64(q)


# --- numpy / scipy references ---------------------------------------------------------------


def matrix_ref(q: np.ndarray) -> np.ndarray:
    """4×4 matrices of numpy dual quaternions via scipy (scalar-last quaternions)."""
    q = f64(q).reshape(-1, 8)
    T = np.tile(np.eye(4), (len(q), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    T[:, :3, 3] = S.pose_translation(q)
    return T


def se3_log_logm(T: np.ndarray) -> np.ndarray:
    """se(3) logarithm (ω, v) of 4×4 matrices with scipy.linalg.logm."""
    out = []
    for Ti in T.reshape(-1, 4, 4):
        L = np.real(scipy.linalg.logm(Ti))
        out.append([L[2, 1], L[0, 2], L[1, 0], L[0, 3], L[1, 3], L[2, 3]])
    return np.array(out)


def se3_log_closed(T: np.ndarray) -> np.ndarray:
    """se(3) logarithm via scipy's rotation vector and the left-Jacobian inverse V⁻¹ t."""
    T = T.reshape(-1, 4, 4)
    w = Rotation.from_matrix(T[:, :3, :3]).as_rotvec()
    t = T[:, :3, 3]
    out = []
    for wi, ti in zip(w, t, strict=True):
        th = np.linalg.norm(wi)
        W = np.array([[0, -wi[2], wi[1]], [wi[2], 0, -wi[0]], [-wi[1], wi[0], 0]])
        if th < 1e-6:
            c = 1 / 12 + th**2 / 720
        else:
            c = (1 - (th / 2) / np.tan(th / 2)) / th**2
        out.append(np.concatenate([wi, (np.eye(3) - 0.5 * W + c * W @ W) @ ti]))
    return np.array(out)


def twist_matrix(xi: np.ndarray) -> np.ndarray:
    w, v = xi[:3], xi[3:]
    return np.array(
        [[0, -w[2], w[1], v[0]], [w[2], 0, -w[0], v[1]], [-w[1], w[0], 0, v[2]], [0, 0, 0, 0]]
    )


# --- shapes, dtypes and errors --------------------------------------------------------------

j_log = jax.jit(D.log)
j_exp = jax.jit(D.exp)
j_screw = jax.jit(D.screw_parameters)
j_from_screw = jax.jit(D.from_screw_parameters)
j_mul = jax.jit(D.multiply)
j_sclerp = jax.jit(D.sclerp)
j_error = jax.jit(D.error)

ONE_ARG_8 = {
    "log": D.log,
    "screw_parameters": D.screw_parameters,
    "conjugate": D.conjugate,
    "inverse": D.inverse,
    "norm": D.norm,
    "normalize": D.normalize,
    "translation": D.translation,
    "rotation": D.rotation,
    "to_matrix": D.to_matrix,
    "to_twist": D.to_twist,
    "shortest": D.shortest,
    "is_unit": D.is_unit,
}


@pytest.mark.parametrize("name", sorted(ONE_ARG_8))
def test_wrong_trailing_shape_names_argument(name):
    with pytest.raises(ValueError, match=r"q must have shape \(\.\.\., 8\), got shape \(3, 7\)"):
        ONE_ARG_8[name](jnp.zeros((3, 7)))


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: D.multiply(jnp.zeros(8), jnp.zeros(4)), r"q must have shape \(\.\.\., 8\)"),
        (lambda: D.multiply(jnp.zeros(3), jnp.zeros(8)), r"p must have shape \(\.\.\., 8\)"),
        (lambda: D.exp(jnp.zeros(3)), r"xi must have shape \(\.\.\., 6\)"),
        (lambda: D.exp(jnp.asarray(1.0)), r"xi must have shape \(\.\.\., 6\), got shape \(\)"),
        (lambda: D.from_twist(jnp.zeros(8)), r"xi must have shape \(\.\.\., 6\)"),
        (lambda: D.sclerp(jnp.zeros(8), jnp.zeros(6), 0.5), r"q1 must have shape"),
        (lambda: D.sclerp(jnp.zeros(6), jnp.zeros(8), 0.5), r"q0 must have shape"),
        (lambda: D.error(jnp.zeros(4), jnp.zeros(8)), r"q_desired must have shape"),
        (lambda: D.apply(jnp.zeros(8), jnp.zeros(4)), r"p must have shape \(\.\.\., 3\)"),
        (
            lambda: D.from_translation_rotation(jnp.zeros(4), jnp.zeros(4)),
            r"t must have shape \(\.\.\., 3\)",
        ),
        (
            lambda: D.from_translation_rotation(jnp.zeros(3), jnp.zeros(3)),
            r"r must have shape \(\.\.\., 4\)",
        ),
        (lambda: D.from_matrix(jnp.zeros((3, 3))), r"T must have shape \(\.\.\., 4, 4\)"),
        (lambda: D.from_screw_parameters(0.1, 0.0, jnp.zeros(2), jnp.zeros(3)), r"l must have"),
        (lambda: D.from_screw_parameters(0.1, 0.0, jnp.zeros(3), jnp.zeros(4)), r"m must have"),
        (lambda: D.spatial_twist(jnp.zeros(8), jnp.zeros(6)), r"q_dot must have shape"),
        (lambda: D.integrate(jnp.zeros(8), jnp.zeros(8), 0.1), r"xi must have shape"),
        (lambda: D.power(jnp.zeros(9), 0.1), r"q must have shape \(\.\.\., 8\)"),
    ],
)
def test_wrong_shapes_raise_value_error(call, message):
    with pytest.raises(ValueError, match=message):
        call()


PUBLIC_CALLS = {
    "multiply": lambda q, x, t: D.multiply(q, q),
    "conjugate": lambda q, x, t: D.conjugate(q),
    "inverse": lambda q, x, t: D.inverse(q),
    "norm": lambda q, x, t: D.norm(q),
    "normalize": lambda q, x, t: D.normalize(q),
    "from_translation_rotation": lambda q, x, t: D.from_translation_rotation(
        x[..., :3], q[..., :4]
    ),
    "translation": lambda q, x, t: D.translation(q),
    "rotation": lambda q, x, t: D.rotation(q),
    "to_matrix": lambda q, x, t: D.to_matrix(q),
    "from_matrix": lambda q, x, t: D.from_matrix(D.to_matrix(q)),
    "apply": lambda q, x, t: D.apply(q, x[..., :3]),
    "from_twist": lambda q, x, t: D.from_twist(x),
    "to_twist": lambda q, x, t: D.to_twist(q),
    "spatial_twist": lambda q, x, t: D.spatial_twist(q, q),
    "integrate": lambda q, x, t: D.integrate(q, x, t),
    "log": lambda q, x, t: D.log(q),
    "exp": lambda q, x, t: D.exp(x),
    "screw_parameters": lambda q, x, t: D.screw_parameters(q),
    "from_screw_parameters": lambda q, x, t: D.from_screw_parameters(t, t, x[..., :3], x[..., 3:]),
    "power": lambda q, x, t: D.power(q, t),
    "sclerp": lambda q, x, t: D.sclerp(q, q, t),
    "error": lambda q, x, t: D.error(q, q),
    "shortest": lambda q, x, t: D.shortest(q),
    "is_unit": lambda q, x, t: D.is_unit(q),
}


def all_calls(q, x, t):
    return {name: call(q, x, t) for name, call in PUBLIC_CALLS.items()}


def test_float32_stays_float32_under_strict_promotion():
    q = jnp.asarray(S.sample_poses(rng(), 2), dtype=jnp.float32)
    x = jnp.asarray(rng(1).normal(size=(2, 6)), dtype=jnp.float32)
    t = jnp.asarray([0.3, 0.7], dtype=jnp.float32)
    with jax.numpy_dtype_promotion("strict"):
        outs = jax.jit(all_calls)(q, x, t)
    for name, out in outs.items():
        for leaf in jax.tree.leaves(out):
            assert leaf.dtype in (jnp.float32, jnp.bool_), (name, leaf.dtype)
            assert leaf.shape[0] == 2


def test_python_scalars_keep_float32():
    """Python floats for τ / dt are weakly typed and must not promote float32 arrays."""
    q = jnp.asarray(S.sample_poses(rng(), 2), dtype=jnp.float32)
    x = jnp.asarray(rng(1).normal(size=(2, 6)), dtype=jnp.float32)
    outs = jax.jit(lambda q, x: all_calls(q, x, 0.25))(q, x)
    for name, out in outs.items():
        for leaf in jax.tree.leaves(out):
            assert leaf.dtype in (jnp.float32, jnp.bool_), (name, leaf.dtype)


def test_integer_inputs_are_promoted_to_float():
    q_int = np.array([1, 0, 0, 0, 0, 1, 0, 0])  # translation (0, 2, 0)
    for f in (D.log, D.translation, D.normalize, D.conjugate, D.to_matrix):
        out = f(q_int)
        assert jnp.issubdtype(out.dtype, jnp.floating)
    np.testing.assert_allclose(D.log(q_int), [0, 0, 0, 2, 0, 0], atol=1e-15)
    np.testing.assert_allclose(D.translation(q_int), [2, 0, 0], atol=1e-15)
    sp = D.screw_parameters(q_int)
    np.testing.assert_allclose([sp.theta, sp.d], [0, 2], atol=1e-15)
    np.testing.assert_allclose(D.exp(np.array([0, 0, 0, 1, 2, 3])), S.pose([1, 2, 3], [1, 0, 0, 0]))
    q = D.from_translation_rotation(np.array([1, 2, 3]), np.array([1, 0, 0, 0]))
    np.testing.assert_allclose(q, S.pose([1, 2, 3], [1, 0, 0, 0]))
    np.testing.assert_allclose(D.from_matrix(np.eye(4, dtype=int)), dq.identity((), "float64"))
    np.testing.assert_allclose(
        D.from_screw_parameters(0, 2, np.array([0, 0, 1]), np.array([0, 0, 0])),
        S.pose([0, 0, 2], [1, 0, 0, 0]),
    )


BATCH_SHAPES = [(), (1,), (3, 1, 2)]


@pytest.mark.parametrize("shape", BATCH_SHAPES)
def test_batch_shapes(shape):
    n = int(np.prod(shape))
    q = jnp.asarray(S.sample_poses(rng(), n).reshape(*shape, 8))
    x = jnp.asarray(rng(1).normal(size=(*shape, 6)))
    t = jnp.asarray(rng(2).uniform(size=shape))
    expect = {
        "norm": (*shape, 2),
        "translation": (*shape, 3),
        "rotation": (*shape, 4),
        "to_matrix": (*shape, 4, 4),
        "apply": (*shape, 3),
        "to_twist": (*shape, 6),
        "spatial_twist": (*shape, 6),
        "log": (*shape, 6),
        "is_unit": shape,
    }
    for name, out in jax.jit(all_calls)(q, x, t).items():
        if name == "screw_parameters":
            assert [a.shape for a in out] == [shape, shape, (*shape, 3), (*shape, 3)]
        else:
            assert out.shape == expect.get(name, (*shape, 8)), name


def test_broadcasting_and_vmap_agree():
    a = jnp.asarray(S.sample_poses(rng(), 3).reshape(3, 1, 8))
    b = jnp.asarray(S.sample_poses(rng(1), 2))
    tau = jnp.asarray(rng(2).uniform(size=(3, 1)))
    pts = jnp.asarray(rng(3).normal(size=(2, 3)))
    cases = {  # (function, arguments, whether each argument has a trailing object axis)
        "multiply": (D.multiply, (a, b), (True, True)),
        "error": (D.error, (a, b), (True, True)),
        "sclerp": (D.sclerp, (a, b, tau), (True, True, False)),
        "apply": (D.apply, (a, pts), (True, True)),
        "power": (D.power, (b, tau), (True, False)),
        "integrate": (D.integrate, (b, pts.repeat(2, -1), tau), (True, True, False)),
    }
    for name, (f, args, vec) in cases.items():
        out = f(*args)
        full = [
            jnp.broadcast_to(x, (3, 2, x.shape[-1]) if v else (3, 2))
            for x, v in zip(args, vec, strict=True)
        ]
        flat = [x.reshape(6, *x.shape[2:]) for x in full]
        ref = jax.vmap(f)(*flat).reshape(out.shape)
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-14, err_msg=name)


def test_vmap_of_screw_parameters_matches_batch():
    q = jnp.asarray(S.mixed_poses(rng(), 3))
    for a, b in zip(jax.vmap(D.screw_parameters)(q), D.screw_parameters(q), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(jax.vmap(D.log)(q), D.log(q), rtol=0, atol=1e-14)


# --- unit checks ----------------------------------------------------------------------------


def test_is_unit_and_normalize():
    q = S.sample_poses(rng(), 20)
    assert bool(jnp.all(D.is_unit(q)))
    assert bool(jnp.all(D.is_unit(jnp.asarray(q, jnp.float32))))
    bad = q * 1.01
    assert not bool(jnp.any(D.is_unit(bad)))
    skew = q.copy()
    skew[:, 4:] += 0.01 * q[:, :4]  # ⟨r, s⟩ ≠ 0
    assert not bool(jnp.any(D.is_unit(skew)))
    nan = q.copy()
    nan[0, 5] = np.nan
    assert not bool(D.is_unit(nan)[0])
    # normalize: unit, idempotent, scale invariant, keeps unit ones, rotation direction kept
    noisy = q + 1e-3 * rng(1).normal(size=q.shape)
    n = D.normalize(noisy)
    assert bool(jnp.all(D.is_unit(n)))
    np.testing.assert_allclose(D.normalize(n), n, atol=1e-15)
    np.testing.assert_allclose(D.normalize(3.7 * noisy), n, atol=1e-14)
    np.testing.assert_allclose(D.normalize(q), q, atol=1e-15)
    np.testing.assert_allclose(
        n[:, :4], noisy[:, :4] / np.linalg.norm(noisy[:, :4], axis=-1, keepdims=True), atol=1e-15
    )
    np.testing.assert_allclose(D.norm(n), np.tile([1.0, 0.0], (20, 1)), atol=1e-14)


def test_check_unit_raises_outside_jit_naming_argument():
    q = jnp.asarray(S.sample_poses(rng(), 4))
    assert dq.check_unit(q, "q_goal") is not None
    bad = q.at[2].multiply(2.0)
    with pytest.raises(ValueError, match=r"q_goal must contain .*unit.*1 of 4.*index \(2,\)"):
        dq.check_unit(bad, "q_goal")
    with pytest.raises(ValueError, match=r"q_goal must have shape \(\.\.\., 8\)"):
        dq.check_unit(jnp.zeros(7), "q_goal")


def test_check_unit_inside_jit_with_checkify():
    q = jnp.asarray(S.sample_poses(rng(), 4))

    def f(x):
        return D.log(dq.check_unit(x, "q_goal"))

    checked = checkify.checkify(jax.jit(f))
    err, out = checked(q)
    assert err.get() is None
    np.testing.assert_allclose(out, D.log(q), atol=1e-14)
    err, _ = checked(q.at[1].multiply(1.5))
    assert "q_goal" in err.get()
    with pytest.raises(Exception, match="q_goal"):
        err.throw()
    err, _ = checkify.checkify(jax.jit(jax.vmap(f)))(q.at[1].multiply(1.5))
    assert "q_goal" in err.get()


# --- construction, matrices, points ---------------------------------------------------------


def test_from_translation_rotation_and_back(dtype):
    q64 = S.mixed_poses(rng(), 5, random_sign=False)
    t64, r64 = S.pose_translation(q64), q64[:, :4]
    q = D.from_translation_rotation(jnp.asarray(t64, dtype), jnp.asarray(r64, dtype))
    np.testing.assert_allclose(q, q64, atol=5 * TOL[dtype])
    np.testing.assert_allclose(D.translation(q), t64, atol=5 * TOL[dtype])
    np.testing.assert_allclose(D.rotation(q), r64, atol=TOL[dtype])
    # broadcasting a single rotation against many positions
    many = D.from_translation_rotation(jnp.asarray(t64, dtype), jnp.asarray(r64[0], dtype))
    assert many.shape == q64.shape


def test_to_matrix_matches_scipy(dtype):
    q64 = S.mixed_poses(rng(), 6)
    q, q_ref = as_dtype_pair(q64, dtype)
    np.testing.assert_allclose(D.to_matrix(q), matrix_ref(q_ref), atol=5 * TOL[dtype])


def test_from_matrix_matches_scipy(dtype):
    q64 = S.mixed_poses(rng(), 6)
    T = matrix_ref(q64)
    # rotations exactly by π about coordinate axes (pivot selection of Shepperd's method)
    for axis in np.eye(3):
        Tp = np.eye(4)
        Tp[:3, :3] = Rotation.from_rotvec(np.pi * axis).as_matrix()
        Tp[:3, 3] = [0.1, 0.2, 0.3]
        T = np.concatenate([T, Tp[None]])
    q = D.from_matrix(jnp.asarray(T, dtype))
    assert bool(jnp.all(q[:, 0] >= 0))
    ref = np.concatenate(
        [Rotation.from_matrix(T[:, :3, :3]).as_quat()[:, [3, 0, 1, 2]], T[:, :3, 3]], axis=-1
    )
    np.testing.assert_allclose(D.translation(q), ref[:, 4:], atol=5 * TOL[dtype])
    assert_same_pose(q[:, :4], ref[:, :4], atol=5 * TOL[dtype])
    np.testing.assert_allclose(D.to_matrix(q), T, atol=5 * TOL[dtype])
    assert bool(jnp.all(D.is_unit(q)))


def test_apply_matches_matrix(dtype):
    q64 = S.mixed_poses(rng(), 4)
    q, q_ref = as_dtype_pair(q64, dtype)
    p = rng(1).normal(size=(len(q64), 3))
    T = matrix_ref(q_ref)
    ref = np.einsum("nij,nj->ni", T[:, :3, :3], p) + T[:, :3, 3]
    np.testing.assert_allclose(D.apply(q, jnp.asarray(p, dtype)), ref, atol=10 * TOL[dtype])


def test_twist_pure_dual_quaternion_round_trip():
    xi = rng().normal(size=(5, 6))
    p = D.from_twist(xi)
    np.testing.assert_array_equal(p[:, [0, 4]], 0.0)
    np.testing.assert_array_equal(p[:, 1:4], xi[:, :3])
    np.testing.assert_array_equal(p[:, 5:], xi[:, 3:])
    np.testing.assert_array_equal(D.to_twist(p), xi)


# --- group axioms ---------------------------------------------------------------------------


def test_group_axioms(dtype):
    a, b, c = (jnp.asarray(S.mixed_poses(rng(i), 3), dtype) for i in range(3))
    tol = 10 * TOL[dtype]
    np.testing.assert_allclose(
        D.multiply(D.multiply(a, b), c), D.multiply(a, D.multiply(b, c)), atol=tol
    )
    e = dq.identity(a.shape[:-1], dtype)
    np.testing.assert_array_equal(D.multiply(a, e), a)
    np.testing.assert_array_equal(D.multiply(e, a), a)
    for inv in (D.conjugate(a), D.inverse(a)):
        np.testing.assert_allclose(D.multiply(a, inv), e, atol=tol)
        np.testing.assert_allclose(D.multiply(inv, a), e, atol=tol)
    np.testing.assert_allclose(D.inverse(a), D.conjugate(a), atol=tol)
    # the product is the composition of homogeneous matrices
    _, a64 = as_dtype_pair(a, dtype)
    _, b64 = as_dtype_pair(b, dtype)
    np.testing.assert_allclose(
        D.to_matrix(D.multiply(a, b)), matrix_ref(a64) @ matrix_ref(b64), atol=tol
    )
    # the product in numpy, written independently
    ref = np.concatenate(
        [
            S.quat_mul(a64[:, :4], b64[:, :4]),
            S.quat_mul(a64[:, :4], b64[:, 4:]) + S.quat_mul(a64[:, 4:], b64[:, :4]),
        ],
        -1,
    )
    np.testing.assert_allclose(D.multiply(a, b), ref, atol=tol)


def test_inverse_of_non_unit():
    q = S.sample_poses(rng(), 10) * rng(1).uniform(0.2, 3.0, (10, 1))
    q = q + 0.3 * rng(2).normal(size=q.shape)
    inv = D.inverse(q)
    e = np.tile(dq.identity((), "float64"), (10, 1))
    np.testing.assert_allclose(D.multiply(q, inv), e, atol=1e-13)
    np.testing.assert_allclose(D.multiply(inv, q), e, atol=1e-13)
    np.testing.assert_allclose(D.inverse(inv), q, atol=1e-12)


def test_norm_is_dual_norm():
    q = S.sample_poses(rng(), 10) * rng(1).uniform(0.2, 3.0, (10, 1))
    q = q + 0.3 * rng(2).normal(size=q.shape)
    r, s = q[:, :4], q[:, 4:]
    nr = np.linalg.norm(r, axis=-1)
    np.testing.assert_allclose(
        D.norm(q), np.stack([nr, np.sum(r * s, -1) / nr], -1), rtol=1e-14, atol=1e-15
    )
    # ‖q̂‖² = q̂ ∘ q̂* is a dual scalar
    qq = D.multiply(q, D.conjugate(q))
    n = D.norm(q)
    np.testing.assert_allclose(qq[:, [1, 2, 3, 5, 6, 7]], 0.0, atol=1e-13)
    np.testing.assert_allclose(qq[:, 0], n[:, 0] ** 2, rtol=1e-13)
    np.testing.assert_allclose(qq[:, 4], 2 * n[:, 0] * n[:, 1], rtol=1e-12, atol=1e-14)


# --- log, exp, screw parameters -------------------------------------------------------------


def test_log_matches_scipy_logm():
    """2 ln(q̂_d ∘ q̂*) equals logm(T_d T⁻¹) (ω, velocity of the point at the origin)."""
    kinds = ("generic", "near_identity", "pure_translation", "zero", "tiny_translation")
    qd = S.mixed_poses(rng(), 4, kinds)
    q = S.mixed_poses(rng(1), 4, kinds)
    T = matrix_ref(qd) @ np.linalg.inv(matrix_ref(q))
    theta = Rotation.from_matrix(T[:, :3, :3]).magnitude()
    keep = theta < np.pi - 0.2  # logm picks branches arbitrarily near π
    assert keep.sum() > 15
    got = D.log(D.error(qd, q))
    np.testing.assert_allclose(got[keep], se3_log_logm(T[keep]), atol=1e-10)
    np.testing.assert_allclose(got, se3_log_closed(T), atol=1e-11)


def test_log_matches_closed_form_reference_all_kinds(dtype):
    q64 = S.mixed_poses(rng(), 8, [k for k in S.KINDS if k != "pi"])
    q, q_ref = as_dtype_pair(q64, dtype)
    ref = se3_log_closed(matrix_ref(q_ref))
    # scale the tolerance by the size of the motion (|t| ≤ √3, θ ≤ π)
    np.testing.assert_allclose(j_log(q), ref, atol=4 * TOL[dtype])


def test_log_at_pi_is_consistent():
    q = S.sample_poses(rng(), 10, "pi")
    xi = np.asarray(D.log(q))
    np.testing.assert_allclose(np.linalg.norm(xi[:, :3], axis=-1), np.pi, atol=1e-14)
    # log of −q̂ is the same (canonical sign at r_w = 0)
    np.testing.assert_array_equal(xi, np.asarray(D.log(-q)))
    assert_same_pose(D.exp(xi), q, atol=1e-14)


def test_exp_matches_scipy_expm(dtype):
    xi = rng().normal(size=(12, 6))
    xi[:3, :3] *= 1e-6  # Taylor branch
    xi[3, :3] = 0.0
    xi[4] = 0.0
    xi[5, :3] *= np.pi / np.linalg.norm(xi[5, :3])
    xi[6, :3] *= 5.0  # beyond π
    x = jnp.asarray(xi, dtype)
    ref = np.stack([scipy.linalg.expm(twist_matrix(v)) for v in f64(x)])
    np.testing.assert_allclose(D.to_matrix(j_exp(x)), ref, atol=30 * TOL[dtype])
    assert bool(jnp.all(D.is_unit(j_exp(x))))


def test_exp_log_round_trip(dtype):
    q64 = S.mixed_poses(rng(), 10)
    q, q_ref = as_dtype_pair(q64, dtype)
    assert_same_pose(j_exp(j_log(q)), q_ref, atol=TOL[dtype])
    xi = rng(1).normal(size=(40, 6))
    xi[:, :3] *= (
        rng(2).uniform(0, np.pi - 1e-3, (40, 1)) / np.linalg.norm(xi[:, :3], axis=-1)[:, None]
    )
    xi[:5, :3] *= 1e-7
    xi[5:8, :3] = 0.0
    x, x_ref = as_dtype_pair(xi, dtype)
    np.testing.assert_allclose(j_log(j_exp(x)), x_ref, atol=2 * TOL[dtype])


def test_log_sign_invariant():
    q = jnp.asarray(S.mixed_poses(rng(), 10, random_sign=False))
    np.testing.assert_array_equal(D.log(q), D.log(-q))
    for a, b in zip(D.screw_parameters(q), D.screw_parameters(-q), strict=True):
        np.testing.assert_array_equal(a, b)


@given(S.poses())
@SETTINGS
def test_property_sign_invariance_and_round_trips(q64):
    q = jnp.asarray(q64)
    np.testing.assert_array_equal(j_log(q), j_log(-q))
    sp, sp_neg = j_screw(q), j_screw(-q)
    for a, b in zip(sp, sp_neg, strict=True):
        np.testing.assert_array_equal(a, b)
    assert_same_pose(j_exp(j_log(q)), q64, atol=1e-12)
    assert_same_pose(j_from_screw(*sp), q64, atol=1e-12)
    # log in terms of the screw parameters (eq. 16)
    th, d, l, m = (f64(a) for a in sp)
    np.testing.assert_allclose(
        j_log(q), np.concatenate([th * l, d * l + th * m]), atol=1e-12 * max(1, np.abs(m).max())
    )


@given(S.poses(), S.poses())
@SETTINGS
def test_property_error_log_matches_closed_form(qd, q):
    ref = se3_log_closed(matrix_ref(qd) @ np.linalg.inv(matrix_ref(q)))[0]
    e = j_error(jnp.asarray(qd), jnp.asarray(q))
    assert e[0] >= 0
    np.testing.assert_allclose(j_log(e), ref, atol=1e-11)


def test_screw_parameters_properties(dtype):
    q64 = S.mixed_poses(rng(), 10, ("generic", "near_identity", "near_pi", "pi"))
    q, q_ref = as_dtype_pair(q64, dtype)
    th, d, l, m = (f64(a) for a in j_screw(q))
    tol = TOL[dtype]
    Rv = Rotation.from_quat(q_ref[:, [1, 2, 3, 0]]).as_rotvec()
    np.testing.assert_allclose(th, np.linalg.norm(Rv, axis=-1), atol=2 * tol)
    pi_max = np.float32(np.pi) if dtype == "float32" else np.pi  # float32(π) > π
    assert np.all((th >= 0) & (th <= pi_max))
    np.testing.assert_allclose(np.linalg.norm(l, axis=-1), 1.0, atol=tol)
    np.testing.assert_allclose(np.sum(l * m, -1), 0.0, atol=tol * (1 + np.abs(m).max()))
    t = S.pose_translation(q_ref)
    far = th > 1e-3
    np.testing.assert_allclose((th[:, None] * l)[far], Rv[far], atol=2 * tol)
    np.testing.assert_allclose(d, np.sum(t * l, -1), atol=tol * 5)
    # a point on the axis is fixed by the rotation part: c = ℓ × m (the foot of the axis)
    c = np.cross(l, m)
    R = Rotation.from_quat(q_ref[:, [1, 2, 3, 0]]).as_matrix()
    moved = np.einsum("nij,nj->ni", R, c) + t
    np.testing.assert_allclose(
        moved[far] - c[far], d[far, None] * l[far], atol=20 * tol * (1 + np.abs(c).max())
    )


def test_screw_parameters_pure_translation_and_zero_motion(dtype):
    t = np.array([[0.3, -0.4, 1.2], [0.0, 0.0, -2.0], [1e-9, 0.0, 0.0]])
    q = D.from_translation_rotation(jnp.asarray(t, dtype), quat.identity((3,), dtype))
    for qq in (q, -q):
        th, d, l, m = D.screw_parameters(qq)
        np.testing.assert_array_equal(th, 0.0)
        np.testing.assert_allclose(d, np.linalg.norm(t, axis=-1), rtol=TOL[dtype])
        np.testing.assert_allclose(
            l, t / np.linalg.norm(t, axis=-1, keepdims=True), atol=TOL[dtype]
        )
        np.testing.assert_array_equal(m, 0.0)
    th, d, l, m = D.screw_parameters(dq.identity((), dtype))
    np.testing.assert_array_equal([th, d], 0.0)
    np.testing.assert_array_equal(l, [0.0, 0.0, 1.0])
    np.testing.assert_array_equal(m, 0.0)
    np.testing.assert_array_equal(D.log(dq.identity((), dtype)), 0.0)
    np.testing.assert_allclose(D.log(q), np.concatenate([0 * t, t], -1), atol=TOL[dtype])


def test_screw_parameters_known_screw():
    """Rotation by θ about the z-parallel line through c = (1, 2, 0), translation d along it."""
    th, d, c = 1.1, 0.4, np.array([1.0, 2.0, 0.0])
    R = Rotation.from_rotvec([0, 0, th]).as_matrix()
    t = c - R @ c + np.array([0, 0, d])
    q = D.from_matrix(np.block([[R, t[:, None]], [np.zeros((1, 3)), 1.0]]))
    sp = D.screw_parameters(q)
    np.testing.assert_allclose(sp.theta, th, atol=1e-15)
    np.testing.assert_allclose(sp.d, d, atol=1e-15)
    np.testing.assert_allclose(sp.l, [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(sp.m, np.cross(c, [0, 0, 1]), atol=1e-15)


def test_screw_round_trips(dtype):
    q64 = S.mixed_poses(rng(), 10)
    q, q_ref = as_dtype_pair(q64, dtype)
    assert_same_pose(j_from_screw(*j_screw(q)), q_ref, atol=TOL[dtype])
    # from parameters with θ ∈ (0, π): recovers them
    n = 50
    g = rng(1)
    th = np.concatenate([g.uniform(1e-6, np.pi - 1e-6, n - 2), [1e-6, np.pi - 1e-6]])
    l = S.unit_vectors(g, n)
    c = g.uniform(-1, 1, (n, 3))
    m = np.cross(c, l)
    d = g.uniform(-1, 1, n)
    x = [jnp.asarray(a, dtype) for a in (th, d, l, m)]
    refs = [f64(a) for a in x]
    out = j_screw(j_from_screw(*x))
    scale = 1.0 / np.minimum(th, np.pi - th)[:, None]  # conditioning of ℓ and m at 0 and π
    np.testing.assert_allclose(out.theta, refs[0], atol=4 * TOL[dtype])
    assert_within(out.d, refs[1], 4 * TOL[dtype] * scale[:, 0], "d")
    assert_within(out.l, refs[2], 4 * TOL[dtype] * scale, "l")
    assert_within(out.m, refs[3], 4 * TOL[dtype] * scale, "m")


def test_float32_accuracy_against_float64_reference():
    """float32 results are within a few ulps of float64 on the same (rounded) input."""
    q64 = S.mixed_poses(rng(), 50)
    q32, q_ref = as_dtype_pair(q64, "float32")
    eps = np.finfo(np.float32).eps
    np.testing.assert_allclose(j_log(q32), j_log(jnp.asarray(q_ref)), atol=16 * eps)
    sp32, sp64 = j_screw(q32), j_screw(jnp.asarray(q_ref))
    np.testing.assert_allclose(sp32.theta, sp64.theta, atol=8 * eps)
    ok = f64(sp64.theta) > 1e-3  # ℓ, m, d are ill-conditioned as θ → 0 (axis at infinity)
    for a, b in zip(sp32[1:], sp64[1:], strict=True):
        np.testing.assert_allclose(f64(a)[ok], f64(b)[ok], atol=1e-4)
    xi = f64(j_log(jnp.asarray(q_ref)))
    np.testing.assert_allclose(
        j_exp(jnp.asarray(xi, "float32")), j_exp(jnp.asarray(xi)), atol=8 * eps
    )


def test_taylor_thresholds_are_continuous(dtype):
    """log, exp and their Jacobians agree on both sides of the Taylor-branch thresholds."""
    from dqjax._numerics import small_threshold

    thr = small_threshold(dtype)
    ax = np.array([0.48, -0.6, 0.64])
    t = np.array([0.3, -0.2, 0.5])
    eps = np.finfo(np.dtype(dtype)).eps
    for f, make in (
        (D.log, lambda a: S.pose(t, S.axis_angle_quat(ax, a))),
        (D.exp, lambda a: np.concatenate([a * ax, t])),
    ):
        # log's branch is on tan²(θ/2) (ρ²), exp's on θ²
        a0 = 2 * np.arctan(np.sqrt(thr)) if f is D.log else np.sqrt(thr)
        below = jnp.asarray(make(a0 * (1 - 8 * eps)), dtype)
        above = jnp.asarray(make(a0 * (1 + 8 * eps)), dtype)
        np.testing.assert_allclose(f(below), f(above), atol=64 * eps)
        jac = jax.jit(jax.jacfwd(f))
        np.testing.assert_allclose(jac(below), jac(above), atol=64 * eps)


# --- power, ScLERP, error, twists -----------------------------------------------------------


def test_power(dtype):
    q64 = S.mixed_poses(rng(), 4, [k for k in S.KINDS if k not in ("pi", "near_pi")])
    q, q_ref = as_dtype_pair(q64, dtype)
    tol = 10 * TOL[dtype]
    e = dq.identity(q.shape[:-1], dtype)
    assert_same_pose(D.power(q, 0.0), e, tol)
    assert_same_pose(D.power(q, 1.0), q_ref, tol)
    assert_same_pose(D.power(q, 2.0), D.multiply(q, q), tol)
    assert_same_pose(D.power(q, -1.0), D.conjugate(q), tol)
    assert_same_pose(D.multiply(D.power(q, 0.3), D.power(q, 0.45)), D.power(q, 0.75), tol)
    # θ and d scale with τ, the axis stays
    sp, sp_half = D.screw_parameters(q), D.screw_parameters(D.power(q, 0.5))
    np.testing.assert_allclose(sp_half.theta, 0.5 * f64(sp.theta), atol=tol)
    np.testing.assert_allclose(sp_half.d, 0.5 * f64(sp.d), atol=tol)


def test_sclerp_endpoints_and_screw(dtype):
    q0, r0 = as_dtype_pair(S.mixed_poses(rng(), 4), dtype)
    q1, r1 = as_dtype_pair(S.mixed_poses(rng(1), 4), dtype)
    tol = 10 * TOL[dtype]
    assert_same_pose(j_sclerp(q0, q1, 0.0), r0, tol)
    assert_same_pose(j_sclerp(q0, q1, 1.0), r1, tol)
    # the relative displacement at τ is the error screw scaled by τ
    tau = jnp.asarray(rng(2).uniform(size=len(r0)), dtype)
    xi = f64(D.log(D.error(q1, q0)))
    np.testing.assert_allclose(
        D.log(D.error(j_sclerp(q0, q1, tau), q0)), f64(tau)[:, None] * xi, atol=tol
    )


def test_sclerp_has_constant_spatial_twist():
    """d/dτ sclerp(τ) gives the same spatial twist for every τ: the log of q̂₁ ∘ q̂₀*."""
    q0 = jnp.asarray(S.mixed_poses(rng(), 3, ("generic", "near_identity", "near_pi")))
    q1 = jnp.asarray(S.mixed_poses(rng(1), 3, ("generic", "pure_translation", "zero")))
    xi = D.log(D.error(q1, q0))

    @jax.jit
    def twist_at(tau):
        qt, qdot = jax.jvp(lambda s: D.sclerp(q0, q1, s), (tau,), (jnp.ones_like(tau),))
        return D.spatial_twist(qt, qdot)

    for tau in (0.0, 0.25, 0.5, 0.9, 1.0):
        tau = jnp.full(q0.shape[:-1], tau)
        np.testing.assert_allclose(twist_at(tau), xi, atol=1e-11)
        # central differences, independently of autodiff
        h = 1e-5
        qdot_fd = (D.sclerp(q0, q1, tau + h) - D.sclerp(q0, q1, tau - h)) / (2 * h)
        np.testing.assert_allclose(D.spatial_twist(D.sclerp(q0, q1, tau), qdot_fd), xi, atol=1e-8)


def test_error_definition():
    qd = S.mixed_poses(rng(), 5)
    q = S.mixed_poses(rng(1), 5)
    e = D.error(qd, q)
    assert bool(jnp.all(e[:, 0] >= 0))
    # q̂_e ∘ q̂ = q̂_d: the error is the base-frame displacement to the goal
    assert_same_pose(D.multiply(e, q), qd, atol=1e-14)
    np.testing.assert_allclose(
        D.to_matrix(e), matrix_ref(qd) @ np.linalg.inv(matrix_ref(q)), atol=1e-13
    )
    np.testing.assert_array_equal(D.error(qd, q), D.error(-qd, q))
    np.testing.assert_array_equal(D.error(qd, q), D.error(qd, -q))


def test_spatial_twist_and_integrate(dtype):
    g = rng()
    q0, _ = as_dtype_pair(S.mixed_poses(g, 2), dtype)
    xi = jnp.asarray(g.normal(size=(len(q0), 6)), dtype)
    dt = 0.37
    q1 = D.integrate(q0, xi, dt)
    # against the matrix exponential: T(dt) = expm(dt [ξ]) T0
    T0 = f64(D.to_matrix(q0))
    ref = np.stack(
        [scipy.linalg.expm(dt * twist_matrix(x)) @ T for x, T in zip(f64(xi), T0, strict=True)]
    )
    np.testing.assert_allclose(D.to_matrix(q1), ref, atol=40 * TOL[dtype])
    # the twist of the path t ↦ integrate(q0, ξ, t) is ξ at every t
    t = jnp.asarray(0.2, dtype)
    qt, qdot = jax.jvp(lambda s: D.integrate(q0, xi, s), (t,), (jnp.ones_like(t),))
    np.testing.assert_allclose(D.spatial_twist(qt, qdot), xi, atol=20 * TOL[dtype])
    # v_O = ṗ − ω × p for the flange position p
    p, pdot = jax.jvp(lambda s: D.translation(D.integrate(q0, xi, s)), (t,), (jnp.ones_like(t),))
    np.testing.assert_allclose(
        f64(pdot) - np.cross(f64(xi[:, :3]), f64(p)), xi[:, 3:], atol=20 * TOL[dtype]
    )
    # dt broadcasts over the batch
    np.testing.assert_allclose(
        D.integrate(q0, xi, jnp.full(len(q0), dt, dtype)), q1, atol=TOL[dtype]
    )


# --- derivatives ----------------------------------------------------------------------------


def central_difference(f, x, h=1e-6):
    """Central differences of ``f`` at ``x`` (float64), all directions in one batched call."""
    x = f64(x)
    steps = h * np.eye(x.size).reshape(x.size, *x.shape)
    fp, fm = f64(f(jnp.asarray(x + steps))), f64(f(jnp.asarray(x - steps)))
    return np.moveaxis((fp - fm) / (2 * h), 0, -1)


def flat_screw(q):
    th, d, l, m = dq.screw_parameters(q)
    return jnp.concatenate([th[..., None], d[..., None], l, m], axis=-1)


EDGES = S.edge_case_poses()
SMOOTH_EDGES = [k for k in EDGES if k != "pi"]  # log/error are discontinuous at exactly π
Q_REF = S.pose(np.array([0.1, 0.5, -0.2]), S.axis_angle_quat(np.array([0.0, 0.6, 0.8]), 0.7))

# (name, function of one flat float64 vector, base points) — differentiable there
DIFFERENTIABLE = {
    "log": (D.log, SMOOTH_EDGES),
    "error": (lambda x: D.error(Q_REF, x), SMOOTH_EDGES),
    "error_desired": (lambda x: D.error(x, Q_REF), SMOOTH_EDGES),
    "sclerp_q1": (lambda x: D.sclerp(Q_REF, D.multiply(x, Q_REF), 0.37), SMOOTH_EDGES),
    "sclerp_q0": (lambda x: D.sclerp(x, D.multiply(Q_REF, x), 0.37), SMOOTH_EDGES),
    # the screw axis is undefined at θ = 0 (a tiny rotation's axis is not the translation
    # direction), so screw_parameters is differentiable only away from it
    "screw_parameters": (flat_screw, ["generic", "rotation_only", "near_pi", "small_rotation"]),
}


@pytest.mark.parametrize("name", sorted(DIFFERENTIABLE))
def test_jacobians_match_finite_differences(name):
    f, points = DIFFERENTIABLE[name]
    f = jax.jit(f)
    jacf, jacr = jax.jit(jax.jacfwd(f)), jax.jit(jax.jacrev(f))
    for point in points:
        x = jnp.asarray(EDGES[point])
        jf, jr = jacf(x), jacr(x)
        np.testing.assert_allclose(jf, jr, atol=1e-12, err_msg=f"{name} at {point}")
        np.testing.assert_allclose(
            jf,
            central_difference(f, x),
            atol=2e-6 * max(1, np.abs(f64(jf)).max()),
            err_msg=f"{name} at {point}",
        )


EXP_POINTS = {
    "zero": np.zeros(6),
    "translation": np.array([0, 0, 0, 0.3, -0.2, 0.5]),
    "tiny": np.array([1e-9, -2e-9, 1e-9, 0.3, -0.2, 0.5]),
    "small": np.array([0.03, -0.02, 0.04, 0.3, -0.2, 0.5]),
    "generic": np.array([0.5, -1.0, 0.7, 0.3, -0.2, 0.5]),
    "pi": np.concatenate([np.pi * np.array([0.0, 0.6, 0.8]), [0.3, -0.2, 0.5]]),
    "two_pi": np.concatenate([2 * np.pi * np.array([0.0, 0.6, 0.8]), [0.3, -0.2, 0.5]]),
}


def test_exp_jacobian_matches_finite_differences():
    jacf, jacr = jax.jit(jax.jacfwd(D.exp)), jax.jit(jax.jacrev(D.exp))
    for point, x in EXP_POINTS.items():
        jf = jacf(jnp.asarray(x))
        np.testing.assert_allclose(jf, jacr(jnp.asarray(x)), atol=1e-12, err_msg=point)
        np.testing.assert_allclose(jf, central_difference(D.exp, x), atol=2e-7, err_msg=point)


def test_tau_derivative_of_sclerp_and_power():
    q0, q1 = jnp.asarray(EDGES["generic"]), jnp.asarray(EDGES["near_pi"])
    f = jax.jit(lambda s: D.sclerp(q0, q1, s))
    jacf, jacr = jax.jit(jax.jacfwd(f)), jax.jit(jax.jacrev(f))
    for tau in (0.0, 0.5, 1.0):
        jf = jacf(jnp.asarray(tau))
        np.testing.assert_allclose(jf, jacr(jnp.asarray(tau)), atol=1e-12)
        np.testing.assert_allclose(jf, central_difference(f, np.asarray(tau))[..., 0], atol=1e-7)


def test_log_jacobian_at_identity_is_tangent_identity():
    """log(exp(h ξ)) = h ξ, so d/dh at 0 is ξ: checks the Taylor branch's derivative exactly."""
    for dtype in ("float32", "float64"):
        x = jnp.eye(6, dtype=dtype)
        h = jnp.zeros(6, dtype)
        out = jax.jvp(lambda h, x=x: D.log(D.exp(h[:, None] * x)), (h,), (jnp.ones_like(h),))[1]
        np.testing.assert_allclose(out, np.eye(6), atol=TOL[dtype])


def _grad_functions(dtype):
    """Functions checked for finite gradients; ``sclerp`` and ``from_screw`` put the edge case in
    the relative motion (the error screw), which is where the Taylor branches are taken."""
    q_ref = jnp.asarray(Q_REF, dtype)
    return {
        "log": dq.log,
        "screw_parameters": flat_screw,
        "log_error": lambda x: dq.log(dq.error(x, q_ref)),
        "sclerp": lambda x: dq.sclerp(q_ref, dq.multiply(x, q_ref), 0.3),
        "from_screw": lambda x: dq.from_screw_parameters(*dq.screw_parameters(x)),
        "normalize": dq.normalize,
        "inverse": dq.inverse,
        "from_matrix": lambda x: dq.from_matrix(dq.to_matrix(x)),
    }


def test_gradients_finite_at_edge_cases(dtype):
    """jacfwd and jacrev of every function are finite at every edge case, at q̂ and at −q̂."""
    labels = [*EDGES, *[f"-{k}" for k in EDGES]]
    x = jnp.asarray(np.stack([*EDGES.values(), *[-v for v in EDGES.values()]]), dtype)
    fs = _grad_functions(dtype)

    def jacobians(x):
        # reverse mode (what jax.grad uses) for all; forward mode too for the two core maps
        # (jacfwd = jacrev is checked at these points in float64 by the finite-difference tests)
        out = {f"{name} jacrev": jax.jacrev(f)(x) for name, f in fs.items()}
        out.update(
            {f"{name} jacfwd": jax.jacfwd(fs[name])(x) for name in ("log", "screw_parameters")}
        )
        return out

    for key, J in jax.jit(jax.vmap(jacobians))(x).items():
        assert J.dtype == jnp.dtype(dtype), key
        finite = np.isfinite(f64(J)).reshape(len(labels), -1).all(axis=1)
        assert finite.all(), f"{key} not finite at {[labels[i] for i in np.flatnonzero(~finite)]}"


def test_exp_and_sclerp_tau_gradients_finite(dtype):
    x = jnp.asarray(np.stack(list(EXP_POINTS.values())), dtype)
    e = dq.identity((), dtype)

    def jacobians(v):
        out = {}
        for jac in (jax.jacfwd, jax.jacrev):
            out[f"exp {jac.__name__}"] = jac(dq.exp)(v)
            out[f"integrate {jac.__name__}"] = jac(lambda u: dq.integrate(e, u, 0.1))(v)
        q1 = dq.exp(v)
        for tau in (0.0, 1.0):
            out[f"sclerp tau={tau}"] = jax.grad(lambda s: jnp.sum(dq.sclerp(e, q1, s)))(
                jnp.asarray(tau, dtype)
            )
        return out

    for key, J in jax.jit(jax.vmap(jacobians))(x).items():
        finite = np.isfinite(f64(J)).reshape(len(x), -1).all(axis=1)
        bad = [k for k, ok in zip(EXP_POINTS, finite, strict=True) if not ok]
        assert finite.all(), f"{key} not finite at {bad}"
