"""The fused kernel's multiply-add contraction checked on the CPU: Pallas's interpret mode with
``Pallas(contract=True)`` (a float64 reference fma: one rounding per multiply-add, as PTX's
``fma.rn``) against the XLA path, same float32 trials. Both are float32 programs that round
differently, so the check is that they agree to float32 rounding: per metric, the largest
difference relative to the metric's scale and the trials over 1e-4 of it; counts and flags.
(On the GPU, ``bench_rollout.py --reference float64`` compares both with a float64 run.)

    python benchmarks/check_contraction_cpu.py            # batch 256, 40 steps, K = 20

Writes ``benchmarks/results/kernel_contraction_interpret_cpu.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_rollout as BR  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--steps-per-kernel", type=int, default=20)
    p.add_argument("--controllers", nargs="+", default=["proportional", "decoupled"])
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    import dqjax
    from dqjax.kinematics import panda
    from dqjax.loop.kernel import Pallas

    chain = panda()
    q0, goal = BR._trials(chain, args.batch, jnp.float32)
    gains = {"k_r": 1.0, "k_t": 1.0}
    report = {
        "benchmark": "check_contraction_cpu",
        "command": " ".join(sys.argv),
        "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "device": str(jax.devices()[0]),
        "batch": args.batch,
        "steps": args.steps,
        "steps_per_kernel": args.steps_per_kernel,
        "dtype": "float32",
        "laws": {},
    }
    for law in args.controllers:

        def run(kernel, law=law):
            out = dqjax.rollout(chain, law, gains, q0, goal, steps=args.steps, kernel=kernel)
            return {k: np.asarray(v) for k, v in out.metrics.items()}

        ref = run("xla")
        with jax.enable_x64(True):  # the reference fma computes in float64
            got = run(Pallas(steps=args.steps_per_kernel, interpret=True, contract=True))
        diff = BR.compare_metrics(ref, got)
        report["laws"][law] = diff
        floats = {k: m for k, m in diff.items() if "max_abs" in m}
        worst = max(floats, key=lambda k: floats[k]["max_rel_to_scale"])
        over = sum(m["trials_over_1e-4_of_scale"] > 0 for m in floats.values())
        counts = {k: m["differing_trials"] for k, m in diff.items() if m.get("differing_trials")}
        print(
            f"{law}: largest float difference {floats[worst]['max_rel_to_scale']:.2e} of the "
            f"scale ({worst}); metrics with a trial over 1e-4 of the scale: {over} of "
            f"{len(floats)}; differing counts/flags {counts or 'none'}",
            flush=True,
        )
    out = Path(args.out or Path(__file__).parent / "results/kernel_contraction_interpret_cpu.json")
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
