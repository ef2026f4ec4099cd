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

NAMES = [
    "proportional",
    "bounded",
    "bounded_ratio",
    "bounded_ratio_origin",
    "sjoberg",
    "cosine",
    "decoupled",
]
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


def closed_form(name, gains, theta, d, l, m, p=None):
    """The table of math.md §5 written directly in screw parameters (float64 numpy); ``p`` is the
    flange position (the flange bound of ``bounded_ratio``)."""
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
    elif name in ("bounded_ratio", "bounded_ratio_origin"):
        xi = closed_form("proportional", gains, theta, d, l, m)
        # the flange velocity ṗ = v_O + ω × p, or (origin variant) v_O itself
        v = xi[3:] + np.cross(xi[:3], p) if name == "bounded_ratio" else xi[3:]
        s = min(1.0, g["theta_mu"] / max(np.linalg.norm(xi[:3]), 1e-300))
        s = min(s, g["d_mu"] / max(np.linalg.norm(v), 1e-300))
        return s * xi
    else:
        raise AssertionError(name)
    return np.concatenate([lr * l, lr * m + lt * l])


GAINS = {
    "proportional": {"k_r": 1.3, "k_t": 0.7},
    "bounded": {"k_r": 2.0, "k_t": 3.0, "theta_mu": 0.5, "d_mu": 0.1},
    "bounded_ratio": {"k_r": 2.0, "k_t": 3.0, "theta_mu": 0.5, "d_mu": 0.1},
    "bounded_ratio_origin": {"k_r": 2.0, "k_t": 3.0, "theta_mu": 0.5, "d_mu": 0.1},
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


B = 48  # one batch shape for (almost) every test: eager ops compile once per shape and dtype


def _build_batch():
    """Poses and goals (B, 8) with known error screws (θ, d, ℓ, m): hand-built rows first
    (zero error, pure translation, tiny rotation about a far axis, θ near π, exactly π, CASES),
    then random screws."""
    rng = np.random.default_rng(0)
    poses = random_pose(rng, (B,))
    theta = rng.uniform(1e-3, np.pi - 1e-3, B)
    d = rng.uniform(-0.5, 0.5, B)
    l = _unit(rng.normal(size=(B, 3)))
    c = rng.uniform(-1, 1, (B, 3))
    special = [
        (0.0, 0.0, [0, 0, 1], [0, 0, 0]),  # zero error
        (0.0, 0.25, [0.2, -0.5, 0.3], [0, 0, 0]),  # pure translation
        (1e-6, 0.0, [0, 0, 1], [0.5, 0.2, 0]),
        (np.pi - 1e-4, 0.1, [1, 1, 0], [0.1, 0, 0]),
        (np.pi, 0.1, [0, 1, 0], [0.1, 0, 0.2]),
        *CASES,
    ]
    for i, (th, dd, ll, cc) in enumerate(special):
        theta[i], d[i], l[i], c[i] = th, dd, _unit(ll), cc
    m = np.cross(c, l)
    D = np.asarray(dq.from_screw_parameters(theta, d, l, m))
    return poses, np.array(dq.multiply(D, poses)), theta, d, l, m


POSES, GOALS, THETA, D, L, M = _build_batch()
EXACT_PI = 4  # the row with θ = π: ℓ and −ℓ describe the same error, so its sign is arbitrary


def _cast(dtype):
    return jnp.asarray(POSES, dtype), jnp.asarray(GOALS, dtype)


def run(name, dtype, gains=None, poses=None, goals=None):
    p, g = _cast(dtype)
    p = p if poses is None else poses
    g = g if goals is None else goals
    return C.get_controller(name)(GAINS[name] if gains is None else gains, p, g)


@pytest.mark.parametrize("name", COUPLED)
def test_coupled_laws_closed_form(name, dtype):
    """Every row against the table of math.md §5 evaluated on the drawn screw parameters."""
    got = np.asarray(run(name, dtype), np.float64)
    assert got.dtype == np.float64 and run(name, dtype).dtype == jnp.dtype(dtype)
    P = np.asarray(dq.translation(POSES))
    want = np.stack(
        [closed_form(name, GAINS[name], THETA[i], D[i], L[i], M[i], P[i]) for i in range(B)]
    )
    rows = np.arange(B) != EXACT_PI
    # float32: the pose products lose ~1e-7; m of a small rotation about a far axis amplifies it
    # (row 2: θ = 1e-6 is below float32's resolution of the error rotation).
    tol = 1e-9 if dtype == "float64" else 3e-4
    if dtype == "float32":
        rows &= np.arange(B) != 2
    np.testing.assert_allclose(got[rows], want[rows], atol=tol, rtol=tol)
    # pure translation: ω = 0 and v along t exactly
    np.testing.assert_allclose(got[1, :3], 0.0, atol=1e-6)
    assert np.linalg.norm(np.cross(got[1, 3:], L[1])) < 1e-6
    np.testing.assert_allclose(got[0], 0.0, atol=1e-6)  # zero error


def test_proportional_equal_gains_is_scaled_log_scipy(dtype):
    """k_r = k_t: ξ = k · 2 ln q̂_e, the se(3) matrix logarithm of T_d T⁻¹ (scipy.linalg.logm)."""
    k = 0.9
    got = np.asarray(run("proportional", dtype, {"k_r": k, "k_t": k}), np.float64)
    Tp, Tg = np.asarray(dq.to_matrix(POSES)), np.asarray(dq.to_matrix(GOALS))
    for i in range(5, 15):
        L_ = np.real(scipy.linalg.logm(Tg[i] @ np.linalg.inv(Tp[i])))
        want = k * np.array([L_[2, 1], L_[0, 2], L_[1, 0], *L_[:3, 3]])
        np.testing.assert_allclose(got[i], want, atol=1e-9 if dtype == "float64" else 1e-4)


def test_proportional_follows_sclerp_in_pure_dq(dtype):
    """Integrating q ← exp(dt ξ) ∘ q with the k_r = k_t law gives
    q_n = ScLERP(q0, q_d, 1 − (1−k dt)^n) exactly (the error screw is fixed and scaled by
    (1 − k dt) each step)."""
    rows = slice(5, 25)
    q0, goal = jnp.asarray(POSES[rows], dtype), jnp.asarray(GOALS[rows], dtype)
    k, dt, n = 2.0, 0.01, 100

    def step(q, _):
        q = dq.integrate(q, C.proportional({"k_r": k, "k_t": k}, q, goal), dt)
        return q, dq.translation(q)

    _, path = jax.lax.scan(step, q0, None, length=n)
    tau = 1.0 - (1.0 - k * dt) ** np.arange(1, n + 1)
    ref = dq.translation(dq.sclerp(POSES[None, rows], GOALS[None, rows], tau[:, None]))
    tol = 1e-11 if dtype == "float64" else 5e-5
    np.testing.assert_allclose(np.asarray(path, np.float64), np.asarray(ref), atol=tol)
    moved = np.linalg.norm(np.asarray(ref[-1]) - np.asarray(dq.translation(POSES[rows])), axis=-1)
    assert np.median(moved) > 0.05  # the path really moved along the screws


def test_proportional_keeps_error_axis_fixed():
    """k_r ≠ k_t: the error screw axis (ℓ, m) stays fixed; θ and d decay by (1 − k dt) per step."""
    rows = np.arange(5, B)
    q = jnp.asarray(POSES[rows])
    goal = jnp.asarray(GOALS[rows])
    k_r, k_t, dt = 1.5, 4.0, 0.01
    for _ in range(30):
        q = dq.integrate(q, C.proportional({"k_r": k_r, "k_t": k_t}, q, goal), dt)
    sp = dq.screw_parameters(dq.error(goal, q))
    np.testing.assert_allclose(sp.l, L[rows], atol=1e-10)
    np.testing.assert_allclose(sp.m, M[rows], atol=1e-9)
    np.testing.assert_allclose(sp.theta, THETA[rows] * (1 - k_r * dt) ** 30, rtol=1e-9)
    np.testing.assert_allclose(sp.d, D[rows] * (1 - k_t * dt) ** 30, rtol=1e-9, atol=1e-12)


def _dual_parallel_residual(xi, l, m):
    """Residual of ξ = (a + εb)(ℓ + εm): zero iff ξ is a dual multiple of the screw axis ℓ̂."""
    a = np.sum(xi[..., :3] * l, -1, keepdims=True)
    b = np.sum(xi[..., 3:] * l, -1, keepdims=True)
    return np.concatenate([xi[..., :3] - a * l, xi[..., 3:] - a * m - b * l], -1)


def test_sjoberg_and_proportional_differ_only_along_screw_axis():
    """Both are λ̂(ℓ_e + εm_e): their difference is a dual multiple of the error screw axis, i.e.
    parallel to ℓ_e in the real part and to ℓ_e once the rotation's moment λ m_e is removed."""
    rows = np.arange(5, B)  # general rotations
    diff = np.asarray(run("sjoberg", "float64", {"k": 1.3})) - np.asarray(
        run("proportional", "float64", {"k_r": 0.8, "k_t": 2.1})
    )
    diff = diff[rows]
    assert np.max(np.abs(_dual_parallel_residual(diff, L[rows], M[rows]))) < 1e-9
    assert np.min(np.linalg.norm(diff, axis=-1)) > 1e-6  # and not trivially zero
    for name in ["proportional", "bounded", "sjoberg", "cosine"]:
        xi = np.asarray(run(name, "float64"))[rows]
        assert np.max(np.abs(_dual_parallel_residual(xi, L[rows], M[rows]))) < 1e-9, name


def test_cosine_is_proportional_times_cos_half_theta(dtype):
    k = 0.6
    got = np.asarray(run("cosine", dtype, {"k": k}), np.float64)
    prop = np.asarray(run("proportional", "float64", {"k_r": k, "k_t": k}))
    np.testing.assert_allclose(got, np.cos(THETA / 2)[:, None] * prop, atol=30 * TOL[dtype])


def test_decoupled_against_scipy(dtype):
    k_r, k_t = 1.5, 0.4
    got = np.asarray(run("decoupled", dtype, {"k_r": k_r, "k_t": k_t}), np.float64)
    Rp = np.asarray(dq.to_matrix(POSES))[:, :3, :3]
    Rg = np.asarray(dq.to_matrix(GOALS))[:, :3, :3]
    rotvec = Rotation.from_matrix(Rg @ np.transpose(Rp, (0, 2, 1))).as_rotvec()
    p_dot = k_t * (np.asarray(dq.translation(GOALS)) - np.asarray(dq.translation(POSES)))
    rows = np.arange(B) != EXACT_PI  # at exactly π the rotation vector's sign is arbitrary
    np.testing.assert_allclose(got[rows, :3], k_r * rotvec[rows], atol=30 * TOL[dtype])
    np.testing.assert_allclose(got[:, 3:], p_dot, atol=30 * TOL[dtype])
    np.testing.assert_allclose(np.linalg.norm(got[EXACT_PI, :3]), k_r * np.pi, rtol=1e-6)


finite_floats = st.floats(0.0, 10.0, allow_nan=False)


@settings(max_examples=30, deadline=None)
@given(
    k_r=finite_floats,
    k_t=finite_floats,
    theta_mu=st.floats(0.0, 2.0),
    d_mu=st.floats(0.0, 2.0),
)
def test_bounded_laws_respect_their_bounds(k_r, k_t, theta_mu, d_mu):
    g = {"k_r": k_r, "k_t": k_t, "theta_mu": theta_mu, "d_mu": d_mu}
    slack = 1e-9
    xi = np.asarray(run("bounded", "float64", g))
    assert np.all(np.isfinite(xi))
    assert np.all(np.linalg.norm(xi[:, :3], axis=-1) <= theta_mu * (1 + slack) + slack)
    assert np.all(np.abs(np.sum(xi[:, 3:] * L, -1)) <= d_mu * (1 + slack) + slack)
    xr = np.asarray(run("bounded_ratio", "float64", g))
    # the flange bound caps ‖ω‖ and the flange speed ‖ṗ‖ = ‖v_O + ω × p‖ (math.md §5)
    p = np.asarray(dq.translation(POSES))
    p_dot = xr[:, 3:] + np.cross(xr[:, :3], p)
    assert np.all(np.linalg.norm(xr[:, :3], axis=-1) <= theta_mu * (1 + slack) + slack)
    assert np.all(np.linalg.norm(p_dot, axis=-1) <= d_mu * (1 + slack) + slack)
    xo = np.asarray(run("bounded_ratio_origin", "float64", g))  # the base-origin variant
    assert np.all(np.linalg.norm(xo[:, :3], axis=-1) <= theta_mu * (1 + slack) + slack)
    assert np.all(np.linalg.norm(xo[:, 3:], axis=-1) <= d_mu * (1 + slack) + slack)
    # ratio preserving: a multiple s ∈ [0, 1] of the proportional twist
    xp = np.asarray(run("proportional", "float64", g))
    p_dot_p = xp[:, 3:] + np.cross(xp[:, :3], p)
    s = np.sum(xr * xp, -1) / np.maximum(np.sum(xp * xp, -1), 1e-300)
    assert np.all((s >= -slack) & (s <= 1 + slack))
    np.testing.assert_allclose(xr, s[:, None] * xp, atol=1e-9)
    inside = (np.linalg.norm(xp[:, :3], axis=-1) <= theta_mu) & (
        np.linalg.norm(p_dot_p, axis=-1) <= d_mu
    )
    np.testing.assert_allclose(xr[inside], xp[inside], atol=1e-12)  # unsaturated inside


@pytest.mark.parametrize("name", NAMES)
def test_finite_values_and_gradients_at_edge_cases(name, dtype):
    """Zero error, pure translation, tiny rotation, θ → π and θ = π (rows 0–4) and the rest:
    finite twists and finite gradients w.r.t. gains, pose and goal (rows are independent, so the
    gradient of the weighted sum gives every row's gradient)."""
    p, g = _cast(dtype)
    gains = {k: jnp.asarray(v, dtype) for k, v in GAINS[name].items()}
    w = jnp.asarray(np.random.default_rng(0).normal(size=(B, 6)), dtype)
    law = C.get_controller(name)
    xi = law(gains, p, g)
    assert bool(jnp.all(jnp.isfinite(xi)))
    np.testing.assert_allclose(np.asarray(xi[0], np.float64), 0.0, atol=10 * TOL[dtype])
    grads = jax.grad(lambda gg, pp, qq: jnp.sum(w * law(gg, pp, qq)), argnums=(0, 1, 2))(
        gains, p, g
    )
    for leaf in jax.tree_util.tree_leaves(grads):
        assert bool(jnp.all(jnp.isfinite(leaf))), leaf


@pytest.mark.parametrize("name", NAMES)
def test_zero_error_gradient_matches_finite_difference(name):
    """Gradient w.r.t. the goal at zero error (goal = exp(x) ∘ pose, x = 0) vs central differences;
    with k_r = k_t (and unsaturated bounds) every law is smooth there."""
    gains = dict(GAINS[name])
    if "k_r" in gains:
        gains["k_t"] = gains["k_r"]
    if "theta_mu" in gains:
        gains["theta_mu"] = gains["d_mu"] = 50.0
    law = C.get_controller(name)
    poses = jnp.asarray(POSES)
    w = jnp.asarray(np.random.default_rng(2).normal(size=(B, 6)))

    def rows(x):  # (B,) outputs, row r depending on x[r] only
        return jnp.sum(w * law(gains, poses, dq.multiply(dq.exp(x), poses)), -1)

    x0 = jnp.zeros((B, 6))
    g = np.asarray(jax.grad(lambda x: jnp.sum(rows(x)))(x0))
    h = 1e-6
    for i in range(6):
        e = x0.at[:, i].set(h)
        fd = np.asarray((rows(e) - rows(-e)) / (2 * h))
        np.testing.assert_allclose(g[:, i], fd, atol=1e-6)


@pytest.mark.parametrize("name", NAMES)
def test_gain_gradient_matches_finite_difference(name):
    rows = slice(5, B)
    gains = {k: jnp.asarray(v) for k, v in GAINS[name].items()}
    w = jnp.asarray(np.random.default_rng(3).normal(size=(B, 6)))[rows]
    p, q = jnp.asarray(POSES), jnp.asarray(GOALS)
    f = lambda gg: jnp.sum(w * C.get_controller(name)(gg, p, q)[rows])
    g = jax.grad(f)(gains)
    h = 1e-6
    for k in gains:
        fd = (f({**gains, k: gains[k] + h}) - f({**gains, k: gains[k] - h})) / (2 * h)
        np.testing.assert_allclose(float(g[k]), float(fd), rtol=1e-5, atol=1e-6, err_msg=k)


@pytest.mark.parametrize("shape", [(), (1,), (3, 1, 2)])
def test_batch_shapes_broadcasting_and_vmap(shape):
    n = int(np.prod(shape))
    poses = POSES[5 : 5 + n].reshape(*shape, 8)
    goals = GOALS[5 : 5 + n].reshape(*shape, 8)
    for name in NAMES:
        law = C.get_controller(name)
        out = law(GAINS[name], poses, goals)
        assert out.shape == (*shape, 6)
        ref = np.asarray(run(name, "float64"))[5 : 5 + n]
        np.testing.assert_allclose(np.asarray(out).reshape(-1, 6), ref, atol=1e-12)
        if shape == (3, 1, 2):
            flat = jax.vmap(lambda p, g, law=law, name=name: law(GAINS[name], p, g))(
                poses.reshape(-1, 8), goals.reshape(-1, 8)
            )
            np.testing.assert_allclose(flat, ref, atol=1e-12)
            # one gain set per trial broadcasts against the poses
            scale = (1.0 + np.arange(3.0)).reshape(3, 1, 1)
            gains = {k: v * scale for k, v in GAINS[name].items()}
            out_b = np.asarray(law(gains, poses, goals))
            for i in range(3):
                gi = {k: v * (1.0 + i) for k, v in GAINS[name].items()}
                want = np.asarray(run(name, "float64", gi))[5 + 2 * i : 7 + 2 * i]
                np.testing.assert_allclose(out_b[i, 0], want, atol=1e-12)
            # one goal broadcast against many poses
            assert law(GAINS[name], poses, goals[0, 0, 0]).shape == (*shape, 6)


def test_float32_matches_float64():
    rows = np.arange(5, B)
    for name in NAMES:
        ref = np.asarray(run(name, "float64"))[rows]
        got = run(name, "float32")
        assert got.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(got, np.float64)[rows], ref, atol=2e-4, err_msg=name)


def test_error_screw_decomposition_matches_screw_parameters():
    e = C.error_screw(POSES, GOALS)
    rows = np.arange(B) != EXACT_PI
    np.testing.assert_allclose(e.theta, THETA, atol=1e-9)
    np.testing.assert_allclose(np.abs(e.d), np.abs(D), atol=1e-9)
    np.testing.assert_allclose(e.d_l[rows], (D[:, None] * L)[rows], atol=1e-9)
    np.testing.assert_allclose(e.theta_m[rows], (THETA[:, None] * M)[rows], atol=1e-9)
    np.testing.assert_allclose(e.log, dq.log(dq.error(GOALS, POSES)), atol=1e-12)
    np.testing.assert_allclose(e.theta_m[1], 0.0, atol=1e-12)  # pure translation
    np.testing.assert_allclose(e.d_l[1], D[1] * L[1], atol=1e-12)


def test_registry_and_controller_metadata():
    assert set(C.PAPER_CONTROLLERS) == set(NAMES)  # the baselines: tests/test_baselines.py
    assert set(C.CONTROLLERS) == set(NAMES) | set(C.BASELINES)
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
