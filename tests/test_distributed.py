"""Sweeps spread by JAX's own runtime: the trials of a chunk sharded over local devices, the
chunks over processes (``jax.distributed``). The table never depends on either: compared row for
row with a single-device, single-process run; a process killed in the middle of its share and
restarted with ``--resume`` loses and duplicates nothing."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pandas as pd
import pytest
from conftest import FAST_COMPILE_FLAG

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
SWEEP = [
    "sweep", "--trials", "10", "--chunk-size", "3", "--goal", "configuration",
    "--controllers", "proportional,decoupled", "--gain", "k_all=1,2", "--duration", "0.02",
    "--device", "cpu", "--no-progress", "--no-figures",
]  # fmt: skip
# 4 chunks (3, 3, 3, 1 trials) of 4 settings: process 0 computes chunks 0 and 2, process 1
# chunks 1 and 3.


def _env(cache: Path, **extra) -> dict:
    # One CPU device per process and a shared compilation cache: the test's processes run the
    # same programs, compiled once.
    env = {**os.environ, "DQJAX_CPU_DEVICES": "1", "DQJAX_CACHE_DIR": str(cache)}
    env["PYTHONPATH"] = f"{ROOT}{os.pathsep}{env.get('PYTHONPATH', '')}"
    env.pop("XLA_FLAGS", None)
    env.update(extra)
    # the suite's compile-time flag (tests/conftest.py), beside the test's own device count
    flags = " ".join(f for f in (env.get("XLA_FLAGS", ""), FAST_COMPILE_FLAG) if f)
    if flags:
        env["XLA_FLAGS"] = flags
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(out: Path, cache: Path, extra=(), **env) -> subprocess.Popen:
    cmd = [sys.executable, str(TESTS / "sweep_processes.py"), *SWEEP, "--out", str(out), *extra]
    return subprocess.Popen(
        cmd, env=_env(cache, **env), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def _processes(out: Path, cache: Path, extra=(), gates=(None, None)) -> list[subprocess.Popen]:
    port = _free_port()
    procs = []
    for i, gate in enumerate(gates):
        dist = [
            "--coordinator",
            f"127.0.0.1:{port}",
            "--num-processes",
            "2",
            "--process-id",
            str(i),
        ]
        env = {"DQJAX_TEST_GATE": str(gate)} if gate else {}
        procs.append(_start(out, cache, [*dist, *extra], **env))
    return procs


def _finish(procs, timeout=240) -> list[str]:
    logs = []
    for p in procs:
        text, _ = p.communicate(timeout=timeout)
        assert p.returncode == 0, text[-3000:]
        logs.append(text)
    return logs


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("xla-cache")


@pytest.fixture(scope="module")
def one_process(tmp_path_factory, cache):
    """The reference: the same sweep in one process with one device."""
    out = tmp_path_factory.mktemp("one")
    _finish([_start(out, cache)])
    return pd.read_parquet(out / "results.parquet")


def test_a_killed_process_resumes_and_process_0_merges_the_table_of_one(
    tmp_path, cache, one_process
):
    """Two processes, process 1 killed after its first chunk (process 0 with it: the job ends);
    restarted with ``--resume``, they compute only what is missing and process 0 merges the same
    table as one process, with no row lost or duplicated. (One test for both: each two-process
    run is two compilations' worth of CPU time.)"""
    out = tmp_path / "killed"
    gate = tmp_path / "gate"
    procs = _processes(out, cache, gates=(None, gate))
    deadline = time.monotonic() + 240
    while not gate.exists():  # process 1 has written its first chunk and waits before the second
        assert time.monotonic() < deadline and procs[1].poll() is None, procs[1].stdout.read()
        time.sleep(0.2)
    for p in procs[::-1]:  # killed in the middle of its share; process 0 with it (the job ends)
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    chunks = out / "chunks"
    kept = {p.name: p.stat().st_mtime_ns for p in chunks.glob("chunk-*.parquet")}
    assert "chunk-00001.parquet" in kept and "chunk-00003.parquet" not in kept
    assert not (out / "COMPLETE").exists()
    logs = _finish(_processes(out, cache, extra=["--resume"]))
    assert "resuming: 1 of this process's 2 chunks" in logs[1]
    assert "process 1 of 2 wrote 2 chunk(s)" in logs[1]
    for name, mtime in kept.items():  # nothing on disk was computed again
        assert (chunks / name).stat().st_mtime_ns == mtime, name
    assert sorted(p.name for p in chunks.iterdir()) == [f"chunk-{i:05d}.parquet" for i in range(4)]
    merged = pd.read_parquet(out / "results.parquet")
    assert not merged.duplicated(["trial", "setting_index"]).any()
    pd.testing.assert_frame_equal(merged, one_process)
    assert json.loads((out / "COMPLETE").read_text())["rows"] == 40


_SHARDED = textwrap.dedent(
    """
    import json, sys
    import jax
    import pandas as pd
    from dqjax import config, sweep
    assert len(jax.devices()) == 4
    tables = {}
    for devices in ("1", "4"):
        cfg = config.from_mapping({
            "trials": 7, "chunk_size": 3, "goal": "configuration", "duration": 0.05,
            "controllers": ["bounded", "decoupled", "sjoberg"], "gains": {"k_all": [1, 3]},
            "devices": devices, "out": sys.argv[1] + "/d" + devices,
        })
        tables[devices] = sweep.run_sweep(cfg, progress=False, figures=False,
                                          log=lambda m: None).table
    pd.testing.assert_frame_equal(tables["1"], tables["4"])
    print(json.dumps({"rows": len(tables["4"])}))
    """
)


def test_a_sweep_sharded_over_four_devices_equals_one_device(tmp_path):
    """Chunks of 3, 3 and 1 trials × 6 settings (batches of 18 rows, padded to 20 on four
    devices), three laws in one batch: the same table row for row."""
    env = _env(tmp_path / "cache", XLA_FLAGS="--xla_force_host_platform_device_count=4")
    env["DQJAX_CACHE_DIR"] = "off"
    res = subprocess.run(
        [sys.executable, "-c", _SHARDED, str(tmp_path)], env=env, capture_output=True, text=True
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert json.loads(res.stdout.strip().splitlines()[-1])["rows"] == 7 * 6


_TUNING = textwrap.dedent(
    """
    import json
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from dqjax import tuning
    from dqjax.kinematics import forward_kinematics, panda, sample_configurations
    from dqjax.kinematics.solve import PAPER_SOLVE
    assert len(jax.devices()) == 4
    chain = panda()
    k0, k1 = jax.random.split(jax.random.PRNGKey(2))
    q0 = sample_configurations(chain, k0, (6,), 0.3, dtype=np.float64)  # 6: padded to 8
    goal = forward_kinematics(chain, sample_configurations(chain, k1, (6,), 0.3, np.float64))
    params = tuning.to_params({"k_r": 2.0, "k_t": 1.5})
    weights = tuning.Objective(integrated_error=1.0, screw_deviation=10.0, joint_travel=0.1)
    # the paper's solve and the ideal plant: the smallest gradient program to compile
    common = dict(plant="ideal", steps=40, dt=0.01, weights=weights, solve=PAPER_SOLVE)
    out = {}
    for devices in (1, 4):
        # the gradient only (each program is a compilation of tens of seconds here): the
        # objective without gradient is the same sharded function (tuning._sharded)
        value, grads = tuning.value_and_grad(
            params, chain, "proportional", q0, goal, devices=devices, **common
        )
        out[devices] = {"value": float(value), "grads": {k: float(v) for k, v in grads.items()}}
    print(json.dumps(out))
    """
)


def test_tuning_gradient_is_averaged_over_trials_sharded_over_four_devices(tmp_path):
    """The objective and its gradient over 6 trials sharded over four devices (padded to 8 with
    rows of weight 0) equal the single-device ones (float64, to summation-order rounding)."""
    env = _env(tmp_path / "cache", XLA_FLAGS="--xla_force_host_platform_device_count=4")
    env["DQJAX_CACHE_DIR"] = "off"
    res = subprocess.run([sys.executable, "-c", _TUNING], env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    one, four = out["1"], out["4"]
    assert four["value"] == pytest.approx(one["value"], rel=1e-10)
    for name, g in one["grads"].items():
        assert g != 0 and four["grads"][name] == pytest.approx(g, rel=1e-9, abs=1e-14), name
