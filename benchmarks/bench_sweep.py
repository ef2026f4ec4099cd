"""Whole jobs: the wall time of a sweep, split into phases, cold and warm.

A job (``--job``) is a ``dqjax sweep`` command run in a fresh process, as a user runs it, so that
process start, imports and JAX's start-up count. Inside that process the phases are timed by
wrapping the sweep's functions (this harness only; the library has no timing state), and JAX's
compilation events (``jax.monitoring``: tracing, lowering, XLA compile or a cache load) are
attributed to the phase that caused them:

- ``start_imports``: from spawning the process to the sweep's first line (Python, dqjax, JAX);
- ``sampling_compile`` / ``sampling_run``: drawing the trials (the screw sampler's IK check);
- ``rollout_compile`` / ``rollout_run``: the closed-loop rollouts of every chunk;
- ``table``: trial descriptors, failure causes and the pandas tables of the chunks, and the
  summary where it is not computed beside the figures (``summary_beside_figures``, not part of
  the sum) (compilations included: ``table_compile``);
- ``parquet``: the chunk files and ``results.parquet`` (which is written in a thread while the
  figures are drawn: ``parquet_beside_figures``, not part of the sum); ``figures``: the PNGs;
- ``other``: the rest of the wall time (argument checks, the summary print, process exit).

Where a sweep overlaps its chunks (two in flight on an accelerator: ``dqjax.sweep._overlap_pays``)
the rollouts and tables run in two threads at once: the row then gives the chunk loop's wall
time (``chunks_overlapped_wall_s``) with the threads' sums beside it (``thread_rollout_s``,
``thread_table_s``), ``rollout_fraction`` is ``None`` and ``chunks_overlapped_fraction`` (the
loop's share, an upper bound of the rollouts') takes its place.

``rollout_fraction`` is ``rollout_run / wall``: the share of the job that is the computation the
user asked for. Runs: ``cold`` (``DQJAX_CACHE_DIR=off``: every program compiled), ``prime``
(an empty cache folder, filled; not a user's case, reported for completeness) and ``warm`` (the
same folder again: every program loaded).

    python benchmarks/bench_sweep.py --job demo                 # make demo's sweep, CPU
    python benchmarks/bench_sweep.py --job small                # the issue's 64-trial sweep
    python benchmarks/bench_sweep.py --job paper --device gpu   # 10,000 goals x 21 settings, 8 s
    python benchmarks/bench_sweep.py --job million --device gpu --runs cold

Writes ``benchmarks/results/sweep_<job>_<device>.json`` (``--out``) with the device, the job's
sizes (trials, settings, steps, trial-steps), the command, the date and every run's phases.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent


def _demo_args() -> list[str]:
    """``make demo``'s sweep arguments, read from ``dqjax.demo`` (its one source). Called in the
    parent only: importing dqjax starts JAX, which a child must not do before its set-up."""
    sys.path.insert(0, str(ROOT))
    from dqjax import demo  # noqa: PLC0415

    return demo.sweep_args()


# The jobs: `dqjax sweep` arguments, or a function returning them (the demo's: `dqjax.demo`).
JOBS = {
    "demo": _demo_args,
    "small": [
        "--trials", "64", "--duration", "1", "--controllers", "proportional,sjoberg,decoupled",
        "--gain", "k_all=1,3",
    ],
    # The paper-scale sweep (shared/design/measurements.md): 10,000 goals × every controller ×
    # 3 gains, 8 s with a 20 ms joint-velocity lag; one chunk (a GPU wants large batches).
    "paper": [
        "--trials", "10000", "--controllers", "all", "--gain", "k_all=1,3,10", "--plant", "lag",
        "--tau", "0.02", "--duration", "8", "--chunk-size", "10000",
    ],
    "million": [
        "--trials", "1000000", "--controllers", "all", "--gain", "k_all=3", "--plant", "lag",
        "--tau", "0.02", "--duration", "8", "--chunk-size", "100000",
    ],
}  # fmt: skip


def job_arguments(name: str) -> list[str]:
    """The ``dqjax sweep`` arguments of the job ``name`` (without ``--device``)."""
    job = JOBS[name]
    return list(job() if callable(job) else job)


# ------------------------------------------------------------------------------- child process


def _child(spec: dict) -> None:
    """Run one job with its phases timed; write them to ``spec["result"]``."""
    t_main = time.time()
    if spec.get("core") is not None:  # before JAX starts: its CPU thread pool follows the mask
        os.sched_setaffinity(0, {spec["core"]})
    import threading  # noqa: PLC0415

    import jax  # noqa: PLC0415

    from dqjax import cli, plotting, results, sweep  # noqa: PLC0415

    phases: dict[str, float] = {}
    compiles: dict[str, float] = {}
    local = threading.local()  # the phase stack of each thread (the sweep compiles in a second)

    def stack() -> list[str]:
        if not hasattr(local, "stack"):  # phases of another thread are kept apart: "thread:..."
            main = threading.current_thread() is threading.main_thread()
            local.stack = ["other" if main else "thread:other"]
        return local.stack

    # [phase, program, XLA compile (or cache load) s, its end in s since start], above 20 ms
    programs: list[list] = []

    def on_duration(event: str, duration: float, **kwargs) -> None:
        if event.startswith("/jax/core/compile/"):
            top = stack()[-1]
            compiles[top] = compiles.get(top, 0.0) + duration
            if event.endswith("backend_compile_duration") and duration >= 0.02:
                name = str(kwargs.get("fun_name", "?"))
                programs.append([top, name, round(duration, 3), round(time.time() - t_main, 2)])

    jax.monitoring.register_event_duration_secs_listener(on_duration)

    def timed(phase, fn):
        def wrapper(*args, **kwargs):
            main = threading.current_thread() is threading.main_thread()
            name = phase if main else f"thread:{phase}"
            stack().append(name)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                phases[name] = phases.get(name, 0.0) + time.perf_counter() - t0
                stack().pop()

        return wrapper

    sweep.build_context = timed("sampling", sweep.build_context)
    sweep.evaluate_chunk_rollout = timed("chunks", sweep.evaluate_chunk_rollout)
    results._chunk_metrics = timed("rollout", results._chunk_metrics)
    write_parquet = sweep._write_parquet_atomic
    chunk_files = timed("parquet_chunks", write_parquet)  # inside the chunk loop
    merged_file = timed("parquet", write_parquet)
    sweep._write_parquet_atomic = lambda table, path: (
        chunk_files if Path(path).parent.name == "chunks" else merged_file
    )(table, path)
    sweep.summarize = timed("summary", sweep.summarize)
    # the merged table: its ordering (earlier checkouts: concatenated, then sorted by _order)
    merge_name = "_merge" if hasattr(sweep, "_merge") else "_order"
    setattr(sweep, merge_name, timed("merge", getattr(sweep, merge_name)))
    returned: list[float] = []  # when run_sweep returned (then the CLI prints the summary)
    run_sweep = sweep.run_sweep

    def run_sweep_timed(*args, **kwargs):
        try:
            return run_sweep(*args, **kwargs)
        finally:
            returned.append(time.time())

    sweep.run_sweep = run_sweep_timed
    # the figures the sweep draws (earlier checkouts: all in one call, after the summary)
    drawn = ("table_figures", "success_rate_figure")
    for name in drawn if hasattr(plotting, drawn[0]) else ("sweep_figures",):
        setattr(plotting, name, timed("figures", getattr(plotting, name)))
    if hasattr(sweep, "_compile_chunk"):  # compiled ahead, in a thread, while sampling
        if spec.get("no_ahead"):  # for an A/B measurement: the thread does nothing
            sweep._compile_chunk = lambda cfg: None
        sweep._compile_chunk = timed("ahead", sweep._compile_chunk)
        sweep._CompileAhead.join = timed("ahead_wait", sweep._CompileAhead.join)
    span: list[float] = []  # the overlapped chunks' first start and last end (threads)
    if hasattr(sweep, "_in_callers_context"):
        in_context = sweep._in_callers_context

        def spanned(fn):
            job = in_context(fn)
            if fn is not sweep.evaluate_chunk_rollout:  # the compile-ahead thread's job
                return job

            def run(*args, **kwargs):
                t0 = time.perf_counter()
                try:
                    return job(*args, **kwargs)
                finally:
                    span[:] = [min(span[:1] or [t0]), time.perf_counter()]

            return run

        sweep._in_callers_context = spanned
    argv = ["sweep", *spec["args"], "--out", spec["out"], "--overwrite", "--no-progress"]
    cli.setup_process()
    t_sweep = time.time()
    status = cli.main(argv)
    t_end = time.time()
    from dqjax.info_cli import device_label  # noqa: PLC0415

    Path(spec["result"]).write_text(
        json.dumps(
            {
                "status": status,
                "t_main": t_main,
                "t_sweep": t_sweep,
                "t_end": t_end,
                "t_returned": returned[0] if returned else None,
                "phases": phases,
                "compiles": compiles,
                "programs": programs,
                "overlap_span": span[1] - span[0] if span else None,
                "device": device_label(),
                "devices": [str(d) for d in jax.devices()],
                "jax": jax.__version__,
            }
        )
    )


# ------------------------------------------------------------------------------- parent


def _sizes(args: list[str]) -> dict:
    """trials, settings, steps and trial-steps of a job (its config, as the sweep resolves it)."""
    sys.path.insert(0, str(ROOT))
    from dqjax import cli, config  # noqa: PLC0415

    ns = cli.build_parser().parse_args(["sweep", *args])
    cfg = cli._sweep_config(ns)
    est = config.estimate(cfg, memory=1)
    return {
        "trials": cfg.trials,
        "settings": est["settings"],
        "steps": cfg.steps,
        "trial_steps": est["trial_steps"],
        "chunk_size": cfg.chunk_size,
        "plant": cfg.plant,
        "controllers": list(cfg.controllers),
    }


def _run(job_args, env_extra, out_dir, label, root=ROOT, no_ahead=False, processes=1) -> dict:
    """One job in fresh processes (the dqjax of the checkout ``root``); the phases (s) of process
    0. With ``processes > 1`` the job runs as that many processes of one ``jax.distributed``
    sweep on this host (``--coordinator 127.0.0.1:PORT``), each pinned to one core on a CPU (one
    CPU device each), or given one GPU (``CUDA_VISIBLE_DEVICES``) with ``--device gpu``; the
    wall time is to the last one's exit."""
    import socket  # noqa: PLC0415

    with tempfile.TemporaryDirectory() as tmp:
        env = {
            **os.environ,
            **env_extra,
            "PYTHONPATH": f"{root}:{os.environ.get('PYTHONPATH', '')}",
        }
        procs, results = [], []
        on_gpu = "gpu" in job_args[job_args.index("--device") + 1 :][:1]
        if processes > 1:
            with socket.socket() as sock:
                sock.bind(("127.0.0.1", 0))
                port = sock.getsockname()[1]
            cores = sorted(os.sched_getaffinity(0))
        t_spawn = time.time()
        for i in range(processes):
            result = Path(tmp) / f"result-{i}.json"
            args, penv = list(job_args), dict(env)
            spec = {"out": str(out_dir), "result": str(result), "no_ahead": no_ahead, "core": None}
            if processes > 1:
                args += ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(processes)]
                args += ["--process-id", str(i)]
                if on_gpu:
                    penv["CUDA_VISIBLE_DEVICES"] = str(i)
                else:
                    spec["core"] = cores[i % len(cores)]
                    penv["DQJAX_CPU_DEVICES"] = "1"
            spec["args"] = args
            procs.append(
                subprocess.Popen(
                    [sys.executable, str(Path(__file__).resolve()), "--child", json.dumps(spec)],
                    env=penv,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                )  # fmt: skip
            )
            results.append(result)
        errors = [p.communicate()[1] for p in procs]
        t_exit = time.time()
        for p, result, err in zip(procs, results, errors, strict=True):
            if p.returncode != 0 or not result.is_file():
                raise RuntimeError(f"{label} run failed ({p.returncode}):\n{err[-4000:]}")
        r = json.loads(results[0].read_text())
    ph, cp = r["phases"], r["compiles"]
    # The compile-ahead thread (its programs: rollout, descriptors, failure causes) overlaps the
    # sampling; only the wait for it after the sampling adds to the wall time, counted as
    # rollout compilation (with what the chunks still compile themselves).
    rollout_compile = cp.get("rollout", 0.0) + ph.get("ahead_wait", 0.0)
    sampling_compile = cp.get("sampling", 0.0)
    table = ph.get("chunks", 0.0) - ph.get("rollout", 0.0) + ph.get("summary", 0.0)
    row = {
        "run": label,
        "wall_s": t_exit - t_spawn,
        "start_imports_s": r["t_sweep"] - t_spawn,
        "sampling_compile_s": sampling_compile,
        "sampling_run_s": ph.get("sampling", 0.0) - sampling_compile,
        "compile_ahead_s": ph.get("thread:ahead", 0.0),
        "compile_ahead_wait_s": ph.get("ahead_wait", 0.0),
        "rollout_compile_s": rollout_compile,
        "rollout_run_s": ph.get("rollout", 0.0) - cp.get("rollout", 0.0),
        "table_s": table,
        "table_compile_s": cp.get("chunks", 0.0) + cp.get("summary", 0.0),
        "parquet_s": ph.get("parquet", 0.0) + ph.get("parquet_chunks", 0.0),
        # results.parquet, written in a thread while the figures are drawn (not in the sum)
        "parquet_beside_figures_s": ph.get("thread:parquet", 0.0),
        # the summary, where computed in a thread beside the figures (not in the sum either)
        "summary_beside_figures_s": ph.get("thread:summary", 0.0),
        "figures_s": ph.get("figures", 0.0),
        "compile_other_s": cp.get("other", 0.0) + cp.get("figures", 0.0),
        "device": r["device"],
        "devices": r["devices"],
        "jax": r["jax"],
        # inside "other": merging the chunks' tables (or, before, sorting the concatenated
        # one), the CLI after run_sweep returned (summary print), and the child's exit
        # (freeing the rows) as the parent sees it
        "merge_order_s": ph.get("merge", 0.0),
        "after_sweep_s": r["t_end"] - r["t_returned"] if r.get("t_returned") else None,
        "exit_s": t_exit - r["t_end"],
        "programs": r.get("programs", []),
    }
    known = sum(
        row[k]
        for k in (
            "start_imports_s", "sampling_compile_s", "sampling_run_s", "rollout_compile_s",
            "rollout_run_s", "table_s", "parquet_s", "figures_s",
        )
    )  # fmt: skip
    overlap = r.get("overlap_span")
    if overlap is not None:
        # Chunks in flight together (sweep._overlap_pays, accelerators): their rollouts and
        # tables ran in two threads at once, so the phases do not add up to the wall time. The
        # chunk loop's wall time is its own phase; the threads' sums are reported beside it
        # (their rollout time includes waiting for the other thread's work on the device).
        t_roll = ph.get("thread:rollout", 0.0) - cp.get("thread:rollout", 0.0)
        row["chunks_overlapped_wall_s"] = overlap
        row["thread_rollout_s"] = t_roll
        row["thread_table_s"] = ph.get("thread:chunks", 0.0) - ph.get("thread:rollout", 0.0)
        # the chunk files are written by the main thread inside the chunk loop's span
        known += overlap - ph.get("parquet_chunks", 0.0)
    row["other_s"] = row["wall_s"] - known
    # overlapped, the rollouts' own share is not measured on the host: the chunk loop's share
    # (rollouts and tables together) bounds it from above
    row["rollout_fraction"] = row["rollout_run_s"] / row["wall_s"] if overlap is None else None
    if overlap is not None:
        row["chunks_overlapped_fraction"] = overlap / row["wall_s"]
    return row


def _line(row: dict) -> str:
    r = {k: (f"{v:.1f}" if isinstance(v, float) else v) for k, v in row.items()}
    return (
        f"{r['run']:>5}: wall {r['wall_s']} s | start+imports {r['start_imports_s']} | sampling "
        f"{r['sampling_compile_s']} compile + {r['sampling_run_s']} run (compiling ahead "
        f"{r['compile_ahead_s']}) | rollout "
        f"{r['rollout_compile_s']} compile + {r['rollout_run_s']} run | table {r['table_s']} | "
        f"parquet {r['parquet_s']} | figures {r['figures_s']} | other {r['other_s']} | "
        + (
            f"rollouts {100 * row['rollout_fraction']:.0f} % of the wall time"
            if row["rollout_fraction"] is not None
            else f"chunks overlapped {r['chunks_overlapped_wall_s']} s (threads: rollouts "
            f"{r['thread_rollout_s']}, tables {r['thread_table_s']}), "
            f"{100 * row['chunks_overlapped_fraction']:.0f} % of the wall time"
        )
    )


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--child", help=argparse.SUPPRESS)
    p.add_argument("--job", choices=sorted(JOBS), default="demo")
    p.add_argument("--device", choices=("cpu", "gpu", "auto"), default="cpu")
    p.add_argument("--runs", default="cold,prime,warm", help="comma-separated: cold,prime,warm")
    p.add_argument("--trials", type=int, help="override the job's number of trials")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more sweep arguments")
    p.add_argument("--out", help="JSON path (default benchmarks/results/sweep_<job>_<device>.json)")
    p.add_argument("--notes", default="", help="free text stored in the JSON (machine load etc.)")
    p.add_argument(
        "--cache",
        help="the compilation cache folder of the prime and warm runs (default: a fresh one; "
        "give one to compare warm runs of several invocations on the same cache)",
    )
    p.add_argument(
        "--processes",
        type=int,
        default=1,
        help="run the job as P processes of one jax.distributed sweep on this host (CPU: each "
        "pinned to a core; GPU: one card each)",
    )
    p.add_argument(
        "--no-compile-ahead",
        action="store_true",
        help="the sweep does not compile its chunk programs while sampling (A/B measurement)",
    )
    p.add_argument(
        "--root",
        default=str(ROOT),
        help="the checkout whose dqjax runs the job (default: this one; another for before/after)",
    )
    args = p.parse_args(argv)
    if args.child:
        _child(json.loads(args.child))
        from dqjax import cli  # noqa: PLC0415

        if hasattr(cli, "exit_process"):  # the process ends as the dqjax command's does
            cli.exit_process(0)
        return
    job_args = job_arguments(args.job) + ["--device", args.device]
    if args.trials:
        job_args += ["--trials", str(args.trials)]
    job_args += list(args.extra)
    sizes = _sizes(job_args)
    runs = [r.strip() for r in args.runs.split(",") if r.strip()]
    if "warm" in runs and "prime" not in runs[: runs.index("warm")] and not args.cache:
        runs.insert(runs.index("warm"), "prime")  # a warm run needs a filled cache
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        cache = Path(args.cache) if args.cache else Path(tmp) / "cache"
        for label in runs:
            env = {"DQJAX_CACHE_DIR": "off"} if label == "cold" else {"DQJAX_CACHE_DIR": str(cache)}
            if label not in ("cold", "prime", "warm"):
                raise SystemExit(f"--runs: unknown run {label!r}")
            load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
            row = _run(
                job_args, env, Path(tmp) / "out", label, args.root, args.no_compile_ahead,
                args.processes,
            )  # fmt: skip
            row["processes"] = args.processes
            row["load_average_1min_before"] = load
            rows.append(row)
            print(_line(row), flush=True)
    device = rows[0]["device"] if rows else args.device
    import datetime as dt  # noqa: PLC0415
    import platform  # noqa: PLC0415

    record = {
        "benchmark": "bench_sweep",
        "job": args.job,
        "command": "dqjax sweep " + " ".join(job_args),
        "bench_command": " ".join([sys.executable, *sys.argv]),
        "date": dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "device": device,
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "sizes": sizes,
        "runs": rows,
        "end_to_end_trial_steps_per_s": {
            r["run"]: sizes["trial_steps"] / r["wall_s"] for r in rows
        },
        "rollout_trial_steps_per_s": {  # not measured where the chunks overlapped
            r["run"]: sizes["trial_steps"] / max(r["rollout_run_s"], 1e-9)
            for r in rows
            if r["rollout_fraction"] is not None
        },
        "notes": args.notes,
        "root": args.root,
        "compile_ahead": not args.no_compile_ahead,
    }
    tag = "gpu" if "gpu" in device.lower() or "cuda" in device.lower() else "cpu"
    suffix = f"_{args.processes}proc" if args.processes > 1 else ""
    default = HERE / "results" / f"sweep_{args.job}_{tag}{suffix}.json"
    out = Path(args.out) if args.out else default
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
