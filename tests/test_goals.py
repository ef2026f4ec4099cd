"""Tests of dqjax.goals: section 4.4.3 goal sequences, the arc geometry of math.md §8, advance."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TOL
from scipy.spatial.transform import Rotation

from dqjax import controllers as C
from dqjax import dq, goals


def _pose(t, rotvec):
    r = Rotation.from_rotvec(rotvec).as_quat()  # (x, y, z, w)
    return np.asarray(dq.from_translation_rotation(np.asarray(t), np.roll(r, 1)))


def _R(q):
    return np.asarray(dq.to_matrix(q))[..., :3, :3]


P0 = _pose([0.4, -0.1, 0.5], [0.3, -0.2, 2.5])
GOAL = _pose([0.55, 0.2, 0.45], [-0.4, 0.6, 1.0])


def test_single():
    assert goals.single(GOAL).shape == (1, 8)
    assert goals.single(np.stack([GOAL] * 3)).shape == (3, 1, 8)
    np.testing.assert_array_equal(goals.single(GOAL)[0], GOAL)


@pytest.mark.parametrize("which", ["start", "end"])
def test_rotation_start_and_end(which, dtype):
    angle = 0.7
    f = goals.rotation_start if which == "start" else goals.rotation_end
    seq = f(jnp.asarray(P0, dtype), jnp.asarray(GOAL, dtype), angle)
    assert seq.shape == (2, 8) and seq.dtype == jnp.dtype(dtype)
    p0, pd = np.asarray(dq.translation(P0)), np.asarray(dq.translation(GOAL))
    n = np.asarray(goals.default_axis(p0, pd))
    assert abs(np.dot(n, pd - p0)) < 1e-12 and abs(np.linalg.norm(n) - 1) < 1e-12
    base = P0 if which == "start" else GOAL
    p_first = p0 if which == "start" else pd
    R_first = Rotation.from_rotvec(angle * n).as_matrix() @ _R(base)
    np.testing.assert_allclose(
        np.asarray(dq.translation(seq[0]), np.float64), p_first, atol=10 * TOL[dtype]
    )
    np.testing.assert_allclose(_R(seq[0]).astype(np.float64), R_first, atol=10 * TOL[dtype])
    np.testing.assert_allclose(np.asarray(seq[1], np.float64), GOAL, atol=TOL[dtype])
    # the first leg from the start is a pure rotation about an axis through p_0 (start) or a
    # screw ending with a pure rotation about an axis through p_d (end)
    if which == "start":
        sp = dq.screw_parameters(dq.error(seq[0], jnp.asarray(P0, dtype)))
        np.testing.assert_allclose(float(sp.theta), angle, atol=10 * TOL[dtype])
        assert abs(float(sp.d)) < 10 * TOL[dtype]
        np.testing.assert_allclose(sp.m, np.cross(p0, np.asarray(sp.l)), atol=50 * TOL[dtype])
    else:
        sp = dq.screw_parameters(dq.error(seq[1], seq[0]))
        np.testing.assert_allclose(float(sp.theta), angle, atol=10 * TOL[dtype])
        np.testing.assert_allclose(sp.m, np.cross(pd, np.asarray(sp.l)), atol=50 * TOL[dtype])


def test_explicit_axis_and_batches():
    rng = np.random.default_rng(0)
    p0s = np.stack([_pose(rng.uniform(-0.5, 0.5, 3), rng.normal(size=3)) for _ in range(6)])
    gs = np.stack([_pose(rng.uniform(-0.5, 0.5, 3), rng.normal(size=3)) for _ in range(6)])
    p0s, gs = p0s.reshape(3, 2, 8), gs.reshape(3, 2, 8)
    seq = goals.rotation_start(p0s, gs, np.array([0.1, 0.2]))
    assert seq.shape == (3, 2, 2, 8)
    for i in range(3):
        for j in range(2):
            np.testing.assert_allclose(
                seq[i, j], goals.rotation_start(p0s[i, j], gs[i, j], [0.1, 0.2][j]), atol=1e-14
            )
    axis = np.array([0.0, 0.0, 2.0])
    seq = goals.rotation_end(P0, GOAL, 0.5, axis=axis)
    R = Rotation.from_rotvec([0, 0, 0.5]).as_matrix() @ _R(GOAL)
    np.testing.assert_allclose(_R(seq[0]), R, atol=1e-12)
    st = goals.smooth_transition(p0s, np.zeros(3), 0.3)
    assert st.shape == (3, 2, 3, 8)
    # vmap agrees with broadcasting
    vm = jax.vmap(lambda p, g: goals.rotation_start(p, g, 0.3))(
        p0s.reshape(-1, 8), gs.reshape(-1, 8)
    )
    np.testing.assert_allclose(
        vm.reshape(3, 2, 2, 8), goals.rotation_start(p0s, gs, 0.3), atol=1e-14
    )


def test_default_axis_choice():
    p0 = np.array([0.3, 0.2, 0.4])
    # horizontal move: the vertical axis
    n = np.asarray(goals.default_axis(p0, p0 + np.array([0.2, -0.1, 0.0])))
    np.testing.assert_allclose(np.abs(n), [0, 0, 1], atol=1e-15)
    # vertical move: z is parallel, so x made orthogonal
    n = np.asarray(goals.default_axis(p0, p0 + np.array([0.0, 0.0, -0.3])))
    np.testing.assert_allclose(n, [1, 0, 0], atol=1e-15)
    rng = np.random.default_rng(1)
    deltas = rng.normal(size=(100, 3))
    ns = np.asarray(goals.default_axis(np.zeros(3), deltas))
    np.testing.assert_allclose(np.linalg.norm(ns, axis=-1), 1, atol=1e-12)
    np.testing.assert_allclose(np.sum(ns * deltas, -1), 0, atol=1e-12)


def test_zero_displacement_is_rejected():
    with pytest.raises(ValueError, match="displacement p_d − p_0 is zero"):
        goals.rotation_start(P0, P0, 0.5)
    with pytest.raises(ValueError, match="zero"):
        goals.smooth_transition(P0, dq.translation(P0), 0.3)
    with pytest.raises(ValueError, match="index"):
        goals.smooth_transition(np.stack([P0, P0]), np.stack([np.ones(3), dq.translation(P0)]), 0.3)
    with pytest.raises(ValueError, match="non-zero"):
        goals.rotation_start(P0, GOAL, 0.5, axis=np.zeros(3))
    # with an explicit axis, a zero displacement is fine (rotation in place)
    seq = goals.rotation_end(P0, P0, 0.5, axis=[0, 0, 1])
    assert np.all(np.isfinite(seq))
    # under jit it cannot raise; the result stays finite
    out = jax.jit(goals.rotation_start)(P0, P0, 0.5)
    assert np.all(np.isfinite(np.asarray(out)))
    with pytest.raises(ValueError, match=r"pose0 must have shape \(\.\.\., 8\)"):
        goals.rotation_start(P0[:7], GOAL, 0.5)


@pytest.mark.parametrize("tilt", [np.pi / 8, np.pi / 4, 1.2])
def test_smooth_transition_arc_matches_closed_form(tilt, dtype):
    """The ScLERP path between goals 1 and 2 is the arc of math.md §8: every point at the radius
    from the centre, in the plane ⊥ n, the midpoint at the bulge; checked against the circle
    through three points of the path (numpy)."""
    pd = np.array([0.6, 0.25, 0.4])
    seq = goals.smooth_transition(jnp.asarray(P0, dtype), jnp.asarray(pd, dtype), tilt)
    assert seq.shape == (3, 8)
    p0 = np.asarray(dq.translation(P0))
    R0 = _R(P0)
    n = np.asarray(goals.default_axis(p0, pd))
    np.testing.assert_allclose(
        _R(seq[0]), Rotation.from_rotvec(tilt * n).as_matrix() @ R0, atol=20 * TOL[dtype]
    )
    np.testing.assert_allclose(
        _R(seq[1]), Rotation.from_rotvec(-tilt * n).as_matrix() @ R0, atol=20 * TOL[dtype]
    )
    np.testing.assert_allclose(_R(seq[2]), R0, atol=20 * TOL[dtype])
    np.testing.assert_allclose(
        np.asarray(dq.translation(seq[2]), np.float64), pd, atol=20 * TOL[dtype]
    )

    tau = np.linspace(0, 1, 41)
    path = np.asarray(
        dq.translation(dq.sclerp(seq[0], seq[1], jnp.asarray(tau, dtype))), np.float64
    )
    centre, radius, n_arc, y = (np.asarray(a, np.float64) for a in goals.arc_in_space(p0, pd, tilt))
    tol = 1e-10 if dtype == "float64" else 3e-6
    np.testing.assert_allclose(np.linalg.norm(path - centre, axis=-1), radius, atol=tol)
    np.testing.assert_allclose((path - p0) @ n_arc, 0, atol=tol)
    # independent: circumcircle of start, middle and end of the path
    a, b, c = path[0], path[20], path[-1]
    ab, ac = b - a, c - a
    w = np.cross(ab, ac)
    cc = a + (np.dot(ac, ac) * np.cross(w, ab) + np.dot(ab, ab) * np.cross(ac, w)) / (
        2 * np.dot(w, w)
    )
    d = np.linalg.norm(pd - p0)
    centre_2d, r_closed, bulge = (np.asarray(v) for v in goals.arc_geometry(d, tilt))
    tol_cc = 1e-6 if dtype == "float64" else 1e-4  # three float32 points: cancellation
    np.testing.assert_allclose(np.linalg.norm(cc - a), r_closed, rtol=tol_cc)
    np.testing.assert_allclose(cc, centre, atol=tol_cc)
    u = (pd - p0) / d
    np.testing.assert_allclose([(cc - p0) @ u, (cc - p0) @ y], centre_2d, atol=tol_cc)
    # the bulge: largest distance from the chord, towards +y, at the middle
    off = (path - p0) @ y
    np.testing.assert_allclose(off.max(), bulge, atol=tol)
    assert np.argmax(off) == 20
    # closed forms by hand
    np.testing.assert_allclose(r_closed, d / (2 * np.sin(tilt)))
    np.testing.assert_allclose(bulge, d / 2 * np.tan(tilt / 2))
    np.testing.assert_allclose(centre_2d, [d / 2, -d / 2 / np.tan(tilt)])


def test_closed_loop_through_smooth_transition_in_pure_dq():
    """Proportional law (k_r = k_t), ideal twist tracking and `advance`: the flange visits the three
    goals in order, follows the arc on the middle leg and ends at p_d with the start rotation."""
    pd = jnp.asarray([0.6, 0.25, 0.4])
    tilt = np.pi / 6
    seq = goals.smooth_transition(jnp.asarray(P0), pd, tilt)
    centre, radius, _, _ = goals.arc_in_space(dq.translation(P0), pd, tilt)
    k, dt, tol = 4.0, 0.005, 1e-3

    def step(carry, _):
        q, idx = carry
        idx = goals.advance(seq, idx, q, tol)
        xi = C.proportional({"k_r": k, "k_t": k}, q, goals.current_goal(seq, idx))
        q = dq.integrate(q, xi, dt)
        return (q, idx), (dq.translation(q), idx)

    (q, idx), (path, idxs) = jax.jit(
        lambda: jax.lax.scan(step, (jnp.asarray(P0), jnp.asarray(0)), None, length=1500)
    )()
    idxs = np.asarray(idxs)
    assert idxs[0] == 0 and int(idx) == 2
    assert np.all(np.diff(idxs) >= 0)  # never goes back
    mid = np.asarray(path)[idxs == 1]
    assert len(mid) > 50
    # on the arc up to the residual error left when the goal switched (≲ tol)
    np.testing.assert_allclose(
        np.linalg.norm(mid - np.asarray(centre), axis=-1), float(radius), atol=2e-3
    )
    np.testing.assert_allclose(np.asarray(dq.translation(q)), pd, atol=1e-4)
    np.testing.assert_allclose(_R(q), _R(P0), atol=1e-4)


def test_goal_error_metrics():
    rng = np.random.default_rng(2)
    poses = np.stack([_pose(rng.uniform(-0.5, 0.5, 3), rng.normal(size=3)) for _ in range(10)])
    gs = np.stack([_pose(rng.uniform(-0.5, 0.5, 3), rng.normal(size=3)) for _ in range(10)])
    sp = dq.screw_parameters(dq.error(gs, poses))
    theta, d, l, m = (np.asarray(a) for a in sp)
    log6 = np.sqrt(theta**2 + np.sum((d[:, None] * l + theta[:, None] * m) ** 2, -1))
    np.testing.assert_allclose(goals.goal_error(poses, gs), log6, rtol=1e-10)
    np.testing.assert_allclose(goals.goal_error(poses, gs, "dual"), theta + np.abs(d), rtol=1e-10)
    np.testing.assert_allclose(goals.goal_error(poses, poses), 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="metric"):
        goals.goal_error(poses, gs, "l2")
    # finite gradient at zero error
    g = jax.grad(lambda p: goals.goal_error(p, jnp.asarray(poses[0])))(jnp.asarray(poses[0]))
    assert np.all(np.isfinite(g))


def test_advance_switching():
    seq = goals.smooth_transition(P0, [0.6, 0.25, 0.4], 0.4)  # (3, 8)
    batch = jnp.broadcast_to(seq, (4, 3, 8))
    idx = jnp.asarray([0, 1, 2, 0], jnp.int32)
    near = dq.multiply(dq.exp(jnp.asarray([1e-4, 0, 0, 0, 1e-4, 0])), seq[0])
    poses = jnp.stack([seq[0], seq[0], seq[2], near])
    out = goals.advance(batch, idx, poses, 1e-3)
    assert out.dtype == jnp.int32
    # at goal 0 → 1; at goal 0 while on 1 → stays; at last goal → stays; near goal 0 → 1
    np.testing.assert_array_equal(out, [1, 1, 2, 1])
    # tolerance per trial
    out = goals.advance(batch, idx, poses, jnp.asarray([1e-3, 1e-3, 1e-3, 1e-5]))
    np.testing.assert_array_equal(out, [1, 1, 2, 0])
    # one sequence shared by the whole batch broadcasts; jit-able
    out = jax.jit(goals.advance)(seq, idx, poses, 1e-3)
    np.testing.assert_array_equal(out, [1, 1, 2, 1])
    np.testing.assert_allclose(goals.current_goal(seq, out)[0], seq[1])
    with pytest.raises(TypeError, match="integer"):
        goals.advance(seq, jnp.zeros(4), poses, 1e-3)
    with pytest.raises(ValueError, match="goals must have shape"):
        goals.current_goal(seq[0], 0)
