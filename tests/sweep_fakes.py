"""A fake sweep evaluator that other processes can import (tests/test_sweep_lock.py).

Run as ``sweep_fakes.main([OUT, MODE, TAG, GATE])`` (a subprocess: ``python -c "import sys;
sys.path.insert(0, TESTS); import sweep_fakes; sys.exit(sweep_fakes.main())" OUT MODE TAG GATE``),
it runs a tiny sweep (6 trials, chunks of 2, one controller) into OUT with
``MODE`` ``plain``, ``resume`` or ``overwrite``; every row carries ``TAG`` (which run wrote it).
With ``GATE``, the evaluator creates ``GATE.started`` before its first chunk (the lock is held
then) and waits until ``GATE.go`` exists. It prints ``chunk START STOP`` for each chunk it
computes, then ``done``, or ``error: MESSAGE`` and exits with 2 on a :class:`ConfigError`.
No JAX program is compiled.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from dqjax import config, results, sweep
from dqjax.config import ConfigError

VALUES = {"trials": 6, "chunk_size": 2, "controllers": ["proportional"]}


def fake_context(cfg):
    return {"settings": [(name, {}) for name in cfg.controllers]}


def fake_rows(seed, settings, start, stop, **columns):
    """The rows of a fake chunk: deterministic per (seed, trial, setting), independent of the
    chunking; ``columns`` are added to every row (after ``setting``)."""
    rows = []
    for s, (name, gains) in enumerate(settings):
        for trial in range(start, stop):
            rng = np.random.default_rng([seed, trial, s])
            rows.append(
                {
                    "trial": trial,
                    "controller": name,
                    "setting_index": s,
                    "setting": results.setting_label(gains),
                    **columns,
                    "converged": bool(rng.random() < 0.8),
                    "diverged": False,
                    "t_converge": float(rng.exponential(1.0)),
                    "rms_dev_screw": float(rng.exponential(1e-3)),
                    "rms_dev_line": float(rng.exponential(1e-2)),
                    "joint_travel": float(rng.exponential(1.0)),
                }
            )
    return pd.DataFrame(rows)


def make_evaluator(tag: str, gate: str | None = None, log=print):
    first = [True]

    def evaluate(cfg, ctx, start, stop):
        if gate and first[0]:
            first[0] = False
            Path(gate + ".started").write_text(str(os.getpid()))
            deadline = time.monotonic() + 60
            while not Path(gate + ".go").exists():
                if time.monotonic() > deadline:
                    raise TimeoutError(f"{gate}.go never appeared")
                time.sleep(0.02)
        log(f"chunk {start} {stop}")
        return fake_rows(cfg.seed, ctx["settings"], start, stop, tag=tag)

    return evaluate


def run(out, mode: str = "plain", tag: str = "x", gate: str | None = None, log=print, **kw):
    cfg = config.from_mapping({**VALUES, "out": str(out)})
    return sweep.run_sweep(
        cfg,
        resume=mode == "resume",
        overwrite=mode == "overwrite",
        progress=False,
        figures=False,
        context_builder=fake_context,
        evaluate_chunk=make_evaluator(tag, gate, log),
        log=lambda msg: None,
        **kw,
    )


def main(argv: list[str] | None = None) -> int:
    out, mode, tag, *rest = sys.argv[1:] if argv is None else argv
    try:
        run(out, mode, tag, rest[0] if rest else None, log=lambda m: print(m, flush=True))
    except ConfigError as exc:
        print(f"error: {exc}", flush=True)
        return 2
    print("done", flush=True)
    return 0
