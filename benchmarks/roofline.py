"""Roofline of the closed-loop step: FLOPs, HBM bytes and kernels per trial-step, XLA path and
Pallas kernel.

    python benchmarks/roofline.py                              # CPU: batch 4096
    python benchmarks/roofline.py --batch 1048576 --steps-per-kernel 50    # GPU

Per law (``--controllers``; the default ``"panda"`` plant and solve, float32):

- ``jaxpr_flops``: the step's arithmetic per trial, counted on its jaxpr (one per element-wise
  arithmetic operation and per reduced element; comparisons, selects and casts counted apart as
  ``jaxpr_other``): the work the step's formulas need, whatever the compiler does.
- ``xla_flops``, ``xla_transcendentals``, ``xla_bytes``: XLA's ``cost_analysis()`` of ONE step
  compiled on its own (the scan's body, no loop: XLA counts a loop's body once), divided by the
  batch. ``xla_bytes`` is what the step's fusions read and write: on a GPU, HBM traffic (the
  carry and every intermediate that crosses a fusion boundary).
- ``kernels_per_step``: kernels (fusions, custom calls, copies, …) in the body of the rollout's
  scan of the optimized HLO (XLA path), or, for the Pallas path, in the body of the scan over
  kernel calls divided by ``K``. On a CPU the XLA path's count is of loop nests, not launches,
  and the Pallas program is lowered for CUDA without compiling it (no GPU).
- ``pallas_bytes``: HBM bytes per trial-step of the kernel: its operands and results per call
  (the carry in and out, the per-trial inputs), divided by ``K``.
- ``intensity`` = ``jaxpr_flops / bytes`` and the bound ``min(peak_flops, intensity ·
  peak_bandwidth)`` in trial-steps/s for ``--peak-tflops`` and ``--peak-tbps`` (H100 SXM:
  ~60 TFLOP/s float32 without tensor cores, ~3.35 TB/s).

Writes ``benchmarks/results/roofline_<device>.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import importlib
import json
import re
import sys
import time
from collections import Counter
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jcore

ARITH = {
    "add", "sub", "mul", "div", "max", "min", "neg", "abs", "sqrt", "rsqrt", "floor", "ceil",
    "round", "exp", "exp2", "expm1", "log", "log1p", "integer_pow", "sign", "pow", "sin", "cos",
    "atan2", "tanh", "add_any", "square", "rem", "clamp",
}  # fmt: skip
OTHER = {
    "select_n", "lt", "le", "gt", "ge", "eq", "ne", "and", "or", "not", "convert_element_type",
    "is_finite",
}  # fmt: skip
REDUCE = {"reduce_sum", "reduce_max", "reduce_min", "reduce_and", "reduce_or"}
KERNEL_OPS = {
    "fusion", "custom-call", "copy", "dynamic-update-slice", "dynamic-slice", "reduce", "sort",
    "scatter", "gather", "all-reduce", "transpose", "concatenate", "slice", "pad", "convolution",
    "dot", "select", "add", "multiply", "subtract", "compare", "broadcast", "iota",
    "copy-start", "send", "recv",
}  # fmt: skip


def count_jaxpr(jaxpr: jcore.Jaxpr) -> Counter:
    """Element-wise arithmetic (``arith``), other element-wise work (``other``) and eqn counts of
    ``jaxpr`` (nested jaxprs included, loops once)."""
    c: Counter = Counter()
    for e in jaxpr.eqns:
        name = e.primitive.name
        size = max((int(np.prod(v.aval.shape)) for v in e.outvars), default=1)
        if name in ARITH:
            c["arith"] += size
        elif name in REDUCE:
            c["arith"] += int(np.prod(e.invars[0].aval.shape)) - size
        elif name in OTHER:
            c["other"] += size
        for p in e.params.values():
            for sub in p if isinstance(p, tuple | list) else [p]:
                if isinstance(sub, jcore.ClosedJaxpr):
                    c.update(count_jaxpr(sub.jaxpr))
                elif isinstance(sub, jcore.Jaxpr):
                    c.update(count_jaxpr(sub))
    return c


def _prepare(chain, controller, batch, steps, kernel, record_every=None, loop="default"):
    from bench_rollout import _loop_kwargs  # noqa: PLC0415  (this folder: the loops' one source)

    R = importlib.import_module("dqjax.loop.rollout")
    kw = {"solve": None, **_loop_kwargs(loop)}  # the plant, and the solve if not the default
    from dqjax import defaults
    from dqjax.kinematics import forward_kinematics, sample_configurations

    k0, k1 = jax.random.split(jax.random.PRNGKey(0))
    q0 = sample_configurations(chain, k0, (batch,), 0.3, dtype=jnp.float32)
    goal = forward_kinematics(chain, sample_configurations(chain, k1, (batch,), 0.3))
    return R._prepare(
        chain, controller, None, q0, goal.astype(jnp.float32), plant=kw["plant"],
        plant_options=None, dt=defaults.DT, steps=steps, record_every=record_every,
        tolerance=R.TOLERANCE, damping=defaults.DAMPING, backend="dq", goal_tolerance=None,
        unroll=1, objective=None, fusion_boundaries=True, kernel=kernel, solve=kw["solve"],
    )  # fmt: skip


def one_step(chain, prep):
    """The jitted single step ``carry -> carry`` of ``prep`` and its carry (XLA path)."""
    from dqjax.loop.step import StepParams, init_carry, step

    cfg = prep.static.cfg
    gains, q0, goal, scalars, plant_params, law = prep.args
    params = StepParams(gains, plant_params, *scalars, law)
    N = prep.static.steps
    with cfg.trace_context():
        carry, goal_final = init_carry(cfg, chain, q0, goal, params, N)

    def f(carry, params, goal_final):
        with cfg.trace_context():
            return step(cfg, chain, params, goal, goal_final, N, carry)[0]

    return f, (carry, params, goal_final)


def while_bodies(text: str) -> dict[str, str]:
    """The computations of ``text`` (optimized HLO) by name."""
    comps, name, lines = {}, None, []
    for line in text.splitlines():
        m = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m and not line.startswith(" "):
            name, lines = m.group(1), []
            continue
        if line.startswith("}") and name is not None:
            comps[name] = "\n".join(lines)
            name = None
            continue
        if name is not None:
            lines.append(line)
    return comps


def kernels_in(body: str) -> Counter:
    ops = Counter(re.findall(r"= [^=]*? ([a-z][\w-]*)\(", body))
    return Counter({k: v for k, v in ops.items() if k in KERNEL_OPS})


def scan_body_kernels(text: str) -> tuple[int, dict]:
    """Kernels in the body of the largest while loop of ``text`` (the scan over steps or calls)."""
    comps = while_bodies(text)
    bodies = re.findall(r"while\(.*?body=%?([\w.\-]+)", text)
    best: Counter = Counter()
    for b in bodies:
        k = kernels_in(comps.get(b, ""))
        if sum(k.values()) > sum(best.values()):
            best = k
    return sum(best.values()), dict(best)


def scan_body_fusions(text: str) -> list[dict]:
    """Each kernel of the largest while loop's body: its op, operand and output counts (arrays
    read and written) and, for a fusion, the instructions of its fused computation; the widest
    first. On a GPU a fusion takes at most a fixed number of operands and outputs, so a step of
    many separate per-trial arrays (structure of arrays) is split into several kernels."""
    comps = while_bodies(text)
    bodies = re.findall(r"while\(.*?body=%?([\w.\-]+)", text)
    body = max((comps.get(b, "") for b in bodies), key=lambda b: sum(kernels_in(b).values()))
    rows = []
    for line in body.splitlines():
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = (.+?) ([a-z][\w-]*)\((.*)$", line)
        if not m or m.group(3) not in KERNEL_OPS:
            continue
        name, result, op, rest = m.groups()
        args = rest.split(")", 1)[0] if op != "fusion" else rest[: rest.find("), ")]
        called = re.search(r"calls=%?([\w.\-]+)", rest)
        rows.append(
            {
                "name": name,
                "op": op,
                "kind": (re.search(r"kind=(\w+)", rest) or [None, None])[1],
                "operands": len(re.findall(r"%[\w.\-]+", args)),
                "outputs": result.count("[") if result.startswith("(") else 1,
                "instructions": len(comps.get(called.group(1), "").splitlines()) if called else 0,
            }
        )
    return sorted(rows, key=lambda r: -(r["operands"] + r["outputs"]))


def pallas_call_bytes(text: str, batch: int) -> int:
    """Bytes of the Triton custom call's operands and results (per call) in lowered StableHLO."""
    for line in text.splitlines():
        if "__gpu$xla.gpu.triton" in line:
            shapes = re.findall(r"tensor<(\d+)x(f32|i32|f64|i64)>", line)
            total = 0
            for n, t in shapes:
                total += int(n) * (8 if t in ("f64", "i64") else 4)
            return total
    return 0


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=None, help="default: 4096 CPU, 1048576 GPU")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--controllers", nargs="+", default=["proportional", "decoupled"])
    p.add_argument(
        "--loops",
        nargs="+",
        default=["default"],
        help="bench_rollout.py's LOOPS (paper: the old loop)",
    )
    p.add_argument("--steps-per-kernel", type=int, default=50)
    p.add_argument("--block", type=int, default=128)
    p.add_argument("--peak-tflops", type=float, default=60.0, help="float32 peak (H100: ~60)")
    p.add_argument("--peak-tbps", type=float, default=3.35, help="HBM bandwidth (H100: 3.35)")
    p.add_argument("--out", default=None)
    p.add_argument(
        "--xla-only", action="store_true", help="skip the Pallas kernel (minutes to compile)"
    )
    p.add_argument(
        "--fusions",
        action="store_true",
        help="also list the XLA path's kernels per step (operands, outputs, instructions)",
    )
    p.add_argument("--hlo-dir", default=None, help="write each loop's optimized HLO text here")
    args = p.parse_args(argv)
    from dqjax.kinematics import panda
    from dqjax.loop.kernel import Pallas

    R = importlib.import_module("dqjax.loop.rollout")
    on_gpu = jax.default_backend() == "gpu"
    batch = args.batch or (1048576 if on_gpu else 4096)
    chain = panda()
    K = args.steps_per_kernel
    rows = []
    for loop, controller in ((lp, c) for lp in args.loops for c in args.controllers):
        t0 = time.perf_counter()
        prep = _prepare(chain, controller, batch, args.steps, "xla", loop=loop)
        f, fargs = one_step(chain, prep)
        counts = count_jaxpr(jax.make_jaxpr(f)(*fargs).jaxpr)
        compiled_step = jax.jit(f).lower(*fargs).compile()
        cost = compiled_step.cost_analysis()
        cost = cost[0] if isinstance(cost, list) else cost
        rollout_text = R._core_jit.lower(chain, *prep.args, static=prep.static).compile().as_text()
        xla_k, xla_ops = scan_body_kernels(rollout_text)
        if args.hlo_dir:
            Path(args.hlo_dir).mkdir(parents=True, exist_ok=True)
            (Path(args.hlo_dir) / f"rollout_{loop}_{controller}.hlo.txt").write_text(rollout_text)
        flops = counts["arith"] / batch
        xla_bytes = float(cost.get("bytes accessed", 0.0)) / batch
        row = {
            "loop": loop,
            "controller": controller,
            "batch": batch,
            "jaxpr_flops": flops,
            "jaxpr_other": counts["other"] / batch,
            "xla_flops": float(cost.get("flops", 0.0)) / batch,
            "xla_transcendentals": float(cost.get("transcendentals", 0.0)) / batch,
            "xla_bytes": xla_bytes,
            "xla_kernels_per_step": xla_k,
            "xla_kernel_ops": xla_ops,
        }
        if args.fusions:
            row["xla_fusions"] = scan_body_fusions(rollout_text)
            for f_ in row["xla_fusions"][:25]:  # the widest (all of them in the JSON)
                print(f"  {loop} {controller} {f_['op']:8s} {f_['kind'] or '':8s} operands "
                      f"{f_['operands']:4d} outputs {f_['outputs']:4d} instructions "
                      f"{f_['instructions']:5d}  {f_['name']}")  # fmt: skip
        if args.xla_only:
            row["seconds"] = time.perf_counter() - t0
            rows.append(row)
            print(f"{loop:8s} {controller:13s} flops/trial-step {flops:7.0f} bytes xla "
                  f"{xla_bytes:6.0f} kernels/step xla {xla_k}", flush=True)  # fmt: skip
            continue
        # the pallas program: compiled on a GPU, lowered for CUDA (not compiled) elsewhere
        kprep = _prepare(
            chain, controller, batch, args.steps, Pallas(steps=K, block=args.block), loop=loop
        )
        traced = R._core_jit.trace(chain, *kprep.args, static=kprep.static)
        lowered = traced.lower(lowering_platforms=("cuda",))
        call_bytes = pallas_call_bytes(lowered.as_text(), batch)
        row["pallas_steps_per_kernel"] = K
        row["pallas_bytes"] = call_bytes / batch / K
        if on_gpu:
            ptext = traced.lower().compile().as_text()
            pk, pops = scan_body_kernels(ptext)
            row["pallas_kernels_per_step"] = pk / K
            row["pallas_kernel_ops_per_call"] = pops
        else:
            row["pallas_kernels_per_step"] = None  # needs the GPU's optimized HLO
        peak_f, peak_b = args.peak_tflops * 1e12, args.peak_tbps * 1e12
        for name, nbytes in (("xla", xla_bytes), ("pallas", row["pallas_bytes"])):
            row[f"{name}_intensity"] = flops / nbytes if nbytes else None
            row[f"{name}_bound_trial_steps_per_s"] = min(peak_f / flops, peak_b / nbytes)
        row["compute_bound_trial_steps_per_s"] = peak_f / flops
        row["seconds"] = time.perf_counter() - t0
        rows.append(row)
        print(
            f"{loop:8s} {controller:13s} flops/trial-step {flops:7.0f} "
            f"(xla {row['xla_flops']:7.0f}, "
            f"transc. {row['xla_transcendentals']:4.0f})  bytes xla {xla_bytes:6.0f} "
            f"pallas {row['pallas_bytes']:6.1f}  kernels/step xla {xla_k} pallas "
            f"{row['pallas_kernels_per_step']}  bounds: compute {peak_f / flops:.2e}, xla "
            f"{row['xla_bound_trial_steps_per_s']:.2e}, pallas "
            f"{row['pallas_bound_trial_steps_per_s']:.2e} trial-steps/s",
            flush=True,
        )
    d = jax.devices()[0]
    device = f"{d.platform}-{getattr(d, 'device_kind', d.platform)}".replace(" ", "_").lower()
    report = {
        "benchmark": "roofline",
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": " ".join(["python", "benchmarks/roofline.py", *(sys.argv[1:] or [])]),
        "device": device,
        "jax": jax.__version__,
        "peak_tflops": args.peak_tflops,
        "peak_tbps": args.peak_tbps,
        "steps": args.steps,
        "results": rows,
    }
    out = Path(args.out or Path(__file__).parent / "results" / f"roofline_{device}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
