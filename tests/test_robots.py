"""The shipped arms (``dqjax.robot``: ``panda``, ``kuka_lw4``, ``barrett_wam``): their kinematics
against DQ Robotics' models (``dqrobotics``, a test-only dependency; those tests are skipped
without it) and against MuJoCo's C functions on the shipped MJCF files, their limits against the
published values, the registry (``dqjax.robot``, ``SweepConfig.robot``, ``dqjax sweep --robot``),
and trials on each of them."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_kinematics import assert_same_pose, mj_reference

import dqjax
from dqjax import cli, config, dq, plants, results, sweep, trials
from dqjax import controllers as C
from dqjax.errors import InputError, InputTypeError
from dqjax.kinematics import ROBOTS, kinematics, mjcf_path, robot, spatial_to_geometric

try:
    import dqrobotics
    from dqrobotics.robots import BarrettWamArmRobot, KukaLw4Robot
except ImportError:  # pragma: no cover - depends on the machine
    dqrobotics = None

needs_dqrobotics = pytest.mark.skipif(
    dqrobotics is None,
    reason="dqrobotics is not installed (test-only dependency: pip install -e '.[test]')",
)

NEW_ARMS = ("kuka_lw4", "barrett_wam")

# The published limits, typed in independently of the MJCF files (rad, rad/s; inf: none published).
# KUKA LWR 4+ specification, axis data A1-A7: ±170/±120° alternating; 110 110 128 128 204 184
# 184°/s.
# Barrett WAM Arm User's Guide, joint ranges of the 7-DoF arm; no joint speed limits published.
PUBLISHED = {
    "kuka_lw4": dict(
        upper=np.deg2rad([170, 120, 170, 120, 170, 120, 170]),
        lower=-np.deg2rad([170, 120, 170, 120, 170, 120, 170]),
        velocity=np.deg2rad([110, 110, 128, 128, 204, 184, 184]),
    ),
    "barrett_wam": dict(
        lower=np.array([-2.6, -2.0, -2.8, -0.9, -4.76, -1.6, -3.0]),
        upper=np.array([2.6, 2.0, 2.8, 3.1, 1.24, 1.6, 3.0]),
        velocity=np.full(7, np.inf),
    ),
}
KUKA_FLANGE = 0.078  # m along z_7: KUKA's flange offset (DQ Robotics' KukaLw4Robot has none)


def _dqr(name):
    """DQ Robotics' model of the arm, aligned with the shipped MJCF: the MJCF world frame is DQ
    Robotics' reference frame (both models' base frame is the identity: asserted below), the
    joint angles are the DH angles θ_i (every DH offset is 0 in both: q = 0 is the DH zero), and
    the site ``flange`` is DH frame 7 times DQ Robotics' effector — the identity for the WAM (its
    d_7 = 0.0609 m is the tool plate), a translation of 0.078 m along z_7 for the KUKA, set here
    (DQ Robotics' KukaLw4Robot ends at the wrist centre)."""
    model = {"kuka_lw4": KukaLw4Robot, "barrett_wam": BarrettWamArmRobot}[name].kinematics()
    for frame in (model.get_reference_frame(), model.get_base_frame(), model.get_effector()):
        np.testing.assert_array_equal(dqrobotics.vec8(frame), [1, 0, 0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(model.get_thetas(), np.zeros(7))
    if name == "kuka_lw4":
        model.set_effector(dqrobotics.DQ([1, 0, 0, 0, 0, 0, 0, 0.5 * KUKA_FLANGE]))
    return model


def _configs(chain, n=48, seed=0):
    """``n`` configurations within the limits and 16 anywhere in [−2π, 2π] (float64)."""
    rng = np.random.default_rng(seed)
    inside = rng.uniform(chain.lower, chain.upper, (n, chain.n_joints))
    anywhere = rng.uniform(-2 * np.pi, 2 * np.pi, (16, chain.n_joints))
    return np.concatenate([inside, anywhere, np.zeros((1, chain.n_joints))])


@needs_dqrobotics
@pytest.mark.parametrize("name", NEW_ARMS)
def test_kinematics_equal_dq_robotics(name):
    """Flange pose (as a pose: q̂ and −q̂ are equal) and pose Jacobian ∂vec8(x̂)/∂q of the "dq"
    backend in float64 against DQ Robotics' ``fkm`` and ``pose_jacobian``, to 1e-12."""
    chain, model = robot(name), _dqr(name)
    q = _configs(chain)
    pose, J_s = kinematics(chain, jnp.asarray(q, jnp.float64))
    J_x = np.asarray(jax.jit(C.pose_jacobian)(pose, J_s))
    pose = np.asarray(pose)
    for i in range(len(q)):
        x, J = dqrobotics.vec8(model.fkm(q[i])), np.asarray(model.pose_jacobian(q[i]))
        sign = 1.0 if np.dot(x, pose[i]) >= 0 else -1.0  # −x̂ is the same pose; J flips with it
        np.testing.assert_allclose(sign * x, pose[i], atol=1e-12, rtol=0)
        np.testing.assert_allclose(sign * J, J_x[i], atol=1e-12, rtol=0)


@pytest.mark.parametrize("name", NEW_ARMS)
def test_kinematics_equal_mujoco(name):
    """Pose and both Jacobians of the "dq" backend (float64) against MuJoCo's C functions on the
    shipped MJCF file (``mj_kinematics``, ``mj_jac`` at the base origin, ``mj_jacSite``). (The
    public ``spatial_jacobian`` / ``geometric_jacobian`` are the same kernel, tested on the Panda
    in test_kinematics.py.)"""
    chain = robot(name)
    q = _configs(chain)  # the configurations (shapes) of the test above: one compiled program
    T, J_s_ref, J_g_ref = mj_reference(chain, q)
    pose, J_s = kinematics(chain, jnp.asarray(q, jnp.float64))
    assert_same_pose(pose, T, 1e-12)
    np.testing.assert_allclose(J_s, J_s_ref, atol=1e-12, rtol=0)
    J_g = spatial_to_geometric(J_s, dq.translation(pose))
    np.testing.assert_allclose(J_g, J_g_ref, atol=1e-12, rtol=0)


@pytest.mark.parametrize("name", NEW_ARMS)
def test_limits_as_published(name):
    chain, ref = robot(name), PUBLISHED[name]
    assert chain.n_joints == 7 and chain.site == "flange"
    np.testing.assert_allclose(chain.lower, ref["lower"], rtol=0, atol=1e-15)
    np.testing.assert_allclose(chain.upper, ref["upper"], rtol=0, atol=1e-15)
    np.testing.assert_allclose(chain.velocity_limit, ref["velocity"], rtol=0, atol=1e-15)
    # neither maker publishes joint acceleration or jerk limits
    assert np.all(np.isinf(chain.acceleration_limit)) and np.all(np.isinf(chain.jerk_limit))


def test_registry():
    assert tuple(ROBOTS) == ("panda", "kuka_lw4", "barrett_wam")
    assert dqjax.robot is robot
    for name in ROBOTS:
        assert robot(name) is robot(name)  # cached
        assert mjcf_path(name).endswith(f"{name}.xml")
    assert robot() is robot("panda") is dqjax.panda()
    with pytest.raises(InputError, match="unknown robot 'ur5'.*panda, kuka_lw4, barrett_wam"):
        robot("ur5")
    with pytest.raises(InputTypeError, match="must be a str"):
        robot(7)


def test_sweep_robot_by_name_or_mjcf(tmp_path):
    """``dqjax sweep --robot NAME`` reads the registry; an MJCF path is still accepted; an unknown
    name is a one-line configuration error naming the shipped arms."""
    args = cli.build_parser().parse_args(["sweep", "--robot", "kuka_lw4", "--out", str(tmp_path)])
    cfg = cli._sweep_config(args)
    assert cfg.robot == "kuka_lw4"
    assert sweep.robot_chain(cfg) is robot("kuka_lw4")
    by_path = sweep.robot_chain(config.SweepConfig(robot=mjcf_path("barrett_wam")))
    np.testing.assert_array_equal(by_path.screws, robot("barrett_wam").screws)
    with pytest.raises(config.ConfigError, match="barrett_wam.xml.*site 'tool'.*flange"):
        sweep.robot_chain(config.SweepConfig(robot="barrett_wam", site="tool"))
    with pytest.raises(config.ConfigError, match="panda, kuka_lw4, barrett_wam"):
        sweep.robot_chain(config.SweepConfig(robot="ur5"))


@pytest.mark.parametrize("name", NEW_ARMS)
def test_panda_plant_without_acceleration_limits(name):
    """The ``"panda"`` plant on an arm with speed limits only (KUKA) scales the command to them
    within one step; with none (WAM) it passes the command on; without acceleration limits it
    does not brake before a position limit, and the hard stop keeps the joints within them."""
    chain = robot(name)
    plant = plants.get_plant("panda", chain)
    cmd = jnp.asarray([[5.0, -5.0, 5.0, -5.0, 5.0, -5.0, 5.0]], jnp.float64)
    step = jax.jit(plant.step)
    state, _ = step(plant.params, plant.init(jnp.zeros((1, 7), jnp.float64)), cmd, 1e-3)
    v, vmax = np.asarray(state.v_cmd[0]), np.asarray(chain.velocity_limit)
    if np.all(np.isinf(vmax)):
        np.testing.assert_array_equal(v, cmd[0])
    else:
        np.testing.assert_allclose(v / cmd[0], np.full(7, vmax.min() / 5.0), rtol=1e-12)
    # from 1 mrad below the upper limits: the joints driven upwards are stopped at them
    q0 = jnp.asarray(chain.upper - 1e-3, jnp.float64)[None]
    state, info = step(plant.params, plant.init(q0), cmd, 1e-3)
    np.testing.assert_array_equal(np.asarray(info["limit_hit"][0]), np.asarray(cmd[0]) > 0)
    q = np.asarray(state.q[0])
    assert np.all((q >= chain.lower) & (q <= chain.upper))


def test_evaluate_on_kuka():
    """A tiny evaluation (8 trials, 0.5 s, the default ``"panda"`` plant) on the KUKA LWR 4
    finishes with finite metrics and known failure causes (the evaluator, descriptors and failure
    causes included; test_rollout_on_wam runs the closed loop alone on the other new arm: each
    arm's compiled loop costs ~12 s of CPU, the evaluator's extra programs ~8 s more)."""
    chain = robot("kuka_lw4")
    tr = trials.configuration_goals(chain, jax.random.PRNGKey(0), 8, dtype="float32")
    res = results.evaluate(
        chain, tr, controllers=("proportional",), gains={"k_r": 2.0, "k_t": 2.0}, steps=485
    )
    table = res.table
    assert len(table) == 8
    for col in ("max_dev_screw", "max_dev_line", "joint_travel", "peak_omega", "peak_v"):
        assert np.all(np.isfinite(table[col])), col
    assert set(table["failure"]) <= set(results.FAILURES)
    assert not table["diverged"].any()
    assert np.isfinite(res.summary["joint_travel_median"]).all()


def test_rollout_on_wam():
    """The closed loop (8 trials, 0.5 s, the default ``"panda"`` plant) on the Barrett WAM:
    finite metrics, the joints within their limits at the end."""
    chain = robot("barrett_wam")
    tr = trials.configuration_goals(chain, jax.random.PRNGKey(0), 8, dtype="float32")
    out = dqjax.rollout(chain, "proportional", {"k_r": 2.0, "k_t": 2.0}, tr.q0, tr.goal, steps=485)
    m = {k: np.asarray(v) for k, v in out.metrics.items()}
    for name in ("max_dev_screw", "max_dev_line", "joint_travel", "peak_omega", "final_err_norm"):
        assert np.all(np.isfinite(m[name])), name
    assert not m["diverged"].any()
    q = np.stack([m[f"final_q_{i + 1}"] for i in range(7)], axis=-1)
    assert np.all((q >= chain.lower - 1e-6) & (q <= chain.upper + 1e-6))
    # 0.5 s at k = 2 removes 1 − e^(−1) of the error screw (math.md §4): it shrank on every trial
    start = dq.log(dq.error(tr.goal, dqjax.forward_kinematics(chain, tr.q0)))
    assert np.all(m["final_err_norm"] < np.linalg.norm(np.asarray(start), axis=-1))
