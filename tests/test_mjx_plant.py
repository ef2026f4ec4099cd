"""The ``"mjx"`` plant (``dqjax.mjx_plant``): the MJCF's dynamics leave the kinematics unchanged,
the MJX steps match ``mujoco.mj_step`` in C, gravity compensation holds the arm, torques stay
within their limits, and a rollout through the closed loop converges.

MJX on CPU compiles slowly (tens of seconds), so every closed-loop test reads from ONE compiled
rollout (module fixture): a float32 batch of five rows, 1 s at ``dt = 1 ms``, recorded at every
step. Four rows run a test law (:data:`SINE`, ``jacobian="pose"``) whose joint-velocity command is
a known function of time, sent unchanged through the loop to the plant, so MuJoCo C can replay it;
the fifth runs the proportional law to an easy goal.
"""

import re

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import dqjax
from dqjax import dq
from dqjax.controllers import Controller
from dqjax.kinematics import chain_from_mujoco, forward_kinematics, panda, panda_mjcf_path
from dqjax.mjx_plant import DEFAULT_KV, dynamics_model, mjx_plant, torque_limits
from dqjax.plants import get_plant

pytestmark = pytest.mark.slow

DT = 1e-3  # the physics at 1 kHz (one substep per control step)
STEPS = 1000  # 1 s
READY = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
# arm stretched forward (joint 2 at 1 rad, elbow nearly straight): ≈ 44 N·m of gravity on joint 2
STRETCHED = np.array([0.0, 1.0, 0.0, -0.2, 0.0, 1.4, 0.0])
FREQ = np.array([0.5, 0.7, 0.9, 1.1, 1.3, 1.5, 1.7])  # Hz, per joint
# float32 against float64 C over 1000 steps: rounding of ~1e-7 rad per step, amplified by the
# servo's feedback; measured 1.1e-7 rad, bound with a margin of ~100
Q_TOL = 2e-5
HOLD_TOL = 1e-5  # rad over 1 s at zero command (float32 rounding of the bias cancellation)


def _sine_law(gains, pose, goal, start, t):
    """``q̇_i(t) = a sin(2π s f_i t)`` (``a = k_r`` rad/s, ``s = k_t``): a command independent of
    the state, for replaying the plant's input in MuJoCo C."""
    a, s = gains["k_r"], gains["k_t"]
    phase = 2 * jnp.pi * s[..., None] * jnp.asarray(FREQ, t.dtype) * t[..., None]
    return a[..., None] * jnp.sin(phase)


SINE = Controller(
    name="sine_test",
    law=_sine_law,
    jacobian="pose",
    default_gains={"k_r": 0.0, "k_t": 1.0},
    gain_names=("k_r", "k_t"),
    doc="test: a joint-velocity command that is a function of time only",
    context=("start",),
)

# rows: (law index, amplitude k_r [rad/s], frequency scale k_t, q0)
ROWS = [
    (0, 0.5, 1.0, READY),  # a slow sine
    (0, 1.0, 2.0, READY + 0.2),  # a faster one
    (0, 0.0, 1.0, STRETCHED),  # zero command: gravity compensation must hold the arm
    (0, 2.0, 12.0, READY),  # fast and large: the wrist torques saturate
    (1, 10.0, 10.0, READY),  # proportional law, easy goal (a few cm and 0.1 rad)
]


def _command(a, s, k):
    """The sine law's command at step ``k`` (float64)."""
    return a * np.sin(2 * np.pi * s * FREQ * (k * DT))


@pytest.fixture(scope="module")
def chain():
    return panda()


@pytest.fixture(scope="module")
def run(chain):
    dtype = jnp.float32
    q0 = np.stack([r[3] for r in ROWS])
    goal = np.array(forward_kinematics(chain, jnp.asarray(q0, jnp.float64)))
    # the proportional row's goal: the ready pose moved by (3, -2, 2) cm and turned by 0.1 rad
    # about the base y axis
    r_turn = jnp.asarray([np.cos(0.05), 0.0, np.sin(0.05), 0.0])
    r_goal = dq.rotation(dq.multiply(dq.from_translation_rotation(jnp.zeros(3), r_turn), goal[4]))
    t_goal = dq.translation(goal[4]) + jnp.asarray([0.03, -0.02, 0.02])
    moved = dq.from_translation_rotation(t_goal, r_goal)
    goal[4] = np.asarray(moved)
    out = dqjax.rollout(
        chain,
        (SINE, "proportional"),
        {
            "k_r": jnp.asarray([r[1] for r in ROWS], dtype),
            "k_t": jnp.asarray([r[2] for r in ROWS], dtype),
        },
        jnp.asarray(q0, dtype),
        jnp.asarray(goal, dtype),
        controller_index=np.asarray([r[0] for r in ROWS]),
        plant="mjx",
        dt=DT,
        steps=STEPS,
        record_every=1,
        normalize_goal=True,
    )
    return {k: np.asarray(v) for k, v in out.metrics.items()}, np.asarray(out.q)


def _replay_c(chain, row: int):
    """MuJoCo C (float64) stepping the plant's model with the sine row's commands: the same
    servo law, ``mj_forward`` for ``qfrc_bias`` then ``mj_step``. Returns ``q (STEPS + 1, 7)``
    and the torques applied ``(STEPS, 7)``."""
    _, a, s, q0 = ROWS[row]
    model = dynamics_model(chain)
    model.opt.timestep = DT
    lo, hi = torque_limits(chain)
    data = mujoco.MjData(model)
    data.qpos[:] = q0
    qs, taus = [q0.copy()], []
    for k in range(STEPS):
        mujoco.mj_forward(model, data)
        tau = np.clip(data.qfrc_bias + DEFAULT_KV * (_command(a, s, k) - data.qvel), lo, hi)
        data.ctrl[:] = tau
        mujoco.mj_step(model, data)
        qs.append(data.qpos.copy())
        taus.append(tau)
    return np.asarray(qs), np.asarray(taus)


def _kinematics_only_xml() -> str:
    """The shipped MJCF without what the dynamics added (inertials, armature and damping,
    motors): the kinematics-only model as it was before them."""
    xml = open(panda_mjcf_path()).read()
    xml = re.sub(r"\s*<inertial [^>]*/>", "", xml)
    xml = re.sub(r"\s*<actuator>.*?</actuator>", "", xml, flags=re.S)
    return xml.replace('armature="0.1" damping="1"', 'damping="0"')


def test_dynamics_leave_the_kinematics_unchanged(chain):
    old = mujoco.MjModel.from_xml_string(_kinematics_only_xml())
    new = chain.mj_model
    assert old.nu == 0 and new.nu == 7
    assert np.allclose(new.body_mass[1:], [4.970684, 0.646926, 3.228604, 3.587895, 1.225946,
                                           1.666555, 0.735522])  # fmt: skip
    old_chain = chain_from_mujoco(old, site="flange")
    np.testing.assert_array_equal(old_chain.screws, chain.screws)
    np.testing.assert_array_equal(old_chain.home, chain.home)
    for name in ("lower", "upper", "velocity_limit", "acceleration_limit", "jerk_limit"):
        np.testing.assert_array_equal(getattr(old_chain, name), getattr(chain, name))
    rng = np.random.default_rng(3)
    d_old, d_new = mujoco.MjData(old), mujoco.MjData(new)
    for q in rng.uniform(chain.lower, chain.upper, (20, 7)):
        d_old.qpos[:] = d_new.qpos[:] = q
        mujoco.mj_kinematics(old, d_old)
        mujoco.mj_kinematics(new, d_new)
        np.testing.assert_array_equal(d_old.xpos, d_new.xpos)
        np.testing.assert_array_equal(d_old.xquat, d_new.xquat)
        np.testing.assert_array_equal(d_old.site_xpos, d_new.site_xpos)


def test_model_and_options(chain):
    lo, hi = torque_limits(chain)
    np.testing.assert_array_equal(hi, [87, 87, 87, 87, 12, 12, 12])
    np.testing.assert_array_equal(lo, -hi)
    m = dynamics_model(chain)
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    assert m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_LIMIT
    assert not chain.mj_model.opt.disableflags  # the chain's own model is unchanged
    np.testing.assert_array_equal(m.dof_armature, 0.1)
    np.testing.assert_array_equal(m.dof_damping, 1.0)
    plant = get_plant("mjx", chain)
    assert plant.params == {"kv": DEFAULT_KV}
    assert plant == get_plant("mjx", chain) and plant != get_plant("mjx", chain, substeps=2)
    from dqjax.config import SweepConfig

    assert SweepConfig().kv == DEFAULT_KV
    for bad in ({"kv": 0.0}, {"kv": float("nan")}, {"substeps": 0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            mjx_plant(chain, **bad)


def test_matches_mujoco_c(chain, run):
    metrics, q = run
    for row in (0, 1, 3):
        q_c, _ = _replay_c(chain, row)
        err = np.abs(q[row] - q_c).max()
        assert err < Q_TOL, (row, err)
        assert np.abs(q_c[-1] - q_c[0]).max() > 0.05  # the arm did move
        assert metrics["joint_limit_hits"][row] == 0  # (the C replay has no position limits)


def test_gravity_compensation_holds_still(run):
    metrics, q = run
    drift = np.abs(q[2] - STRETCHED).max()
    assert drift < HOLD_TOL, drift
    assert metrics["peak_torque_2"][2] > 30  # it did hold against gravity
    assert metrics["torque_saturated"][2] == 0


def test_torques_within_limits(chain, run):
    metrics, _ = run
    _, hi = torque_limits(chain)
    peak = np.stack([metrics[f"peak_torque_{i + 1}"] for i in range(7)], axis=-1)
    assert np.all(peak <= hi.astype(np.float32))
    assert metrics["torque_saturated"][3] > 0  # the fast row asked for more than the wrist has
    assert metrics["peak_torque_ratio"][3] == 1.0
    assert np.all(metrics["peak_torque_ratio"] <= 1.0)
    # the C replay of the saturating row: its torques are within the limits too, and the same peak
    _, taus = _replay_c(chain, 3)
    np.testing.assert_allclose(np.abs(taus).max(axis=0), peak[3], rtol=1e-4, atol=1e-3)


def test_rollout_converges_on_an_easy_goal(run):
    metrics, _ = run
    for name, v in metrics.items():
        assert np.all(np.isfinite(v)), name
    assert not metrics["diverged"].any()
    assert metrics["converged"][4], (metrics["final_pos_err"][4], metrics["final_rot_err"][4])
    assert metrics["t_converge"][4] < 0.9
    # near its screw: 2.5 mm at this gain (the servo lag bends the path; on the ideal plant < 0.1)
    assert metrics["max_dev_screw"][4] < 5e-3


def test_cli_parses_plant_mjx():
    from dqjax import cli
    from dqjax.sweep import plant_options_of

    args = cli.build_parser().parse_args(["sweep", "--plant", "mjx", "--kv", "50"])
    cfg = cli._sweep_config(args)
    assert cfg.plant == "mjx" and cfg.kv == 50
    assert plant_options_of(cfg) == {"kv": 50}
