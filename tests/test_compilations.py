"""A sweep compiles each of its programs once: controllers and gains are per-row data of one
rollout, and the sampler, the trial descriptors and the failure causes run on fixed shapes, so
neither the number of controllers nor a shorter last chunk compiles anything again."""

from __future__ import annotations

import logging
import re
from collections import Counter
from pathlib import Path

import jax
import pytest

from dqjax import config, sweep

_FINISHED = re.compile(r"Finished XLA compilation of jit\((\w+)\)")


class _Compiles(logging.Handler):
    """Collects the names of the programs XLA compiles (JAX's compile log)."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.names: list[str] = []
        self.threads: dict[str, set[str]] = {}  # program -> the threads that compiled it

    def emit(self, record):
        m = _FINISHED.search(record.getMessage())
        if m:
            self.names.append(m.group(1))
            self.threads.setdefault(m.group(1), set()).add(record.threadName)


def _dqjax_functions() -> set[str]:
    """Names of the functions defined in the dqjax package (the programs dqjax compiles; the
    rest of the log are JAX's own single-primitive programs)."""
    root = Path(sweep.__file__).parent
    names = set()
    for path in root.rglob("*.py"):
        names.update(re.findall(r"^\s*def (\w+)\(", path.read_text(), re.MULTILINE))
    return names


@pytest.mark.parametrize("concurrent", [False, True], ids=["one-by-one", "side-by-side"])
def test_a_sweep_of_3_controllers_x_2_gains_compiles_each_program_once(
    tmp_path, monkeypatch, concurrent
):
    """Also with the compile-ahead's programs compiled side by side in threads (as on a machine
    of many cores: ``dqjax.parallel.run_concurrently``)."""
    from dqjax import parallel

    cfg = config.from_mapping(
        {
            "controllers": ["proportional", "sjoberg", "decoupled"],
            "gains": {"k_all": [1, 3]},
            "trials": 10,
            "chunk_size": 6,  # two chunks, the second shorter
            "duration": 0.02,
            "out": str(tmp_path),
        }
    )
    jax.clear_caches()  # programs of earlier tests in this process must not hide a compilation
    handler = _Compiles()
    logger = logging.getLogger("jax")
    logger.addHandler(handler)
    per_chunk: list[list[str]] = []

    real = sweep.evaluate_chunk_rollout

    def evaluate_chunk(cfg, ctx, start, stop):
        before = len(handler.names)
        table = real(cfg, ctx, start, stop)
        per_chunk.append(handler.names[before:])
        return table

    # in place of the default evaluator (and compiling ahead in a thread, as on a machine of many
    # cores: every program still compiles once)
    monkeypatch.setattr(sweep, "evaluate_chunk_rollout", evaluate_chunk)
    monkeypatch.setattr(sweep, "_compile_ahead_pays", lambda: True)
    monkeypatch.setattr(parallel, "compiles_concurrently", lambda: concurrent)
    # JAX logs every compilation at DEBUG level (``jax.log_compiles`` only raises the level, and
    # only in its own thread: the sweep compiles in a second one)
    level, propagate = logger.level, logger.propagate
    logger.setLevel(logging.DEBUG)
    logger.propagate = False
    try:
        res = sweep.run_sweep(cfg, progress=False, figures=False, log=lambda msg: None)
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
        logger.propagate = propagate
    assert res.complete and len(res.table) == 10 * 6
    counts = Counter(handler.names)
    ours = {name: k for name, k in counts.items() if name in _dqjax_functions()}
    assert {"_ik_rows", "_draw_screw_candidates", "_trial_geometry"} <= set(ours), counts
    rollouts = counts["_core_static"] + counts["_sharded"]
    assert rollouts == 1, counts  # six settings, three laws: one compiled rollout
    assert max(ours.values()) == 1, ours
    assert len(per_chunk) == 2 and per_chunk[1] == [], per_chunk  # the shorter chunk: nothing
    # side by side: the rollout and the descriptors were compiled in their own threads
    rollout = "_core_static" if counts["_core_static"] else "_sharded"
    where = {handler.threads[name].pop() for name in ("_trial_geometry", rollout)}
    if concurrent:
        assert len(where) == 2 and all(t.startswith("dqjax-compile-job") for t in where), where
    else:
        assert where == {"dqjax-compile-ahead"}, where


@pytest.mark.parametrize("ahead", [True, False], ids=["compiled-ahead", "first-chunk-alone"])
def test_chunks_overlapped_on_an_accelerator_give_the_same_table(tmp_path, monkeypatch, ahead):
    """On an accelerator two chunks are in flight (one's rollout on the device, the other's table
    on the host; ``sweep._overlap_pays``): forced here on the CPU, the table equals the one of
    chunks run one after the other, and the chunks ran in the worker threads, both at once when
    the programs were compiled ahead; without, the first chunk runs alone (two threads must not
    compile its programs twice)."""
    import threading
    import time

    import pandas as pd

    def cfg_in(name):
        return config.from_mapping(
            {
                "controllers": ["proportional", "sjoberg", "decoupled"],
                "gains": {"k_all": [1, 3]},
                "trials": 10,
                "chunk_size": 6,  # the previous test's programs (this module's jit caches)
                "duration": 0.02,
                "out": str(tmp_path / name),
            }
        )

    sequential = sweep.run_sweep(cfg_in("one"), progress=False, figures=False, log=lambda m: None)
    real = sweep.evaluate_chunk_rollout
    running, seen = [0], []
    lock = threading.Lock()

    def evaluate_chunk(cfg, ctx, start, stop):
        with lock:
            running[0] += 1
            seen.append((threading.current_thread().name, running[0], jax.config.jax_enable_x64))
        time.sleep(0.5)  # both chunks are submitted before either ends
        try:
            return real(cfg, ctx, start, stop)
        finally:
            with lock:
                running[0] -= 1

    monkeypatch.setattr(sweep, "evaluate_chunk_rollout", evaluate_chunk)
    monkeypatch.setattr(sweep, "_overlap_pays", lambda: True)
    monkeypatch.setattr(sweep, "_compile_ahead_pays", lambda: ahead)
    overlapped = sweep.run_sweep(cfg_in("two"), progress=False, figures=False, log=lambda m: None)
    assert len(seen) == 2 and all(name.startswith("dqjax-chunk") for name, _, _ in seen), seen
    # compiled ahead: the two chunks were in flight together; else the first ran alone
    assert max(k for _, k, _ in seen) == (2 if ahead else 1), seen
    assert all(x64 == jax.config.jax_enable_x64 for _, _, x64 in seen)  # the caller's settings
    pd.testing.assert_frame_equal(overlapped.table, sequential.table)
    pd.testing.assert_frame_equal(overlapped.summary, sequential.summary)
