"""Chunked, resumable sweeps: random trials × controllers × gain settings -> Parquet table.

A sweep is cut into chunks of ``chunk_size`` trials. Every finished chunk is written to
``<out>/chunks/chunk-NNNNN.parquet`` atomically (written to a temporary name, then renamed), so
an interrupted sweep resumes with ``resume=True`` and recomputes nothing that is on disk. The
settings that decide the numbers are stored in ``<out>/config.json`` before the first chunk; a
resume checks them against the new ones and refuses to mix two different sweeps.

Output folder::

    config.json        the resolved configuration (every setting, including defaults)
    chunks/            one Parquet file per finished chunk
    results.parquet    the merged table: one row per trial × controller × gain setting
    summary.csv        one row per controller × gain setting, with 95 % confidence intervals
    figures/*.png      distributions of convergence time, path deviation, joint travel; success

The trials (start configurations and goals) are drawn once for the whole sweep from the seed, so
a trial's numbers do not depend on which chunk it lands in. Each chunk is evaluated by
:func:`dqjax.results.evaluate` — the one evaluator — and the merged table is summarised by
:func:`dqjax.results.summarize`, so a sweep gives the table and summary of ``evaluate`` for the
same settings. Each controller runs with the gains it reads (``Controller.gain_names``); the gain
grid is expanded per controller, so a grid over the bounds does not repeat the unbounded laws.

On CPU the chunks are computed by worker processes, one per core, each pinned to its core
(:class:`dqjax.parallel.CoreWorkers`; ``workers`` in the config, ``dqjax sweep --workers``): on
the 2-core development machine their closed loop runs ~1.4× the rate of one process using both
cores, which pays for their start and their own compilations only in long sweeps. The
parent draws the trials, hands out chunks and writes every finished chunk; the numbers do not
depend on the number of workers.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from dqjax import config as _config
from dqjax.config import ConfigError, SweepConfig
from dqjax.folder_lock import FolderLock
from dqjax.results import format_summary, summarize, write_parquet

__all__ = [
    "SweepResult",
    "run_sweep",
    "controller_settings",
    "format_summary",
    "chunk_path",
    "resolve_workers",
    "CONFIG_FILE",
    "RESULTS_FILE",
    "SUMMARY_FILE",
    "COMPLETE_FILE",
    "is_complete",
]

CONFIG_FILE = "config.json"
RESULTS_FILE = "results.parquet"
SUMMARY_FILE = "summary.csv"
CHUNK_DIR = "chunks"
FIGURE_DIR = "figures"
# Written (atomically) after a sweep's last output, figures included; removed when a run starts
# writing. A folder with chunks but no marker was interrupted: `--resume` finishes it.
COMPLETE_FILE = "COMPLETE"

# evaluate_chunk(cfg, context, start, stop) -> DataFrame with rows for trials [start, stop)
ChunkEvaluator = Callable[[SweepConfig, Any, int, int], pd.DataFrame]
ContextBuilder = Callable[[SweepConfig], Any]


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """What :func:`run_sweep` returns: the merged table, the summary and the written files."""

    table: pd.DataFrame
    summary: pd.DataFrame
    out: Path
    files: tuple[Path, ...]
    complete: bool


def chunk_path(out: str | Path, index: int) -> Path:
    return Path(out) / CHUNK_DIR / f"chunk-{index:05d}.parquet"


def controller_settings(cfg: SweepConfig) -> list[tuple[str, dict[str, float]]]:
    """(controller, gains) pairs of a sweep: each controller × the grid over the gains it reads.

    Every pair holds all the gains its controller reads (defaults from
    ``Controller.default_gains``); ``k_all`` in the grid sets ``k_r``, ``k_t`` and ``k`` together.
    """
    from dqjax.controllers import get_controller  # noqa: PLC0415

    out = []
    tied = "k_all" in cfg.gains
    for name in cfg.controllers:
        ctrl = get_controller(name)
        uses = set(ctrl.gain_names)
        grid = {
            k: v
            for k, v in cfg.gains.items()
            if (k in uses and not (tied and k in _config.TIED_GAINS))
            or (k == "k_all" and uses & set(_config.TIED_GAINS))
        }
        sub = dataclasses.replace(cfg, gains=grid)
        for gains in _config.gain_settings(sub):
            full = {k: float(ctrl.default_gains[k]) for k in ctrl.gain_names}
            if "k_all" in gains:
                value = gains.pop("k_all")
                full.update({k: value for k in _config.TIED_GAINS if k in uses})
            full.update(gains)
            if (name, full) not in out:
                out.append((name, full))
    return out


# --------------------------------------------------------------------------------------------
# Storage helpers


def _write_atomic_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _write_parquet_atomic(table: pd.DataFrame, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    write_parquet(table, tmp)
    os.replace(tmp, path)


def _read_chunk(path: Path, expected_rows: int) -> pd.DataFrame | None:
    """A stored chunk, or None if it is missing, unreadable or of the wrong size."""
    if not path.is_file():
        return None
    try:
        table = pd.read_parquet(path)
    except Exception:
        return None
    return table if len(table) == expected_rows else None


def ensure_writable(folder: str | Path) -> Path:
    """Create ``folder`` if needed and check that files can be written in it.

    Raises:
        ConfigError: one line naming the folder and the reason.
    """
    out = Path(folder)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ConfigError(f"output folder {str(out)!r} is not writable: {reason}") from None
    return out


def is_complete(out: str | Path) -> bool:
    """Whether the sweep folder ``out`` holds a finished sweep (its completion marker)."""
    return (Path(out) / COMPLETE_FILE).is_file()


def _write_complete(out: Path, n_chunks: int, n_rows: int, figures: bool) -> Path:
    from datetime import datetime  # noqa: PLC0415

    marker = {
        "complete": True,
        "finished": datetime.now().astimezone().isoformat(timespec="seconds"),
        "chunks": n_chunks,
        "rows": n_rows,
        "figures": figures,
    }
    _write_atomic_bytes(out / COMPLETE_FILE, (json.dumps(marker, indent=2) + "\n").encode())
    return out / COMPLETE_FILE


def _prepare_out(
    cfg: SweepConfig, resume: bool, overwrite: bool, share: tuple[int, int] = (0, 1)
) -> Path:
    """Check the folder against ``resume``/``overwrite`` and store the config (under the lock).

    With several processes (``share = (index, count)``) every process checks the folder as it
    found it, then process 0 alone writes (barriers around the write), so no process sees
    another's config as a foreign sweep and none writes a chunk that an overwrite deletes."""
    out = _check_out(cfg, resume, overwrite)
    index, count = share
    _barrier("dqjax-sweep-checked", count)
    if index == 0:
        _write_out(cfg, out, resume)
    _barrier("dqjax-sweep-prepared", count)
    return out


def _check_out(cfg: SweepConfig, resume: bool, overwrite: bool) -> Path:
    """Refuse a folder that does not fit ``resume``/``overwrite`` (reads only)."""
    out = Path(cfg.out)
    stored = out / CONFIG_FILE
    chunks = out / CHUNK_DIR
    has_chunks = chunks.is_dir() and any(chunks.glob("chunk-*.parquet"))
    if resume:
        if stored.is_file():
            try:
                old = json.loads(stored.read_text())
            except json.JSONDecodeError:
                raise ConfigError(f"{stored}: stored config is not valid JSON") from None
            old_id = {k: v for k, v in old.items() if k in _config.FIELDS}
            for key in _config.NON_IDENTITY:
                old_id.pop(key, None)
            new_id = _config.identity(cfg)
            diff = sorted(k for k in set(old_id) | set(new_id) if old_id.get(k) != new_id.get(k))
            if diff:
                details = "; ".join(
                    f"{k}: stored {old_id.get(k)!r}, now {new_id.get(k)!r}" for k in diff
                )
                raise ConfigError(
                    f"cannot resume in {str(out)!r}: the config differs from the stored one "
                    f"({details})"
                )
        elif has_chunks:
            raise ConfigError(f"cannot resume in {str(out)!r}: chunks without a stored config.json")
    elif stored.is_file() or has_chunks:
        if not overwrite:
            if is_complete(out):
                raise ConfigError(
                    f"output folder {str(out)!r} already holds a sweep (complete); use --resume "
                    "to rebuild its outputs, --overwrite to replace it, or another --out"
                )
            raise ConfigError(
                f"output folder {str(out)!r} already holds a sweep that is incomplete (no "
                f"{COMPLETE_FILE} marker: interrupted or still being written); use --resume to "
                "finish it, --overwrite to replace it, or another --out"
            )
    return out


def _write_out(cfg: SweepConfig, out: Path, resume: bool) -> None:
    """Clear an overwritten sweep, store the resolved config (process 0 of a sweep)."""
    stored = out / CONFIG_FILE
    chunks = out / CHUNK_DIR
    has_chunks = chunks.is_dir() and any(chunks.glob("chunk-*.parquet"))
    # From here on this run writes: the folder is not complete until it says so again.
    (out / COMPLETE_FILE).unlink(missing_ok=True)
    if not resume and (stored.is_file() or has_chunks):  # overwrite
        shutil.rmtree(chunks, ignore_errors=True)
        shutil.rmtree(out / FIGURE_DIR, ignore_errors=True)
        for name in (RESULTS_FILE, SUMMARY_FILE):
            (out / name).unlink(missing_ok=True)
    chunks.mkdir(exist_ok=True)
    resolved = _config.to_dict(cfg)
    resolved["steps"] = cfg.steps
    resolved["settings"] = [{"controller": c, "gains": g} for c, g in controller_settings(cfg)]
    from dqjax import __version__  # noqa: PLC0415

    resolved["dqjax_version"] = __version__
    _write_atomic_bytes(stored, (json.dumps(resolved, indent=2) + "\n").encode())


def process_share() -> tuple[int, int]:
    """``(index, count)`` of this process among the processes of a sweep: JAX's own runtime
    (``jax.distributed.initialize``; ``(0, 1)`` without it). Chunk ``i`` is computed by process
    ``i mod count``; process 0 merges."""
    import jax  # noqa: PLC0415

    return int(jax.process_index()), int(jax.process_count())


# A barrier of a sweep's processes waits for the slowest share: days, not a collective's timeout.
BARRIER_TIMEOUT_MS = 7 * 24 * 3600 * 1000


def _barrier(name: str, count: int) -> None:
    """Wait until every process of the sweep arrives (nothing to do for one process): the
    ``jax.distributed`` coordination service's barrier (no device computation, a timeout of
    :data:`BARRIER_TIMEOUT_MS`), or, where that is not reachable, a collective over every device
    (``multihost_utils.sync_global_devices``)."""
    if count <= 1:
        return
    wait = None
    try:
        from jax._src import distributed  # noqa: PLC0415

        wait = getattr(distributed.global_state.client, "wait_at_barrier", None)
    except ImportError:
        pass
    if wait is None:
        from jax.experimental import multihost_utils  # noqa: PLC0415

        multihost_utils.sync_global_devices(name)
        return
    wait(name, BARRIER_TIMEOUT_MS)


# --------------------------------------------------------------------------------------------
# The sweep


def _sort_keys(table: pd.DataFrame, cfg: SweepConfig) -> list[np.ndarray]:
    """The merged table's order, most significant first: the controller as listed in
    ``cfg.controllers``, the setting, the trial."""
    ctrl_rank = {c: i for i, c in enumerate(cfg.controllers)}
    rank = table["controller"].map(ctrl_rank).fillna(len(ctrl_rank))  # others last
    keys = [rank.to_numpy(np.int64)]
    if "setting_index" in table:
        keys.append(table["setting_index"].to_numpy(np.int64))
    return [*keys, table["trial"].to_numpy(np.int64)]


def _order(table: pd.DataFrame, cfg: SweepConfig) -> pd.DataFrame:
    """``table`` sorted (stably) into the sweep's order (:func:`_sort_keys`)."""
    order = np.lexsort(_sort_keys(table, cfg)[::-1])  # lexsort: last key most significant
    return table.take(order).reset_index(drop=True)


MERGE_MAX_RUNS = 10_000
"""Runs per chunk table above which :func:`_merge` sorts instead (a sweep's chunk has one run
per setting)."""


def _merge(tables: Sequence[pd.DataFrame], cfg: SweepConfig) -> pd.DataFrame:
    """The chunks' tables (in chunk order) as one table in the sweep's order.

    A chunk's rows are runs of one setting, each in trial order, and chunks hold disjoint trial
    spans: the merged table is those runs put in order and concatenated, one copy of the rows.
    Concatenating and then sorting moved every row twice, the second time by a gather (11 s of
    a million-goal sweep's 7·10⁶ rows). Tables that are not made of such runs (keys repeated or
    interleaved) are concatenated and sorted (:func:`_order`), with the same result."""
    runs = []  # (keys of the first row, last trial, table, start, stop)
    for t_index, table in enumerate(tables):
        if not len(table):
            continue
        *group, trial = _sort_keys(table, cfg)
        breaks = np.diff(trial) <= 0  # a new run where the setting changes or trials restart
        for g in group:
            breaks |= np.diff(g) != 0
        if breaks.sum() > MERGE_MAX_RUNS:  # not a sweep chunk's few runs
            return _order(pd.concat(list(tables), ignore_index=True), cfg)
        edges = [0, *(np.flatnonzero(breaks) + 1).tolist(), len(table)]
        for a, b in itertools.pairwise(edges):
            first = tuple(int(g[a]) for g in group)
            runs.append((first, int(trial[a]), int(trial[b - 1]), t_index, a, b))
    runs.sort(key=lambda r: (r[0], r[1]))
    disjoint = all(
        prev[0] != nxt[0] or prev[2] < nxt[1] for prev, nxt in itertools.pairwise(runs)
    )  # fmt: skip
    if not disjoint:
        return _order(pd.concat(list(tables), ignore_index=True), cfg)
    pieces = [tables[t].iloc[a:b] for *_, t, a, b in runs]
    return pd.concat(pieces, ignore_index=True) if pieces else pd.DataFrame()


def run_sweep(
    cfg: SweepConfig,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    figures: bool = True,
    stop_after: int | None = None,
    context_builder: ContextBuilder | None = None,
    evaluate_chunk: ChunkEvaluator | None = None,
    log: Callable[[str], None] | None = None,
    workers: int | None = None,
) -> SweepResult:
    """Run (or resume) the sweep ``cfg`` chunk by chunk and write its outputs to ``cfg.out``.

    Args:
        cfg: a validated :class:`~dqjax.config.SweepConfig`.
        resume: keep the chunks already on disk (their config must match); otherwise an output
            folder that already holds a sweep is an error unless ``overwrite``.
        overwrite: delete a previous sweep in ``cfg.out`` first.
        progress: show a tqdm bar over chunks (on stderr).
        figures: write the PNG figures at the end.
        stop_after: stop after computing this many new chunks (to test resuming); the merged
            outputs are then not written and ``complete`` is False.
        context_builder, evaluate_chunk: replace the trial sampler and the evaluator (tests);
            a replaced evaluator runs in this process.
        workers: worker processes (default ``cfg.workers``; ``0``: automatic, see
            :func:`resolve_workers`); ``1`` computes every chunk in this process.

    Returns:
        :class:`SweepResult`; ``table`` holds the rows of every finished chunk.

    Raises:
        ConfigError: a setting out of range or a sweep too large for the machine's memory
            (checked before anything is written), an unwritable folder, a folder in use by
            another sweep (:class:`~dqjax.folder_lock.FolderLock`, held for the whole run), a
            plain run in a folder that holds a sweep, a resume with a different config.

    The folder's ``COMPLETE`` marker is removed when the run starts writing and written after
    its last output (figures included); a resume of a folder whose chunks are all on disk but
    that has no marker (killed while merging or drawing) computes no chunk and finishes it.
    """
    # Every input is checked before the folder is touched; then one writer at a time: the lock
    # is taken before anything in the folder is read, deleted or written, and held to the end.
    _config.validate(cfg)
    requested = cfg.workers if workers is None else int(workers)
    if requested < 0:
        raise ConfigError(f"workers: expected a non-negative number of processes, got {requested}")
    if requested > 1:
        if evaluate_chunk is not None or context_builder is not None:
            raise ConfigError("workers: a replaced evaluator runs in this process; use workers=1")
        resolve_workers(cfg, 2, requested)  # more than one worker: the CPU only
    _config.check_memory(cfg)
    if context_builder is None:
        robot_chain(cfg)  # a bad robot or site is an error before anything is written
    folder = ensure_writable(cfg.out)
    share = process_share()
    if share[1] > 1 and requested > 1:
        raise ConfigError("workers: a sweep of several processes runs its chunks in each of them")
    # Process 0 holds the folder's lock (a plain sweep of the folder is refused), every other
    # process a lock of its own share (a second run of the same share is refused).
    lock = FolderLock(folder) if share[0] == 0 else FolderLock(folder, name=f".lock.{share[0]}")
    with lock:
        return _run_locked(
            cfg,
            share=share,
            resume=resume,
            overwrite=overwrite,
            progress=progress,
            figures=figures,
            stop_after=stop_after,
            context_builder=context_builder,
            evaluate_chunk=evaluate_chunk,
            log=log,
            workers=workers,
        )


def _run_locked(
    cfg: SweepConfig,
    *,
    resume: bool,
    overwrite: bool,
    progress: bool,
    figures: bool,
    stop_after: int | None,
    context_builder: ContextBuilder | None,
    evaluate_chunk: ChunkEvaluator | None,
    log: Callable[[str], None] | None,
    workers: int | None,
    share: tuple[int, int] = (0, 1),
) -> SweepResult:
    """:func:`run_sweep`'s work, with the folder's lock held: this process's share of the chunks
    (``share = (index, count)``: chunk ``i`` is computed by process ``i mod count``); process 0
    then merges every chunk."""
    from dqjax._progress import progress_bar  # noqa: PLC0415

    log = log or (lambda msg: print(msg, file=sys.stderr))
    custom = evaluate_chunk is not None or context_builder is not None
    build: ContextBuilder = context_builder or build_context
    evaluate: ChunkEvaluator = evaluate_chunk or evaluate_chunk_rollout
    index, count = share
    out = _prepare_out(cfg, resume, overwrite, share)
    n_chunks = cfg.n_chunks
    spans = [
        (i * cfg.chunk_size, min(cfg.trials, (i + 1) * cfg.chunk_size)) for i in range(n_chunks)
    ]
    n_settings = max(1, len(controller_settings(cfg)))
    mine = [i for i in range(n_chunks) if i % count == index]  # this process's share
    tables: dict[int, pd.DataFrame] = {}
    if resume:
        for i in mine:
            a, b = spans[i]
            t = _read_chunk(chunk_path(out, i), (b - a) * n_settings)
            if t is not None:
                tables[i] = t
        if tables:
            of = f" of this process's {len(mine)}" if count > 1 else f" of {n_chunks}"
            log(f"resuming: {len(tables)}{of} chunks already on disk in {out}")
    todo = [i for i in mine if i not in tables]
    initial = len(mine) - len(todo)
    if stop_after is not None:
        todo = todo[: max(stop_after, 0)]
    if custom:  # a replaced evaluator need not be importable in another process (checked above)
        n_workers = 1
    else:
        work = sum(spans[i][1] - spans[i][0] for i in todo) * n_settings * cfg.steps
        n_workers = resolve_workers(cfg, len(todo), workers, trial_steps=work)
    # The default evaluator's programs compile while the trials are drawn (in this process),
    # where there are cores to spare.
    ahead = None
    if todo and n_workers == 1 and evaluate is evaluate_chunk_rollout and _compile_ahead_pays():
        ahead = _CompileAhead(cfg)
    context = build(cfg) if todo else None
    if ahead is not None:
        ahead.join()
    bar = progress_bar(
        total=len(mine),
        initial=initial,
        desc="sweep",
        unit="chunk",
        disable=not progress,
        file=sys.stderr,
        dynamic_ncols=True,
    )
    trial_steps = 0
    t_start = time.perf_counter()

    def finished(i: int, table: pd.DataFrame) -> None:
        nonlocal trial_steps
        table = table.assign(chunk=i)
        _write_parquet_atomic(table, chunk_path(out, i))
        tables[i] = table
        trial_steps += len(table) * cfg.steps
        rate = trial_steps / max(time.perf_counter() - t_start, 1e-9)
        bar.set_postfix_str(f"{rate:.3g} trial-steps/s")
        bar.update(1)

    try:
        if n_workers > 1:
            from dqjax.parallel import CoreWorkers  # noqa: PLC0415

            # Only the default evaluator reaches here (see above): its context.
            assert isinstance(context, SweepContext)
            bar.set_postfix_str(f"starting {n_workers} worker processes")
            with CoreWorkers(
                n_workers,
                initializer=_worker_init,
                initargs=(cfg, context.trials, context.settings),
                x64=cfg.dtype == "float64",
            ) as pool:
                tasks = [spans[i] for i in todo]
                for pos, table in pool.imap_unordered(_worker_chunk, tasks):
                    finished(todo[pos], table)
        elif len(todo) > 1 and evaluate is evaluate_chunk_rollout and _overlap_pays():
            # Two chunks in flight: the next chunk's rollout runs on the device while the other
            # thread's chunk builds its table on the host; tables are written in chunk order.
            # Without the compile-ahead the first chunk runs alone: two threads must not both
            # compile its programs.
            from collections import deque  # noqa: PLC0415
            from concurrent.futures import ThreadPoolExecutor  # noqa: PLC0415

            in_flight: deque = deque()
            job = _in_callers_context(evaluate)
            with ThreadPoolExecutor(OVERLAP_CHUNKS, thread_name_prefix="dqjax-chunk") as pool_:
                for submitted, i in enumerate(todo):
                    a, b = spans[i]
                    in_flight.append((i, pool_.submit(job, cfg, context, a, b)))
                    if len(in_flight) == OVERLAP_CHUNKS or (submitted == 0 and ahead is None):
                        j, future = in_flight.popleft()
                        finished(j, future.result())
                while in_flight:
                    j, future = in_flight.popleft()
                    finished(j, future.result())
        else:
            for i in todo:
                a, b = spans[i]
                finished(i, evaluate(cfg, context, a, b))
    finally:
        bar.close()
    if count > 1:
        # Every process has written its share (or stopped): process 0 merges what is on disk.
        _barrier("dqjax-sweep-computed", count)
        if index != 0:
            written = [chunk_path(out, i) for i in sorted(tables)]
            done = all(chunk_path(out, i).is_file() for i in range(n_chunks))
            mine_table = (
                pd.concat([tables[i] for i in sorted(tables)], ignore_index=True)
                if tables
                else pd.DataFrame()
            )
            return SweepResult(mine_table, pd.DataFrame(), out, tuple(written), done)
        for i, (a, b) in enumerate(spans):
            if i not in tables:
                t = _read_chunk(chunk_path(out, i), (b - a) * n_settings)
                if t is not None:
                    tables[i] = t
    complete = len(tables) == n_chunks
    merged = _merge([tables[i] for i in sorted(tables)], cfg) if tables else pd.DataFrame()
    files: list[Path] = [out / CONFIG_FILE] + [chunk_path(out, i) for i in sorted(tables)]
    if not complete:
        log(f"stopped after {len(tables)} of {n_chunks} chunks; run again with --resume to finish")
        return SweepResult(merged, pd.DataFrame(), out, tuple(files), False)
    from concurrent.futures import ThreadPoolExecutor  # noqa: PLC0415

    # Three jobs at once: the merged table is written (pyarrow, without Python's lock) and the
    # summary computed (numpy's sorts, without it) in threads, while this thread draws the
    # figures of the table; the success-rate figure then waits for the summary, COMPLETE for all.
    figure_files: list[Path] = []
    with ThreadPoolExecutor(2, thread_name_prefix="dqjax-results") as results_pool:
        table_written = results_pool.submit(_write_parquet_atomic, merged, out / RESULTS_FILE)
        summarized = results_pool.submit(summarize, merged)
        if figures:
            from dqjax import plotting  # noqa: PLC0415

            figure_files = plotting.table_figures(merged, out / FIGURE_DIR)
        summary = summarized.result()
        tmp = out / f".{SUMMARY_FILE}.tmp-{os.getpid()}"
        summary.to_csv(tmp, index=False)
        os.replace(tmp, out / SUMMARY_FILE)
        if figure_files:
            path = out / FIGURE_DIR / "success_rate.png"
            figure_files.append(plotting.success_rate_figure(summary, path))
        table_written.result()
    files += [out / RESULTS_FILE, out / SUMMARY_FILE, *figure_files]
    files.append(_write_complete(out, n_chunks, len(merged), figures))  # the very last write
    return SweepResult(merged, summary, out, tuple(files), True)


# Automatic worker processes only for sweeps of at least this many trial-steps (~90 s of computing
# in one process on 2 cores). Every worker compiles its own rollouts, pinned to one core (~6 s per
# controller, against ~4.5 s in one process) and starting them costs ~3 s, so the closed loop's
# ~1.4× must run long to pay: measured on 2 cores, 2.3e8 trial-steps (two controllers, no
# compilation cache) took 33 s in two workers against 29 s in one process. 1e9 is an estimate.
AUTO_WORKERS_MIN_TRIAL_STEPS = 1e9


def resolve_workers(
    cfg: SweepConfig, n_chunks: int, workers: int | None = None, trial_steps: float = math.inf
) -> int:
    """The number of worker processes a sweep uses for ``n_chunks`` chunks still to compute.

    ``workers`` (default ``cfg.workers``) above 0 is taken as given (at most one per chunk). 0 picks
    one per available core when the sweep runs on the CPU and its remaining ``trial_steps`` reach
    ``AUTO_WORKERS_MIN_TRIAL_STEPS``, else 1 (the calling process; always on a GPU).

    Raises:
        ConfigError: workers > 1 on a GPU device.
    """
    requested = cfg.workers if workers is None else int(workers)
    if requested < 0:
        raise ConfigError(f"workers: expected a non-negative number of processes, got {requested}")
    if n_chunks <= 1:
        return 1
    import jax  # noqa: PLC0415

    on_cpu = cfg.device == "cpu" or (cfg.device == "auto" and jax.default_backend() == "cpu")
    if requested == 0:
        from dqjax.parallel import available_cores  # noqa: PLC0415

        big = trial_steps >= AUTO_WORKERS_MIN_TRIAL_STEPS
        requested = len(available_cores()) if on_cpu and big else 1
    elif requested > 1 and not on_cpu:
        raise ConfigError("workers: worker processes run on the CPU; use workers=1 on a GPU")
    return max(1, min(requested, n_chunks))


# The worker side of a sweep (dqjax.parallel.CoreWorkers): the trials arrive once, at start.
_WORKER_CONTEXT: list = []


def _worker_init(cfg, trials, settings) -> None:
    _WORKER_CONTEXT[:] = [cfg, SweepContext(robot_chain(cfg), trials, settings)]


def _worker_chunk(start: int, stop: int) -> pd.DataFrame:
    cfg, ctx = _WORKER_CONTEXT
    return evaluate_chunk_rollout(cfg, ctx, start, stop)


# --------------------------------------------------------------------------------------------
# The default evaluator: dqjax.trials for the trials, dqjax.results.evaluate for each chunk


@dataclasses.dataclass(frozen=True)
class SweepContext:
    """The trials of a whole sweep (drawn once from the seed, numpy arrays), the chain and the
    (controller, gains) settings."""

    chain: Any
    trials: Any  # dqjax.trials.Trials with numpy leaves
    settings: tuple[tuple[str, dict[str, float]], ...]


def robot_chain(cfg: SweepConfig):
    """The kinematic chain of ``cfg.robot`` (a shipped arm's name, ``dqjax.kinematics.ROBOTS``, or
    an MJCF file) to ``cfg.site``."""
    from dqjax.kinematics import ROBOTS, chain_from_mujoco, mjcf_path, robot  # noqa: PLC0415

    if cfg.robot in ROBOTS and cfg.site == "flange":
        return robot(cfg.robot)
    import mujoco  # noqa: PLC0415

    path = Path(mjcf_path(cfg.robot) if cfg.robot in ROBOTS else cfg.robot)
    if not path.is_file():
        raise ConfigError(
            f"robot: expected one of {', '.join(ROBOTS)} or the path of an MJCF file, "
            f"got {cfg.robot!r}"
        )
    try:
        model = mujoco.MjModel.from_xml_path(str(path))
    except ValueError as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ConfigError(f"robot: {str(path)!r} is not a loadable MJCF model: {msg}") from None
    try:
        return chain_from_mujoco(model, site=cfg.site)
    except ValueError as exc:
        raise ConfigError(f"robot {str(path)!r}: {exc}") from None


def sample_trials(cfg: SweepConfig, chain):
    """The ``cfg.trials`` trials of a sweep, drawn from ``cfg.seed`` (a ``dqjax.trials.Trials``
    with numpy leaves): random screw goals or random configuration goals."""
    import jax  # noqa: PLC0415

    from dqjax import trials as trials_mod  # noqa: PLC0415

    key = jax.random.PRNGKey(cfg.seed)
    if cfg.goal == "screw":
        batch = trials_mod.screw_goals(
            chain,
            key,
            cfg.trials,
            angle_range=cfg.angle_range,
            translation_range=cfg.translation_range,
            axis_offset=cfg.axis_offset,
            axis_distance=None if cfg.axis_distance[1] <= 0 else cfg.axis_distance,
            dtype=cfg.dtype,
        )
    else:
        batch = trials_mod.configuration_goals(chain, key, cfg.trials, dtype=cfg.dtype)
    return jax.tree.map(np.asarray, batch)


def build_context(cfg: SweepConfig) -> SweepContext:
    """Draw the trials of ``cfg`` (once for the whole sweep)."""
    chain = robot_chain(cfg)
    return SweepContext(chain, sample_trials(cfg, chain), tuple(controller_settings(cfg)))


def plant_options_of(cfg: SweepConfig) -> dict | None:
    """The plant options of a sweep: the lag's ``tau``, the Panda's ``mode`` and ``tau``, or the
    ``"mjx"`` plant's servo gain ``kv``."""
    if cfg.plant == "lag":
        return {"tau": cfg.tau}
    if cfg.plant == "panda":
        return {"mode": cfg.rate_limit, "tau": cfg.panda_tau}
    if cfg.plant == "mjx":
        return {"kv": cfg.kv}
    return None


def _evaluate_kwargs(cfg: SweepConfig, settings) -> dict:
    """The arguments of :func:`dqjax.results.evaluate` for a chunk of the sweep ``cfg`` (one
    place, so that the compile-ahead of :class:`_CompileAhead` runs the chunks' programs)."""
    from dqjax.kinematics.solve import Solve  # noqa: PLC0415

    return dict(
        settings=settings,
        plant=cfg.plant,
        plant_options=plant_options_of(cfg),
        dt=cfg.dt,
        steps=cfg.steps,
        chunk_size=min(cfg.chunk_size, cfg.trials) * max(1, len(settings)),
        pad=True,
        seed=cfg.seed,
        tolerance=(cfg.pos_tol, cfg.rot_tol),
        damping=cfg.damping,
        solve=Solve(cfg.solve_frame, cfg.damping_scheme, cfg.epsilon, cfg.lambda2_max),
        backend=cfg.backend,
        summary=False,
        devices=cfg.devices,
        fusion_boundaries=_config.ROLLOUT_FUSION_BOUNDARIES[cfg.fusion_boundaries],
    )


def evaluate_chunk_rollout(cfg: SweepConfig, ctx: SweepContext, start: int, stop: int):
    """The table rows of trials ``[start, stop)``: :func:`dqjax.results.evaluate` of those trials
    with every (controller, gains) setting of the sweep.

    A chunk is one batch of ``min(chunk_size, trials) × settings`` rows (every controller and
    gain setting as per-row data), the last, shorter chunk padded to it, so the whole sweep runs
    one compiled rollout.
    """
    from dqjax.results import evaluate  # noqa: PLC0415

    trials = ctx.trials.select(np.arange(start, stop))
    res = evaluate(ctx.chain, trials, trial_offset=start, **_evaluate_kwargs(cfg, ctx.settings))
    assert res is not None  # computed (not compile-only)
    return res.table


def _compile_ahead_pays() -> bool:
    """The chunk programs compile while the trials are drawn where there are the cores for it
    (:func:`dqjax.parallel.compiles_concurrently`; A/B with ``bench_sweep.py
    --no-compile-ahead``)."""
    from dqjax.parallel import compiles_concurrently  # noqa: PLC0415

    return compiles_concurrently()


OVERLAP_CHUNKS = 2
"""Chunks of a single-process sweep in flight at once on an accelerator (:func:`_overlap_pays`):
while one chunk's table (trial descriptors, failure causes, pandas columns) is built on the host,
the next chunk's rollout runs on the device."""


def _overlap_pays() -> bool:
    """Chunks overlap where the rollouts run on an accelerator: there the host is idle while the
    device computes, and the table of a chunk costs about as much as its rollout (a million-goal
    sweep on an H100: 35.7 s of tables beside 43.8 s of rollouts). On a CPU the rollout already
    uses the cores the table would need, so chunks run one after the other."""
    import jax  # noqa: PLC0415

    return jax.default_backend() != "cpu"


def _in_callers_context(fn):
    """:func:`dqjax.parallel.in_callers_context` (a seam: ``bench_sweep.py`` times the chunks'
    threads through it)."""
    from dqjax.parallel import in_callers_context  # noqa: PLC0415

    return in_callers_context(fn)


class _CompileAhead:
    """Compiles a sweep's chunk programs (the rollout, the trial descriptors, the failure
    causes) in a thread while the trials are drawn: XLA compiles without Python's lock, so on a
    machine of several cores the sampler's and the rollout's compilations overlap (seconds of a
    cold run; a warm run loads them from the cache either way). The thread traces with the
    caller's dtype and device (JAX's context settings are per thread). :meth:`join` waits; the
    chunks then find every program compiled (should the thread fail, :meth:`join` warns and the
    chunks compile as without it)."""

    def __init__(self, cfg: SweepConfig):
        import threading  # noqa: PLC0415

        self.error: BaseException | None = None
        compile_chunk = _in_callers_context(_compile_chunk)

        def run():
            try:
                compile_chunk(cfg)
            except BaseException as exc:  # noqa: BLE001  (reported by join)
                self.error = exc

        self.thread = threading.Thread(target=run, name="dqjax-compile-ahead", daemon=True)
        self.thread.start()

    def join(self) -> None:
        self.thread.join()
        if self.error is not None:  # an optimisation only: the chunks then compile themselves
            import warnings  # noqa: PLC0415

            warnings.warn(
                f"dqjax sweep: compiling ahead failed ({self.error!r}); the chunks compile their "
                "programs themselves",
                RuntimeWarning,
                stacklevel=2,
            )


def _compile_chunk(cfg: SweepConfig) -> None:
    """:func:`dqjax.results.evaluate` of a chunk's shapes in ``compile_only`` mode (placeholder
    trials: the start ``q = 0`` and the identity goal; only their shapes and dtype matter)."""
    import jax.numpy as jnp  # noqa: PLC0415

    from dqjax.results import evaluate  # noqa: PLC0415
    from dqjax.trials import Trials  # noqa: PLC0415

    chain = robot_chain(cfg)
    n, joints = min(cfg.chunk_size, cfg.trials), int(chain.n_joints)
    q0 = np.zeros((n, joints), cfg.dtype)
    goal = np.zeros((n, 8), cfg.dtype)
    goal[:, 0] = 1.0
    trials = Trials(
        q0=jnp.asarray(q0), goal=jnp.asarray(goal), valid=jnp.ones(n, bool),
        reason=jnp.zeros(n, jnp.int32), q_goal=jnp.asarray(q0), info={}, key=None, kind=cfg.goal,
    )  # fmt: skip
    evaluate(chain, trials, compile_only=True, **_evaluate_kwargs(cfg, controller_settings(cfg)))
