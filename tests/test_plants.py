"""Tests of dqjax.plants against closed forms and an ODE solver."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TOL
from scipy.integrate import solve_ivp

from dqjax import plants as P
from dqjax.kinematics import panda
from dqjax.plants import PLANTS, get_plant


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


# --------------------------------------------------------------------------- the "panda" plant


def _limit_rate_reference(v_max, a_max, j_max, v_cmd, v_last, a_last, dt, upper=None, lower=None):
    """libfranka's ``limitRate`` for joint velocities (rate_limiting.cpp, per joint), in numpy
    float64, written from its documented behaviour: jerk limit, then the "safe" acceleration
    interval that brakes before the velocity limit (``±v_max``, or ``upper``/``lower`` as in
    libfranka ≥ 0.9), then integration."""
    upper = v_max if upper is None else upper
    lower = -v_max if lower is None else lower
    out = np.empty_like(v_cmd)
    for i in range(v_cmd.shape[-1]):
        jerk = ((v_cmd[i] - v_last[i]) / dt - a_last[i]) / dt
        acc = a_last[i] + max(min(jerk, j_max[i]), -j_max[i]) * dt
        safe_max = min((j_max[i] / a_max[i]) * (upper[i] - v_last[i]), a_max[i])
        safe_min = max((j_max[i] / a_max[i]) * (lower[i] - v_last[i]), -a_max[i])
        out[i] = v_last[i] + max(min(acc, safe_max), safe_min) * dt
    return out


def _limits():
    c = panda()
    return (
        np.asarray(c.velocity_limit),
        np.asarray(c.acceleration_limit),
        np.asarray(c.jerk_limit),
    )


def _middle(B):
    """Start angles in the middle of the joint ranges (no position limit within reach)."""
    c = panda()
    return jnp.asarray(np.broadcast_to((c.lower + c.upper) / 2, (B, 7)), jnp.float64)


def test_chain_reads_the_published_panda_limits():
    v, a, j = _limits()
    np.testing.assert_array_equal(v, [2.175] * 4 + [2.61] * 3)
    np.testing.assert_array_equal(a, [15, 7.5, 10, 12.5, 15, 20, 20])
    np.testing.assert_array_equal(j, [7500, 3750, 5000, 6250, 7500, 10000, 10000])


def test_rate_limiter_clip_matches_libfranka_on_random_sequences():
    """Per-joint mode against the numpy libfranka reference over random command sequences (both
    run from their own outputs, so any difference would grow)."""
    v_max, a_max, j_max = _limits()
    rng = np.random.default_rng(0)
    dt = 1.0 / 970.0
    plant = get_plant("panda", panda(), mode="clip")
    B, T = 16, 200
    cmds = rng.normal(scale=3.0, size=(T, B, 7)) * rng.uniform(0, 1, size=(T, B, 1))
    cmds[T // 2 :] = np.cumsum(rng.normal(scale=0.05, size=(T - T // 2, B, 7)), axis=0)  # smooth
    state = plant.init(_middle(B))
    v_ref, a_ref = np.zeros((B, 7)), np.zeros((B, 7))
    step = jax.jit(lambda s, c: plant.step({}, s, c, dt))
    hits = 0
    for t in range(T):
        state, info = step(state, jnp.asarray(cmds[t]))
        for b in range(B):
            out = _limit_rate_reference(v_max, a_max, j_max, cmds[t, b], v_ref[b], a_ref[b], dt)
            a_ref[b] = (out - v_ref[b]) / dt
            v_ref[b] = out
        np.testing.assert_allclose(np.asarray(state.v_cmd), v_ref, rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.asarray(state.a_cmd), a_ref, rtol=0, atol=1e-5)
        hits += int(np.asarray(info["rate_limited"]).sum())
    assert hits > 0  # the sequences do exercise the limiter


def test_rate_limiter_scale_keeps_the_direction_and_respects_the_limits():
    """Direction-preserving mode: wherever the output is a multiple of the command, it is one with
    s ≥ 0 and it is a fixed point of libfranka's limiter (within every limit); on smooth
    commands that is every step."""
    v_max, a_max, j_max = _limits()
    rng = np.random.default_rng(1)
    dt = 1.0 / 970.0
    plant = get_plant("panda", panda(), mode="scale")
    B, T = 16, 300
    base = rng.normal(scale=4.0, size=(B, 7))  # far beyond the limits: scaling binds
    t_ = np.arange(T)[:, None, None] * dt  # a smooth drift of the direction
    drift = 0.5 * np.sin(2 * np.pi * rng.uniform(0.5, 2, (B, 7)) * t_ + rng.uniform(0, 6, (B, 7)))
    cmds = base[None] * np.exp(-np.linspace(0, 3, T))[:, None, None] + drift
    state = plant.init(_middle(B))
    step = jax.jit(lambda s, c: plant.step({}, s, c, dt))
    parallel = 0
    for t in range(T):
        v_last, a_last = np.asarray(state.v_cmd), np.asarray(state.a_cmd)
        state, info = step(state, jnp.asarray(cmds[t]))
        out = np.asarray(state.v_cmd)
        for b in range(B):
            # within every limit: the limiter leaves the output unchanged
            again = _limit_rate_reference(v_max, a_max, j_max, out[b], v_last[b], a_last[b], dt)
            np.testing.assert_allclose(again, out[b], rtol=0, atol=1e-9)
            c = cmds[t, b]
            s = out[b] @ c / (c @ c)
            if np.allclose(out[b], s * c, rtol=0, atol=1e-9 * (1 + np.abs(c).max())):
                assert s >= 0
                parallel += 1
        assert np.all(np.abs(out) <= v_max * (1 + 1e-12))
    assert parallel >= 0.95 * B * T, parallel  # the direction is kept (nearly) everywhere


def test_panda_plant_hard_stop_is_a_last_resort_and_flags_it():
    """A joint that cannot brake in time any more (at full speed 1e-4 rad before the limit, a
    state the braking never lets it reach) is stopped at the limit and flagged."""
    chain = panda()
    plant = get_plant("panda", chain)
    up = jnp.asarray(np.array(chain.upper), jnp.float64)[None]
    v = jnp.asarray(chain.velocity_limit, jnp.float64)[None]
    state = P.PandaState(q=up - 1e-4, q_dot=v, v_cmd=v, a_cmd=jnp.zeros_like(v))
    state, info = jax.jit(plant.step)({}, state, v, 1 / 970)
    assert np.all(np.asarray(info["limit_hit"]))
    np.testing.assert_array_equal(np.asarray(state.q), np.asarray(up))
    assert not np.asarray(state.v_cmd).any() and not np.asarray(state.a_cmd).any()


def _drive(plant, q0, cmds, dt):
    """Step ``plant`` through ``cmds`` (T, B, 7); return q (T+1, B, 7), v_cmd (T+1, ...), hits."""

    @jax.jit
    def run(q0, cmds):
        def body(s, u):
            s, info = plant.step({}, s, u, dt)
            return s, (s.q, s.v_cmd, info["limit_hit"])

        s0 = plant.init(q0)
        q, v, hit = jax.lax.scan(body, s0, cmds)[1]
        return jnp.concatenate([s0.q[None], q]), jnp.concatenate([s0.v_cmd[None], v]), hit

    return [np.asarray(x) for x in run(q0, cmds)]


def _ratios(x, dt, chain):
    """Largest |velocity|, |acceleration|, |jerk| over their limits of samples ``x`` (T, ..., 7):
    positions (first to third differences) or, with ``x`` a velocity, its first two."""
    out = []
    for limit in (chain.velocity_limit, chain.acceleration_limit, chain.jerk_limit):
        out.append(float(np.max(np.abs(x) / limit)) if x.ndim else 0.0)
        x = np.diff(x, axis=0) / dt
    return out


@pytest.mark.parametrize("mode", ["scale", "clip"])
def test_panda_plant_brakes_before_a_position_limit(mode, dtype):
    """Every joint commanded far beyond full speed toward a limit, from 1.4 rad before it (the
    first trial towards the upper limits, the second towards the lower ones): each reaches
    full speed, brakes and stops inside its range (in "clip" mode at the limit, in "scale" mode
    the whole arm where its first joint reaches its limit), within the velocity, acceleration and
    jerk limits, and no step is stopped by the hard limit (``limit_hit``)."""
    chain = panda()
    dt, T = 1 / 970, 1300
    plant = get_plant("panda", chain, mode=mode)
    lo, hi = np.asarray(chain.lower), np.asarray(chain.upper)
    v_max = np.asarray(chain.velocity_limit)
    cmd = np.stack([10 * v_max, -10 * v_max])  # (2, 7)
    mid = (lo + hi) / 2  # 1.4 rad from the limit, or the middle of a shorter range
    q0 = np.stack([np.maximum(mid, hi - 1.4), np.minimum(mid, lo + 1.4)])
    q, v, hit = _drive(
        plant,
        jnp.asarray(q0, dtype),
        jnp.asarray(np.broadcast_to(cmd, (T, 2, 7)), dtype),
        dt,
    )
    assert not hit.any()
    q64 = q.astype(np.float64)
    assert np.all(q64 >= lo) and np.all(q64 <= hi)
    slack = 1 + (1e-6 if dtype == "float64" else 1e-3)
    # the commanded velocity (float32: accurate to ~1e-7 rad/s): velocity, acceleration, jerk
    assert max(_ratios(v.astype(np.float64), dt, chain)) <= slack
    if dtype == "float64":  # the positions themselves (float32 differences are rounding noise)
        assert max(_ratios(np.diff(q64, axis=0) / dt, dt, chain)) <= slack
    assert np.max(np.abs(v[:, 0] / v_max)) > 0.999  # full speed was reached
    gap = np.where(np.arange(2)[:, None] == 0, hi - q64[-1], q64[-1] - lo)  # (2, 7)
    assert np.all(np.abs(v[-1]) < 1e-3)  # stopped ...
    if mode == "clip":
        assert np.all(gap < 1e-3)  # ... every joint at its limit
    else:
        assert np.all(np.min(gap, axis=1) < 1e-3)  # ... the arm where its first joint is at one
        assert np.all(np.max(gap, axis=1) > 0.1)


def test_position_bounds_are_followed_within_the_jerk_limit_from_any_approach():
    """The braking bound from the worst states the limiter can be in: a joint at any distance
    from its limit, moving toward it at any speed the bound allows there, accelerating at up to
    a_max toward it (as far as the bound's own safe interval allows) or braking at a_max, with a
    command held at 10 v_max toward the limit. Per joint ("clip"), float64, from the recorded
    positions: no limit exceeded, no hard stop, and each joint ends at its limit."""
    chain = panda()
    dt, T = 1 / 970, 900
    plant = get_plant("panda", chain, mode="clip")
    lo, hi = np.asarray(chain.lower), np.asarray(chain.upper)
    v_max, a_max = np.asarray(chain.velocity_limit), np.asarray(chain.acceleration_limit)
    rng = np.random.default_rng(4)
    B = 64
    side = np.where(rng.uniform(size=(B, 7)) < 0.5, 1.0, -1.0)  # toward the upper or lower limit
    dist = rng.uniform(0, 0.8, (B, 7)) ** 2  # distance to the limit (rad), many close ones
    q0 = np.where(side > 0, hi - dist, lo + dist)
    v_lo, v_hi, g_p = (np.asarray(x) for x in P.position_velocity_bounds(
        q0, lo, hi, a_max, np.asarray(chain.jerk_limit)))  # fmt: skip
    bound = np.minimum(np.where(side > 0, v_hi, -v_lo), v_max)  # the speed allowed at q0
    speed = rng.uniform(0, 1, (B, 7)) * bound
    acc = rng.choice([-1.0, 0.0, 1.0], (B, 7)) * a_max  # toward the limit
    acc = np.minimum(acc, np.minimum(g_p * (bound - speed), 500 * (v_max - speed)))
    v0, a0 = side * speed, side * acc
    state0 = P.PandaState(*(jnp.asarray(x) for x in (q0, v0, v0, a0)))
    cmds = jnp.asarray(np.broadcast_to(10 * side * v_max, (T, B, 7)))

    @jax.jit
    def run(state0, cmds):
        def body(s, u):
            s, info = plant.step({}, s, u, dt)
            return s, (s.q, info["limit_hit"])

        return jax.lax.scan(body, state0, cmds)[1]

    q, hit = (np.asarray(x) for x in run(state0, cmds))
    assert not hit.any()
    q = np.concatenate([q0[None], q])
    assert np.all(q >= lo) and np.all(q <= hi)
    # v and a from the start state on (the first steps' acceleration and jerk involve v0, a0)
    v = np.concatenate([v0[None], np.diff(q, axis=0) / dt])
    a = np.concatenate([a0[None], np.diff(v, axis=0) / dt])
    for x, limit in ((v, v_max), (a, a_max), (np.diff(a, axis=0) / dt, chain.jerk_limit)):
        assert np.max(np.abs(x) / limit) <= 1 + 1e-6
    assert np.max(np.where(side > 0, hi - q[-1], q[-1] - lo)) < 1e-3  # at the limit


def test_panda_plant_gradient_near_a_position_limit_is_finite(dtype):
    """jax.grad through a few plant steps that start at, and just before, a position limit
    (d = 0, where the bound's square root would be singular without its offset), commanded
    toward it and away from it, is finite; the command's gradient is not zero everywhere."""
    chain = panda()
    d = np.array([0.0, 1e-6, 1e-3] * 2)[:, None]
    sign = np.repeat([1.0, -1.0], 3)[:, None]  # toward the upper limit, away from it
    q0 = jnp.asarray(np.asarray(chain.upper) - d, dtype)  # one row per (distance, direction)
    cmd = jnp.asarray(np.broadcast_to(1e-3 * sign, (6, 7)), dtype)  # within the rate limits
    for mode in ("scale", "clip"):
        plant = get_plant("panda", chain, mode=mode)

        @jax.jit
        @functools.partial(jax.grad, argnums=(0, 1))
        def grad(q0, cmd, plant=plant):
            def body(s, _):
                return plant.step({}, s, cmd, 1 / 970)[0], None

            s = jax.lax.scan(body, plant.init(q0), None, length=4)[0]
            return jnp.sum(s.q) + jnp.sum(s.v_cmd)

        gq, gc = (np.asarray(g) for g in grad(q0, cmd))  # rows are independent
        assert np.all(np.isfinite(gq)) and np.all(np.isfinite(gc)), mode
        assert np.all(np.any(gc[3:] != 0, axis=1)), (mode, gc)  # away from the limit: it moves


def test_rate_limit_with_asymmetric_velocity_bounds_matches_the_reference():
    """``rate_limit(..., v_min=)`` against the per-joint reference with an upper and a lower
    bound (libfranka ≥ 0.9's ``limitRate(upper, lower, ...)``), on random states."""
    v_max, a_max, j_max = _limits()
    rng = np.random.default_rng(5)
    dt = 1 / 970
    for _ in range(50):
        upper = rng.uniform(0, 1, 7) * v_max
        lower = -rng.uniform(0, 1, 7) * v_max
        v_last = rng.uniform(lower, upper)
        a_last = rng.uniform(-1, 1, 7) * a_max
        cmd = rng.normal(scale=2, size=7)
        out, _ = P.rate_limit(
            jnp.asarray(cmd), jnp.asarray(v_last), jnp.asarray(a_last), jnp.asarray(upper),
            jnp.asarray(a_max), jnp.asarray(j_max), dt, mode="clip", v_min=jnp.asarray(lower),
        )  # fmt: skip
        want = _limit_rate_reference(
            v_max, a_max, j_max, cmd, v_last, a_last, dt, upper=upper, lower=lower
        )
        np.testing.assert_allclose(np.asarray(out), want, rtol=0, atol=1e-12)


def test_panda_plant_is_hashable_by_value_and_in_the_registry():
    assert "panda" in PLANTS
    a, b = get_plant("panda", panda()), get_plant("panda", panda())
    assert a == b and hash(a) == hash(b)
    assert get_plant("panda", panda(), mode="clip") != a
    with pytest.raises(ValueError, match="mode"):
        get_plant("panda", panda(), mode="nope")


def test_recorded_random_trials_never_exceed_a_limit():
    """Random closed-loop trials on the default ("panda") plant, recorded every step in float64:
    EVERY trial, including those whose path heads for a position limit (braked there), stays
    within the joint position, velocity, acceleration and jerk limits (first to third differences
    of the recorded q), and no step needs the hard stop (``joint_limit_hits == 0``)."""
    from dqjax import rollout, trials

    chain = panda()
    tr = trials.screw_goals(chain, jax.random.PRNGKey(3), 8, dtype="float64")
    dt = 1.0 / 970.0
    out = rollout(chain, "proportional", {"k_r": 10.0, "k_t": 10.0}, tr.q0, tr.goal, steps=600,
                  record_every=1)  # fmt: skip
    q = np.asarray(out.q)  # (B, T, 7)
    assert np.all(q >= chain.lower) and np.all(q <= chain.upper)
    v = np.diff(q, axis=1) / dt
    a = np.diff(v, axis=1) / dt
    j = np.diff(a, axis=1) / dt
    tol = 1 + 1e-6
    assert np.all(np.abs(v) <= chain.velocity_limit * tol + 1e-9)
    assert np.all(np.abs(a) <= chain.acceleration_limit * tol + 1e-6)
    assert np.all(np.abs(j) <= chain.jerk_limit * tol + 1e-3)
    assert np.all(np.asarray(out.metrics["joint_limit_hits"]) == 0)
    # the trials do head for limits: several end braked against one (these trials were stopped
    # by the hard limit before the braking existed)
    margin = np.minimum(q - chain.lower, chain.upper - q).min(axis=(1, 2))
    assert np.sum(margin < 1e-2) >= 2, margin
    assert np.all(np.asarray(out.metrics["rate_limited"]) > 0)  # k = 10 is far beyond the limits
