"""The paper's laws against what people run today: DQ Robotics' controllers and ScLERP tracking.

On the same random screw goals (``dqjax.trials.screw_goals``, seed 0: angle 0.1–1.5 rad, axial
translation 0–0.2 m, axis within 0.1 m of the flange; the goals of ``panda_limits``), the default
``"panda"`` plant (libfranka's rate limits, the joint limits) and the default solve, for 8 s at the
paper's 970 Hz in float32:

- ``proportional`` (eq. 31, k_r = k_t = 1) and ``decoupled`` (eq. 40 corrected, k_r = k_t = 1);
- ``dqr_pose``: DQ Robotics' ``DQ_PseudoinverseController`` (pose objective, k = 1, λ = 0);
- ``dqr_pose_filtered``: ``DQ_NumericalFilteredPseudoinverseController`` (k = 1, DQ Robotics'
  example values λ = λ_max = 0.01, ε = 0.001);
- ``sclerp_track``: a minimum-jerk ScLERP reference of ``--ref-duration`` (3 s) tracked with its
  twist as feed-forward and the proportional law (k_r = k_t = 1) as feedback.

All five run in one compiled program (``dqjax.evaluate``, rows interleaved). Reported per law:
success over all trials (Wilson 95 % interval), the Kaplan–Meier median time to converge (1 mm,
1 mrad; trials that never converge censored at the horizon), the horizon-free deviations from the
screw path and from the straight line (maximum, and RMS over the motion), and the joint travel.
``--quick``: 4 trials, 0.5 s (a smoke test of the script; its numbers mean nothing).

Written to ``--out``: ``results.parquet`` (one row per trial × law), ``summary.csv``,
``summary_table.txt``, ``table.md`` (the markdown table of EXPERIMENTS.md), ``summary.json`` and
``survival.png`` (Kaplan–Meier curves).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from dqjax import config, defaults, plotting, results, trials  # noqa: E402
from dqjax.kinematics import panda  # noqa: E402
from experiments import _common  # noqa: E402

NAME = "baselines"


def settings(ref_duration: float) -> list[tuple[str, dict[str, float]]]:
    """The compared (controller, gains) pairs, in table order."""
    return [
        ("proportional", {"k_r": 1.0, "k_t": 1.0}),
        ("decoupled", {"k_r": 1.0, "k_t": 1.0}),
        ("dqr_pose", {"k": 1.0, "dqr_damping": 0.0}),
        (
            "dqr_pose_filtered",
            {
                "k": 1.0,
                "dqr_damping": 0.01,
                "singular_region_size": 1e-3,
                "max_filtered_damping": 0.01,
            },
        ),  # fmt: skip
        ("sclerp_track", {"k_r": 1.0, "k_t": 1.0, "ref_duration": ref_duration}),
    ]


def _extra(parser):
    parser.add_argument("--trials", type=int, default=None, help="random screw goals (2000)")
    parser.add_argument("--duration", type=float, default=None, help="seconds per trial (8)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the goals (0)")
    parser.add_argument("--plant", default="panda", choices=config.PLANTS, help="plant (panda)")
    parser.add_argument(
        "--ref-duration", type=float, default=3.0, help="sclerp_track's reference duration [s] (3)"
    )
    parser.add_argument("--chunk-size", type=int, default=2000, help="rows per compiled batch")


def _fmt(x, scale=1.0, digits=3):
    return "∞" if not np.isfinite(x) else f"{x * scale:.{digits}g}"


def markdown_table(summary) -> str:
    """Per law: success [CI], KM median time [CI], median deviations and joint travel."""
    head = (
        "| controller | success [95 % CI] | KM median t_conv [s] [CI] | max dev. screw [mm] | "
        "RMS dev. screw, motion [mm] | max dev. line [mm] | RMS dev. line, motion [mm] | "
        "joint travel [rad] |\n|---|---|---|---|---|---|---|---|"
    )
    rows = [head]
    for _, r in summary.iterrows():
        rows.append(
            f"| {r['controller']} | {r['success_rate']:.3f} [{r['success_lo']:.3f}, "
            f"{r['success_hi']:.3f}] | {_fmt(r['t_converge_km_median'])} "
            f"[{_fmt(r['t_converge_km_lo'])}, {_fmt(r['t_converge_km_hi'])}] | "
            f"{_fmt(r['max_dev_screw_median'], 1e3)} | "
            f"{_fmt(r['rms_dev_screw_motion_median'], 1e3)} | "
            f"{_fmt(r['max_dev_line_median'], 1e3)} | {_fmt(r['rms_dev_line_motion_median'], 1e3)} "
            f"| {_fmt(r['joint_travel_median'])} |"
        )
    return "\n".join(rows)


def main(argv=None) -> dict:
    args = _common.parse_args(NAME, argv, __doc__.splitlines()[0], extra=_extra)
    quick = args.quick
    n = args.trials or (4 if quick else 2000)
    duration = args.duration or (0.5 if quick else 8.0)
    steps = max(1, int(round(duration / defaults.DT)))
    chain = panda()
    t0 = time.perf_counter()
    tr = trials.screw_goals(chain, jax.random.PRNGKey(args.seed), n, dtype="float32")
    t_goals = time.perf_counter() - t0
    pairs = settings(args.ref_duration)
    t0 = time.perf_counter()
    res = results.evaluate(
        chain,
        tr,
        settings=pairs,
        plant=args.plant,
        steps=steps,
        chunk_size=min(args.chunk_size, n * len(pairs)),
        seed=args.seed,
        progress=not args.no_progress,
        by=["controller"],
    )
    assert res is not None
    t_run = time.perf_counter() - t0
    table, summary = res.table, res.summary
    results.write_parquet(table, args.out / "results.parquet")
    summary.to_csv(args.out / "summary.csv", index=False)
    text = results.format_summary(summary)
    (args.out / "summary_table.txt").write_text(text + "\n")
    md = markdown_table(summary)
    (args.out / "table.md").write_text(md + "\n")
    print(text)
    print(md)
    info = {
        "trials": n,
        "valid": int(np.asarray(tr.valid).sum()),
        "duration_s": steps * defaults.DT,
        "steps": steps,
        "plant": args.plant,
        "seed": args.seed,
        "settings": [{"controller": c, **g} for c, g in pairs],
        "seconds": {"goals": round(t_goals, 1), "evaluate": round(t_run, 1)},
        "device": str(jax.devices()[0]),
        "per_controller": {
            r["controller"]: {
                k: float(r[k])
                for k in (
                    "success_rate",
                    "t_converge_km_median",
                    "max_dev_screw_median",
                    "rms_dev_screw_motion_median",
                    "max_dev_line_median",
                    "rms_dev_line_motion_median",
                    "joint_travel_median",
                    "n_diverged",
                )
                if k in r
            }
            for _, r in summary.iterrows()
        },
    }
    files = [
        args.out / "results.parquet",
        args.out / "summary.csv",
        args.out / "summary_table.txt",
        args.out / "table.md",
        _common.write_json(args.out, "summary.json", info),
        plotting.survival_figure(table, args.out / "survival.png"),
    ]
    print(f"goals {t_goals:.1f} s, evaluate {t_run:.1f} s")
    return {"files": files, "summary": summary, "table": table, "info": info}


if __name__ == "__main__":
    main()
