"""Splitting trials over devices, the CPU fusion boundary, and the vectorised atan2."""

import json
import pickle
import subprocess
import sys
import textwrap
import types
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dqjax._numerics import atan2_q1, fusion_boundaries, materialize
from dqjax.parallel import split_over_devices, use_cpu_cores

_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    from dqjax.parallel import use_cpu_cores
    assert use_cpu_cores(int(sys.argv[1])) == int(sys.argv[1])
    import numpy as np
    from dqjax import loop as R
    from dqjax.kinematics import forward_kinematics, panda, sample_configurations
    chain = panda()
    k0, k1 = jax.random.split(jax.random.PRNGKey(3))
    q0 = sample_configurations(chain, k0, (5,), 0.3, dtype=np.float64)  # 5: padded on 2 devices
    goal = forward_kinematics(chain, sample_configurations(chain, k1, (5,), 0.3, dtype=np.float64))
    q0 = q0.at[2, 0].set(np.nan)  # a diverging trial stays in its own shard's lane
    out = R.rollout(chain, "proportional", {"k_r": np.array([1.0, 2, 3, 4, 5])}, q0, goal,
                    plant="lag", steps=60, record_every=20)
    print(json.dumps({"devices": len(jax.devices()),
                      "metrics": {k: np.asarray(v).tolist() for k, v in out.metrics.items()},
                      "q": np.asarray(out.q).tolist()}))
    """
)


def _run(devices: int) -> dict:
    res = subprocess.run(
        [sys.executable, "-c", _SCRIPT, str(devices)], capture_output=True, text=True, check=True
    )
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_rollout_split_over_two_cpu_devices_matches_one_device():
    one, two = _run(1), _run(2)
    assert one["devices"] == 1 and two["devices"] == 2
    assert one["metrics"]["diverged"] == [False, False, True, False, False]
    assert two["metrics"]["diverged"] == one["metrics"]["diverged"]
    for name, ref in one["metrics"].items():
        np.testing.assert_allclose(two["metrics"][name], ref, rtol=1e-9, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(np.asarray(two["q"]), np.asarray(one["q"]), rtol=1e-9, atol=1e-12)


_SAMPLER = textwrap.dedent(
    """
    import json
    from dqjax import parallel
    assert parallel.use_cpu_cores(2) == 2
    import jax
    import numpy as np
    from dqjax import trials
    from dqjax.kinematics import panda

    def draw():
        # 150 goals: 225 candidates, an IK block of 256 rows (split 128 + 128 over the two
        # devices), and restarts for the goals the start misses
        t = trials.screw_goals(panda(), jax.random.PRNGKey(5), 150, axis_distance=(0.2, 0.6))
        return {k: np.asarray(v).tolist() for k, v in dict(
            q0=t.q0, goal=t.goal, valid=t.valid, q_goal=t.q_goal, pos=t.info["ik_pos_err"]
        ).items()}

    real, calls = parallel.split_over_devices, []

    def counted(*args, **kwargs):
        out = real(*args, **kwargs)
        calls.append(out is not None)
        return out

    parallel.split_over_devices = counted
    split = draw()
    assert calls and all(calls), calls  # every IK block ran split over the two devices
    parallel.split_over_devices = lambda *args, **kwargs: None  # as on one device
    alone = draw()
    print(json.dumps({"devices": len(jax.devices()), "valid": sum(split["valid"]),
                      "equal": split == alone}))
    """
)


def test_the_samplers_ik_split_over_two_cpu_devices_draws_the_same_trials():
    """The reachability IK runs its rows split over the local devices (both cores): the trials
    are the same, bit for bit, as with the IK on one device (the sweep's trials must not depend
    on the device count). One process of two CPU devices, the split then turned off."""
    res = subprocess.run(
        [sys.executable, "-c", _SAMPLER], capture_output=True, text=True, check=True
    )
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["devices"] == 2 and out["valid"] > 0 and out["equal"], out


def test_split_over_devices_with_one_device_declines():
    assert len(jax.devices()) == 1
    assert split_over_devices(lambda x: x, (jnp.ones(4),), 4, key="identity") is None


def test_use_cpu_cores_after_start_warns_and_keeps_the_count():
    jnp.ones(1).block_until_ready()  # JAX has started
    with pytest.warns(UserWarning, match="before the first JAX computation"):
        assert use_cpu_cores(len(jax.devices("cpu")) + 1) == len(jax.devices("cpu"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        use_cpu_cores(len(jax.devices("cpu")) + 1, warn=False)
    with pytest.raises(ValueError, match="positive"):
        use_cpu_cores(0)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_materialize_is_the_identity_with_identity_derivatives(dtype):
    x = jnp.linspace(-2, 3, 11, dtype=dtype)
    tree = {"a": x, "b": (x * 2, None, 1.5), "i": jnp.arange(3)}
    out = jax.jit(materialize)(tree)
    np.testing.assert_array_equal(out["a"], x)
    assert out["b"][1] is None and out["b"][2] == 1.5
    np.testing.assert_array_equal(out["i"], jnp.arange(3))

    def f(x):
        y = materialize((jnp.sin(x), x * x))
        return jnp.sum(y[0] * y[1])

    g = jax.jit(jax.grad(f))(x)
    np.testing.assert_allclose(g, jnp.cos(x) * x * x + 2 * x * jnp.sin(x), rtol=1e-5)
    _, t = jax.jvp(lambda x: materialize(x * 3), (x,), (jnp.ones_like(x),))
    np.testing.assert_allclose(t, 3.0)
    # under vmap, and the loops are really there on CPU (fusion boundaries, not folded away;
    # XLA may drop a program's only boundary, where there is nothing to recompute anyway)
    np.testing.assert_array_equal(jax.vmap(materialize)(x[:, None]), x[:, None])

    def chain(x):
        y = materialize([jnp.sin(x * k) for k in range(4)])
        z = materialize([a * b for a in y for b in y])
        return sum(z)

    hlo = jax.jit(chain).lower(x).compile().as_text()
    assert hlo.count(" while(") == 2
    np.testing.assert_allclose(
        jax.jit(chain)(x), sum(jnp.sin(x * k) for k in range(4)) ** 2, rtol=1e-5
    )


def _sines(x, accelerator):
    with fusion_boundaries(True, accelerator=accelerator):
        y = materialize([jnp.sin(x * k) for k in range(3)])
    return sum(y[i] * y[j] for i in range(3) for j in range(3))


def test_accelerator_boundaries_are_barriers_off_the_cpu_and_change_no_number():
    x = jnp.linspace(-2, 3, 11, dtype=jnp.float32)
    for accelerator, barriers in ((False, 0), (True, 1)):
        traced = jax.jit(_sines, static_argnums=1).trace(x, accelerator)
        gpu = traced.lower(lowering_platforms=("cuda",)).as_text()
        assert gpu.count("stablehlo.optimization_barrier") == barriers
        # on the CPU the boundary is the loop either way (no barrier: XLA:CPU would drop it)
        cpu = traced.lower().as_text()
        assert "optimization_barrier" not in cpu and cpu.count("stablehlo.while") == 1
    ref = sum(jnp.sin(x * k) for k in range(3)) ** 2
    np.testing.assert_allclose(jax.jit(_sines, static_argnums=1)(x, True), ref, rtol=1e-5)
    g = jax.jit(jax.grad(lambda x: jnp.sum(_sines(x, True))))(x)
    s = sum(jnp.sin(x * k) for k in range(3))
    np.testing.assert_allclose(g, 2 * s * sum(k * jnp.cos(x * k) for k in range(3)), rtol=2e-5)


def test_a_nested_library_jit_is_traced_again_for_another_boundary_state():
    from dqjax.kinematics import kinematics, panda

    chain, q = panda(), jnp.zeros((3, 7), jnp.float32)
    kinematics(chain, q)  # traced (and cached) first at the top level, without GPU barriers

    def inside(q):
        with fusion_boundaries(True, accelerator=True):
            return kinematics(chain, q)

    text = jax.jit(inside).trace(q).lower(lowering_platforms=("cuda",)).as_text()
    assert text.count("stablehlo.optimization_barrier") == 7  # the kinematics' boundaries
    top = jax.jit(lambda q: kinematics(chain, q)).trace(q).lower(lowering_platforms=("cuda",))
    assert "optimization_barrier" not in top.as_text()  # nor did they leak back


def test_boundary_keyed_jit_takes_static_arguments_by_position_or_name():
    from dqjax._numerics import boundary_keyed_jit

    f = boundary_keyed_jit(lambda x, k: jnp.tile(x, k), static_argnames=("k",))  # k concrete
    x = jnp.arange(3.0)
    np.testing.assert_array_equal(f(x, 2), jnp.tile(x, 2))
    np.testing.assert_array_equal(f(x, k=3), jnp.tile(x, 3))
    with pytest.raises(TypeError):
        f(x)  # a missing argument is still an error


def test_atan2_q1_against_numpy_and_derivatives():
    rng = np.random.default_rng(0)
    y = np.abs(rng.normal(size=20000)) * 10 ** rng.uniform(-8, 3, 20000)
    x = np.abs(rng.normal(size=20000)) * 10 ** rng.uniform(-8, 3, 20000)
    y[:3], x[:3] = [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]  # axes and the origin
    ref = np.arctan2(y, x)
    got32 = np.asarray(atan2_q1(jnp.asarray(y, jnp.float32), jnp.asarray(x, jnp.float32)))
    np.testing.assert_allclose(got32, ref, rtol=4e-7, atol=1e-7)
    got64 = np.asarray(atan2_q1(jnp.asarray(y), jnp.asarray(x)))
    np.testing.assert_allclose(got64, ref, rtol=1e-15, atol=0)
    # derivatives: (x dy - y dx) / r², zero at the origin
    dy, dx = jax.vmap(jax.grad(atan2_q1, argnums=(0, 1)))(
        jnp.asarray(y[3:200], jnp.float32), jnp.asarray(x[3:200], jnp.float32)
    )
    r2 = x[3:200] ** 2 + y[3:200] ** 2
    np.testing.assert_allclose(dy, x[3:200] / r2, rtol=1e-5)
    np.testing.assert_allclose(dx, -y[3:200] / r2, rtol=1e-5)
    g0 = jax.grad(atan2_q1, argnums=(0, 1))(jnp.float32(0), jnp.float32(0))
    assert all(float(v) == 0.0 for v in g0)


# ------------------------------------------------------------------------------------------------
# Worker processes pinned to cores (module-level functions: they travel by pickle)


def _where(x):
    import os

    return sorted(os.sched_getaffinity(0)), len(jax.devices()), jax.devices()[0].platform, 2 * x


def _fail(x):
    raise ValueError(f"task failed on purpose with {x}")


def _unpicklable_result():
    return lambda: 1


def _die():
    import os

    os._exit(3)


@pytest.mark.skipif(not hasattr(__import__("os"), "sched_setaffinity"), reason="Linux only")
def test_core_workers_are_pinned_one_device_processes():
    from dqjax.parallel import CoreWorkers, WorkerError, available_cores

    cores = available_cores()
    with CoreWorkers(2) as pool:
        assert pool.n == 2 and pool.cores == [cores[0], cores[1 % len(cores)]]
        each = pool.run_each(_where, [(1,), (2,)])
        for core, (affinity, n_devices, platform, _) in zip(pool.cores, each, strict=True):
            assert affinity == [core] and n_devices == 1 and platform == "cpu"
        assert [e[3] for e in each] == [2, 4]
        # Every task runs exactly once, whatever worker takes it.
        got = dict(pool.imap_unordered(_where, [(i,) for i in range(7)]))
        assert sorted(got) == list(range(7))
        assert [got[i][3] for i in range(7)] == [2 * i for i in range(7)]
        # Stopping early leaves no result behind for the next call.
        for _ in pool.imap_unordered(_where, [(i,) for i in range(4)]):
            break
        assert [e[3] for e in pool.run_each(_where, [(5,), (6,)])] == [10, 12]
        with pytest.raises(ValueError, match="one entry per worker"):
            pool.run_each(_where, [(1,)])
    with CoreWorkers(1) as pool:
        with pytest.raises(WorkerError, match="task failed on purpose with 5"):
            list(pool.imap_unordered(_fail, [(5,)]))
    with CoreWorkers(1) as pool:
        with pytest.raises(WorkerError, match="pickle"):
            pool.run_each(_unpicklable_result, [()])  # reported, not lost in a queue thread
    with CoreWorkers(1) as pool:
        with pytest.raises(WorkerError, match="died .exit code 3"):
            pool.run_each(_die, [()])
    with CoreWorkers(1) as pool:
        with pytest.raises(
            (AttributeError, TypeError, pickle.PicklingError), match="lambda|pickle"
        ):
            pool.run_each(lambda: 1, [()])  # not importable by name: refused in the caller
        assert pool.run_each(_where, [(4,)])[0][3] == 8  # the worker is still usable
    # A function that only the parent can import (as one defined in a notebook): a clear error.
    only_here = types.ModuleType("dqjax_test_only_in_the_parent")
    exec("def f():\n    return 1\n", only_here.__dict__)
    sys.modules[only_here.__name__] = only_here
    try:
        with CoreWorkers(1) as pool:
            with pytest.raises(WorkerError, match="could not unpickle task"):
                pool.run_each(only_here.f, [()])
    finally:
        del sys.modules[only_here.__name__]
    with pytest.raises(ValueError, match="positive number of workers"):
        CoreWorkers(0)


_CACHED = textwrap.dedent(
    """
    import json, os, sys
    from dqjax.parallel import enable_compilation_cache
    folder = enable_compilation_cache(sys.argv[1])
    import jax, numpy as np
    from dqjax import loop as R
    from dqjax.kinematics import forward_kinematics, panda, sample_configurations
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # cache even tiny ones
    chain = panda()
    q0 = sample_configurations(chain, jax.random.PRNGKey(1), (4,), 0.3, dtype=np.float32)
    goal = forward_kinematics(chain, q0[::-1])
    out = R.rollout(chain, "proportional", {}, q0, goal, steps=20)
    print(json.dumps({"folder": folder, "files": sorted(os.listdir(folder)),
                      "err": np.asarray(out.metrics["final_pos_err"]).tolist()}))
    """
)


def test_compilation_cache_is_written_then_reused(tmp_path):
    def run(env_dir):
        env = {**__import__("os").environ, "DQJAX_CACHE_DIR": "off"}
        res = subprocess.run(
            [sys.executable, "-c", _CACHED, str(env_dir)],
            capture_output=True, text=True, check=True, env=env,
        )  # fmt: skip
        return json.loads(res.stdout.strip().splitlines()[-1])

    first, second = run(tmp_path / "c"), run(tmp_path / "c")
    assert first["folder"] == str(tmp_path / "c") and first["files"]  # programs were stored
    assert second["files"] == first["files"]  # the same programs: read back, none added
    assert second["err"] == first["err"]


def test_compilation_cache_folder_and_off_switch(tmp_path, monkeypatch):
    from dqjax.parallel import enable_compilation_cache

    monkeypatch.setenv("DQJAX_CACHE_DIR", "off")
    assert enable_compilation_cache() is None
    monkeypatch.setenv("DQJAX_CACHE_DIR", str(tmp_path))
    previous = jax.config.jax_compilation_cache_dir
    try:
        folder = enable_compilation_cache()
        # A subfolder per CPU type and JAX version, under the given folder.
        assert folder.startswith(str(tmp_path)) and jax.__version__ in folder
        assert jax.config.jax_compilation_cache_dir == folder
    finally:
        jax.config.update("jax_compilation_cache_dir", previous)


@pytest.mark.parametrize("concurrent", [False, True])
def test_run_concurrently_keeps_order_settings_and_errors(monkeypatch, concurrent):
    """``run_concurrently``: the jobs' results in order; with the cores for it each job in a
    thread of its own, with the caller's float64 setting (a per-thread JAX setting), and the
    first failing job's exception raised once all have ended; else in turn, up to a failure."""
    import threading

    from dqjax import parallel

    monkeypatch.setattr(parallel, "compiles_concurrently", lambda: concurrent)
    seen, done = [], []

    def job(i):
        def run():
            seen.append(threading.current_thread().name)
            done.append(i)
            return i, jnp.zeros(1).dtype

        return run

    with jax.enable_x64(True):
        out = parallel.run_concurrently([job(0), job(1), job(2)])
    assert [i for i, _ in out] == [0, 1, 2] and all(d == jnp.float64 for _, d in out)
    assert all(n.startswith("dqjax-compile-job") for n in seen) == concurrent
    assert len(set(seen)) == (3 if concurrent else 1)

    def fail():
        raise ValueError("job failed")

    done.clear()
    with pytest.raises(ValueError, match="job failed"):
        parallel.run_concurrently([fail, job(1)])
    assert done == ([1] if concurrent else [])  # in threads the other job still ran
