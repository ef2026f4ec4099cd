"""A sweep compiles each of its programs once: controllers and gains are per-row data of one
rollout, and the sampler, the trial descriptors and the failure causes run on fixed shapes, so
neither the number of controllers nor a shorter last chunk compiles anything again."""

from __future__ import annotations

import logging
import re
from collections import Counter
from pathlib import Path

import jax

from dqjax import config, sweep

_FINISHED = re.compile(r"Finished XLA compilation of jit\((\w+)\)")


class _Compiles(logging.Handler):
    """Collects the names of the programs XLA compiles (JAX's compile log)."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.names: list[str] = []

    def emit(self, record):
        m = _FINISHED.search(record.getMessage())
        if m:
            self.names.append(m.group(1))


def _dqjax_functions() -> set[str]:
    """Names of the functions defined in the dqjax package (the programs dqjax compiles; the
    rest of the log are JAX's own single-primitive programs)."""
    root = Path(sweep.__file__).parent
    names = set()
    for path in root.rglob("*.py"):
        names.update(re.findall(r"^\s*def (\w+)\(", path.read_text(), re.MULTILINE))
    return names


def test_a_sweep_of_3_controllers_x_2_gains_compiles_each_program_once(tmp_path, monkeypatch):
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
