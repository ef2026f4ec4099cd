"""A statistical sweep the paper could not run: many random screw goals × every controller × gains.

Full size: 10,000 random screw goals (``dqjax.trials.screw_goals`` with the sweep's defaults:
angle 0.1–1.5 rad, axial translation 0–0.1 m, the axis 0.2–0.6 m from the flange; the 2026-12-12
runs of EXPERIMENTS.md had it within 0.1 m) × every registered controller × a tied gain
grid k_all ∈ {1, 3, 10} (k_r = k_t = k), on the first-order-lag plant (τ = 20 ms) where the gain
changes the path, for 8 s at the paper's 970 Hz. It runs through ``dqjax.sweep`` (chunked and
resumable: ``--resume``). ``--quick``: 6 trials (random-configuration goals, which need no IK
check), two controllers, two gains, 0.2 s.

Written to ``--out``: everything ``dqjax sweep`` writes (``results.parquet``, ``summary.csv``,
``config.json``, ``chunks/``, ``figures/*.png``) plus ``summary_table.txt`` (the printed table)
and ``deviation_vs_gain.png`` (median maximum deviation from each law's own reference path — the
straight line for the decoupled law, the screw path for the others — with 95 % intervals).
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dqjax import config, plotting, results, sweep  # noqa: E402
from dqjax.controllers import own_reference  # noqa: E402
from experiments import _common  # noqa: E402

NAME = "statistical_sweep"


def _extra(parser):
    parser.add_argument("--trials", type=int, default=None, help="number of trials (10000)")
    parser.add_argument("--plant", default="lag", choices=config.PLANTS, help="plant (lag)")
    parser.add_argument("--gains", default=None, help="k_all grid, comma-separated (1,3,10)")
    parser.add_argument("--duration", type=float, default=None, help="seconds per trial (8)")
    parser.add_argument("--chunk-size", type=int, default=2000, help="trials per chunk")
    parser.add_argument("--resume", action="store_true", help="continue a stopped sweep")


def main(argv=None) -> dict:
    args = _common.parse_args(NAME, argv, __doc__.splitlines()[0], extra=_extra)
    quick = args.quick
    trials = args.trials or (6 if quick else 10_000)
    gains = args.gains or ("1,4" if quick else "1,3,10")
    cfg = config.from_mapping(
        {
            "controllers": ["proportional", "decoupled"] if quick else ["all"],
            # the bounds as in the paper's experiments (0.5 rad/s, 0.1 m/s); k_all ties the gains
            "gains": {"k_all": gains, "theta_mu": [0.5], "d_mu": [0.1]},
            "plant": args.plant,
            "tau": 0.02,
            "trials": trials,
            "goal": "configuration" if quick else "screw",  # quick: no IK compile
            "duration": args.duration or (0.2 if quick else 8.0),
            "chunk_size": min(args.chunk_size, trials),
            "dtype": "float32",
            "out": str(args.out),
        }
    )
    res = sweep.run_sweep(
        cfg,
        resume=args.resume,
        overwrite=not args.resume,
        progress=not args.no_progress,
    )
    text = results.format_summary(res.summary)
    (args.out / "summary_table.txt").write_text(text + "\n")
    print(text)

    table = res.table
    # the maximum deviation does not depend on how long a trial runs after it has converged
    # (the RMS over a fixed horizon shrinks with the gain only because convergence is faster)
    line = table["controller"].map(own_reference) == "line"  # the law's own reference
    own = np.where(line, table["max_dev_line"], table["max_dev_screw"])
    # the tied gain of each row: k_r = k_t, or k for the laws with one gain
    table = table.assign(max_dev_own=own, gain=table["k_r"].fillna(table["k"]))
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    for i, (ctrl, sub) in enumerate(table.groupby("controller", sort=False)):
        ks, meds, los, his = [], [], [], []
        for k, g in sub.groupby("gain"):
            ok = ~g["diverged"].to_numpy(bool)
            med, lo, hi = results.median_ci(g["max_dev_own"].to_numpy(float)[ok])
            ks.append(k)
            meds.append(med * 1e3)
            los.append(lo * 1e3)
            his.append(hi * 1e3)
        color = plotting.controller_color(ctrl, i)
        ax.errorbar(
            ks,
            meds,
            yerr=[np.subtract(meds, los), np.subtract(his, meds)],
            marker="o",
            capsize=3,
            color=color,
            label=ctrl,
        )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("gain k_all = k_r = k_t = k [1/s]")
    ax.set_ylabel("median max deviation from own reference [mm]")
    plant = f"lag plant τ = {cfg.tau * 1e3:.0f} ms" if cfg.plant == "lag" else "ideal plant"
    ax.set_title(f"{cfg.trials} random screw goals, {plant} (95 % CI of the median)", fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    files = [*res.files, plotting.savefig(fig, args.out / "deviation_vs_gain.png")]
    return {"files": files, "summary": res.summary, "table": res.table, "config": cfg}


if __name__ == "__main__":
    main()
