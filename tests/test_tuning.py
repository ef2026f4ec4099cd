"""Gain tuning: gradients against finite differences, finiteness at edge cases, a tuning run.

Rollouts are short (tens of steps) and every test uses batches of ``N = 4`` trials and the same
few configurations, so that the compiled objective and its gradient are reused across tests
(compiling the gradient of a rollout costs far more than running it).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dqjax import dq, tuning
from dqjax.kinematics import forward_kinematics, panda, sample_configurations
from dqjax.kinematics.solve import PAPER_SOLVE

CHAIN = panda()
STEPS = 40
DT = 0.01  # coarse, so that a short horizon covers a good part of the motion
WEIGHTS = tuning.Objective(
    integrated_error=1.0,
    terminal_error=0.5,
    screw_deviation=10.0,
    line_deviation=1.0,
    joint_travel=0.01,
    velocity_penalty=0.1,
    twist_penalty=0.1,
    twist_limits=(0.5, 0.2),
)


class _Trials(NamedTuple):
    q0: jax.Array
    goal: jax.Array
    valid: np.ndarray


def _sampler(chain, key, n):
    k1, k2 = jax.random.split(key)
    q0 = sample_configurations(chain, k1, (n,), margin=0.4)
    q_goal = q0 + 0.3 * jax.random.normal(k2, q0.shape, q0.dtype)
    return _Trials(q0, forward_kinematics(chain, q_goal), np.ones(n, bool))


N = 4


def _trials(dtype, n=N, seed=0):
    t = _sampler(CHAIN, jax.random.PRNGKey(seed), n)
    return jnp.asarray(t.q0, dtype), jnp.asarray(t.goal, dtype)


def _edge_trials(dtype):
    """Goal = start, pure translation, two normal screw goals."""
    q0, goal = _trials(dtype)
    pose0 = forward_kinematics(CHAIN, q0)
    shift = dq.from_translation_rotation(
        jnp.asarray([0.05, -0.03, 0.02], dtype), jnp.asarray([1.0, 0, 0, 0], dtype)
    )
    goal = goal.at[0].set(pose0[0]).at[1].set(dq.multiply(shift, pose0[1]))
    return q0, goal


CASES = [
    ("proportional", {"k_r": 2.0, "k_t": 3.0, "damping": 1e-2}, "lag"),
    ("bounded", {"k_r": 2.0, "k_t": 2.0, "theta_mu": 0.5, "d_mu": 0.1}, "ideal"),
    ("decoupled", {"k_r": 1.5, "k_t": 2.5}, "lag"),
]


# These tests tune the damping z among the gains: z is a setting of the paper's constant damping
# (the rollout's default solve, the variable damping, has none), so they run the paper's solve.
COMMON = dict(dt=DT, steps=STEPS, weights=WEIGHTS, solve=PAPER_SOLVE)


def _loss(controller, plant, q0, goal):
    def f(params):
        return tuning.objective(params, CHAIN, controller, q0, goal, plant=plant, **COMMON)

    return f


def _value_and_grad(controller, plant, q0, goal, params, **settings):
    """``tuning.value_and_grad`` with :data:`COMMON`, ``settings`` overriding it."""
    kw = {**COMMON, **settings}
    return tuning.value_and_grad(params, CHAIN, controller, q0, goal, plant=plant, **kw)


@pytest.mark.parametrize("controller,gains,plant", CASES)
def test_gradient_matches_central_differences_float64(controller, gains, plant):
    q0, goal = _trials(jnp.float64)
    params = tuning.to_params({k: np.float64(v) for k, v in gains.items()})
    # Small batches store the carry of every step (chunk 1, the automatic choice); the last case
    # takes the chunked form that large batches get: 41 iterations in 7 chunks of 6, the last
    # padded with iterations that must leave the carry unchanged.
    settings = {"chunk": 6} if controller == CASES[-1][0] else {}
    value, grads = _value_and_grad(controller, plant, q0, goal, params, **settings)
    assert np.isfinite(float(value)) and float(value) > 0
    if controller == CASES[0][0]:  # the objective alone is a second program (one law suffices)
        f = _loss(controller, plant, q0, goal)
        np.testing.assert_allclose(float(value), float(f(params)), rtol=1e-12)

    def f_value(p):  # the objective's value, from the gradient program already compiled
        return float(_value_and_grad(controller, plant, q0, goal, p, **settings)[0])

    h = 1e-5
    for name in params:
        up = {**params, name: params[name] + h}
        down = {**params, name: params[name] - h}
        fd = (f_value(up) - f_value(down)) / (2 * h)
        g = float(grads[name])
        scale = max(abs(fd), 1e-6 * abs(float(value)))
        assert abs(g - fd) <= 1e-4 * scale, (name, g, fd)


# The defaults: the "panda" plant and the flange-frame solve with variable damping, a bounded law
# with its bounds fixed (what `tune` tunes by default). In float32 this is the program that
# test_tuning_on_the_panda_plant_keeps_the_bounds_fixed compiles: the two share it.
DEFAULT_CASE = ("bounded_ratio", {"k_r": 3.0, "k_t": 3.0}, "panda")
DEFAULT_FIXED = {"theta_mu": 0.5, "d_mu": 0.1}
DEFAULT_SETTINGS = {"solve": None, "fixed_gains": DEFAULT_FIXED}


@pytest.mark.parametrize(
    "controller,gains,plant,settings,dtype",
    [
        (*CASES[0], {}, jnp.float64),
        (*CASES[1], {}, jnp.float64),
        (*DEFAULT_CASE, DEFAULT_SETTINGS, jnp.float32),
    ],
)
def test_gradients_finite_at_edge_cases(controller, gains, plant, settings, dtype):
    # A NaN in any trial's gradient would propagate into the batch mean, so one batch holding
    # goal = start, a pure translation and two normal goals checks them all.
    q0, goal = _edge_trials(dtype)
    params = {k: jnp.asarray(np.log(v), dtype) for k, v in gains.items()}
    value, grads = _value_and_grad(controller, plant, q0, goal, params, **settings)
    assert np.isfinite(float(value)) and value.dtype == dtype
    for name, g in grads.items():
        assert np.isfinite(float(g)), name
        assert g.dtype == dtype


def test_parameters_stay_positive_and_reject_nonpositive():
    gains = tuning.to_gains({"k_r": jnp.asarray(-30.0), "k_t": jnp.asarray(5.0)})
    assert float(gains["k_r"]) > 0 and np.isclose(float(gains["k_t"]), np.exp(5.0))
    with pytest.raises(ValueError, match="k_t"):
        tuning.to_params({"k_r": 1.0, "k_t": 0.0})
    with pytest.raises(ValueError, match="joint_travel"):
        tuning.Objective(joint_travel=-1.0)


def test_unknown_tunable_name_is_rejected():
    with pytest.raises(ValueError, match="theta_mu"):
        tuning.tune(CHAIN, "proportional", tunable=("theta_mu",), sampler=_sampler, iterations=1)
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="held_out must be an integer >= 0"):
            tuning.tune(CHAIN, "proportional", sampler=_sampler, iterations=1, held_out=bad)
    for name, bad in (("iterations", 0), ("iterations", 2.5), ("batch_size", True)):
        with pytest.raises(ValueError, match=f"{name} must be a positive integer, got {bad!r}"):
            tuning.tune(CHAIN, "proportional", sampler=_sampler, **{"iterations": 1, name: bad})
    q0, goal = _trials(jnp.float64)
    params = tuning.to_params({"k_r": 1.0, "k_t": 1.0})
    for bad in (0, 2.5):  # chunk: steps per rematerialised chunk, or None (automatic)
        with pytest.raises(ValueError, match="chunk must be a positive integer or None"):
            tuning.objective(params, CHAIN, "proportional", q0, goal, steps=STEPS, chunk=bad)


def test_objective_terms_match_a_direct_computation():
    """Zero gains keep the arm still: every term has a closed form."""
    q0, goal = _trials(jnp.float64)
    params = tuning.to_params({"k_r": 1e-30, "k_t": 1e-30, "damping": 1e-2})
    total, terms = tuning.objective(
        params,
        CHAIN,
        "proportional",
        q0,
        goal,
        plant="lag",
        dt=DT,
        steps=STEPS,
        weights=WEIGHTS,
        return_terms=True,
        solve=PAPER_SOLVE,
    )
    e = np.asarray(dq.log(dq.error(goal, forward_kinematics(CHAIN, q0))))
    e2 = np.sum(e * e, axis=-1)
    t_mid = (np.arange(STEPS) + 0.5) * DT
    horizon = STEPS * DT
    expected_int = np.mean(e2) * np.sum((t_mid / horizon) * DT / horizon)
    np.testing.assert_allclose(float(terms["integrated_error"]), expected_int, rtol=1e-9)
    np.testing.assert_allclose(float(terms["terminal_error"]), np.mean(e2), rtol=1e-9)
    assert float(terms["joint_travel"]) < 1e-12
    assert float(terms["screw_deviation"]) < 1e-20 and float(terms["line_deviation"]) < 1e-20
    assert float(terms["velocity_penalty"]) == 0.0 and float(terms["twist_penalty"]) == 0.0


def test_tuning_lowers_held_out_objective_and_is_reproducible():
    kwargs = dict(
        tunable=("k_r", "k_t", "damping"),
        initial_gains={"k_r": 0.3, "k_t": 0.3, "damping": 1e-2},
        sampler=_sampler,
        plant="lag",
        dt=DT,
        steps=STEPS,
        weights=WEIGHTS,
        iterations=12,
        batch_size=N,
        learning_rate=0.2,
        held_out=N,
        seed=3,
        dtype=jnp.float64,
        progress=False,
        solve=PAPER_SOLVE,
    )
    result = tuning.tune(CHAIN, "proportional", **kwargs)
    held = result.held_out.set_index("gains")["objective"]
    assert held["tuned"] < 0.8 * held["initial"]
    assert result.gains["k_r"] > 0.3 and result.gains["k_t"] > 0.3
    assert result.n_rollouts == 12 * N
    assert list(result.history["iteration"]) == list(range(12))
    # without a held-out set (no other program compiled): the same training draws and result
    again = tuning.tune(CHAIN, "proportional", **{**kwargs, "held_out": 0})
    assert len(again.held_out) == 0 and list(again.held_out.columns) == ["gains", "objective"]
    np.testing.assert_array_equal(
        result.history["objective"].to_numpy(), again.history["objective"].to_numpy()
    )
    assert result.gains == again.gains


def test_grid_search_counts_rollouts_and_finds_the_minimum():
    q0, goal = _trials(jnp.float64)
    grid = {"k_r": [0.5, 2.0], "k_t": [0.5, 2.0, 4.0], "damping": [1e-2]}
    df = tuning.grid_search(
        CHAIN,
        "proportional",
        grid,
        q0,
        goal,
        plant="lag",
        dt=DT,
        steps=STEPS,
        weights=WEIGHTS,
        solve=PAPER_SOLVE,
    )
    assert len(df) == 6 and df.attrs["n_rollouts"] == 6 * N
    # Each row agrees with a direct evaluation of the objective.
    for _, row in df.iloc[[0, -1]].iterrows():
        p = tuning.to_params({"k_r": row["k_r"], "k_t": row["k_t"], "damping": 1e-2})
        direct = tuning.objective(p, CHAIN, "proportional", q0, goal, plant="lag", **COMMON)
        np.testing.assert_allclose(row["objective"], float(direct), rtol=1e-9)
    assert df["objective"].is_monotonic_increasing


def test_second_call_with_new_values_does_not_recompile():
    q0, goal = _trials(jnp.float64)
    params = tuning.to_params(CASES[0][1])
    _value_and_grad("proportional", "lag", q0, goal, params)
    size = tuning._value_and_grad_jit._cache_size()
    other = {k: v + 0.1 for k, v in params.items()}
    q1, goal1 = _trials(jnp.float64, seed=5)
    _value_and_grad("proportional", "lag", q1, goal1, other)
    # Python floats instead of arrays: cast to the trials' dtype, still the same entry.
    _value_and_grad("proportional", "lag", q1, goal1, {k: float(v) for k, v in params.items()})
    assert tuning._value_and_grad_jit._cache_size() == size


def test_tuning_on_the_panda_plant_keeps_the_bounds_fixed():
    """The defaults (the "panda" plant, the flange-frame solve with variable damping): finite
    gradients, and the bounds θ_μ, d_μ of a bounded law are not tuned unless asked."""
    controller, gains, plant = DEFAULT_CASE
    start = {**gains, **DEFAULT_FIXED}
    result = tuning.tune(
        CHAIN,
        controller,
        initial_gains=start,
        sampler=_sampler,
        dt=DT,
        steps=STEPS,
        weights=WEIGHTS,
        iterations=2,
        batch_size=N,
        learning_rate=0.2,
        held_out=N,
        dtype=jnp.float32,  # the edge-case test's float32 program (no second compilation)
        progress=False,
    )
    assert np.all(np.isfinite(result.history["objective"]))
    assert np.all(np.isfinite(result.history["grad_norm"]))
    assert result.history["grad_norm"].iloc[0] > 0
    assert result.gains["theta_mu"] == 0.5 and result.gains["d_mu"] == 0.1
    assert result.gains["k_r"] != 3.0
    with pytest.raises(ValueError, match="constant"):  # z belongs to the constant scheme
        tuning.objective(
            tuning.to_params({"damping": 1e-3}),
            CHAIN,
            "proportional",
            *_trials(jnp.float64),
            **{**COMMON, "solve": None},
        )
