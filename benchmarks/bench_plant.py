"""What the ``panda`` plant costs in the closed loop: rollouts that differ only in the plant,
interleaved in one process (the CPU of the development machine is shared: alternating the variants
call by call exposes them to the same load; the script reports medians of the wall time and of the
process's CPU time, which other processes on the machine disturb less, and the per-variant
difference to the ideal plant).

    python benchmarks/bench_plant.py                                   # ideal, panda scale, clip
    python benchmarks/bench_plant.py --baseline-plants /path/to/old/dqjax/plants.py   # + before
    python benchmarks/bench_plant.py --plants ideal mjx --batch 4096 --steps 100   # the MJX plant
    python benchmarks/bench_plant.py --plants ideal panda-scale mjx --batch 65536 --steps 200 \
        --repeats 5 --out benchmarks/results/plant_mjx_gpu.json          # on a GPU (and larger)

``mjx`` is the rigid-body dynamics plant (``dqjax.mjx_plant``: MJX behind the joint-velocity
servo); its ``plant − ideal`` column is what MJX and the servo add to the step, ``share`` that
cost's part of the whole step.

Every rollout uses the paper's solve (``PAPER_SOLVE``), as ``bench_rollout.py --loops paper
paper-solve`` does, so the difference between two rows is the plant alone. ``--baseline-plants``
loads another version of ``dqjax/plants.py`` (e.g. ``git show main:dqjax/plants.py > old.py``)
and adds its ``panda`` plant as the row ``panda-baseline``.

Writes ``benchmarks/results/plant_<device>.json`` (or ``--out``) and prints a table.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402
from bench_rollout import _trials  # noqa: E402


def _baseline(path: str, chain):
    """The ``panda`` plant of another ``plants.py``, wrapped as a :class:`dqjax.plants.Plant`."""
    from dqjax import plants as P

    spec = importlib.util.spec_from_file_location("_baseline_plants", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["_baseline_plants"] = mod
    spec.loader.exec_module(mod)
    p = mod.panda(chain)
    return P.Plant(
        name="panda_baseline",
        init=p.init,
        step=p.step,
        default_params=p.default_params,
        options=p.options,
        chain=chain,
    )


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=11)
    ap.add_argument("--controllers", nargs="+", default=["proportional", "decoupled"])
    ap.add_argument("--baseline-plants", default=None, help="another dqjax/plants.py to compare")
    ap.add_argument(
        "--plants",
        nargs="+",
        default=["ideal", "panda-scale", "panda-clip"],
        choices=["ideal", "panda-scale", "panda-clip", "mjx"],
        help="plants to time (ideal, the reference of the cost columns, is always added)",
    )
    ap.add_argument("--cpu-devices", type=int, default=None, help="dqjax.parallel.use_cpu_cores")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    from dqjax.parallel import use_cpu_cores

    use_cpu_cores(args.cpu_devices)
    import dqjax
    from dqjax.kinematics import panda
    from dqjax.kinematics.solve import PAPER_SOLVE
    from dqjax.plants import get_plant

    chain = panda()
    known = {
        "ideal": lambda: "ideal",
        "panda-scale": lambda: get_plant("panda", chain, mode="scale"),
        "panda-clip": lambda: get_plant("panda", chain, mode="clip"),
        "mjx": lambda: get_plant("mjx", chain),
    }
    variants = {name: known[name]() for name in dict.fromkeys(["ideal", *args.plants])}
    if args.baseline_plants:
        variants["panda-baseline"] = _baseline(args.baseline_plants, chain)
    q0, goal = _trials(chain, args.batch, jnp.float32)
    n = args.batch * (args.steps + 1)
    # the process's CPU time measures the work only where the work runs on the host's cores; on
    # an accelerator it is the host thread's waiting (left out: None in the JSON)
    on_cpu = jax.default_backend() == "cpu"
    rows = []
    for ctrl in args.controllers:

        def run(plant, i, ctrl=ctrl):
            gains = {"k_r": 1.0 + 0.01 * i, "k_t": 1.0}  # new values: no recompilation
            out = dqjax.rollout(chain, ctrl, gains, q0, goal, steps=args.steps, plant=plant,
                                solve=PAPER_SOLVE)  # fmt: skip
            jax.block_until_ready(out.metrics)

        for plant in variants.values():
            run(plant, 0)
        times: dict[str, list[float]] = {k: [] for k in variants}
        cpu: dict[str, list[float]] = {k: [] for k in variants}
        for i in range(args.repeats):
            for name, plant in variants.items():  # interleaved: the same load for every variant
                t0, c0 = time.perf_counter(), time.process_time()
                run(plant, i + 1)
                times[name].append(time.perf_counter() - t0)
                cpu[name].append(time.process_time() - c0)
        ideal_ns = float(np.median(times["ideal"])) / n * 1e9
        ideal_cpu = float(np.median(cpu["ideal"])) / n * 1e9
        for name, t in times.items():
            ns = float(np.median(t)) / n * 1e9
            cpu_ns = float(np.median(cpu[name])) / n * 1e9
            rows.append(
                {
                    "controller": ctrl,
                    "plant": name,
                    "ns_per_trial_step": ns,
                    "ns_min": float(np.min(t)) / n * 1e9,
                    "trial_steps_per_s": n / float(np.median(t)),
                    "plant_cost_ns": ns - ideal_ns,
                    "plant_share_of_step": (ns - ideal_ns) / ns,
                    # CPU time of the process (all cores): less sensitive to other processes
                    "cpu_ns_per_trial_step": cpu_ns if on_cpu else None,
                    "plant_cost_cpu_ns": cpu_ns - ideal_cpu if on_cpu else None,
                    "plant_share_of_step_cpu": (cpu_ns - ideal_cpu) / cpu_ns if on_cpu else None,
                }
            )
    _common.print_table(
        rows,
        [
            ("controller", "controller", ""),
            ("plant", "plant", ""),
            ("ns_per_trial_step", "ns/trial-step", ".1f"),
            ("trial_steps_per_s", "trial-steps/s", ".3e"),
            ("plant_cost_ns", "plant − ideal [ns]", ".1f"),
            ("plant_share_of_step", "share", ".3f"),
            *(
                [
                    ("cpu_ns_per_trial_step", "CPU ns/trial-step", ".1f"),
                    ("plant_cost_cpu_ns", "plant − ideal [CPU ns]", ".1f"),
                    ("plant_share_of_step_cpu", "share (CPU)", ".3f"),
                ]
                if on_cpu
                else []
            ),
        ],
    )
    payload = {
        "batch": args.batch,
        "steps": args.steps,
        "dtype": "float32",
        "repeats": args.repeats,
        "solve": "PAPER_SOLVE",
        "baseline_plants": args.baseline_plants,
        "plants": list(variants),
        "devices": [str(d) for d in jax.devices()],
        "results": rows,
    }
    name = f"plant_{jax.default_backend()}"
    path = _common.write_result(name, payload, args.out)
    print(f"wrote {path}")
    return payload


if __name__ == "__main__":
    main()
