"""Spreading a batch of trials over the local devices (CPU cores or GPUs).

The rollout's work is element-wise over trials, so a batch splits across devices with no
communication: :func:`split_over_devices` runs it under ``shard_map`` on a 1-D mesh of the local
devices, one shard of trials per device.

On CPU one XLA device runs its element-wise loops on one core (spreading a single loop over
threads costs more than it saves at these sizes: measured 1.4× *slower* on 2 cores), so the cores
are used by making each one a device. JAX creates one CPU device unless told otherwise before it
starts; :func:`use_cpu_cores` does that (``jax_num_cpu_devices``) and must run before the first
JAX computation. The ``dqjax`` command line, the demo and the benchmarks call it; in a notebook,
call it first thing.

Within one process, though, XLA:CPU spreads a program's small loops over every core's thread
and moves the arrays between cores at each step; on a 2-core machine two devices in one process
gave only 1.2–1.7× one core. Processes that are each pinned to one core, with a one-device JAX of
their own, keep every array in their core's cache: :class:`CoreWorkers` starts them, and chunked
sweeps (``dqjax.sweep.run_sweep(..., workers=...)``, ``dqjax sweep --workers``) hand their chunks
to them (the closed loop at ~1.4× the in-process rate on 2 cores; ``docs/performance.md``).
"""

from __future__ import annotations

import functools
import multiprocessing
import os
import pickle
import queue
import traceback
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from dqjax.errors import InputError

_Tracer: Any = getattr(jax.core, "Tracer", None)
if _Tracer is None:  # pragma: no cover - moved in a later JAX
    from jax._src.core import Tracer as _Tracer

__all__ = [
    "use_cpu_cores",
    "split_over_devices",
    "batch_devices",
    "available_cores",
    "CoreWorkers",
    "WorkerError",
    "enable_compilation_cache",
    "compilation_cache_dir",
    "compiles_concurrently",
    "run_concurrently",
    "in_callers_context",
]


def use_cpu_cores(n: int | None = None, *, warn: bool = True) -> int:
    """Make ``n`` CPU devices (default: ``$DQJAX_CPU_DEVICES``, else one per core this process
    may run on, its affinity mask) so that rollouts on CPU use every core. Returns the number of
    CPU devices in effect.

    Must be called before JAX creates its backends (the first array or computation); later it
    changes nothing and (with ``warn``) warns if the count differs. It does not affect GPUs.
    """
    from jax._src import xla_bridge  # noqa: PLC0415  (no public query for "already started")

    if n is None:  # the cores this process may run on (one, for a process pinned to a core)
        n = int(os.environ.get("DQJAX_CPU_DEVICES", 0)) or len(available_cores())
    want = int(n)
    if want < 1:
        raise InputError(f"n must be a positive number of CPU devices, got {n!r}")
    if xla_bridge.backends_are_initialized():
        have = len(jax.local_devices(backend="cpu"))
        if have != want and warn:
            warnings.warn(
                f"use_cpu_cores({want}) called after JAX started with {have} CPU device(s); "
                "call it before the first JAX computation",
                stacklevel=2,
            )
        return have
    jax.config.update("jax_num_cpu_devices", want)
    return want


def batch_devices(devices=None) -> list:
    """The devices a batch is spread over (its trials sharded on a 1-D mesh of them).

    ``devices``: ``None`` or ``"all"`` (every local device of the platform in use: the one of
    ``jax.default_device`` when it is set, else JAX's default backend), a number ``N`` (the first
    ``N`` of those) or a sequence of devices. Only local devices: in a run of several processes
    (``jax.distributed``) each process shards its own trials over its own devices.

    Raises:
        InputError: a number outside ``1 …`` the local device count, or an unknown value.
    """
    if devices is not None and not isinstance(devices, (str, int, np.integer)):
        found = list(devices)
        if not found:
            raise InputError("devices: expected at least one device")
        return found
    default = getattr(jax.config, "jax_default_device", None)
    platform = getattr(default, "platform", default) if default is not None else None
    local = jax.local_devices(backend=platform) if platform else jax.local_devices()
    if devices is None or devices == "all":
        return local
    if isinstance(devices, str):
        try:
            devices = int(devices)
        except ValueError:
            raise InputError(f"devices: expected 'all' or a number, got {devices!r}") from None
    if isinstance(devices, bool) or not 1 <= int(devices) <= len(local):
        raise InputError(
            f"devices: expected 'all' or a number from 1 to {len(local)} (the local "
            f"{local[0].platform} devices), got {devices!r}"
        )
    return local[: int(devices)]


def _is_trial_leaf(x, size: int) -> bool:
    return getattr(x, "ndim", 0) >= 1 and x.shape[0] == size


def split_over_devices(fn, args: tuple, size: int, key=None, devices=None, compile_only=False):
    """``fn(*args)`` with the trials (leaves whose leading axis is ``size``) split over devices.

    ``fn`` must be element-wise over trials, return arrays whose leading axis is the batch, and be
    hashable by what it computes (a module-level function, or a frozen dataclass / ``NamedTuple``
    binding its static arguments — not a ``lambda`` or ``functools.partial``, which compare by
    identity and would compile again on every call): it is a static argument of the compiled,
    sharded program, so the jit cache is the only cache. It runs under ``shard_map`` on a 1-D mesh
    of :func:`batch_devices`, one shard per device, with the other leaves replicated; nothing is
    communicated between devices (the CPU fusion boundaries' random trip counts stay per device).
    A batch that does not divide by the device count is padded by repeating its last trial, and
    the outputs are cut back to ``size``. ``devices``: as for :func:`batch_devices` (default: every
    local device). (``key`` is accepted for compatibility and ignored.)

    Returns ``None`` when there is nothing to split (one device, fewer trials than devices, or
    traced arguments inside someone else's ``jit``); the caller then runs ``fn`` itself. With
    ``compile_only`` the sharded program is compiled into JAX's caches and not run (returns
    ``True``, or ``None`` as above).
    """
    del key
    devices = batch_devices(devices)
    leaves = jax.tree.leaves(args)
    if len(devices) < 2 or size < len(devices) or is_traced(leaves):
        return None
    k = len(devices)
    padded = -(-size // k) * k

    def pad(x):
        x = jnp.asarray(x)
        if _is_trial_leaf(x, size) and padded != size:
            tail = jnp.broadcast_to(x[-1:], (padded - size, *x.shape[1:]))
            x = jnp.concatenate([x, tail], axis=0)
        return x

    args = jax.tree.map(pad, args)
    if compile_only:
        _sharded.lower(args, fn=fn, devices=tuple(devices), size=padded).compile()
        return True
    out = _sharded(args, fn=fn, devices=tuple(devices), size=padded)
    if padded != size:
        out = jax.tree.map(lambda x: x[:size], out)
    return out


@functools.partial(jax.jit, static_argnames=("fn", "devices", "size"))
def _sharded(args, *, fn, devices: tuple, size: int):
    """``fn(*args)`` under ``shard_map``: trial leaves (leading axis ``size``) split, the rest
    replicated. Everything that decides the program is a static argument (the jit cache key)."""
    mesh = jax.sharding.Mesh(np.array(devices), ("batch",))
    P = jax.sharding.PartitionSpec
    specs = jax.tree.map(lambda x: P("batch") if _is_trial_leaf(x, size) else P(), args)
    mapped = _shard_map(lambda *a: fn(*a), mesh=mesh, in_specs=tuple(specs), out_specs=P("batch"))
    return mapped(*args)


def is_traced(tree) -> bool:
    """Whether a leaf of ``tree`` is a tracer (the caller is inside ``jit``, ``grad``, ...)."""
    return any(isinstance(x, _Tracer) for x in jax.tree.leaves(tree))


def shard_map_batch(fn, devices: Sequence, batch: Sequence[bool]):
    """``fn`` under ``shard_map`` on a 1-D mesh ``("batch",)`` of ``devices``: the arguments
    flagged in ``batch`` split along their leading axis, the others replicated, the outputs
    replicated (``fn`` makes them so, e.g. by ``psum`` over ``"batch"``)."""
    mesh = jax.sharding.Mesh(np.array(list(devices)), ("batch",))
    P = jax.sharding.PartitionSpec
    specs = tuple(P("batch") if b else P() for b in batch)
    return _shard_map(fn, mesh=mesh, in_specs=specs, out_specs=P())


def _shard_map(fn, mesh, in_specs, out_specs):
    # The body is per-device code with no collectives; replication checking is off because
    # control flow inside it (``lax.cond`` mixing per-trial and constant values) trips it.
    kw = dict(mesh=mesh, in_specs=in_specs, out_specs=out_specs)
    if hasattr(jax, "shard_map"):
        return jax.shard_map(fn, check_vma=False, **kw)
    from jax.experimental.shard_map import shard_map  # noqa: PLC0415  (older JAX)

    return shard_map(fn, check_rep=False, **kw)


# --------------------------------------------------------------------------------------------
# Compiled programs kept on disk


def _machine_tag() -> str:
    """A folder name for this kind of CPU and JAX: compiled CPU code uses the CPU's instruction
    set, so a cache shared through a network home must not mix machines."""
    import hashlib  # noqa: PLC0415
    import platform  # noqa: PLC0415

    flags = ""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith(("flags", "Features"))), "")
    except OSError:
        pass
    digest = hashlib.sha1(f"{platform.processor()} {flags}".encode()).hexdigest()[:10]
    return f"{platform.machine()}-{digest}-jax{jax.__version__}"


def compilation_cache_dir(path: str | os.PathLike | None = None) -> str | None:
    """The folder :func:`enable_compilation_cache` would use, without creating or enabling it:
    ``path``, else ``$DQJAX_CACHE_DIR``, else ``$XDG_CACHE_HOME/dqjax/xla`` (default
    ``~/.cache/dqjax/xla``), with a subfolder per CPU type and JAX version for the last two.
    ``None`` when ``DQJAX_CACHE_DIR`` turns the cache off (``off``, ``0``, ``none``, ``false``
    or empty)."""
    if path is not None:
        return os.fspath(path)
    env = os.environ.get("DQJAX_CACHE_DIR")
    if env is not None and env.strip().lower() in ("", "0", "off", "none", "false"):
        return None
    if env:
        base = env
    else:
        home = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        base = os.path.join(home, "dqjax", "xla")
    return os.path.join(base, _machine_tag())


GC_THRESHOLDS = (50_000, 20, 20)
"""Python's cyclic-GC thresholds of the command-line programs and the test suite
(:func:`raise_gc_thresholds`); Python's defaults are ``(700, 10, 10)``."""


def raise_gc_thresholds() -> None:
    """Collect cyclic garbage less often (:data:`GC_THRESHOLDS`), process-wide.

    Tracing a closed loop or its gradient creates millions of short-lived Python objects, and with
    Python's default thresholds the collector runs over a growing heap again and again: on the
    2-core CPU, tracing the tuning gradient of the default loop took 13-16 s with the defaults and
    10-12 s with these (alternated runs, ``docs/performance.md``). Reference counting still frees
    everything that is not in a cycle at once; cycles wait longer. For programs (the CLI, the
    test suite), not for a library call: it changes the interpreter's state.
    """
    import gc

    gc.set_threshold(*GC_THRESHOLDS)


def enable_compilation_cache(path: str | os.PathLike | None = None) -> str | None:
    """Keep compiled XLA programs on disk (JAX's persistent compilation cache), so that a later
    process reuses them: the rollout's first call drops from ~4.5 s to ~1 s on the 2-core CPU.

    Every program is stored (``jax_persistent_cache_min_compile_time_secs = 0``; JAX's default
    keeps only those that took a second to compile).
    The folder is :func:`compilation_cache_dir`'s: ``path``, else ``$DQJAX_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/dqjax/xla`` (default ``~/.cache/dqjax/xla``), with a subfolder per CPU type
    and JAX version. ``DQJAX_CACHE_DIR=off`` turns it off. The ``dqjax`` command line calls this;
    :class:`CoreWorkers` passes the parent's cache folder on to its workers. Returns the folder in
    use, or ``None`` when off.
    """
    folder = compilation_cache_dir(path)
    if folder is None:
        return None
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as exc:
        warnings.warn(
            f"compilation cache {folder!r} not usable ({exc.strerror}); not caching", stacklevel=2
        )
        return None
    jax.config.update("jax_compilation_cache_dir", folder)
    # Every program, not only those that took a second (JAX's default): a sweep's few dozen
    # small programs (the sampler's and the tables' bookkeeping) otherwise compile again in every
    # process, seconds of a warm run.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return folder


# --------------------------------------------------------------------------------------------
# Compiling in threads


def available_cores() -> list[int]:
    """The CPU cores this process may run on (its affinity mask; all cores where there is none)."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


CONCURRENT_COMPILE_MIN_CORES = 4
"""Cores from which independent XLA compilations run at once in threads (XLA compiles without
Python's lock): ``dqjax sweep`` compiles its chunk programs while it draws the trials, and
``dqjax.evaluate(compile_only=True)`` compiles its programs side by side. Measured on the 2-core
CPU (the 64-trial sweep of ``benchmarks/bench_sweep.py --job small``, cold): 32.6 s with the
compile-ahead, 28.2 s without: XLA's CPU compiler already uses both cores, and two compilations
at once slowed each other by ~2.4×. On GPU hosts (16 cores) the compilations are
single-threaded passes (``docs/performance.md``, "Compile time on a GPU") and overlap."""


def compiles_concurrently() -> bool:
    """Whether this machine has the cores to run XLA compilations side by side
    (:data:`CONCURRENT_COMPILE_MIN_CORES`)."""
    return len(available_cores()) >= CONCURRENT_COMPILE_MIN_CORES


def in_callers_context(fn: Callable) -> Callable:
    """``fn`` wrapped to run in another thread with this thread's JAX settings (``x64`` and the
    default device are per-thread context settings in JAX)."""
    import contextlib  # noqa: PLC0415

    x64 = bool(getattr(jax.config, "jax_enable_x64", False))
    device = getattr(jax.config, "jax_default_device", None)

    @functools.wraps(fn)
    def run(*args, **kwargs):
        with contextlib.ExitStack() as stack:
            if device is not None:
                stack.enter_context(jax.default_device(device))
            stack.enter_context(jax.enable_x64(x64))
            return fn(*args, **kwargs)

    return run


def run_concurrently(jobs: Sequence[Callable[[], Any]]) -> list:
    """``[job() for job in jobs]``, the jobs in threads at once where
    :func:`compiles_concurrently` (each with the caller's JAX settings; the first failing job's
    exception is raised once all have ended), else one after the other (stopping at the first
    that fails). For independent compilations."""
    if len(jobs) < 2 or not compiles_concurrently():
        return [job() for job in jobs]
    import threading  # noqa: PLC0415

    results: list = [None] * len(jobs)
    errors: list[BaseException | None] = [None] * len(jobs)

    def run(i, job):
        try:
            results[i] = job()
        except BaseException as exc:  # noqa: BLE001  (raised below, in the caller's thread)
            errors[i] = exc

    target = in_callers_context(run)
    threads = [
        threading.Thread(target=target, args=(i, job), name=f"dqjax-compile-job-{i}")
        for i, job in enumerate(jobs)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    first = next((e for e in errors if e is not None), None)
    if first is not None:
        raise first
    return results


# --------------------------------------------------------------------------------------------
# Worker processes pinned to cores


class WorkerError(RuntimeError):
    """A task failed in a :class:`CoreWorkers` process (the message carries its traceback), or a
    worker process died."""


def _worker_main(index, core, tasks, results, x64, initializer, initargs, cache_dir=None):
    """Body of one worker process: pin, start a one-device CPU JAX, then run tasks until None."""
    try:
        if core is not None and hasattr(os, "sched_setaffinity"):
            # Before JAX starts: XLA sizes its thread pool from the affinity mask, so the
            # worker's whole program runs on this core.
            os.sched_setaffinity(0, {core})
        # JAX is imported (this module imports it) but its backends start at the first use.
        os.environ["DQJAX_CPU_DEVICES"] = "1"
        jax.config.update("jax_platforms", "cpu")
        jax.config.update("jax_num_cpu_devices", 1)
        if x64:
            jax.config.update("jax_enable_x64", True)
        if cache_dir:
            jax.config.update("jax_compilation_cache_dir", cache_dir)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        if initializer is not None:
            initializer(*initargs)
    except BaseException:  # noqa: BLE001  (reported to the parent, which raises)
        results.put((index, None, False, traceback.format_exc()))
        return
    while True:
        task = tasks.get()
        if task is None:
            return
        task_id, payload = task
        try:
            fn, args = pickle.loads(payload)
        except BaseException:  # noqa: BLE001  (e.g. a function defined in a notebook)
            tb = traceback.format_exc()
            msg = f"could not unpickle task {task_id} (functions must be importable by name):"
            results.put((index, task_id, False, f"{msg}\n{tb}"))
            continue
        try:
            # Pickled here, for the same reason as the tasks (see CoreWorkers._send).
            results.put((index, task_id, True, pickle.dumps(fn(*args))))
        except BaseException:  # noqa: BLE001
            results.put((index, task_id, False, traceback.format_exc()))


class CoreWorkers:
    """Worker processes, one per CPU core, each pinned to its core and running a one-device JAX.

    Use it for work that splits into independent pieces on CPU (the chunks of a sweep, shards of a
    benchmark): each worker compiles its own programs once and keeps its arrays in its own core's
    caches. Functions and arguments travel by pickle, so tasks must be module-level functions.
    Workers start with the ``spawn`` method (a fresh interpreter: safe after JAX has started in
    the parent) and begin by running ``initializer(*initargs)`` (e.g. to load shared data once).
    They use the parent's compilation cache folder, if it has one
    (:func:`enable_compilation_cache`).

    Args:
        n: number of workers (default: one per available core). More workers than cores share
            cores round-robin.
        initializer, initargs: run once in every worker after JAX has started there.
        x64: enable float64 in the workers (``jax_enable_x64``).
        pin: pin each worker to one core (Linux); ``False`` leaves scheduling to the OS.

    Use as a context manager, or call :meth:`close`. A failing task raises :class:`WorkerError`
    in the parent with the worker's traceback; the other workers are stopped.
    """

    def __init__(
        self,
        n: int | None = None,
        *,
        initializer: Callable[..., Any] | None = None,
        initargs: tuple = (),
        x64: bool = False,
        pin: bool = True,
    ):
        cores = available_cores()
        n = len(cores) if n is None else int(n)
        if n < 1:
            raise InputError(f"n must be a positive number of workers, got {n!r}")
        ctx = multiprocessing.get_context("spawn")
        self._results = ctx.Queue()
        self._tasks = [ctx.Queue() for _ in range(n)]
        self.cores = [cores[i % len(cores)] if pin else None for i in range(n)]
        self._procs = []
        for i in range(n):
            p = ctx.Process(
                target=_worker_main,
                args=(
                    i,
                    self.cores[i],
                    self._tasks[i],
                    self._results,
                    x64,
                    initializer,
                    initargs,
                    getattr(jax.config, "jax_compilation_cache_dir", None),
                ),  # fmt: skip
                daemon=True,
                name=f"dqjax-worker-{i}",
            )
            p.start()
            self._procs.append(p)
        self._next_id = 0

    @property
    def n(self) -> int:
        """Number of worker processes."""
        return len(self._procs)

    def _send(self, worker: int, fn, args) -> int:
        # Pickled here, so that an unpicklable task raises in the caller (a queue would pickle it
        # in a background thread, print the error and never deliver the task).
        payload = pickle.dumps((fn, tuple(args)))
        task_id = self._next_id
        self._next_id += 1
        self._tasks[worker].put((task_id, payload))
        return task_id

    def _receive(self, busy: dict[int, int]):
        """The next result ``(worker, task_id, value)``; raises if a task failed or a busy
        worker died."""
        while True:
            try:
                worker, task_id, ok, value = self._results.get(timeout=1.0)
            except queue.Empty:
                for w in busy:
                    if not self._procs[w].is_alive():
                        self.close(force=True)
                        raise WorkerError(
                            f"worker process {w} died (exit code {self._procs[w].exitcode})"
                        ) from None
                continue
            if not ok:
                self.close(force=True)
                where = "while starting" if task_id is None else f"in task {task_id}"
                raise WorkerError(f"worker process {worker} failed {where}:\n{value}")
            if task_id is None:  # pragma: no cover - workers report only failures at start
                continue
            return worker, task_id, pickle.loads(value)

    def imap_unordered(self, fn: Callable[..., Any], tasks: Iterable[Sequence]) -> Iterator:
        """``fn(*args)`` for every ``args`` of ``tasks`` on whichever worker is free; yields
        ``(position, result)`` in the order the results arrive (``position`` indexes ``tasks``)."""
        pending = list(enumerate(tasks))[::-1]
        busy: dict[int, int] = {}  # worker -> position
        ids: dict[int, int] = {}  # task id -> position
        free = list(range(self.n))[::-1]
        try:
            while pending or busy:
                while pending and free:
                    w = free.pop()
                    pos, args = pending.pop()
                    ids[self._send(w, fn, args)] = pos
                    busy[w] = pos
                w, task_id, value = self._receive(busy)
                busy.pop(w, None)
                free.append(w)
                yield ids.pop(task_id), value
        finally:
            # Left early (the caller stopped iterating): collect the running tasks' results, so
            # that the next call does not receive them.
            while busy and all(p.is_alive() for p in self._procs):
                w, _, _ = self._receive(busy)
                busy.pop(w, None)

    def run_each(self, fn: Callable[..., Any], args_per_worker: Sequence[Sequence]) -> list:
        """``fn(*args_per_worker[i])`` on worker ``i``, all at once; the results in worker order."""
        if len(args_per_worker) != self.n:
            raise InputError(
                f"args_per_worker must have one entry per worker ({self.n}), "
                f"got {len(args_per_worker)}"
            )
        ids = {self._send(w, fn, args): w for w, args in enumerate(args_per_worker)}
        busy = {w: w for w in range(self.n)}
        out: list = [None] * self.n
        while busy:
            w, task_id, value = self._receive(busy)
            out[ids[task_id]] = value
            busy.pop(w, None)
        return out

    def close(self, force: bool = False) -> None:
        """Stop the workers (``force``: at once, abandoning running tasks)."""
        for p, q in zip(self._procs, self._tasks, strict=True):
            if p.is_alive() and not force:
                q.put(None)
        for p in self._procs:
            if not force:
                p.join(timeout=10)
            if p.is_alive():
                p.terminate()
                p.join(timeout=5)

    def __enter__(self) -> CoreWorkers:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(force=exc_type is not None)
