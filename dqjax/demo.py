"""The README's main job (``make demo``): a default sweep of every controller, table, figures.

Runs ``dqjax sweep`` with 2,000 random screw goals × every registered controller (gains
k_r = k_t = k = 4, bounds θ_μ = 1 rad/s and d_μ = 0.3 m/s) for 4 s of simulated time at 970 Hz
on the ``"panda"`` plant (libfranka's joint rate limits and the joint limits; the sweep's
default) with the flange-frame, variable-damping solve, in float32 on the CPU (``--device gpu``:
on the GPU, what ``make demo DEVICE=gpu`` runs); writes ``runs/demo/`` (results.parquet,
summary.csv, config.json, figures/*.png) and prints the summary table. Same as::

    dqjax sweep --trials 2000 --controllers all --gain k_all=4 --bounds 1,0.3 --duration 4 \\
        --chunk-size 1000 --device cpu --out runs/demo --overwrite

The settings are chosen so that the horizon does not decide the table: at k = 4 the unbounded
laws reach 1 mm / 1 mrad in ln(1500)/4 ≈ 1.8 s, and the bounds (a Panda's flange can do
2.5 rad/s and 1.7 m/s) still saturate the larger motions but let each bounded law arrive within
the 4 s (README.md, "Two commands"). :data:`GAIN`, :data:`BOUNDS`, :data:`DURATION`,
:data:`TRIALS` and :func:`sweep_args` are the one source of these settings
(``benchmarks/bench_sweep.py`` reads them for its ``demo`` job).

Options: ``python -m dqjax.demo [--trials N] [--out DIR] [--device cpu|gpu|auto]``.
"""

from __future__ import annotations

import argparse

from dqjax import cli

TRIALS = 2000  # random screw goals
GAIN = 4.0  # k_r = k_t = k [1/s]
BOUNDS = (1.0, 0.3)  # θ_μ [rad/s], d_μ [m/s] of the bounded laws
DURATION = 4.0  # simulated seconds per trial
CHUNK_SIZE = 1000  # trials per chunk


def sweep_args(trials: int = TRIALS, duration: float = DURATION) -> list[str]:
    """The ``dqjax sweep`` arguments of the demo (without ``--device``, ``--out``)."""
    return [
        "--trials", str(trials),
        "--controllers", "all",
        "--gain", f"k_all={GAIN:g}",
        "--bounds", f"{BOUNDS[0]:g},{BOUNDS[1]:g}",
        "--duration", f"{duration:g}",
        "--chunk-size", str(min(CHUNK_SIZE, max(1, trials))),
    ]  # fmt: skip


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dqjax.demo", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--trials", type=int, default=TRIALS, help=f"random trials ({TRIALS})")
    parser.add_argument(
        "--duration", type=float, default=DURATION, help=f"seconds per trial ({DURATION:g})"
    )
    parser.add_argument("--out", default="runs/demo", help="output folder (runs/demo)")
    parser.add_argument(
        "--device",
        choices=("cpu", "gpu", "auto"),
        default="cpu",
        help="JAX platform (cpu; gpu needs the CUDA extra: docs/install.md)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    sweep_argv = [
        "sweep",
        *sweep_args(args.trials, args.duration),
        "--device", args.device,
        "--out", args.out,
        "--overwrite",
    ]  # fmt: skip
    if args.no_progress:
        sweep_argv.append("--no-progress")
    cli.setup_process()
    return cli.main(sweep_argv)


if __name__ == "__main__":
    cli.exit_process(main())
