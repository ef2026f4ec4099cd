"""Tests of dqjax.controllers against closed forms, scipy references and identities."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from conftest import TOL
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from dqjax import controllers as C
from dqjax import dq, quat

NAMES = ["proportional", "bounded", "bounded_ratio", "sjoberg", "cosine", "decoupled"]
COUPLED = [n for n in NAMES if n != "decoupled"]


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_pose(rng, shape=()):
    axis = _unit(rng.normal(size=(*shape, 3)))
    angle = rng.uniform(0, np.pi, size=shape)
    t = rng.uniform(-0.8, 0.8, size=(*shape, 3))
    return np.asarray(dq.from_translation_rotation(t, quat.from_axis_angle(axis, angle)))


def screw(theta, d, l, c):
    """Displacement: rotate θ about and translate d along the line through c with direction l."""
    l = _unit(l)
    return np.asarray(dq.from_screw_parameters(theta, d, l, np.cross(c, l)))


def closed_form(name, gains, theta, d, l, m):
    """The table of math.md §5 written directly in screw parameters (float64 numpy)."""
    g = {k: float(v) for k, v in gains.items()}
    if name == "proportional":
        lr, lt = g["k_r"] * theta, g["k_t"] * d
    elif name == "bounded":
        lr = min(g["k_r"] * theta, g["theta_mu"])
        lt = np.sign(d) * min(g["k_t"] * abs(d), g["d_mu"])
    elif name == "sjoberg":
        lr, lt = g["k"] * np.sin(theta), g["k"] * d * np.cos(theta / 2) ** 2
    elif name == "cosine":
        lr, lt = g["k"] * np.cos(theta / 2) * theta, g["k"] * np.cos(theta / 2) * d
    elif name == "bounded_ratio":
        xi = closed_form("proportional", gains, theta, d, l, m)
        s = min(1.0, g["theta_mu"] / max(np.linalg.norm(xi[:3]), 1e-300))
        s = min(s, g["d_mu"] / max(np.linalg.norm(xi[3:]), 1e-300))
        return s * xi
    else:
        raise AssertionError(name)
    return np.concatenate([lr * l, lr * m + lt * l])


GAINS = {
    "proportional": {"k_r": 1.3, "k_t": 0.7},
    "bounded": {"k_r": 2.0, "k_t": 3.0, "theta_mu": 0.5, "d_mu": 0.1},
    "bounded_ratio": {"k_r": 2.0, "k_t": 3.0, "theta_mu": 0.5, "d_mu": 0.1},
    "sjoberg": {"k": 1.7},
    "cosine": {"k": 1.7},
    "decoupled": {"k_r": 1.3, "k_t": 0.7},
}

# (θ, d, axis direction, point on axis): pure rotation about an offset axis, a screw, a rotation
# near π, a small rotation about a far axis, and bounded-law cases on both sides of the bounds.
CASES = [
    (0.8, 0.0, [0.0, 0.0, 1.0], [0.3, -0.2, 0.1]),
    (1.1, 0.15, [1.0, 2.0, -0.5], [0.1, 0.4, -0.3]),
    (3.0, -0.05, [-0.3, 1.0, 0.2], [0.2, 0.0, 0.5]),
    (0.02, 0.3, [0.5, -0.5, 1.0], [1.5, 0.3, -0.2]),
    (0.1, 0.01, [0.0, 1.0, 0.0], [0.0, 0.0, 0.3]),
]


@pytest.mark.parametrize("name", COUPLED)
@pytest.mark.parametrize("case", range(len(CASES)))
def test_coupled_laws_closed_form(name, case, dtype):
    theta, d, l, c = CASES[case]
    rng = np.random.default_rng(case)
    pose = random_pose(rng)
    D = screw(theta, d, l, np.asarray(c))
    goal = np.asarray(dq.multiply(D, pose))
    l = _unit(l)
    m = np.cross(c, l)
    want = closed_form(name, GAINS[name], theta, d, l, m)
    got = C.get_controller(name)(
        GAINS[name], jnp.asarray(pose, dtype=dtype), jnp.asarray(goal, dtype=dtype)
    )
    assert got.dtype == jnp.dtype(dtype)
    # float32: the pose product loses ~1e-7; m of a small rotation about a far axis amplifies it.
    tol = 1e-10 if dtype == "float64" else 3e-5
    np.testing.assert_allclose(np.asarray(got, np.float64), want, atol=tol * 10, rtol=tol)


@pytest.mark.parametrize("name", COUPLED)
def test_pure_translation_closed_form(name, dtype):
    rng = np.random.default_rng(3)
    pose = random_pose(rng)
    t = np.array([0.05, -0.12, 0.08])
    goal = np.asarray(dq.multiply(dq.from_translation_rotation(t, quat.identity()), pose))
    got = C.get_controller(name)(
        GAINS[name], jnp.asarray(pose, dtype=dtype), jnp.asarray(goal, dtype=dtype)
    )
    g = GAINS[name]
    k_t = g.get("k_t", g.get("k"))
    v = k_t * t
    if name == "bounded":
        v = min(k_t * np.linalg.norm(t), g["d_mu"]) * t / np.linalg.norm(t)
    if name == "bounded_ratio":
        v = v * min(1.0, g["d_mu"] / np.linalg.norm(v))
    want = np.concatenate([np.zeros(3), v])
    np.testing.assert_allclose(np.asarray(got, np.float64), want, atol=20 * TOL[dtype])


def test_proportional_equal_gains_is_scaled_log_scipy(dtype):
    """k_r = k_t: ξ = k · 2 ln q̂_e, the se(3) matrix logarithm of T_d T⁻¹ (scipy.linalg.logm)."""
    rng = np.random.default_rng(0)
    k = 0.9
    for _ in range(5):
        pose, goal = random_pose(rng), random_pose(rng)
        T = np.asarray(dq.to_matrix(goal)) @ np.linalg.inv(np.asarray(dq.to_matrix(pose)))
        L = np.real(scipy.linalg.logm(T))
        want = k * np.array([L[2, 1], L[0, 2], L[1, 0], *L[:3, 3]])
        got = C.proportional(
            {"k_r": k, "k_t": k}, jnp.asarray(pose, dtype), jnp.asarray(goal, dtype)
        )
        np.testing.assert_allclose(np.asarray(got, np.float64), want, atol=50 * TOL[dtype])


def test_proportional_follows_sclerp_in_pure_dq(dtype):
    """Integrating q ← exp(dt ξ) ∘ q with the k_r = k_t law gives
    q_n = ScLERP(q0, q_d, 1 − (1−k dt)^n) exactly (the error screw is fixed and scaled by
    (1 − k dt) each step)."""
    rng = np.random.default_rng(7)
    q0 = random_pose(rng)
    goal = np.asarray(dq.multiply(screw(1.2, 0.2, [0.3, 1.0, 0.4], np.array([0.2, 0.1, 0.0])), q0))
    k, dt, n = 2.0, 0.01, 150
    q0_, goal_ = jnp.asarray(q0, dtype), jnp.asarray(goal, dtype)

    def step(q, _):
        q = dq.integrate(q, C.proportional({"k_r": k, "k_t": k}, q, goal_), dt)
        return q, q

    _, qs = jax.lax.scan(step, q0_, None, length=n)
    tau = 1.0 - (1.0 - k * dt) ** np.arange(1, n + 1)
    ref = dq.sclerp(jnp.asarray(q0), jnp.asarray(goal), jnp.asarray(tau))
    tol = 1e-12 if dtype == "float64" else 2e-5
    np.testing.assert_allclose(
        np.asarray(dq.translation(qs), np.float64), np.asarray(dq.translation(ref)), atol=tol
    )
    # also away from the start: the path has really moved along the screw
    assert np.linalg.norm(np.asarray(dq.translation(ref[-1])) - dq.translation(q0)) > 0.1


def test_proportional_keeps_error_axis_fixed():
    """k_r ≠ k_t: the error screw axis (ℓ, m) stays fixed; θ and d decay by (1 − k dt) per step."""
    rng = np.random.default_rng(11)
    q = jnp.asarray(random_pose(rng))
    theta0, d0, l, c = 1.0, 0.25, _unit([1.0, -0.4, 0.3]), np.array([0.1, -0.3, 0.2])
    goal = dq.multiply(screw(theta0, d0, l, c), q)
    k_r, k_t, dt = 1.5, 4.0, 0.01
    for n in range(1, 41):
        q = dq.integrate(q, C.proportional({"k_r": k_r, "k_t": k_t}, q, goal), dt)
        sp = dq.screw_parameters(dq.error(goal, q))
        np.testing.assert_allclose(sp.l, l, atol=1e-12)
        np.testing.assert_allclose(sp.m, np.cross(c, l), atol=1e-12)
        np.testing.assert_allclose(sp.theta, theta0 * (1 - k_r * dt) ** n, rtol=1e-10)
        np.testing.assert_allclose(sp.d, d0 * (1 - k_t * dt) ** n, rtol=1e-10)


def _random_errors(rng, n):
    poses = random_pose(rng, (n,))
    theta = rng.uniform(1e-3, np.pi - 1e-3, n)
    d = rng.uniform(-0.5, 0.5, n)
    l = _unit(rng.normal(size=(n, 3)))
    c = rng.uniform(-1, 1, (n, 3))
    D = dq.from_screw_parameters(theta, d, l, np.cross(c, l))
    return poses, np.array(dq.multiply(D, poses))


def _dual_parallel_residual(xi, l, m):
    """Residual of ξ = (a + εb)(ℓ + εm): zero iff ξ is a dual multiple of the screw axis ℓ̂."""
    a = np.sum(xi[..., :3] * l, -1, keepdims=True)
    b = np.sum(xi[..., 3:] * l, -1, keepdims=True)
    return np.concatenate([xi[..., :3] - a * l, xi[..., 3:] - a * m - b * l], -1)


def test_sjoberg_and_proportional_differ_only_along_screw_axis():
    """Both are λ̂(ℓ_e + εm_e): their difference is a dual multiple of the error screw axis, i.e.
    parallel to ℓ_e in the real part and to ℓ_e once the rotation's moment λ m_e is removed."""
    rng = np.random.default_rng(5)
    poses, goals = _random_errors(rng, 200)
    sp = dq.screw_parameters(dq.error(goals, poses))
    l, m = np.asarray(sp.l), np.asarray(sp.m)
    diff = np.asarray(C.sjoberg({"k": 1.3}, poses, goals)) - np.asarray(
        C.proportional({"k_r": 0.8, "k_t": 2.1}, poses, goals)
    )
    assert np.max(np.abs(_dual_parallel_residual(diff, l, m))) < 1e-9
    # and the difference is not trivially zero
    assert np.min(np.linalg.norm(diff, axis=-1)) > 1e-6
    # every coupled law is itself a twist about the error screw axis
    for name in COUPLED:
        xi = np.asarray(C.get_controller(name)(GAINS[name], poses, goals))
        if name == "bounded_ratio":
            continue  # scales the whole proportional twist: checked below
        assert np.max(np.abs(_dual_parallel_residual(xi, l, m))) < 1e-9, name


def test_cosine_is_proportional_times_cos_half_theta(dtype):
    rng = np.random.default_rng(2)
    poses, goals = _random_errors(rng, 100)
    theta = np.asarray(dq.screw_parameters(dq.error(goals, poses)).theta)
    k = 0.6
    got = C.cosine({"k": k}, jnp.asarray(poses, dtype), jnp.asarray(goals, dtype))
    want = np.cos(theta / 2)[:, None] * np.asarray(
        C.proportional({"k_r": k, "k_t": k}, poses, goals)
    )
    np.testing.assert_allclose(np.asarray(got, np.float64), want, atol=30 * TOL[dtype])


def test_decoupled_against_scipy(dtype):
    rng = np.random.default_rng(4)
    poses, goals = random_pose(rng, (20,)), random_pose(rng, (20,))
    k_r, k_t = 1.5, 0.4
    got = np.asarray(
        C.decoupled({"k_r": k_r, "k_t": k_t}, jnp.asarray(poses, dtype), jnp.asarray(goals, dtype)),
        np.float64,
    )
    Rp = np.asarray(dq.to_matrix(poses))[:, :3, :3]
    Rg = np.asarray(dq.to_matrix(goals))[:, :3, :3]
    rotvec = Rotation.from_matrix(Rg @ np.transpose(Rp, (0, 2, 1))).as_rotvec()
    p_dot = k_t * (np.asarray(dq.translation(goals)) - np.asarray(dq.translation(poses)))
    np.testing.assert_allclose(got[:, :3], k_r * rotvec, atol=30 * TOL[dtype])
    np.testing.assert_allclose(got[:, 3:], p_dot, atol=30 * TOL[dtype])


finite_floats = st.floats(0.0, 10.0, allow_nan=False)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31),
    k_r=finite_floats,
    k_t=finite_floats,
    theta_mu=st.floats(0.0, 2.0),
    d_mu=st.floats(0.0, 2.0),
)
def test_bounded_laws_respect_their_bounds(seed, k_r, k_t, theta_mu, d_mu):
    rng = np.random.default_rng(seed)
    poses, goals = _random_errors(rng, 16)
    # include zero error and pure translation
    goals[0] = poses[0]
    goals[1] = np.asarray(
        dq.multiply(dq.from_translation_rotation([0.3, 0, 0.1], quat.identity()), poses[1])
    )
    g = {"k_r": k_r, "k_t": k_t, "theta_mu": theta_mu, "d_mu": d_mu}
    sp = dq.screw_parameters(dq.error(goals, poses))
    l = np.asarray(sp.l)
    slack = 1e-9
    xi = np.asarray(C.bounded(g, poses, goals))
    assert np.all(np.isfinite(xi))
    assert np.all(np.linalg.norm(xi[:, :3], axis=-1) <= theta_mu * (1 + slack) + slack)
    assert np.all(np.abs(np.sum(xi[:, 3:] * l, -1)) <= d_mu * (1 + slack) + slack)
    xr = np.asarray(C.bounded_ratio(g, poses, goals))
    assert np.all(np.linalg.norm(xr[:, :3], axis=-1) <= theta_mu * (1 + slack) + slack)
    assert np.all(np.linalg.norm(xr[:, 3:], axis=-1) <= d_mu * (1 + slack) + slack)
    # ratio preserving: a non-negative multiple of the proportional twist, ≤ 1
    xp = np.asarray(C.proportional(g, poses, goals))
    s = np.sum(xr * xp, -1) / np.maximum(np.sum(xp * xp, -1), 1e-300)
    assert np.all((s >= -slack) & (s <= 1 + slack))
    np.testing.assert_allclose(xr, s[:, None] * xp, atol=1e-9)
    # unsaturated where the proportional twist is within the bounds
    inside = (np.linalg.norm(xp[:, :3], axis=-1) <= theta_mu) & (
        np.linalg.norm(xp[:, 3:], axis=-1) <= d_mu
    )
    np.testing.assert_allclose(xr[inside], xp[inside], atol=1e-12)


def _edge_cases(dtype):
    rng = np.random.default_rng(9)
    pose = random_pose(rng)
    t = dq.from_translation_rotation(np.array([0.1, -0.2, 0.05]), quat.identity())
    goals = {
        "zero": pose,
        "translation": np.asarray(dq.multiply(t, pose)),
        "tiny_rotation_far_axis": np.asarray(
            dq.multiply(screw(1e-6, 0.0, [0, 0, 1], np.array([0.5, 0.2, 0])), pose)
        ),
        "near_pi": np.asarray(
            dq.multiply(screw(np.pi - 1e-4, 0.1, [1, 1, 0], np.array([0.1, 0, 0])), pose)
        ),
        "pi": np.asarray(dq.multiply(screw(np.pi, 0.1, [0, 1, 0], np.array([0.1, 0, 0.2])), pose)),
    }
    return jnp.asarray(pose, dtype), {k: jnp.asarray(v, dtype) for k, v in goals.items()}


@pytest.mark.parametrize("name", NAMES)
def test_finite_values_and_gradients_at_edge_cases(name, dtype):
    pose, goals = _edge_cases(dtype)
    law = C.get_controller(name)
    gains = {k: jnp.asarray(v, dtype) for k, v in GAINS[name].items()}
    w = jnp.asarray(np.random.default_rng(0).normal(size=6), dtype)

    def f(gains, pose, goal):
        return jnp.sum(w * law(gains, pose, goal))

    grad = jax.jit(jax.grad(f, argnums=(0, 1, 2)))
    for case, goal in goals.items():
        xi = law(gains, pose, goal)
        assert bool(jnp.all(jnp.isfinite(xi))), (case, xi)
        g_gains, g_pose, g_goal = grad(gains, pose, goal)
        for leaf in [*jax.tree_util.tree_leaves(g_gains), g_pose, g_goal]:
            assert bool(jnp.all(jnp.isfinite(leaf))), (case, leaf)
        if case == "zero":
            np.testing.assert_allclose(np.asarray(xi, np.float64), 0.0, atol=10 * TOL[dtype])


@pytest.mark.parametrize("name", NAMES)
def test_zero_error_gradient_matches_finite_difference(name):
    """Gradient w.r.t. the goal at zero error (through a smooth pose parametrisation) vs central
    differences; the proportional law at k_r = k_t is smooth there."""
    pose = jnp.asarray(random_pose(np.random.default_rng(1)))
    gains = dict(GAINS[name])
    if "k_r" in gains:
        gains["k_t"] = gains["k_r"]
    if "theta_mu" in gains:
        gains["theta_mu"] = gains["d_mu"] = 50.0  # unsaturated near zero
    law = C.get_controller(name)
    w = jnp.asarray(np.random.default_rng(2).normal(size=6))

    def f(x):  # x = (ω, v) displacement of the goal from the pose
        return jnp.sum(w * law(gains, pose, dq.multiply(dq.exp(x), pose)))

    x0 = jnp.zeros(6)
    g = np.asarray(jax.grad(f)(x0))
    h = 1e-6
    fd = np.array([(f(x0.at[i].set(h)) - f(x0.at[i].set(-h))) / (2 * h) for i in range(6)])
    np.testing.assert_allclose(g, fd, atol=1e-6)


@pytest.mark.parametrize("name", NAMES)
def test_gain_gradient_matches_finite_difference(name):
    rng = np.random.default_rng(3)
    pose, goal = random_pose(rng), random_pose(rng)
    law = C.get_controller(name)
    gains = {k: jnp.asarray(v) for k, v in GAINS[name].items()}
    w = jnp.asarray(rng.normal(size=6))
    f = lambda gg: jnp.sum(w * law(gg, pose, goal))
    g = jax.grad(f)(gains)
    h = 1e-6
    for k in gains:
        fd = (f({**gains, k: gains[k] + h}) - f({**gains, k: gains[k] - h})) / (2 * h)
        np.testing.assert_allclose(float(g[k]), float(fd), atol=1e-6, err_msg=k)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("shape", [(), (1,), (3, 1, 2)])
def test_batch_shapes_broadcasting_and_vmap(name, shape):
    rng = np.random.default_rng(6)
    poses = random_pose(rng, shape)
    goals = random_pose(rng, shape)
    law = C.get_controller(name)
    out = law(GAINS[name], poses, goals)
    assert out.shape == (*shape, 6)
    flat = jax.vmap(lambda p, g: law(GAINS[name], p, g))(poses.reshape(-1, 8), goals.reshape(-1, 8))
    np.testing.assert_allclose(np.asarray(out).reshape(-1, 6), flat, atol=1e-12)
    # gains with a batch shape broadcast against the poses (one gain set per trial)
    if shape == (3, 1, 2):
        gains = {k: v * (1.0 + np.arange(3.0)).reshape(3, 1, 1) for k, v in GAINS[name].items()}
        out_b = law(gains, poses, goals)
        for i in range(3):
            gi = {k: v[i, 0, 0] for k, v in gains.items()}
            np.testing.assert_allclose(out_b[i], law(gi, poses[i], goals[i]), atol=1e-12)
    # broadcasting one goal against many poses
    one = law(GAINS[name], poses, goals[(0,) * len(shape)] if shape else goals)
    assert one.shape == (*shape, 6)


def test_float32_matches_float64():
    rng = np.random.default_rng(8)
    poses, goals = _random_errors(rng, 64)
    for name in NAMES:
        law = C.get_controller(name)
        ref = np.asarray(law(GAINS[name], poses, goals))
        got = law(GAINS[name], jnp.asarray(poses, "float32"), jnp.asarray(goals, "float32"))
        assert got.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(got, np.float64), ref, atol=2e-4, err_msg=name)


def test_error_screw_decomposition_matches_screw_parameters():
    rng = np.random.default_rng(12)
    poses, goals = _random_errors(rng, 50)
    e = C.error_screw(poses, goals)
    sp = dq.screw_parameters(dq.error(goals, poses))
    np.testing.assert_allclose(e.theta, sp.theta, atol=1e-10)
    np.testing.assert_allclose(e.d, sp.d, atol=1e-10)
    np.testing.assert_allclose(e.d_l, sp.d[:, None] * sp.l, atol=1e-10)
    np.testing.assert_allclose(e.theta_m, sp.theta[:, None] * sp.m, atol=1e-10)
    np.testing.assert_allclose(e.log, dq.log(dq.error(goals, poses)), atol=1e-12)


def test_registry_and_controller_metadata():
    assert set(C.CONTROLLERS) == set(NAMES)
    for name in NAMES:
        c = C.get_controller(name)
        assert c.name == name
        assert c.jacobian == ("geometric" if name == "decoupled" else "spatial")
        assert tuple(c.default_gains) == c.gain_names
        hash(c)  # usable as a static jit argument
        assert C.get_controller(c) is c
    with pytest.raises(ValueError, match="valid names: proportional, bounded"):
        C.get_controller("pid")
    with pytest.raises(TypeError):
        C.get_controller(3)


def test_validate_gains():
    g = C.validate_gains("bounded", {"k_r": 2.0})
    assert set(g) == {"k_r", "k_t", "theta_mu", "d_mu"}
    assert float(g["k_r"]) == 2.0 and float(g["d_mu"]) == 0.1
    with pytest.raises(ValueError, match=r"unknown gain\(s\) \['k'\].*'proportional'"):
        C.validate_gains("proportional", {"k": 1.0})
    with pytest.raises(ValueError, match=r"missing gain\(s\) \['k_t'\]"):
        C.validate_gains("decoupled", {"k_r": 1.0}, fill_defaults=False)
    with pytest.raises(ValueError, match="'k_t'.*>= 0"):
        C.validate_gains("proportional", {"k_r": 1.0, "k_t": np.array([1.0, -0.5])})
    with pytest.raises(ValueError, match="finite"):
        C.validate_gains("sjoberg", {"k": np.nan})
    with pytest.raises(TypeError, match="dict"):
        C.validate_gains("sjoberg", [1.0])
    # traced gains are not inspected, but still pass through
    out = jax.jit(lambda k: C.validate_gains("cosine", {"k": k})["k"])(-1.0)
    assert float(out) == -1.0


def test_bad_inputs_raise_clear_errors():
    pose = np.asarray(dq.identity())
    with pytest.raises(ValueError, match=r"pose must have shape \(\.\.\., 8\)"):
        C.proportional({"k_r": 1.0, "k_t": 1.0}, pose[:7], pose)
    with pytest.raises(ValueError, match=r"goal must have shape"):
        C.decoupled({"k_r": 1.0, "k_t": 1.0}, pose, pose[:6])
    with pytest.raises(ValueError, match="'k_t'"):
        C.proportional({"k_r": 1.0}, pose, pose)
    with pytest.raises(TypeError, match="dict"):
        C.sjoberg(1.0, pose, pose)
