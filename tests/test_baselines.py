"""The baseline controllers (dqjax.controllers: ``dqr_pose``, ``dqr_pose_filtered``,
``sclerp_track``): against DQ Robotics itself (``dqrobotics``, a test-only dependency; those tests
are skipped without it), against numpy references of DQ Robotics' published formulas, and in the
closed loop."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dqjax import config as _config
from dqjax import controllers as C
from dqjax import dq, loop
from dqjax.kinematics import forward_kinematics, kinematics, panda

try:
    import dqrobotics
    from dqrobotics.robot_control import (
        ControlObjective,
        DQ_NumericalFilteredPseudoinverseController,
        DQ_PseudoinverseController,
    )
    from dqrobotics.robot_modeling import DQ_SerialManipulatorMDH
except ImportError:  # pragma: no cover - depends on the machine
    dqrobotics = None

needs_dqrobotics = pytest.mark.skipif(
    dqrobotics is None,
    reason="dqrobotics is not installed (test-only dependency: pip install -e '.[test]')",
)

B = 48  # random configurations per comparison


@pytest.fixture(scope="module")
def chain():
    return panda()


@functools.cache
def _cases(n=B, seed=0, min_sigma=1e-2):
    """Random configurations within the limits (margin 0.1 rad) and goals near them (float64),
    with the 6th singular value of the pose Jacobian at least ``min_sigma``: there the numbers are
    conditioned well enough for 1e-10 (near a singularity both pseudo-inverses lose ~eps·κ² of
    accuracy; at σ_6 = 7e-4, where q̇ reaches 200 rad/s, they differ by 5e-8)."""
    chain = panda()
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(chain.lower) + 0.1, np.asarray(chain.upper) - 0.1
    q = rng.uniform(lo, hi, (3 * n, chain.n_joints))
    pose, J_s = kinematics(chain, q)
    J_x = np.asarray(_pose_jacobian(pose, J_s))
    sigma6 = np.linalg.svd(J_x, compute_uv=False)[:, 5]
    q = q[sigma6 >= min_sigma][:n]
    assert len(q) == n
    goal = np.array(forward_kinematics(chain, q + rng.normal(0.0, 0.4, q.shape)))
    goal[::5] *= -1.0  # the other sign of the same pose: DQ Robotics' error does not identify them
    pose, J_s = kinematics(chain, q)
    return q, np.asarray(pose), np.asarray(J_s), goal


_pose_jacobian = jax.jit(C.pose_jacobian)
_LAWS = {name: jax.jit(C.CONTROLLERS[name].law) for name in C.BASELINES}


def _law(name, gains, *args):
    return np.asarray(_LAWS[name](C.validate_gains(name, gains), *args))


# --- DQ Robotics itself ----------------------------------------------------------------------


def _dqr_panda():
    """The Panda for DQ Robotics from the shipped model's joint frames: Franka's modified DH
    parameters (math.md §9), the base frame at the model's base (no base offset, unlike DQ
    Robotics' FrankaEmikaPandaRobot with its 0.0413 m mounting offset) and the flange 0.107 m
    along z of frame 7. test_dqrobotics_panda_is_the_shipped_chain checks it."""
    pi2 = np.pi / 2
    mdh = np.array(
        [
            [0.0] * 7,  # θ offsets
            [0.333, 0, 0.316, 0, 0.384, 0, 0],  # d
            [0, 0, 0, 0.0825, -0.0825, 0, 0.088],  # a
            [0, -pi2, pi2, pi2, -pi2, pi2, pi2],  # α
            [0.0] * 7,  # revolute joints
        ]
    )
    robot = DQ_SerialManipulatorMDH(mdh)
    robot.set_effector(dqrobotics.DQ([1, 0, 0, 0, 0, 0, 0, 0.5 * 0.107]))
    return robot


def _dqr_controller(robot, cls, gains):
    c = cls(robot)
    c.set_control_objective(ControlObjective.Pose)
    c.set_gain(float(gains["k"]))
    c.set_damping(float(gains["dqr_damping"]))
    if "singular_region_size" in gains:
        c.set_singular_region_size(float(gains["singular_region_size"]))
        c.set_maximum_numerical_filtered_damping(float(gains["max_filtered_damping"]))
    return c


@needs_dqrobotics
def test_dqrobotics_panda_is_the_shipped_chain(chain):
    """Same pose (the same sign, not only the same pose) and the same pose Jacobian."""
    robot = _dqr_panda()
    q, pose, J_s, _ = _cases(seed=1)
    J_x = np.asarray(_pose_jacobian(pose, J_s))
    for i in range(len(q)):
        np.testing.assert_allclose(dqrobotics.vec8(robot.fkm(q[i])), pose[i], atol=1e-13)
        np.testing.assert_allclose(robot.pose_jacobian(q[i]), J_x[i], atol=1e-13)


DQR_POSE = [
    {"k": 1.7, "dqr_damping": 0.0},  # DQ Robotics' pinv (SVD, MATLAB's tolerance)
    {"k": 0.5, "dqr_damping": 0.05},  # (JᵀJ + λ²I)⁻¹ Jᵀ
    {"k": 2.0, "dqr_damping": 0.01},
]
DQR_FILTERED = [
    C.CONTROLLERS["dqr_pose_filtered"].default_gains,  # DQ Robotics' example values
    {"k": 1.7, "dqr_damping": 0.02, "singular_region_size": 0.05, "max_filtered_damping": 0.1},
    # ε above every singular value: every direction filtered
    {"k": 1.0, "dqr_damping": 0.05, "singular_region_size": 5.0, "max_filtered_damping": 0.3},
    # λ_max = 0: the plain controller
    {"k": 1.0, "dqr_damping": 0.0, "singular_region_size": 0.05, "max_filtered_damping": 0.0},
]


@needs_dqrobotics
@pytest.mark.parametrize(
    "name, gains",
    [("dqr_pose", g) for g in DQR_POSE] + [("dqr_pose_filtered", g) for g in DQR_FILTERED],
)
def test_one_step_equals_dq_robotics(chain, name, gains):
    """One control step equals compute_setpoint_control_signal(q, vec8(x_d)) of DQ Robotics'
    controller configured the same way, to 1e-10 (float64)."""
    robot = _dqr_panda()
    cls = DQ_PseudoinverseController if name == "dqr_pose" else (
        DQ_NumericalFilteredPseudoinverseController
    )  # fmt: skip
    q, pose, J_s, goal = _cases()
    ours = _law(name, gains, pose, goal, J_s)
    theirs = np.stack(
        [
            _dqr_controller(robot, cls, gains).compute_setpoint_control_signal(q[i], goal[i])
            for i in range(len(q))
        ]
    )
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-10)
    assert np.abs(theirs).max() > 0.1  # not a comparison of zeros


@needs_dqrobotics
def test_closed_loop_step_equals_dq_robotics(chain):
    """Through the rollout (ideal plant, one step, both baselines in one program, rows
    interleaved): the joint velocities the loop sent are DQ Robotics' control signal."""
    robot = _dqr_panda()
    q, _, _, goal = _cases(n=12, seed=2)
    laws = ("dqr_pose", "dqr_pose_filtered")
    index = np.arange(len(q)) % 2
    gains = {"k": 1.3, "dqr_damping": 0.02, "singular_region_size": 0.05}
    dt = 0.01
    out = loop.rollout(
        chain, laws, gains, q, goal, plant="ideal", steps=1, dt=dt, controller_index=index
    )
    q1 = np.stack([np.asarray(out.metrics[f"final_q_{i + 1}"]) for i in range(7)], -1)
    q_dot = (q1 - q) / dt
    full = {**C.CONTROLLERS["dqr_pose_filtered"].default_gains, **gains}
    for i in range(len(q)):
        cls = [DQ_PseudoinverseController, DQ_NumericalFilteredPseudoinverseController][index[i]]
        g = full if index[i] == 1 else {"k": 1.3, "dqr_damping": 0.02}
        u = _dqr_controller(robot, cls, g).compute_setpoint_control_signal(q[i], goal[i])
        np.testing.assert_allclose(q_dot[i], u, rtol=0, atol=1e-10)


# --- numpy references of DQ Robotics' formulas (run without dqrobotics too) -----------------


def _reference(J, e, gains, filtered):
    """DQ Robotics' formulas in numpy (src/robot_control/DQ_PseudoinverseController.cpp,
    DQ_NumericalFilteredPseudoInverseController.cpp): SVD, MATLAB's rank tolerance."""
    k, lam = gains["k"], gains["dqr_damping"]
    b = -k * e
    U, S, Vt = np.linalg.svd(J)  # full U (8×8)
    tol = max(J.shape) * S[0] * np.finfo(float).eps
    rank = int((S > tol).sum())
    eps, lmax = gains.get("singular_region_size", 0.0), gains.get("max_filtered_damping", 0.0)
    if filtered and eps > 0 and lmax > 0 and rank < min(J.shape):
        F = sum(
            ((1 - (S[i] / eps) ** 2) * lmax**2) * np.outer(U[:, i], U[:, i])
            for i in range(rank)
            if S[i] < eps
        )
        if not np.isscalar(F):
            return J.T @ np.linalg.solve(J @ J.T + lam**2 * np.eye(8) + F, b)
    if lam == 0:
        return np.linalg.pinv(J, rcond=max(J.shape) * np.finfo(float).eps) @ b
    return np.linalg.solve(J.T @ J + lam**2 * np.eye(J.shape[1]), J.T @ b)


@pytest.mark.parametrize(
    "name, gains", [("dqr_pose", DQR_POSE[1]), ("dqr_pose", DQR_POSE[0])]
    + [("dqr_pose_filtered", g) for g in DQR_FILTERED[1:3]],
)  # fmt: skip
def test_against_numpy_reference_of_the_formulas(chain, name, gains):
    q, pose, J_s, goal = _cases(seed=3)
    J_x = np.asarray(_pose_jacobian(pose, J_s))
    ours = _law(name, gains, pose, goal, J_s)
    for i in range(len(q)):
        want = _reference(J_x[i], pose[i] - goal[i], gains, name == "dqr_pose_filtered")
        # q̇ reaches 100 rad/s on some of these goals: 1e-10 absolute, or 1e-11 relative
        np.testing.assert_allclose(ours[i], want, rtol=1e-11, atol=1e-10)


def test_pose_jacobian_is_the_derivative_of_vec8(chain):
    q, pose, J_s, _ = _cases(seed=4)
    h = 1e-5
    fd = np.stack(
        [
            (
                np.asarray(forward_kinematics(chain, q + h * e))
                - forward_kinematics(chain, q - h * e)
            )
            / (2 * h)
            for e in np.eye(7)
        ],
        axis=-1,
    )
    np.testing.assert_allclose(_pose_jacobian(pose, J_s), fd, atol=1e-9)


def test_filtered_differs_from_plain_only_inside_the_singular_region(chain):
    """ε below every singular value: the filtered controller is the plain one (same λ)."""
    _, pose, J_s, goal = _cases(seed=5)
    g = {"k": 1.0, "dqr_damping": 0.01}
    plain = _law("dqr_pose", g, pose, goal, J_s)
    f = "dqr_pose_filtered"
    outside = _law(
        f, {**g, "singular_region_size": 1e-3, "max_filtered_damping": 0.5}, pose, goal, J_s
    )
    inside = _law(
        f, {**g, "singular_region_size": 10.0, "max_filtered_damping": 0.5}, pose, goal, J_s
    )
    np.testing.assert_allclose(outside, plain, atol=1e-12)
    assert np.abs(np.asarray(inside) - np.asarray(plain)).max() > 1e-3


# --- the ScLERP tracker --------------------------------------------------------------------


def test_min_jerk_profile():
    T = 2.0
    t = jnp.linspace(-0.5, 3.0, 36)
    s, s_dot = C.min_jerk(t, T)
    assert float(s[0]) == 0.0 and float(s[-1]) == 1.0
    np.testing.assert_allclose(C.min_jerk(jnp.asarray(1.0), T)[0], 0.5, atol=1e-15)
    grad = jax.vmap(jax.grad(lambda x: C.min_jerk(x, T)[0]))(t)
    np.testing.assert_allclose(s_dot, jnp.where(t < 0, 0.0, grad), atol=1e-12)
    s0, v0 = C.min_jerk(t, 0.0)  # T = 0: at the goal at once
    assert np.all(np.asarray(s0) == 1.0) and np.all(np.asarray(v0) == 0.0)


def test_sclerp_track_on_its_reference_is_the_feed_forward(chain):
    """At the reference pose the feedback vanishes: the twist is ṡ · 2 ln(q̂_d ∘ q̂_0*); with
    ``ref_duration = 0`` the law is the proportional law."""
    _, start, _, goal = _cases(seed=6)
    goal = np.asarray(dq.shortest(goal))
    gains = {"k_r": 1.5, "k_t": 0.7, "ref_duration": 2.0}
    t = np.linspace(0.0, 2.5, len(goal))
    s, s_dot = C.min_jerk(jnp.asarray(t), 2.0)
    ref = jax.jit(dq.sclerp)(start, goal, s)
    xi = _law("sclerp_track", gains, ref, goal, start, t)
    screw = jax.jit(lambda g, p: dq.log(dq.error(g, p)))(goal, start)
    np.testing.assert_allclose(xi, np.asarray(s_dot)[:, None] * screw, atol=1e-12)
    prop = jax.jit(C.proportional)({"k_r": 1.5, "k_t": 0.7}, start, goal)
    zero = _law("sclerp_track", {**gains, "ref_duration": 0.0}, start, goal, start, t)
    np.testing.assert_allclose(zero, prop, atol=1e-14)


def test_sclerp_track_follows_the_screw_and_arrives_on_time(chain):
    """Ideal plant, one program: rows 0–3 go to their goal (a sequence of the goal twice), rows
    4–7 to the goal and then on to a second goal. The flange follows the ScLERP path (the screw
    reference; the Euler step's error, held to O(dt/k) by the feedback) and arrives by
    ``ref_duration`` T; the second leg's reference starts at the switch, so it takes about T
    again."""
    q, _, _, goal = _cases(n=4, seed=7)
    goal = np.asarray(dq.shortest(goal))
    q2 = q + np.random.default_rng(9).normal(0.0, 0.4, q.shape)
    goal2 = np.asarray(forward_kinematics(chain, q2))
    seq = np.concatenate(
        [np.stack([goal, goal], axis=1), np.stack([goal, goal2], axis=1)], axis=0
    )  # fmt: skip
    T, dt = 1.0, 0.002
    out = loop.rollout(
        chain, "sclerp_track", {"ref_duration": T, "k_r": 10.0, "k_t": 10.0},
        np.concatenate([q, q]), seq, plant="ideal", dt=dt, steps=int(2.5 * T / dt),
        goal_tolerance=1e-4,  # switch once there (tighter than the 1 mm / 1 mrad tolerance)
    )  # fmt: skip
    m = {k: np.asarray(v) for k, v in out.metrics.items()}
    assert m["converged"].all() and (m["goal_index"] == 1).all()
    there = slice(0, 4)
    assert (m["t_converge"][there] <= T).all()
    assert m["max_dev_screw"][there].max() < 0.5e-3  # m
    assert m["final_pos_err"].max() < 1e-5
    # the switch comes near T, the second leg's reference takes T from there
    assert (m["t_converge"][4:] > 1.6 * T).all() and (m["t_converge"][4:] < 2.0 * T).all()


# --- the registry, the sweep and gradients --------------------------------------------------


def test_registry_metadata_and_groups():
    assert C.BASELINES == ("dqr_pose", "dqr_pose_filtered", "sclerp_track")
    assert set(C.PAPER_CONTROLLERS) | set(C.BASELINES) == set(C.CONTROLLERS)
    assert C.CONTROLLERS["dqr_pose"].jacobian == "pose"
    assert C.CONTROLLERS["dqr_pose"].context == ("jacobian",)
    assert C.CONTROLLERS["sclerp_track"].jacobian == "spatial"
    assert C.CONTROLLERS["sclerp_track"].context == ("start",)
    cfg = _config.from_mapping({"controllers": "proportional,baselines"})
    assert cfg.controllers == ("proportional", *C.BASELINES)
    assert _config.from_mapping({"controllers": "all"}).controllers == C.PAPER_CONTROLLERS
    assert _config.SweepConfig().controllers == C.PAPER_CONTROLLERS


def test_gradients_of_the_baselines(chain):
    """Gradients of the DQ Robotics laws with respect to the gains and the configuration (through
    the kinematics) match central differences: tuning and jax.grad of a rollout reach them."""
    q, _, _, goal = _cases(n=2, seed=8)
    gains = {"k": 1.5, "dqr_damping": 0.02, "singular_region_size": 0.05}

    def f(k, lam, x):
        pose, J_s = kinematics(chain, x)
        g = C.validate_gains("dqr_pose_filtered", {**gains, "k": k, "dqr_damping": lam})
        q_dot = C.dqr_pose_filtered(g, pose, goal, J_s)
        return jnp.sum(jnp.sin(q_dot))

    args = (jnp.float64(1.5), jnp.float64(0.02), jnp.asarray(q))
    value_and_grad = jax.jit(jax.value_and_grad(f, argnums=(0, 1, 2)))
    _, grads = value_and_grad(*args)
    h = 1e-6
    dq_ = np.zeros(q.shape)
    dq_[0, 3] = h
    for i, (delta, g) in enumerate([(h, grads[0]), (h, grads[1]), (dq_, grads[2][0, 3])]):
        plus = [a + delta if j == i else a for j, a in enumerate(args)]
        minus = [a - delta if j == i else a for j, a in enumerate(args)]
        fd = (value_and_grad(*plus)[0] - value_and_grad(*minus)[0]) / (2 * h)
        assert np.isfinite(g)
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8)
