"""Tests of dqjax.plants against closed forms and an ODE solver."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TOL
from scipy.integrate import solve_ivp

from dqjax import plants as P
from dqjax.kinematics import panda


@pytest.fixture(scope="module")
def chain():
    return panda()


def _run(plant, q0, cmds, dt, params=None):
    """Step ``plant`` through the commands ``cmds`` (T, ..., n) with lax.scan."""
    params = plant.params if params is None else params

    @jax.jit
    def run(q0, cmds, params):
        def body(s, u):
            s, info = plant.step(params, s, u, dt)
            return s, (s.q, s.q_dot, info["velocity_saturated"], info["limit_hit"])

        return jax.lax.scan(body, plant.init(q0), cmds)[1]

    return run(q0, cmds, params)


def test_ideal_integration_is_exact(dtype):
    rng = np.random.default_rng(0)
    q0 = rng.uniform(-1, 1, 7)
    cmds = rng.uniform(-0.5, 0.5, (50, 7))
    dt = 0.004
    qs, qds, sat, hit = _run(
        P.ideal(), jnp.asarray(q0, dtype), jnp.asarray(cmds, dtype), jnp.asarray(dt, dtype)
    )
    want = q0 + dt * np.cumsum(cmds, axis=0)
    np.testing.assert_allclose(np.asarray(qs, np.float64), want, atol=10 * TOL[dtype])
    np.testing.assert_allclose(np.asarray(qds, np.float64), cmds, atol=TOL[dtype])
    assert qs.dtype == jnp.dtype(dtype)
    assert not bool(jnp.any(sat)) and not bool(jnp.any(hit))


@pytest.mark.parametrize("dt", [1 / 970, 0.01])
def test_lag_step_response_matches_closed_form(dtype, dt):
    """From rest with a constant command u: q̇(t) = u(1 − e^{−t/τ}), q(t) = u(t − τ(1 − e^{−t/τ}))
    at every sample, for a fine and a coarse step (the discretisation is exact)."""
    tau, n = 0.02, 120
    u = np.array([1.0, -0.5, 0.3, 0.0, 2.0, -1.0, 0.1])
    plant = P.first_order_lag(tau=tau)
    qs, qds, _, _ = _run(
        plant, jnp.zeros(7, dtype), jnp.broadcast_to(jnp.asarray(u, dtype), (n, 7)), dt
    )
    t = dt * np.arange(1, n + 1)[:, None]
    np.testing.assert_allclose(
        np.asarray(qds, np.float64), u * (1 - np.exp(-t / tau)), atol=10 * TOL[dtype]
    )
    np.testing.assert_allclose(
        np.asarray(qs, np.float64), u * (t - tau * (1 - np.exp(-t / tau))), atol=10 * TOL[dtype]
    )
    q_ref, qd_ref = P.step_response(tau, t)
    np.testing.assert_allclose(np.asarray(qs, np.float64), u * np.asarray(q_ref), atol=1e-5)
    np.testing.assert_allclose(np.asarray(qds, np.float64), u * np.asarray(qd_ref), atol=1e-5)


def test_lag_matches_ode_solver_for_varying_commands():
    rng = np.random.default_rng(1)
    tau, dt, n = 0.03, 0.005, 20
    cmds = rng.uniform(-1, 1, (n, 7))
    q0, qd0 = rng.uniform(-1, 1, 7), rng.uniform(-1, 1, 7)
    plant = P.first_order_lag(tau=tau)
    state = P.PlantState(q=jnp.asarray(q0), q_dot=jnp.asarray(qd0))
    x = np.concatenate([q0, qd0])
    for k in range(n):
        state, _ = plant.step(None, state, cmds[k], dt)
        u = cmds[k]
        sol = solve_ivp(
            lambda _t, y, u=u: np.concatenate([y[7:], (u - y[7:]) / tau]),
            (0, dt),
            x,
            rtol=1e-12,
            atol=1e-14,
        )
        x = sol.y[:, -1]
        np.testing.assert_allclose(state.q, x[:7], atol=1e-10)
        np.testing.assert_allclose(state.q_dot, x[7:], atol=1e-10)


def test_lag_tau_zero_is_ideal_and_tau_gradient_is_finite():
    rng = np.random.default_rng(2)
    q0 = jnp.asarray(rng.uniform(-1, 1, 7))
    cmds = jnp.asarray(rng.uniform(-1, 1, (30, 7)))
    dt = 0.002
    lag0 = P.first_order_lag(tau=0.0)
    q_lag = _run(lag0, q0, cmds, dt)[0]
    q_ideal = _run(P.ideal(), q0, cmds, dt)[0]
    np.testing.assert_allclose(q_lag, q_ideal, atol=1e-14)

    lag = P.first_order_lag(tau=0.02)

    def final(tau):
        return jnp.sum(_run(lag, q0, cmds, dt, {"tau": tau})[0][-1])

    for tau in [0.0, 1e-4, 0.02]:
        g = jax.grad(final)(jnp.asarray(tau))
        assert np.isfinite(float(g)), tau
    h, tau = 1e-6, 0.02
    fd = (final(tau + h) - final(tau - h)) / (2 * h)
    np.testing.assert_allclose(float(jax.grad(final)(jnp.asarray(tau))), float(fd), rtol=1e-6)
    # a batch of time constants, one per trial, broadcasts against the batch
    taus = jnp.asarray([0.0, 0.01, 0.05])
    qb = _run(
        lag,
        jnp.broadcast_to(q0, (3, 7)),
        jnp.broadcast_to(cmds[:, None], (30, 3, 7)),
        dt,
        {"tau": taus},
    )[0]
    for i, t in enumerate([0.0, 0.01, 0.05]):
        np.testing.assert_allclose(qb[:, i], _run(lag, q0, cmds, dt, {"tau": t})[0], atol=1e-13)


def test_velocity_saturation_clip_and_scale(chain, dtype):
    v = np.asarray(chain.velocity_limit)
    cmd = np.array([3.0, -0.5, -4.0, 1.0, 2.0, -2.7, 0.0])
    over = np.abs(cmd) > v
    q0 = jnp.asarray(np.asarray(chain.home_q) if hasattr(chain, "home_q") else np.zeros(7), dtype)
    for mode in ["clip", "scale"]:
        plant = P.ideal(chain, saturate_velocity=True, saturation=mode)
        s, info = plant.step(plant.params, plant.init(q0), jnp.asarray(cmd, dtype), 0.001)
        qd = np.asarray(s.q_dot, np.float64)
        np.testing.assert_array_equal(np.asarray(info["velocity_saturated"]), over)
        assert np.all(np.abs(qd) <= v * (1 + 1e-6))
        if mode == "clip":
            np.testing.assert_allclose(qd, np.clip(cmd, -v, v), atol=TOL[dtype])
        else:
            scale = np.min(v / np.maximum(np.abs(cmd), 1e-300))
            np.testing.assert_allclose(qd, cmd * scale, atol=10 * TOL[dtype])
            assert np.isclose(
                np.max(np.abs(qd) / v), 1.0, atol=1e-6
            )  # the worst joint at its limit
    # off: flags still reported, command passes unchanged
    plant = P.ideal(chain)
    s, info = plant.step({}, plant.init(q0), jnp.asarray(cmd, dtype), 0.001)
    np.testing.assert_array_equal(np.asarray(info["velocity_saturated"]), over)
    np.testing.assert_allclose(np.asarray(s.q_dot, np.float64), cmd, atol=TOL[dtype])
    # a lagged saturated command keeps the actual velocity within the limits
    lag = P.first_order_lag(chain, tau=0.01, saturate_velocity=True)
    qs, qds, sat, _ = _run(lag, q0, jnp.broadcast_to(jnp.asarray(cmd, dtype), (200, 7)), 0.001)
    assert np.all(np.abs(np.asarray(qds)) <= v * (1 + 1e-6))
    np.testing.assert_allclose(np.asarray(qds[-1], np.float64), np.clip(cmd, -v, v), atol=1e-5)


def test_joint_limit_clamp_and_flags(chain):
    lo, hi = np.asarray(chain.lower), np.asarray(chain.upper)
    q0 = jnp.asarray(0.5 * (lo + hi))
    cmd = jnp.asarray([5.0, 0.0, 0.0, -5.0, 0.0, 0.0, 0.0])  # joint 1 up, joint 4 down
    dt, n = 0.01, 300
    for plant in [P.ideal(chain, clamp_limits=True), P.first_order_lag(chain, clamp_limits=True)]:
        qs, qds, _, hit = _run(plant, q0, jnp.broadcast_to(cmd, (n, 7)), dt)
        qs, qds, hit = np.asarray(qs), np.asarray(qds), np.asarray(hit)
        assert np.all((qs >= lo) & (qs <= hi))
        np.testing.assert_allclose(qs[-1, 0], hi[0])
        np.testing.assert_allclose(qs[-1, 3], lo[3])
        assert hit[-1, 0] and hit[-1, 3] and not hit[-1, 1]
        assert not hit[0].any()
        assert qds[-1, 0] == 0.0 and qds[-1, 3] == 0.0  # stopped at the limit
        # the first flagged step is the first one whose unclamped update leaves the limits
        first = np.argmax(hit[:, 0])
        assert qs[first - 1, 0] < hi[0]
    # without clamping: the flags are raised and q leaves the limits
    qs, _, _, hit = _run(P.ideal(chain), q0, jnp.broadcast_to(cmd, (n, 7)), dt)
    assert np.asarray(qs)[-1, 0] > hi[0] and bool(np.asarray(hit)[-1, 0])
    np.testing.assert_array_equal(np.asarray(hit)[:, 0], np.asarray(qs)[:, 0] > hi[0])


@pytest.mark.parametrize("shape", [(), (1,), (3, 1, 2)])
def test_batch_shapes_and_vmap(chain, shape):
    rng = np.random.default_rng(3)
    q0 = jnp.asarray(rng.uniform(-0.5, 0.5, (*shape, 7)))
    cmd = jnp.asarray(rng.uniform(-3, 3, (*shape, 7)))
    plant = P.first_order_lag(chain, saturate_velocity=True, clamp_limits=True)
    s, info = plant.step(None, plant.init(q0), cmd, 0.01)
    assert s.q.shape == (*shape, 7) and info["limit_hit"].shape == (*shape, 7)
    flat = jax.vmap(lambda q, u: plant.step(None, plant.init(q), u, 0.01)[0].q)(
        q0.reshape(-1, 7), cmd.reshape(-1, 7)
    )
    np.testing.assert_allclose(np.asarray(s.q).reshape(-1, 7), flat, atol=1e-14)
    # the state is a pytree and the plant a valid static jit argument
    assert len(jax.tree_util.tree_leaves(s)) == 2
    f = jax.jit(lambda p, st, u: p.step(None, st, u, 0.01)[0], static_argnums=0)
    np.testing.assert_allclose(f(plant, plant.init(q0), cmd).q, s.q, atol=1e-14)


def test_registry_and_errors(chain):
    assert P.get_plant("ideal", chain).name == "ideal"
    lag = P.get_plant("lag", chain, tau=0.05, saturate_velocity=True)
    assert lag.name == "lag" and lag.params["tau"] == 0.05
    assert P.get_plant(lag) is lag
    hash(lag)
    with pytest.raises(ValueError, match="valid names: ideal, lag"):
        P.get_plant("pid", chain)
    with pytest.raises(ValueError, match="chain"):
        P.ideal(None, saturate_velocity=True)
    with pytest.raises(ValueError, match="tau"):
        P.first_order_lag(chain, tau=-1.0)
    with pytest.raises(ValueError, match="saturation"):
        P.ideal(chain, saturation="soft")
    with pytest.raises(TypeError, match="lower"):
        P.ideal(object(), clamp_limits=True)
    plant = P.ideal(chain)
    with pytest.raises(ValueError, match=r"q0 must have shape \(\.\.\., 7\)"):
        plant.init(jnp.zeros(6))
    with pytest.raises(ValueError, match="q_dot_cmd"):
        plant.step({}, plant.init(jnp.zeros(7)), jnp.zeros(6), 0.01)
