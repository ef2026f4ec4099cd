"""One writer per sweep folder (dqjax.folder_lock), the completion marker, the input limits.

The races start a real second process (tests/sweep_fakes.py, a fake evaluator: no JAX program
is compiled) that holds the folder's lock while it waits on a gate file; the test process then
tries the same folder.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import sweep_fakes

from dqjax import cli, config, sweep
from dqjax.config import ConfigError
from dqjax.folder_lock import LOCK_FILE, FolderLock, read_holder

TESTS = str(Path(__file__).resolve().parent)
SCRIPT = (
    f"import sys; sys.path.insert(0, {TESTS!r}); import sweep_fakes; sys.exit(sweep_fakes.main())"
)


class Holder:
    """A sweep in another process that holds the folder's lock until :meth:`finish`."""

    def __init__(self, out: Path, mode: str, gate: Path):
        self.gate = str(gate)
        env = {**os.environ, "JAX_PLATFORMS": "cpu"}
        self.proc = subprocess.Popen(
            [sys.executable, "-c", SCRIPT, str(out), mode, "first", self.gate],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
        )
        deadline = time.monotonic() + 60
        while not Path(self.gate + ".started").exists():  # its evaluator runs: the lock is held
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.proc.kill()
                raise AssertionError(f"the first sweep did not start: {self.proc.communicate()}")
            time.sleep(0.02)

    def finish(self) -> tuple[int, str]:
        Path(self.gate + ".go").write_text("")
        out, _ = self.proc.communicate(timeout=60)
        return self.proc.returncode, out


def second(out, mode, calls):
    return sweep_fakes.run(out, mode, tag="second", log=calls.append)


def rows_by_tag(out: Path) -> set[str]:
    return set(pd.read_parquet(out / sweep.RESULTS_FILE)["tag"])


@pytest.mark.parametrize("mode", ["plain", "resume", "overwrite"])
def test_a_second_writer_is_refused_and_the_first_finishes(tmp_path, mode):
    out = tmp_path / "sweep"
    if mode == "resume":  # both resume the same interrupted sweep
        sweep_fakes.run(out, "plain", tag="first", stop_after=1, log=lambda m: None)
    first = Holder(out, "resume" if mode == "resume" else "plain", tmp_path / "gate")
    try:
        calls: list[str] = []
        with pytest.raises(ConfigError) as info:
            second(out, mode, calls)
        msg = str(info.value)
        assert "\n" not in msg and "in use by another sweep" in msg
        assert f"pid {first.proc.pid}@{socket.gethostname()} since " in msg
        assert calls == []  # the second computed nothing
        assert not (out / sweep.COMPLETE_FILE).exists()  # and deleted or marked nothing
    finally:
        code, text = first.finish()
    assert code == 0, text
    computed = [line for line in text.splitlines() if line.startswith("chunk ")]
    assert len(computed) == (2 if mode == "resume" else 3)  # only the missing chunks
    assert rows_by_tag(out) == {"first"} and sweep.is_complete(out)
    assert len(pd.read_parquet(out / sweep.RESULTS_FILE)) == 6
    assert read_holder(out) == {}  # released: no holder recorded


def test_a_lock_of_a_killed_sweep_is_taken_over(tmp_path):
    out = tmp_path / "sweep"
    first = Holder(out, "plain", tmp_path / "gate")
    holder = read_holder(out)
    assert holder["pid"] == first.proc.pid and holder["host"] == socket.gethostname()
    first.proc.kill()  # the kernel releases its flock; the lock file still names it
    first.proc.wait()
    assert read_holder(out)["pid"] == first.proc.pid
    with pytest.raises(ConfigError, match="incomplete.*--resume"):
        sweep_fakes.run(out, "plain", tag="second", log=lambda m: None)
    res = sweep_fakes.run(out, "resume", tag="second", log=lambda m: None)
    assert res.complete and rows_by_tag(out) == {"second"}


def test_a_stale_lock_file_with_a_dead_pid_is_taken_over(tmp_path):
    out = tmp_path / "sweep"
    out.mkdir()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = {"pid": dead.pid, "host": socket.gethostname(), "since": "2020-01-01T00:00:00"}
    (out / LOCK_FILE).write_text(json.dumps(stale))
    seen = []

    def evaluate(cfg, ctx, start, stop):
        seen.append(read_holder(out))
        return sweep_fakes.make_evaluator("x", log=lambda m: None)(cfg, ctx, start, stop)

    cfg = config.from_mapping({**sweep_fakes.VALUES, "out": str(out)})
    res = sweep.run_sweep(
        cfg,
        progress=False,
        figures=False,
        context_builder=sweep_fakes.fake_context,
        evaluate_chunk=evaluate,
        log=lambda m: None,
    )
    assert res.complete
    assert seen[0]["pid"] == os.getpid() and seen[0]["since"] != stale["since"]
    assert read_holder(out) == {}


def test_the_lock_is_exclusive_within_a_process_too(tmp_path):
    with FolderLock(tmp_path) as lock:
        assert lock.held
        with pytest.raises(ConfigError, match=f"pid {os.getpid()}@"):
            FolderLock(tmp_path).acquire()
    with FolderLock(tmp_path):  # released: free again
        pass


# ------------------------------------------------------------------------------------------------
# The completion marker


def test_a_sweep_killed_during_the_figures_is_finished_by_resume(tmp_path, monkeypatch):
    from dqjax import plotting

    out = tmp_path / "sweep"
    cfg = config.from_mapping({**sweep_fakes.VALUES, "out": str(out)})
    calls: list[str] = []

    def run(**kw):
        return sweep.run_sweep(
            cfg,
            progress=False,
            context_builder=sweep_fakes.fake_context,
            evaluate_chunk=sweep_fakes.make_evaluator("x", log=calls.append),
            log=lambda m: None,
            **kw,
        )

    def killed(*args, **kwargs):
        raise KeyboardInterrupt  # as a Ctrl-C (or kill) while the figures are drawn

    with monkeypatch.context() as m:
        m.setattr(plotting, "table_figures", killed)
        with pytest.raises(KeyboardInterrupt):
            run()
    assert (out / sweep.RESULTS_FILE).is_file() and len(calls) == 3
    assert not sweep.is_complete(out)  # results exist, but the run did not finish
    with pytest.raises(ConfigError, match="incomplete.*--resume"):
        run()
    calls.clear()
    res = run(resume=True)
    assert res.complete and calls == []  # no chunk computed again
    assert sweep.is_complete(out)
    marker = json.loads((out / sweep.COMPLETE_FILE).read_text())
    assert marker["complete"] is True and marker["rows"] == 6 and marker["figures"] is True
    assert len(list((out / sweep.FIGURE_DIR).glob("*.png"))) == 4
    assert out / sweep.COMPLETE_FILE == res.files[-1]  # the last file written
    with pytest.raises(ConfigError, match=r"already holds a sweep \(complete\)"):
        run()


def test_the_marker_is_removed_when_a_run_starts_writing(tmp_path):
    out = tmp_path / "sweep"
    sweep_fakes.run(out, log=lambda m: None)
    assert sweep.is_complete(out)
    states = []

    def evaluate(cfg, ctx, start, stop):
        states.append(sweep.is_complete(out))
        return sweep_fakes.make_evaluator("y", log=lambda m: None)(cfg, ctx, start, stop)

    cfg = config.from_mapping({**sweep_fakes.VALUES, "out": str(out)})
    sweep.run_sweep(
        cfg,
        overwrite=True,
        progress=False,
        figures=False,
        context_builder=sweep_fakes.fake_context,
        evaluate_chunk=evaluate,
        log=lambda m: None,
    )
    assert states == [False] * 3 and sweep.is_complete(out) and rows_by_tag(out) == {"y"}


# ------------------------------------------------------------------------------------------------
# Every input checked before anything is written


@pytest.mark.parametrize(
    "argv, words",
    [
        (["--seed", "1180591620717411303424"], ["seed", "2**32"]),
        (["--seed", str(10**400)], ["seed", "2**32"]),
        (["--seed", "-1"], ["seed", "0 <= seed"]),
        (["--duration", "1e300"], ["duration", "[1e-9, 1e6] s"]),
        (["--dt", "0"], ["dt", "positive"]),
        (["--dt", "-0.001"], ["dt", "positive"]),
        (["--duration", "nan"], ["duration", "finite"]),
        (["--duration", "inf"], ["duration", "finite"]),
        (["--tau", "nan"], ["tau", "finite"]),
        (["--pos-tol", "inf"], ["pos_tol", "finite"]),
        (["--gain", "k_r=1e400"], ["k_r", "finite"]),
        (["--duration", "1e5", "--dt", "1e-6"], ["1e11 steps", "at most 1e8", "--dt"]),
        (["--trials", "1000000000000"], ["trials", "at most 1e9"]),
        (["--chunk-size", "1000000000000"], ["chunk_size", "at most 1e9"]),
        (["--trials", "100000000", "--duration", "100"], ["trial-steps", "at most 1e13"]),
        (["--trials", "1000000000", "--duration", "0.001", "--dt", "0.001"], ["trials", "memory"]),
    ],
)
def test_bad_values_give_one_line_errors_and_write_nothing(tmp_path, capsys, argv, words):
    out = tmp_path / "out"
    code = cli.main(["sweep", *argv, "--no-progress", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dqjax: error:"), err
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0]
    assert not out.exists()


def test_a_chunk_too_large_for_the_memory_is_refused(tmp_path, capsys, monkeypatch):
    """A sweep that fits with a smaller chunk: the error names the largest chunk size that fits."""
    values = {
        "trials": 10**6,
        "chunk_size": 10**6,
        "controllers": ["proportional"],
        "goal": "configuration",
        "workers": 1,
    }
    cfg = config.from_mapping(values)
    est = config.estimate(cfg, memory=2**40)
    assert est["rows"] == 10**6 and est["chunk_rows"] == 10**6 and est["settings"] == 1
    row = config.ROW_BYTES["float32"]
    assert est["chunk_bytes"] == 10**6 * (config.ROLLOUT_BYTES["float32"] + 2 * row)
    assert est["table_bytes"] == 10**6 * row
    during = est["trials_bytes"] + est["table_bytes"] + est["chunk_bytes"]
    merging = est["trials_bytes"] + config.MERGE_COPIES * est["table_bytes"]
    assert est["sampler_bytes"] == 10**6 * config.SAMPLER_BYTES["configuration"]
    assert est["peak_bytes"] == pytest.approx(
        config.MEMORY_SAFETY * max(est["sampler_bytes"], during, merging)
    )
    assert est["sampler_bytes"] < merging < during
    memory = int(config.MEMORY_SAFETY * (during + merging) / 2)  # merging fits, the chunk not
    monkeypatch.setattr(config, "total_memory", lambda: memory)
    suggested = config.estimate(cfg)["max_chunk_size"]
    assert 1 <= suggested < 10**6
    smaller = config.from_mapping({**values, "chunk_size": suggested})
    assert config.check_memory(smaller)["peak_bytes"] <= memory  # the suggestion fits
    out = tmp_path / "out"
    argv = ["sweep", "--trials", "1000000", "--chunk-size", "1000000", "--goal", "configuration"]
    argv += ["--workers", "1", "--controllers", "proportional", "--out", str(out)]
    code = cli.main(argv)
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "chunk_size: a chunk of 1000000 trials" in err
    assert f"use --chunk-size {suggested} or less" in err
    assert not out.exists()
    with pytest.raises(ConfigError, match="chunk_size"):  # run_sweep checks it too
        sweep.run_sweep(
            config.from_mapping({**values, "out": str(out)}),
            context_builder=sweep_fakes.fake_context,
            evaluate_chunk=sweep_fakes.make_evaluator("x"),
        )
    assert not out.exists()


def test_limits_at_the_boundary():
    ok = config.from_mapping({"seed": 2**32 - 1, "duration": 1e6, "dt": 1e-2, "trials": 1})
    assert ok.steps == 10**8
    with pytest.raises(ConfigError, match="seed"):
        config.from_mapping({"seed": 2**32})
    with pytest.raises(ConfigError, match="steps per trial"):
        config.from_mapping({"duration": 1e6, "dt": 0.99e-2})
    assert config.total_memory() > 2**28  # the machine's memory is read
