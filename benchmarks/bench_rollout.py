"""Closed-loop rollout throughput: trial-steps per second and compile time.

One trial-step is the whole control step of one trial: kinematics (pose and J_s), controller,
J_g conversion (decoupled), damped solve, plant integration and every metric accumulator.

    python benchmarks/bench_rollout.py                       # CPU defaults: batch 4096, float32
    python benchmarks/bench_rollout.py --batch 1048576 --steps 200 --mjx-batch 65536   # GPU
    python benchmarks/bench_rollout.py --backends dq --controllers proportional --unroll 1 2 4
    python benchmarks/bench_rollout.py --backends dq --controllers proportional decoupled mixed
    python benchmarks/bench_rollout.py --backends dq --batch 1048576 --steps 200 \
        --kernels xla pallas --steps-per-kernel 50 --no-compile-time --processes 0   # GPU kernel

``mixed`` is every registered controller in one program, rows interleaved (as a sweep runs them:
each row's law selected from all of them); beside the single laws it gives the per-step cost of
running controllers as data.

On CPU the "dq" rows come twice: one process using every core as a device (``rollout`` splits the
batch over them), and ``--processes`` worker processes each pinned to one core
(``dqjax.parallel.CoreWorkers``, as ``dqjax sweep`` runs its chunks) with the batch split between
them, all starting at the same time; their rate is the sum of the workers' median rates (the JSON
also holds the stricter whole batch over the wall time to the last worker's end).

Writes ``benchmarks/results/rollout_<device>.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import importlib
import itertools
import json
import os
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def _device_name() -> str:
    d = jax.devices()[0]
    kind = getattr(d, "device_kind", d.platform)
    return f"{d.platform}-{kind}".replace(" ", "_").lower()


def _trials(chain, batch, dtype, seed=0):
    from dqjax.kinematics import forward_kinematics, sample_configurations

    k0, k1 = jax.random.split(jax.random.PRNGKey(seed))
    q0 = sample_configurations(chain, k0, (batch,), 0.3, dtype=dtype)
    q1 = sample_configurations(chain, k1, (batch,), 0.3, dtype=dtype)
    return q0, forward_kinematics(chain, q1)


LOOPS = ("default", "paper", "ideal-plant", "paper-solve", "lagged", "ideal-lagged")
"""The loops ``--loops`` can time: ``default`` (the library's defaults: the panda plant and the
flange-frame variable-damping solve), ``paper`` (the ideal plant and the paper's constant-damping
spatial solve: the loop of the code before both existed, for like-for-like comparisons with older
checkouts), and one change at a time for attribution: ``ideal-plant`` (default solve, ideal
plant), ``paper-solve`` (panda plant, paper solve), ``lagged`` / ``ideal-lagged`` (the panda /
ideal plant with the flange-frame ``"lagged"`` damping: one factorisation per step)."""


def _loop_kwargs(loop: str) -> dict:
    """The rollout's keyword arguments of a loop of :data:`LOOPS`."""
    from dqjax.kinematics.solve import PAPER_SOLVE, Solve

    ideal = loop in ("paper", "ideal-plant", "ideal-lagged")
    kw: dict = {"plant": "ideal" if ideal else "panda"}
    if loop in ("paper", "paper-solve"):
        kw["solve"] = PAPER_SOLVE
    elif loop in ("lagged", "ideal-lagged"):
        kw["solve"] = Solve(damping="lagged")
    return kw


def _laws(controller: str, batch: int) -> tuple:
    """``(controller argument, controller_index)`` of a row: ``"mixed"`` is every law of the paper
    (``PAPER_CONTROLLERS``; not the baselines) in one program, rows interleaved
    (``dqjax.rollout`` with several controllers, as a sweep runs them), to compare its per-step
    cost with a single law's."""
    if controller != "mixed":
        return controller, None
    from dqjax.controllers import PAPER_CONTROLLERS

    laws = PAPER_CONTROLLERS
    return laws, np.arange(batch) % len(laws)


def bench(
    chain, controller, backend, batch, steps, dtype, unroll, repeats, loop="default", kernel="xla"
):
    R = importlib.import_module("dqjax.loop")

    q0, goal = _trials(chain, batch, dtype)
    kw = dict(steps=steps, backend=backend, unroll=unroll, kernel=kernel, **_loop_kwargs(loop))
    name = controller
    controller, kw["controller_index"] = _laws(controller, batch)
    t0 = time.perf_counter()
    out = R.rollout(chain, controller, {"k_r": 1.0, "k_t": 1.0}, q0, goal, **kw)
    jax.block_until_ready(out.metrics)
    first = time.perf_counter() - t0
    times = []
    for i in range(repeats):
        gains = {"k_r": 1.0 + 0.1 * (i + 1), "k_t": 1.0}  # new values: must not recompile
        t0 = time.perf_counter()
        out = R.rollout(chain, controller, gains, q0, goal, **kw)
        jax.block_until_ready(out.metrics)
        times.append(time.perf_counter() - t0)
    run = float(np.median(times))
    row = {
        "controller": name,
        "backend": backend,
        "kernel": _kernel_name(kernel),
        "batch": batch,
        "steps": steps,
        "dtype": str(jnp.dtype(dtype)),
        "unroll": unroll,
        "loop": loop,
        "run_s": run,
        "compile_s": max(first - run, 0.0),
        "trial_steps_per_s": batch * (steps + 1) / run,
        "converged_frac": float(np.mean(np.asarray(out.metrics["converged"]))),
        "diverged_frac": float(np.mean(np.asarray(out.metrics["diverged"]))),
    }
    if not isinstance(kernel, str):
        row.update(
            steps_per_kernel=kernel.steps,
            block=kernel.block,
            num_warps=kernel.num_warps,
            interpret=kernel.interpret,
            reload_inputs=kernel.reload_inputs,
            contract=kernel.contract,
        )
    return row, {k: np.asarray(v) for k, v in out.metrics.items()}


def _kernel_name(kernel) -> str:
    return kernel if isinstance(kernel, str) else "pallas"


def compare_metrics(ref: dict, other: dict) -> dict:
    """Per metric, how far the pallas kernel's values are from the XLA path's (same trials, same
    gains): the largest absolute difference of a float metric (and the largest relative to the
    metric's scale), the number of differing trials of a count or flag."""
    out = {}
    for k, a in ref.items():
        b = other[k]
        if a.dtype == bool or np.issubdtype(a.dtype, np.integer):
            out[k] = {"differing_trials": int(np.sum(a != b))}
        else:
            diff = np.abs(a.astype(np.float64) - b.astype(np.float64))
            scale = float(np.max(np.abs(a))) or 1.0
            out[k] = {
                "max_abs": float(np.max(diff)),
                "max_rel_to_scale": float(np.max(diff)) / scale,
                # how many trials: one chaotic trial sets the max, a wrong formula moves them all
                "p99_rel_to_scale": float(np.quantile(diff, 0.99)) / scale,
                "trials_over_1e-4_of_scale": int(np.sum(diff > 1e-4 * scale)),
            }
    return out


def reference_float64(chain, controller, batch, steps, repeats, loop):
    """The XLA path's metrics in float64 for :func:`bench`'s trials (drawn in float32, then
    widened) and its last gains: the reference against which the float32 paths' rounding is
    measured (``--reference float64``)."""
    R = importlib.import_module("dqjax.loop")

    q0, goal = _trials(chain, batch, jnp.float32)
    gains = {"k_r": 1.0 + 0.1 * repeats, "k_t": 1.0}
    laws, index = _laws(controller, batch)
    with jax.enable_x64(True):
        out = R.rollout(
            chain,
            laws,
            gains,
            jnp.asarray(q0, jnp.float64),
            jnp.asarray(goal, jnp.float64),
            steps=steps,
            backend="dq",
            controller_index=index,
            normalize_goal=True,
            **_loop_kwargs(loop),
        )  # fmt: skip  (normalize_goal: float32-unit goals re-normalised, by ≈ 1e-8)
        return {k: np.asarray(v) for k, v in out.metrics.items()}


# Worker side of the process rows (dqjax.parallel.CoreWorkers): the shard stays in the worker.
_SHARD: dict = {}


def _proc_prepare(controller, batch, steps, dtype, worker, n_workers, loop):
    """Draw the whole batch, keep this worker's share, compile; returns the first call's time."""
    R = importlib.import_module("dqjax.loop")
    from dqjax.kinematics import panda

    chain = panda()
    q0, goal = _trials(chain, batch, jnp.dtype(dtype))
    share = slice(worker * batch // n_workers, (worker + 1) * batch // n_workers)
    laws, index = _laws(controller, batch)
    kw = dict(_loop_kwargs(loop), controller_index=None if index is None else index[share])
    _SHARD.update(chain=chain, q0=q0[share], goal=goal[share], kw=kw, laws=laws)
    t0 = time.perf_counter()
    out = R.rollout(
        chain, laws, {"k_r": 1.0, "k_t": 1.0}, _SHARD["q0"], _SHARD["goal"], steps=steps,
        **_SHARD["kw"],
    )  # fmt: skip
    jax.block_until_ready(out.metrics)
    return time.perf_counter() - t0


def _proc_timed(controller, steps, repeats, t_start):
    """Wait for the common start, run ``repeats`` rollouts; returns (end time, medians, trials)."""
    R = importlib.import_module("dqjax.loop")

    while time.time() < t_start:
        time.sleep(0.001)
    times = []
    for i in range(repeats):
        gains = {"k_r": 1.0 + 0.1 * (i + 1), "k_t": 1.0}
        t0 = time.perf_counter()
        out = R.rollout(
            _SHARD["chain"], _SHARD["laws"], gains, _SHARD["q0"], _SHARD["goal"], steps=steps,
            **_SHARD["kw"],
        )  # fmt: skip
        jax.block_until_ready(out.metrics)
        times.append(time.perf_counter() - t0)
    return time.time(), float(np.median(times)), int(_SHARD["q0"].shape[0])


def bench_processes(pool, controller, batch, steps, dtype, repeats, loop="default"):
    """The rollout of ``batch`` trials split over the pinned worker processes of ``pool``."""
    n = pool.n
    first = pool.run_each(
        _proc_prepare, [(controller, batch, steps, str(dtype), w, n, loop) for w in range(n)]
    )
    t_start = time.time() + 0.2
    done = pool.run_each(_proc_timed, [(controller, steps, repeats, t_start)] * n)
    wall = max(end for end, _, _ in done) - t_start
    return {
        "controller": controller,
        "backend": "dq",
        "batch": batch,
        "steps": steps,
        "dtype": str(jnp.dtype(dtype)),
        "unroll": 1,
        "loop": loop,
        "processes": n,
        "cores": pool.cores,
        "run_s": wall / repeats,
        "worker_run_s": [med for _, med, _ in done],
        "worker_batch": [b for _, _, b in done],
        "compile_s": max(first),
        # Median per worker (as the in-process rows), summed: the workers run at the same time.
        "trial_steps_per_s": sum(b * (steps + 1) / med for _, med, b in done),
        # The stricter figure: the whole batch over the wall time to the last worker's end.
        "trial_steps_per_s_wall": batch * (steps + 1) * repeats / wall,
    }


def compile_time(chain, controller, dtype):
    """Lowering + XLA compilation of the rollout alone (batch 4096, 2000 steps)."""
    R = importlib.import_module("dqjax.loop.rollout")
    from dqjax import defaults

    q0, goal = _trials(chain, 4096, dtype)
    laws, index = _laws(controller, 4096)
    prep = R._prepare(
        chain, laws, None, q0, goal, plant="ideal", plant_options=None, dt=defaults.DT,
        steps=2000, record_every=None, tolerance=(1e-3, 1e-3), damping=1e-3, backend="dq",
        goal_tolerance=None, unroll=1, objective=None, fusion_boundaries=True,
        controller_index=index,
    )  # fmt: skip
    t0 = time.perf_counter()
    lowered = R._core_jit.lower(chain, *prep.args, static=prep.static)
    t1 = time.perf_counter()
    lowered.compile()
    t2 = time.perf_counter()
    return {"controller": controller, "lower_s": t1 - t0, "compile_s": t2 - t1}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=4096)
    p.add_argument("--mjx-batch", type=int, default=64, help="batch for the mjx backend")
    p.add_argument("--steps", type=int, default=500)
    p.add_argument("--mjx-steps", type=int, default=10)
    p.add_argument("--backends", nargs="+", default=["dq", "mjx"])
    p.add_argument("--controllers", nargs="+", default=["proportional", "decoupled"])
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    p.add_argument("--unroll", nargs="+", type=int, default=[1])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-compile-time", action="store_true")
    p.add_argument(
        "--kernels",
        nargs="+",
        default=["xla"],
        choices=["xla", "pallas"],
        help="xla: the lax.scan of XLA fusions; pallas: the fused multi-step Pallas kernel (GPU; "
        "on CPU only with --interpret, slow); both on the same trials, and the pallas metrics "
        "compared with the xla ones (JSON 'kernel_check')",
    )
    p.add_argument("--steps-per-kernel", nargs="+", type=int, default=[50], help="K (pallas)")
    p.add_argument("--block", nargs="+", type=int, default=[128], help="trials per program")
    p.add_argument("--num-warps", nargs="+", type=int, default=[None], help="Triton warps")
    p.add_argument(
        "--interpret", action="store_true", help="run pallas in interpret mode (CPU; tests)"
    )
    p.add_argument(
        "--reload-inputs",
        nargs="+",
        type=int,
        default=[0],
        choices=[0, 1],
        help="pallas: 1 reads the read-only inputs in every step (fewer registers); 0 holds them",
    )
    p.add_argument(
        "--contract",
        nargs="+",
        type=int,
        default=[-1],
        choices=[-1, 0, 1],
        help="pallas: multiply-adds contracted into fma: -1 the default (GPU yes, interpret no), "
        "1 always (interpret: a float64 reference fma), 0 never",
    )
    p.add_argument(
        "--loops",
        nargs="+",
        default=["default"],
        choices=LOOPS,
        help="default: panda plant + variable-damping flange solve (the library's defaults); "
        "paper: ideal plant + the paper's constant-damping spatial solve (the older code's loop); "
        "ideal-plant, paper-solve: one of the two changes at a time",
    )
    p.add_argument(
        "--processes",
        type=int,
        default=None,
        help="pinned worker processes for the second set of CPU 'dq' rows (default: one per "
        "core; 0: none)",
    )
    p.add_argument(
        "--reference",
        choices=["none", "float64"],
        default="none",
        help="float64: also run the XLA path in float64 on the same trials and report each "
        "float32 path's distance to it (the kernel against the XLA path's own rounding)",
    )
    p.add_argument("--out", default=None, help="JSON path (default benchmarks/results/...)")
    p.add_argument(
        "--cpu-devices",
        type=int,
        default=os.cpu_count(),
        help="CPU devices (one per core by default; dqjax.parallel.use_cpu_cores)",
    )
    args = p.parse_args(argv)
    from dqjax.parallel import use_cpu_cores

    use_cpu_cores(args.cpu_devices)
    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.dtype(args.dtype)

    from dqjax.kinematics import panda

    chain = panda()
    from dqjax.loop.kernel import Pallas

    kernels: list = []
    for name in args.kernels:
        if name == "xla":
            kernels.append("xla")
            continue
        if jax.default_backend() == "cpu" and not args.interpret:
            print("pallas skipped: the kernel needs a GPU (or --interpret, slow)", flush=True)
            continue
        for K, blk, nw, reload, fma in itertools.product(
            args.steps_per_kernel, args.block, args.num_warps, args.reload_inputs, args.contract
        ):
            kernels.append(
                Pallas(steps=K, block=blk, num_warps=nw, interpret=args.interpret,
                       reload_inputs=bool(reload), contract=None if fma < 0 else bool(fma))
            )  # fmt: skip
    rows, checks, checks64 = [], [], []
    for backend in args.backends:
        batch = args.batch if backend == "dq" else args.mjx_batch
        steps = args.steps if backend == "dq" else args.mjx_steps
        for loop, controller in itertools.product(args.loops, args.controllers):
            reference = ref64 = None
            for unroll in args.unroll if backend == "dq" else [1]:
                for kernel in kernels if backend == "dq" else ["xla"]:
                    if not isinstance(kernel, str) and unroll != args.unroll[0]:
                        continue  # unroll does not apply to the kernel
                    r, metrics = bench(
                        chain, controller, backend, batch, steps, dtype, unroll, args.repeats,
                        loop, kernel,
                    )  # fmt: skip
                    rows.append(r)
                    if args.reference == "float64" and backend == "dq":
                        if ref64 is None:
                            ref64 = reference_float64(
                                chain, controller, batch, steps, args.repeats, loop
                            )
                        checks64.append({
                            "controller": controller, "loop": loop, "batch": batch,
                            "steps": steps, "kernel": r, "metrics": compare_metrics(ref64, metrics),
                        })  # fmt: skip
                    if kernel == "xla" and reference is None:
                        reference = metrics
                    elif kernel != "xla" and reference is not None:
                        diff = compare_metrics(reference, metrics)
                        checks.append({
                            "controller": controller, "loop": loop, "batch": batch,
                            "steps": steps, "kernel": r, "metrics": diff,
                        })  # fmt: skip
                    extra = ""
                    if not isinstance(kernel, str):
                        extra = (
                            f" K={kernel.steps} block={kernel.block} warps={kernel.num_warps}"
                            f" reload={int(kernel.reload_inputs)} fma={kernel.contract}"
                        )
                    print(
                        f"{backend:4s} {loop:7s} {controller:13s} B={batch:8d} steps={steps:5d} "
                        f"unroll={unroll} {_kernel_name(kernel)}{extra} "
                        f"{r['trial_steps_per_s']:10.3e} trial-steps/s  run {r['run_s']:.3f}s  "
                        f"first call {r['run_s'] + r['compile_s']:.2f}s",
                        flush=True,
                    )
    for c in checks:
        floats = {k: m["max_rel_to_scale"] for k, m in c["metrics"].items() if "max_abs" in m}
        worst_key = max(floats, key=floats.__getitem__)
        worst = (floats[worst_key], worst_key if floats[worst_key] else "all equal")
        counts = {
            k: m["differing_trials"] for k, m in c["metrics"].items() if m.get("differing_trials")
        }
        over = {
            k: m["trials_over_1e-4_of_scale"] for k, m in c["metrics"].items() if "max_abs" in m
        }
        over_key = max(over, key=over.get) if over else None
        print(
            f"pallas vs xla, {c['controller']} K={c['kernel'].get('steps_per_kernel')}: largest "
            f"float difference {worst[0]:.2e} of the scale ({worst[1]}); trials over 1e-4 of "
            f"the scale: {max(over.values(), default=0)} of {c['batch']} ({over_key}); "
            f"differing counts/flags {counts or 'none'}",
            flush=True,
        )
    for c in checks64:
        over = {k: m.get("trials_over_1e-4_of_scale", 0) for k, m in c["metrics"].items()}
        counts = {
            k: m["differing_trials"] for k, m in c["metrics"].items() if "differing_trials" in m
        }
        worst = max(over, key=over.get)
        print(
            f"{c['kernel']['kernel']} (fma={c['kernel'].get('contract', '-')}) vs the float64 XLA "
            f"path, {c['controller']}: trials over 1e-4 of a metric's scale: {over[worst]} of "
            f"{c['batch']} ({worst}); trials with a differing count or flag: "
            f"{ {k: v for k, v in counts.items() if v} or 'none' }",
            flush=True,
        )
    from dqjax.parallel import CoreWorkers, available_cores

    n_proc = len(available_cores()) if args.processes is None else args.processes
    if (
        "dq" in args.backends
        and jax.default_backend() == "cpu"
        and n_proc > 0
        and "xla" in args.kernels
    ):
        with CoreWorkers(n_proc, x64=args.dtype == "float64") as pool:
            for loop, controller in itertools.product(args.loops, args.controllers):
                r = bench_processes(
                    pool, controller, args.batch, args.steps, dtype, args.repeats, loop
                )
                rows.append(r)
                print(
                    f"dq   {loop:7s} {controller:13s} B={args.batch:8d} steps={args.steps:5d} "
                    f"{n_proc} pinned processes (cores {r['cores']}) "
                    f"{r['trial_steps_per_s']:10.3e} trial-steps/s "
                    f"(wall: {r['trial_steps_per_s_wall']:.3e})",
                    flush=True,
                )
    compiles = []
    if not args.no_compile_time:
        for controller in args.controllers:
            c = compile_time(chain, controller, dtype)
            compiles.append(c)
            print(f"compile {controller:13s} lower {c['lower_s']:.2f}s  XLA {c['compile_s']:.2f}s")
    device = _device_name()
    report = {
        "benchmark": "rollout",
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": " ".join(
            [
                "python",
                f"benchmarks/{Path(__file__).name}",
                *(sys.argv[1:] if argv is None else argv),
            ]
        ),
        "device": device,
        "card": getattr(jax.devices()[0], "device_kind", "cpu"),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "host": platform.node(),
        "cpu_count": os.cpu_count(),
        "devices": [str(d) for d in jax.devices()],
        "results": rows,
        "kernel_check": checks,
        "float64_check": checks64,
        "compile": compiles,
    }
    out = Path(args.out or Path(__file__).parent / "results" / f"rollout_{device}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(
        f"\n{'backend':8s} {'loop':8s} {'controller':14s} {'batch':>9s} {'trial-steps/s':>14s}  how"
    )
    for r in rows:
        rate = r["trial_steps_per_s"]
        how = (
            f"{r['processes']} pinned processes"
            if "processes" in r
            else f"one process, {len(jax.devices())} device(s)"
        )
        if r.get("kernel") == "pallas":
            how += f", pallas K={r['steps_per_kernel']} block={r['block']}"
        print(
            f"{r['backend']:8s} {r['loop']:8s} {r['controller']:14s} {r['batch']:9d} {rate:14.3e}"
            f"  {how}"
        )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
