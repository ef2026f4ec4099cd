"""The fused Pallas kernel of the closed loop (``rollout(kernel="pallas")``, dqjax.loop.kernel):
the same metrics and records as the XLA path (on CPU through Pallas's interpret mode), a program
that lowers to Triton (checked on CPU: the lowering runs without a GPU), gradients through the
XLA path, and clear errors for what it does not support.

Kept small for CI: one program holds both laws (rows interleaved, ``controller_index``; a row's
numbers are those of its law run alone, tests/test_controllers_as_data.py)."""

from __future__ import annotations

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax._src.lax.lax import unstack_p  # the primitive itself: JAX 0.10 never binds it

import dqjax
from dqjax.errors import InputError
from dqjax.kinematics import forward_kinematics, panda, sample_configurations
from dqjax.loop import rows as R
from dqjax.loop.kernel import Pallas, as_kernel

rollout_mod = importlib.import_module("dqjax.loop.rollout")
CHAIN = panda()
LAWS = ("proportional", "decoupled")
GAINS = {"k_r": 4.0, "k_t": 4.0}
B, STEPS, K = 200, 40, 20  # B pads to 256: two programs of 128, the second one partly padding


def _trials(n=B, dtype=jnp.float32, seed=0):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    q0 = sample_configurations(CHAIN, k1, (n,), margin=0.3, dtype=dtype)
    q_goal = sample_configurations(CHAIN, k2, (n,), margin=0.3, dtype=dtype)
    return q0, forward_kinematics(CHAIN, q_goal)


def _prepare(kernel, record_every=K, n=B):
    q0, goal = _trials(n)
    return rollout_mod._prepare(
        CHAIN, LAWS, GAINS, q0, goal, plant="panda", plant_options=None, dt=dqjax.defaults.DT,
        steps=STEPS, record_every=record_every, tolerance=rollout_mod.TOLERANCE,
        damping=dqjax.defaults.DAMPING, backend="dq", goal_tolerance=None, unroll=1,
        objective=None, fusion_boundaries=True, controller_index=np.arange(n) % 2,
        kernel=kernel,
    )  # fmt: skip


def _rollout(kernel):
    q0, goal = _trials()
    out = dqjax.rollout(
        CHAIN, LAWS, GAINS, q0, goal, steps=STEPS, record_every=K,
        controller_index=np.arange(B) % 2, kernel=kernel,
    )  # fmt: skip
    return out.metrics, (out.q, out.pose, out.error_norm)


def test_pallas_kernel_equals_the_xla_path():
    """Same trials: the kernel's metrics (interpret mode) equal the XLA path's to float32
    rounding (in practice bit for bit: the interpret mode keeps the XLA path's fusion
    boundaries), and recording every K steps records the same samples."""
    ref_metrics, ref_rec = _rollout("xla")
    metrics, rec = _rollout(Pallas(steps=K, block=128, interpret=True))
    assert list(metrics) == list(ref_metrics)
    moved = np.asarray(ref_metrics["joint_travel"]) > 1e-3
    assert moved.mean() > 0.9  # the trials do move within the 40 steps
    for name, expected in ref_metrics.items():
        got, expected = np.asarray(metrics[name]), np.asarray(expected)
        if expected.dtype == bool or np.issubdtype(expected.dtype, np.integer):
            np.testing.assert_array_equal(got, expected, err_msg=name)
        else:
            np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-7, err_msg=name)
    for got, expected in zip(rec, ref_rec, strict=True):
        assert got.shape == expected.shape == (B, STEPS // K + 1, *expected.shape[2:])
        np.testing.assert_allclose(np.asarray(got), np.asarray(expected), rtol=1e-5, atol=1e-6)


def test_pallas_kernel_carries_the_lagged_damping():
    """``Solve(damping="lagged")`` carries its estimate (λ², the iteration vector) through the
    kernel's calls like the rest of the carry: the same metrics as the XLA path, bit for bit in
    interpret mode (one block, one law, 2 calls of 10 steps; the ideal plant, whose smaller
    program compiles faster: the panda plant goes through the kernel in the test above)."""
    from dqjax.kinematics.solve import Solve

    q0, goal = _trials(128)
    kw = dict(steps=19, solve=Solve(damping="lagged"), plant="ideal")
    ref = dqjax.rollout(CHAIN, "proportional", GAINS, q0, goal, **kw).metrics
    got = dqjax.rollout(
        CHAIN, "proportional", GAINS, q0, goal, kernel=Pallas(steps=10, interpret=True), **kw
    ).metrics
    for name, expected in ref.items():
        np.testing.assert_array_equal(np.asarray(got[name]), np.asarray(expected), err_msg=name)


@pytest.mark.skipif(jax.default_backend() != "gpu", reason="the compiled kernel needs a GPU")
def test_pallas_kernel_on_the_gpu_equals_the_xla_path():
    """On a GPU: the compiled Triton kernel against the XLA path, same trials. Two differently
    compiled float32 programs (FMA contraction, operation order): float metrics to 1e-3 of their
    scale, counts and flags the same on all but a few trials (a threshold met by a rounding)."""
    ref_metrics, ref_rec = _rollout("xla")
    metrics, rec = _rollout(Pallas(steps=K, block=128))
    for name, expected in ref_metrics.items():
        got, expected = np.asarray(metrics[name]), np.asarray(expected)
        if expected.dtype == bool or np.issubdtype(expected.dtype, np.integer):
            assert np.mean(got != expected) <= 0.02, name
        else:
            scale = max(float(np.max(np.abs(expected))), 1e-6)
            assert float(np.max(np.abs(got - expected))) <= 1e-3 * scale, name
    for got, expected in zip(rec, ref_rec, strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(expected), rtol=1e-3, atol=1e-4)


def test_pallas_kernel_lowers_to_triton():
    """The GPU program lowers without a GPU: one Triton kernel, every step's primitive lowered
    (``lax.round`` and the joint-axis reductions replaced by element-wise forms), Triton's
    module verified."""
    from jax._src.pallas.triton import lowering  # the module Pallas lowers with

    modules = []
    original = lowering.lower_jaxpr_to_triton_module

    def capture(*args, **kwargs):
        result = original(*args, **kwargs)
        modules.append(result.module.operation)
        return result

    prep = _prepare(Pallas(steps=K, block=128), record_every=None, n=256)
    try:
        lowering.lower_jaxpr_to_triton_module = capture
        traced = rollout_mod._core_jit.trace(CHAIN, *prep.args, static=prep.static)
        text = traced.lower(lowering_platforms=("cuda",)).as_text()
    finally:
        lowering.lower_jaxpr_to_triton_module = original
    assert text.count("__gpu$xla.gpu.triton") == 1
    assert len(modules) == 1 and modules[0].verify()
    asm = modules[0].get_asm(large_elements_limit=1)
    assert "tensor<7x" not in asm  # joints as rows
    # the step's multiply-adds contracted into PTX fma (Pallas(contract=True), the default):
    # most multiplications go into one (the step has ≈ 1,350 multiplications per trial)
    fmas, muls = asm.count("fma.rn.f32"), asm.count("arith.mulf")
    print("fma", fmas, "mulf", muls)
    assert fmas > 600 and muls < fmas, (fmas, muls)


def test_pallas_gradient_runs_the_xla_path():
    """``jax.grad`` of a pallas rollout: the rollout's custom VJP saves only its inputs and its
    backward pass differentiates the XLA path's differentiable scan, never the kernel (checked
    on the configuration: tracing that backward pass takes ~10 s; the gradient itself is that of
    the XLA path, tests/test_loop.py)."""
    prep = _prepare(Pallas(steps=K, interpret=True), record_every=None, n=8)
    assert prep.static.kernel == Pallas(steps=K, interpret=True)
    backward = rollout_mod._differentiable(prep.static)
    assert backward.kernel is None and backward.cfg.differentiable


def test_pallas_kernel_errors():
    q0, goal = _trials(8)

    def run(**kw):
        return dqjax.rollout(CHAIN, "proportional", None, q0, goal, steps=10, **kw)

    if jax.default_backend() == "cpu":
        with pytest.raises(InputError, match="GPU"):  # CPU without interpret
            run(kernel="pallas", steps_per_kernel=5)
    with pytest.raises(InputError, match="backend='dq'"):
        run(kernel=Pallas(interpret=True), backend="mjx")
    with pytest.raises(InputError, match="multiple of steps_per_kernel"):
        run(kernel=Pallas(steps=4, interpret=True), record_every=2)
    with pytest.raises(InputError, match="goal sequences"):
        dqjax.rollout(
            CHAIN, "proportional", None, q0, jnp.stack([goal, goal], 1), steps=10,
            kernel=Pallas(interpret=True),
        )  # fmt: skip
    with pytest.raises(InputError, match="PAPER_CONTROLLERS"):
        dqjax.rollout(CHAIN, "dqr_pose", None, q0, goal, steps=10, kernel=Pallas(interpret=True))
    if not jax.config.read("jax_enable_x64"):  # the interpret mode's reference fma needs it
        with pytest.raises(InputError, match="float64 enabled"):
            run(kernel=Pallas(steps=5, interpret=True, contract=True))
    with pytest.raises(InputError, match="power of two"):
        as_kernel(Pallas(block=96))
    with pytest.raises(InputError, match="kernel must be"):
        as_kernel("triton")
    with pytest.raises(InputError, match="kernel='pallas' only"):
        as_kernel("xla", 10)
    assert as_kernel("xla") is None
    assert as_kernel("pallas", 8) == Pallas(steps=8)


def test_round_even_is_lax_round():
    x = np.concatenate([
        np.arange(-6, 6, 0.25, dtype=np.float32),
        np.random.default_rng(0).normal(size=4096).astype(np.float32) * 1e3,
        np.array([2**23 + 1, -(2**23) - 1, 3e30, -0.0, 0.0, 0.49999997, -0.49999997], np.float32),
    ])  # fmt: skip
    got, expected = np.asarray(jax.jit(R.round_even)(x)), np.asarray(jnp.round(x))
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_array_equal(np.signbit(got), np.signbit(expected))


def test_eval_rows_is_the_function_on_rows():
    """Joint-axis operations (reductions, broadcasts, rows, stacking, unstacking along either
    axis) evaluated on rows."""
    n = 3

    def f(q, x):
        v = jnp.asarray([0.5, 1.0, 2.0], q.dtype).reshape(-1, 1)
        y = jnp.where(q > 0, q * v, -q) + x
        s = jnp.max(jnp.abs(y), axis=0, keepdims=True)
        a, b, c = unstack_p.bind(y, axis=0)  # what JAX >= 0.11 binds for a, b, c = y
        z = jnp.stack([a / s[0], b / s[0], c / s[0]]) + jnp.stack(unstack_p.bind(y, axis=1), 1)
        return z, jnp.all(y > -1, axis=0), jnp.sum(y, 0)

    q = jax.random.normal(jax.random.PRNGKey(0), (n, 16), jnp.float32)
    x = jnp.linspace(-1, 1, 16, dtype=jnp.float32)
    closed = jax.make_jaxpr(f)(q, x)
    out = R.eval_rows(closed.jaxpr, closed.consts, [R.Rows(list(q)), x], n)
    expected = f(q, x)
    assert isinstance(out[0], R.Rows) and not isinstance(out[1], R.Rows)
    np.testing.assert_allclose(jnp.stack(out[0].rows), expected[0], rtol=1e-6)
    np.testing.assert_array_equal(out[1], expected[1])
    np.testing.assert_allclose(out[2], expected[2], rtol=1e-6)


def test_eval_rows_contracts_multiply_adds():
    """With ``fma``, each addition or subtraction of a product becomes one ``fma(a, b, c)`` (on
    rows too, scalars and literals broadcast), and a sum over the joint axis of a product a chain
    of them; a product is formed only for its other uses (returned, or used by another
    operation)."""
    n = 3

    def f(q, x, s):
        v = jnp.asarray([0.5, 1.0, 2.0], q.dtype).reshape(-1, 1)
        a = q * v + x  # rows: p + c (v a constant: a literal per row)
        b = x - q * q  # c - p
        c = q * s - 2.0  # p - c, a traced scalar factor
        d = x * x + s * x  # p + p: one contracted, the other formed
        twice = x * s
        e = twice + 1.0 + twice  # two contracting uses: two fmas, no product
        kept = x * 3.0  # returned: formed
        g = jnp.exp(x * 0.5) + kept  # used by exp: formed; kept is also added: contracted
        h = 1.0 + -(x * s)  # a negated product: fma(-x, s, 1)
        k = jax.jit(lambda u, w: u * w)(x, s) + x  # a product returned by a nested jaxpr
        sums = jnp.sum(q * x, axis=0)  # a joint-axis sum: one product, two fmas
        return a, b, c, d, e, kept, g, h, k, sums

    calls = []

    def fma(a, b, c):
        calls.append(np.shape(a))
        assert np.shape(a) == np.shape(b) == np.shape(c)
        return a * b + c

    q = jax.random.normal(jax.random.PRNGKey(0), (n, 16), jnp.float32)
    x = jnp.linspace(-1, 1, 16, dtype=jnp.float32)
    s = jnp.float32(0.75)
    closed = jax.make_jaxpr(f)(q, x, s)
    assert len(R.contractible(closed.jaxpr, n)) == 9  # a b c, d's two, twice, kept, h, q * x
    assert len(R.contractible(closed.jaxpr)) == 8  # without n: no joint-axis sums

    @jax.jit
    def on_rows(q, x, s):
        out = R.eval_rows(closed.jaxpr, closed.consts, [R.Rows(list(q)), x, s], n, fma)
        return [jnp.stack(o.rows) if isinstance(o, R.Rows) else o for o in out]

    got = on_rows(q, x, s)
    assert calls == [(16,)] * (3 * n + 1 + 2 + 1 + 1 + 1 + (n - 1))
    for g, e in zip(got, f(q, x, s), strict=True):
        np.testing.assert_allclose(g, e, rtol=1e-6, atol=1e-6)
