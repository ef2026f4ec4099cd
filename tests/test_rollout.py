"""Closed-loop rollouts on the Panda: reference paths, edge cases, divergence isolation, metric
accumulators against a numpy/scipy recomputation from the recorded trajectory, caching.

Compilations are the cost here, so the tests share a few runs (module fixtures) of one batch of six
trials with per-trial gains: a moderate screw, a pure translation, goal = start, a near-180°
rotation, a general configuration goal and a NaN start.
"""

from __future__ import annotations

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_metrics import np_path_metrics

from dqjax import dq
from dqjax.kinematics import forward_kinematics, panda
from dqjax.kinematics.solve import PAPER_SOLVE
from dqjax.loop import rollout as _rollout


def rollout(*args, **kw):
    """These tests are about the loop on the ideal plant with a small constant damping (the
    paper's solve, J_s and z): they pass both, unless a test names another plant or solve."""
    kw.setdefault("plant", "ideal")
    kw.setdefault("solve", PAPER_SOLVE)
    return _rollout(*args, **kw)


READY = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
DT = 1 / 970
STEPS = 2000
K = 5.0  # 1/s: the tolerance of 1 mm / 1 mrad is reached in ~1.7 s from 3 rad
DAMPING = 1e-6  # small: the damping z = 1e-3 alone moves the path off the screw by ~1 mm
# the module of the compiled rollout (dqjax.rollout is the function dqjax.loop.rollout)
rollout_mod = importlib.import_module("dqjax.loop.rollout")


def _compiled() -> int:
    """Programs the rollout has compiled so far (its jit cache size)."""
    return rollout_mod._core_jit._cache_size()


NAMES = ["screw", "translation", "goal_is_start", "near_pi", "configuration", "nan_start"]


@pytest.fixture(scope="module")
def chain():
    return panda()


def make_trials(chain, dtype):
    """``q0 (6, 7)`` and ``goal (6, 8)`` of the six trials in NAMES."""
    q0 = np.tile(READY, (6, 1))
    q0[3, 6] = -0.6  # near-π rotation about the flange axis by joint 7 (stays within limits)
    q0[4] = READY + [0.3, 0.2, -0.3, 0.3, 0.2, -0.2, 0.1]
    pose0 = np.asarray(forward_kinematics(chain, jnp.asarray(q0, jnp.float64)))
    goals = np.empty((6, 8))
    goals[0] = np.asarray(
        forward_kinematics(chain, jnp.asarray(READY + [0.2, -0.3, 0.3, 0.4, -0.3, 0.3, 0.5]))
    )
    t0 = np.asarray(dq.translation(jnp.asarray(pose0[1])))
    goals[1] = np.asarray(
        dq.from_translation_rotation(
            jnp.asarray(t0 + [0.05, -0.04, 0.06]), jnp.asarray(pose0[1, :4])
        )
    )
    goals[2] = pose0[2]
    q_pi = q0[3].copy()
    q_pi[6] += 3.1
    goals[3] = np.asarray(forward_kinematics(chain, jnp.asarray(q_pi)))
    goals[4] = np.asarray(
        forward_kinematics(chain, jnp.asarray(READY - [0.4, 0.3, 0.2, -0.4, 0.3, 0.3, 0.4]))
    )
    goals[5] = goals[0]
    q0[5] = np.nan
    return jnp.asarray(q0, dtype), jnp.asarray(goals, dtype)


def run(chain, controller, q0, goal, k=K, **kw):
    gains = {"k_r": jnp.full(q0.shape[0], k, q0.dtype), "k_t": jnp.full(q0.shape[0], k, q0.dtype)}
    kw.setdefault("damping", DAMPING)
    kw.setdefault("steps", STEPS)
    return rollout(chain, controller, gains, q0, goal, dt=DT, **kw)


@pytest.fixture(scope="module")
def trials64(chain):
    return make_trials(chain, jnp.float64)


@pytest.fixture(scope="module")
def prop64(chain, trials64):
    q0, goal = trials64
    return run(chain, "proportional", q0, goal, record_every=1)


@pytest.fixture(scope="module")
def decoupled64(chain, trials64):
    q0, goal = trials64
    return run(chain, "decoupled", q0, goal, record_every=1)


def _m(r, name, i=None):
    v = np.asarray(r.metrics[name])
    return v if i is None else v[i]


def test_proportional_follows_sclerp(prop64, trials64):
    """Ideal plant, k_r = k_t: the flange stays on the screw (ScLERP) path of the initial error."""
    dev = _m(prop64, "max_dev_screw")
    assert dev[0] <= 1e-4 and dev[1] <= 1e-4, dev  # moderate rotation, pure translation
    # large rotations (near π, and the configuration goal): explicit Euler at k dt = 0.005 and
    # joint speeds up to ~15 rad/s leave the screw by a little more
    assert dev[3] <= 3e-4 and dev[4] <= 3e-4, dev
    # the recorded poses are ScLERP poses: the error screw axis of every recorded pose is the
    # initial one (ℓ_e, and θ_e m_e/θ_e, constant), checked through the algebra directly
    pose = prop64.pose[0, ::50]
    sp = dq.screw_parameters(dq.error(jnp.broadcast_to(trials64[1][0], pose.shape), pose))
    moving = np.asarray(sp.theta) > 1e-3
    l_ = np.asarray(sp.l)[moving]
    np.testing.assert_allclose(l_, np.broadcast_to(l_[0], l_.shape), atol=2e-3)
    # the straight line is not the screw path: the screw trial bows away from the line
    assert _m(prop64, "max_dev_line", 0) > 1e-3


def test_decoupled_follows_straight_line(decoupled64, prop64):
    dev = _m(decoupled64, "max_dev_line")
    # explicit Euler in joint space at k dt = 0.005 bends the line by O(dt) (a few 1e-4 m at
    # joint speeds of 2 rad/s); the proportional law's screw path bows away by millimetres
    for i in (0, 1, 4):
        assert dev[i] <= 5e-4 and dev[i] <= 1e-3 * _m(decoupled64, "path_length", i), (
            NAMES[i],
            dev,
        )
    assert dev[1] <= 1e-4  # a pure translation needs no rotation: straight to 1e-4
    assert _m(prop64, "max_dev_line", 0) > 10 * dev[0]
    # it leaves the screw path where the screw is curved
    assert _m(decoupled64, "max_dev_screw", 0) > 1e-3
    # both converge
    assert _m(decoupled64, "converged")[:5].all()


def test_edge_cases_converge_finite(prop64, decoupled64):
    for r in (prop64, decoupled64):
        for name, v in r.metrics.items():
            assert np.all(np.isfinite(np.asarray(v, float))), name
        conv = _m(r, "converged")
        assert conv[:5].all(), conv
        assert not _m(r, "diverged")[:5].any()
        assert (_m(r, "final_pos_err")[:5] <= 1e-3).all()
        assert (_m(r, "final_rot_err")[:5] <= 1e-3).all()
    # goal = start: converged at t = 0 without moving
    assert _m(prop64, "t_converge", 2) == 0.0
    assert _m(prop64, "path_length", 2) < 1e-12
    assert _m(prop64, "joint_travel", 2) < 1e-12
    assert _m(prop64, "rms_dev_line_rel", 2) == 0.0  # no path: relative deviations are 0
    # near-π rotation about the flange axis: the flange barely moves (rotation in place)
    assert _m(prop64, "path_length", 3) < 1e-3
    assert _m(prop64, "max_dev_screw", 3) < 3e-4


def test_nan_start_is_flagged_and_isolated(chain, trials64, prop64):
    assert _m(prop64, "diverged", 5)
    assert not _m(prop64, "converged", 5)
    q0, goal = trials64
    clean = run(chain, "proportional", q0.at[5].set(q0[0]), goal, record_every=1)
    assert not _m(clean, "diverged", 5)
    for name in prop64.metrics:
        a, b = _m(prop64, name)[:5], _m(clean, name)[:5]
        assert np.array_equal(a, b), name  # bit-identical


def test_accumulators_match_recorded_trajectory(prop64, decoupled64, trials64):
    """Every path metric recomputed in numpy/scipy from the full recorded trajectory."""
    _, goal = trials64
    assert prop64.t.shape == (STEPS + 1,)
    np.testing.assert_allclose(np.asarray(prop64.t[-1]), STEPS * DT, rtol=1e-12)
    for r in (prop64, decoupled64):
        for i in range(5):
            ref = np_path_metrics(r.q[i], r.pose[i], goal[i], r.t)
            for name, v in ref.items():
                got = _m(r, name, i)
                if name == "converged":
                    assert bool(got) == v, (NAMES[i], name)
                else:
                    np.testing.assert_allclose(
                        got, v, rtol=1e-8, atol=1e-10, err_msg=f"{NAMES[i]} {name}"
                    )
            # relative deviations
            if ref["path_length"] > 1e-6:
                np.testing.assert_allclose(
                    _m(r, "rms_dev_line_rel", i),
                    ref["rms_dev_line"] / ref["path_length"],
                    rtol=1e-8,
                )
        # recorded error norm is the 6-D error screw of the recorded poses
        from dqjax import metrics

        err = jax.jit(metrics.pose_errors)(r.pose[:5], goal[:5, None, :])
        np.testing.assert_allclose(np.asarray(r.error_norm[:5]), np.asarray(err.screw), atol=1e-12)


def test_peaks_match_recorded_joint_motion(prop64):
    """Joint travel is Σ|Δq| of the recorded joints; peak speeds bound the recorded motion."""
    q = np.asarray(prop64.q[:5])
    np.testing.assert_allclose(
        _m(prop64, "joint_travel")[:5], np.abs(np.diff(q, axis=1)).sum(axis=(1, 2)), rtol=1e-10
    )
    idx = [0, 1, 4]  # (the near-π trial rotates in place: its flange speed is O(dt) noise)
    p = np.asarray(dq.translation(prop64.pose[np.asarray(idx)]))
    speed = np.linalg.norm(np.diff(p, axis=1), axis=-1) / DT
    # the commanded flange speed is the realised one up to O(dt) and the damping
    np.testing.assert_allclose(_m(prop64, "peak_v")[idx], speed.max(axis=1), rtol=0.05)


def test_gain_only_rescales_time_without_lag(chain, trials64):
    """Ideal plant: the path does not depend on the gain; with a lag it does (math.md errata)."""
    q0, goal = trials64
    idx = jnp.asarray([0, 0, 0, 4, 4, 4])
    ks = jnp.asarray([5.0, 7.0, 10.0, 5.0, 7.0, 10.0])
    gains = {"k_r": ks, "k_t": ks}
    traces = _compiled()
    ideal = rollout(
        chain,
        "proportional",
        gains,
        q0[idx],
        goal[idx],
        dt=DT,
        steps=STEPS,
        damping=DAMPING,
        record_every=1,
    )
    assert _compiled() == traces  # same static configuration as prop64: no recompilation
    lag = rollout(
        chain,
        "proportional",
        gains,
        q0[idx],
        goal[idx],
        dt=DT,
        steps=STEPS,
        damping=DAMPING,
        plant="lag",
        plant_options={"tau": 0.05},
    )
    for r in (ideal, lag):
        assert _m(r, "converged").all()
    for name in ("path_length", "max_dev_line", "joint_travel"):
        a = _m(ideal, name)
        b = _m(lag, name)
        for s in (slice(0, 3), slice(3, 6)):
            spread_ideal = np.ptp(a[s]) / a[s].mean()
            spread_lag = np.ptp(b[s]) / b[s].mean()
            assert spread_ideal < 2e-3, (name, a[s])
            assert spread_lag > 10 * spread_ideal, (name, b[s], a[s])
    # with the lag the path leaves the screw, more so with a larger gain
    dev = _m(lag, "max_dev_screw")
    assert dev[2] > dev[1] > dev[0] > 1e-4
    # and a new tau value does not recompile either (a traced plant parameter)
    traces = _compiled()
    rollout(
        chain,
        "proportional",
        gains,
        q0[idx],
        goal[idx],
        dt=DT,
        steps=STEPS,
        damping=DAMPING,
        plant="lag",
        plant_options={"tau": 0.02},
    )
    assert _compiled() == traces


def test_new_gain_values_do_not_recompile(chain, trials64, prop64):
    q0, goal = trials64
    traces = _compiled()
    r = run(chain, "proportional", q0, goal, k=3.0, record_every=1, damping=1e-4)
    assert _compiled() == traces
    # the new gain did change the result (slower convergence)
    assert _m(r, "t_converge", 0) > _m(prop64, "t_converge", 0)


BOUNDED = ("bounded", "bounded_ratio", "bounded_ratio_origin")


@pytest.fixture(scope="module")
def bounded_runs(chain, trials64):
    """The three bounded laws and ``leaky`` (the proportional law given theta_mu/d_mu gains,
    which it ignores) on the first five trials, as one mixed batch (one compiled program; a row's
    numbers are those of its law alone, tests/test_controllers_as_data.py)."""
    from types import SimpleNamespace

    from dqjax.controllers import Controller, proportional

    leaky = Controller(
        name="leaky",
        law=proportional,
        jacobian="spatial",
        default_gains={"k_r": 1.0, "k_t": 1.0, "theta_mu": 0.1, "d_mu": 0.1},
        gain_names=("k_r", "k_t", "theta_mu", "d_mu"),
    )
    laws = (*BOUNDED, leaky)
    q0, goal = (jnp.tile(x[:5], (len(laws), 1)) for x in trials64)
    gains = {"k_r": 5.0, "k_t": 5.0, "theta_mu": 0.3, "d_mu": 0.05}
    r = rollout(chain, laws, gains, q0, goal, dt=DT, steps=600, damping=DAMPING,
                controller_index=np.repeat(np.arange(len(laws)), 5))  # fmt: skip
    rows = {k: np.asarray(v).reshape(len(laws), 5) for k, v in r.metrics.items()}
    names = (*BOUNDED, "leaky")
    return {
        c: SimpleNamespace(metrics={k: v[i] for k, v in rows.items()}) for i, c in enumerate(names)
    }


@pytest.mark.parametrize("controller", BOUNDED)
def test_bounded_laws_respect_bounds(bounded_runs, controller):
    theta_mu, d_mu = 0.3, 0.05
    r = bounded_runs[controller]
    assert (_m(r, "bound_violations") == 0).all()
    assert (_m(r, "peak_omega") <= theta_mu * (1 + 1e-9)).all()
    assert (_m(r, "peak_v_axial") <= d_mu * (1 + 1e-9)).all()
    # the bound is active (the test could fail): the unbounded command would exceed it
    active = np.maximum(_m(r, "peak_omega") / theta_mu, _m(r, "peak_v_axial") / d_mu)
    if controller == "bounded_ratio":  # the flange speed ‖ṗ‖ (math.md §5)
        assert (_m(r, "peak_v") <= d_mu * (1 + 1e-9)).all()
        active = np.maximum(active, _m(r, "peak_v") / d_mu)
    if controller == "bounded_ratio_origin":  # the speed of the point at the base origin
        assert (_m(r, "peak_v_origin") <= d_mu * (1 + 1e-9)).all()
        active = np.maximum(active, _m(r, "peak_v_origin") / d_mu)
    assert active[0] > 0.99


def test_bound_violations_are_counted(bounded_runs):
    """A law that ignores its bounds (the proportional law with theta_mu/d_mu gains) is caught."""
    r = bounded_runs["leaky"]
    v = _m(r, "bound_violations")
    assert v[0] > 0 and (v <= 600).all()
    assert v[2] == 0  # goal = start: no command at all
    assert _m(r, "peak_omega")[0] > 0.3


def test_float32(chain):
    q0, goal = make_trials(chain, jnp.float32)
    r = run(chain, "proportional", q0, goal)
    assert r.metrics["final_pos_err"].dtype == jnp.float32
    assert _m(r, "converged")[:5].all()
    assert _m(r, "diverged")[5] and not _m(r, "diverged")[:5].any()
    for i in (0, 1, 3, 4):
        assert _m(r, "max_dev_screw", i) <= 2e-4, (NAMES[i], _m(r, "max_dev_screw"))
    for name, v in r.metrics.items():
        assert np.all(np.isfinite(np.asarray(v, float))), name


def test_batch_shapes(chain, trials64, prop64):
    q0, goal = trials64
    # (3, 1, 2) -> the same flat batch of six: equal to the flat run
    gains = {"k_r": jnp.full((3, 1, 2), K), "k_t": jnp.full((3, 1, 2), K)}
    r = rollout(
        chain,
        "proportional",
        gains,
        q0.reshape(3, 1, 2, 7),
        goal.reshape(3, 1, 2, 8),
        dt=DT,
        steps=STEPS,
        damping=DAMPING,
        record_every=1,
    )
    assert r.metrics["path_length"].shape == (3, 1, 2)
    assert r.q.shape == (3, 1, 2, STEPS + 1, 7)
    assert r.pose.shape == (3, 1, 2, STEPS + 1, 8)
    assert r.error_norm.shape == (3, 1, 2, STEPS + 1)
    for name in prop64.metrics:
        np.testing.assert_array_equal(
            np.asarray(r.metrics[name]).reshape(6), _m(prop64, name), err_msg=name
        )
    # () and (1,): one trial, scalar gains broadcast
    r0 = rollout(
        chain,
        "proportional",
        {"k_r": K, "k_t": K},
        q0[0],
        goal[0],
        dt=DT,
        steps=200,
        damping=DAMPING,
    )
    r1 = rollout(
        chain,
        "proportional",
        {"k_r": K, "k_t": K},
        q0[:1],
        goal[:1],
        dt=DT,
        steps=200,
        damping=DAMPING,
    )
    assert r0.metrics["path_length"].shape == ()
    assert r1.metrics["path_length"].shape == (1,)
    assert r0.t is None and r0.q is None
    for name in r0.metrics:
        np.testing.assert_array_equal(np.asarray(r0.metrics[name]), np.asarray(r1.metrics[name])[0])
    # one start broadcast against a gain array of shape (2,)
    # one start and goal broadcast against gain arrays of shape (6,) (the same compiled run as
    # prop64): equal to running the start six times
    ks = jnp.full(6, K)
    r2 = rollout(
        chain,
        "proportional",
        {"k_r": ks, "k_t": ks},
        q0[0],
        goal[0],
        dt=DT,
        steps=STEPS,
        damping=DAMPING,
        record_every=1,
    )
    assert r2.metrics["path_length"].shape == (6,)
    for name in prop64.metrics:
        np.testing.assert_array_equal(
            np.asarray(r2.metrics[name]), np.full(6, _m(prop64, name, 0)), err_msg=name
        )


def test_goal_sequence(chain, trials64):
    """Goal sequences (K, 8) are visited in order; metrics refer to the last goal."""
    from dqjax import goals

    q0, goal = trials64
    pose0 = forward_kinematics(chain, q0[0])
    seq = goals.rotation_start(pose0, goal[0], 0.4)
    assert seq.shape == (2, 8)
    r = rollout(
        chain,
        "proportional",
        {"k_r": 2 * K, "k_t": 2 * K},
        q0[0],
        seq,
        dt=DT,
        steps=STEPS,
        damping=DAMPING,
        goal_tolerance=1e-2,
    )
    assert int(r.metrics["goal_index"]) == seq.shape[-2] - 1
    assert bool(r.metrics["converged"])
    np.testing.assert_allclose(float(r.metrics["final_pos_err"]), 0, atol=1e-3)


def test_geometric_jacobian_vs_kinematics(dtype):
    """The J_g the rollout uses (kinematics.spatial_to_geometric) gives ṗ = v + ω × p (numpy)."""
    from dqjax.kinematics import spatial_to_geometric

    rng = np.random.default_rng(0)
    J_s = jnp.asarray(rng.normal(size=(3, 6, 7)), dtype)
    p = jnp.asarray(rng.normal(size=(3, 3)), dtype)
    J_g = spatial_to_geometric(J_s, p)
    qd = rng.normal(size=(3, 7))
    xi = np.einsum("bij,bj->bi", np.asarray(J_s, float), qd)
    expected = xi[:, 3:] + np.cross(xi[:, :3], np.asarray(p, float))
    got = np.einsum("bij,bj->bi", np.asarray(J_g, float), qd)[:, 3:]
    np.testing.assert_allclose(got, expected, atol=1e-4 if dtype == "float32" else 1e-12)


def test_bad_inputs(chain, trials64):
    q0, goal = trials64
    with pytest.raises(ValueError, match="q0"):
        rollout(chain, "proportional", {}, q0[:, :6], goal)
    with pytest.raises(ValueError, match="goal"):
        rollout(chain, "proportional", {}, q0, goal[:, :7])
    with pytest.raises(ValueError, match="unknown controller"):
        rollout(chain, "nope", {}, q0, goal)
    with pytest.raises(ValueError, match="record_every"):
        rollout(chain, "proportional", {}, q0, goal, steps=10, record_every=3)
    with pytest.raises(ValueError, match="unknown gain"):
        rollout(chain, "proportional", {"k": 1.0}, q0, goal)
    with pytest.raises(ValueError, match="broadcast"):
        rollout(chain, "proportional", {"k_r": jnp.ones(4)}, q0, goal)
    with pytest.raises(ValueError, match="plant"):
        rollout(chain, "proportional", {}, q0, goal, plant="nope")
    with pytest.raises(ValueError, match="backend"):
        rollout(chain, "proportional", {}, q0, goal, backend="nope")
    with pytest.raises(ValueError, match="steps"):
        rollout(chain, "proportional", {}, q0, goal, steps=0)
