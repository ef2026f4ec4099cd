"""The paper's laws and the baselines on three arms: the Franka Panda, the KUKA LWR 4, the WAM.

For each shipped arm (``dqjax.kinematics.ROBOTS``: ``panda``, ``kuka_lw4``, ``barrett_wam``),
random screw goals of that arm (``dqjax.trials.screw_goals`` with the sweep's defaults,
``SweepConfig``: angle 0.1–1.5 rad, axial translation 0–0.1 m, the axis 0.2–0.6 m from the flange;
seed 0; every goal checked reachable within the joint limits by inverse kinematics) run with every
law of one table, in one compiled program per arm (``dqjax.evaluate``, rows interleaved), on the
default ``"panda"`` plant (the rate limiter with the arm's own limits: on the KUKA its speed limits
only, on the WAM none — neither maker publishes acceleration or jerk limits, so neither brakes
before a position limit and a joint that reaches one is stopped there; docs/kinematics.md) and the
default solve, float32, the paper's 970 Hz:

- the paper's laws (``dqjax.controllers.PAPER_CONTROLLERS``): ``proportional`` (eq. 31), ``bounded``
  (33/34), ``bounded_ratio``, ``bounded_ratio_origin``, ``sjoberg`` (46), ``cosine`` (47),
  ``decoupled`` (40 corrected);
- the baselines (``dqjax.controllers.BASELINES``): DQ Robotics' ``dqr_pose`` (λ = 0) and
  ``dqr_pose_filtered`` (DQ Robotics' example values), and ``sclerp_track`` (a minimum-jerk ScLERP
  reference of ``--ref-duration`` tracked with the proportional law as feedback);

all at one gain ``--k`` (4 /s: k_r = k_t = k, DQ Robotics' ``set_gain``), the bounded laws with
``--bounds`` θ_μ = 1 rad/s, d_μ = 0.3 m/s, for ``--duration`` 4 s: the settings of ``make demo``
(``dqjax.demo``: ``GAIN``, ``BOUNDS``, ``DURATION``), chosen so that every law can finish well
within the horizon on the goals it can reach. ``--trials`` 500 goals per arm by default (what fits
in ~10 minutes on the 2-core development CPU with the ten laws in one program); on a GPU use
``--trials 10000``.

Reported per arm × law, from :func:`dqjax.results.summarize`: success over all trials (Wilson 95 %
interval), the Kaplan–Meier median time to converge (1 mm, 1 mrad; censored at the horizon), the
horizon-free largest deviation from the screw path and from the straight line (medians), the joint
travel, the peak commanded speeds ‖ω‖ and ‖ṗ‖ (medians), and the failure causes
(:func:`dqjax.results.failure_causes`). ``--quick``: 4 trials, 0.5 s, two laws (a smoke test of
the script; its numbers mean nothing).

Written to ``--out``: ``results.parquet`` (one row per arm × trial × law), ``summary.csv``,
``summary_table.txt``, ``table.md`` (the markdown table of EXPERIMENTS.md), ``summary.json`` and
``survival_<arm>.png`` (Kaplan–Meier curves).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from dqjax import defaults, demo, plotting, results, trials  # noqa: E402
from dqjax.controllers import BASELINES, CONTROLLERS, PAPER_CONTROLLERS  # noqa: E402
from dqjax.kinematics import ROBOTS, robot  # noqa: E402
from experiments import _common  # noqa: E402

NAME = "arms"
FAILURE_COLUMNS = tuple(f"n_{c}" for c in results.FAILURES[1:])


def settings(k: float, theta_mu: float, d_mu: float, ref_duration: float, laws=None):
    """The compared (controller, gains) pairs, in table order: every law at the one gain ``k``,
    the bounded ones with the bounds, ``sclerp_track`` with its reference duration, the rest of
    each law's gains its defaults (``Controller.default_gains``: λ = 0 for ``dqr_pose``, DQ
    Robotics' example values for ``dqr_pose_filtered``)."""
    shared = {"k_r": k, "k_t": k, "k": k, "theta_mu": theta_mu, "d_mu": d_mu}
    shared["ref_duration"] = ref_duration
    out = []
    for name in laws or (*PAPER_CONTROLLERS, *BASELINES):
        ctrl = CONTROLLERS[name]
        gains = {g: float(shared.get(g, ctrl.default_gains[g])) for g in ctrl.gain_names}
        out.append((name, gains))
    return out


def _extra(parser):
    parser.add_argument("--trials", type=int, default=None, help="random screw goals per arm (500)")
    parser.add_argument(
        "--duration", type=float, default=None, help=f"seconds per trial ({demo.DURATION:g})"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the goals (0)")
    parser.add_argument(
        "--k", type=float, default=demo.GAIN, help=f"the gain of every law ({demo.GAIN:g})"
    )
    bounds = ",".join(f"{b:g}" for b in demo.BOUNDS)
    parser.add_argument(
        "--bounds", default=bounds, help=f"θ_μ [rad/s], d_μ [m/s] of the bounded laws ({bounds})"
    )
    parser.add_argument(
        "--ref-duration", type=float, default=2.0, help="sclerp_track's reference duration [s] (2)"
    )
    parser.add_argument(
        "--robots", default=",".join(ROBOTS), help=f"comma-separated arms ({','.join(ROBOTS)})"
    )
    parser.add_argument("--chunk-size", type=int, default=5000, help="rows per compiled batch")


def _fmt(x, scale=1.0, digits=3):
    return "∞" if not np.isfinite(x) else f"{x * scale:.{digits}g}"


def markdown_table(summary: pd.DataFrame) -> str:
    """Per arm × law: success [CI], KM median time [CI], median deviations, joint travel, peak
    commanded speeds and the failure causes."""
    head = (
        "| arm | controller | success [95 % CI] | KM median t_conv [s] [CI] | max dev. screw [mm] "
        "| max dev. line [mm] | joint travel [rad] | peak ‖ω‖ [rad/s] | peak ‖ṗ‖ [m/s] | "
        "failures: joint limit / singular / timeout / unreachable / diverged |\n"
        "|---|---|---|---|---|---|---|---|---|---|"
    )
    rows = [head]
    for _, r in summary.iterrows():
        fails = " / ".join(str(int(r.get(c, 0))) for c in ("n_joint_limit", "n_singular",
                                                            "n_timeout", "n_unreachable",
                                                            "n_diverged"))  # fmt: skip
        rows.append(
            f"| {r['robot']} | {r['controller']} | {r['success_rate']:.3f} "
            f"[{r['success_lo']:.3f}, {r['success_hi']:.3f}] | "
            f"{_fmt(r['t_converge_km_median'])} [{_fmt(r['t_converge_km_lo'])}, "
            f"{_fmt(r['t_converge_km_hi'])}] | {_fmt(r['max_dev_screw_median'], 1e3)} | "
            f"{_fmt(r['max_dev_line_median'], 1e3)} | {_fmt(r['joint_travel_median'])} | "
            f"{_fmt(r['peak_omega_median'])} | {_fmt(r['peak_v_median'])} | {fails} |"
        )
    return "\n".join(rows)


def main(argv=None) -> dict:
    args = _common.parse_args(NAME, argv, __doc__.splitlines()[0], extra=_extra)
    quick = args.quick
    n = args.trials or (4 if quick else 500)
    duration = args.duration or (0.5 if quick else demo.DURATION)
    steps = max(1, int(round(duration / defaults.DT)))
    theta_mu, d_mu = (float(x) for x in args.bounds.split(","))
    laws = ("proportional", "dqr_pose") if quick else None
    pairs = settings(args.k, theta_mu, d_mu, args.ref_duration, laws)
    arms = [a.strip() for a in args.robots.split(",") if a.strip()]
    tables, summaries, info_arms, files = [], [], {}, []
    for arm in arms:
        chain = robot(arm)
        t0 = time.perf_counter()
        tr = trials.screw_goals(chain, jax.random.PRNGKey(args.seed), n, dtype="float32")
        t_goals = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = results.evaluate(
            chain,
            tr,
            settings=pairs,
            steps=steps,
            chunk_size=min(args.chunk_size, n * len(pairs)),
            seed=args.seed,
            progress=not args.no_progress,
            by=["controller"],
        )
        assert res is not None
        t_run = time.perf_counter() - t0
        table = res.table.assign(robot=arm)
        tables.append(table)
        summaries.append(res.summary.assign(robot=arm))
        files.append(plotting.survival_figure(table, args.out / f"survival_{arm}.png"))
        info_arms[arm] = {
            "valid": int(np.asarray(tr.valid).sum()),
            "seconds": {"goals": round(t_goals, 1), "evaluate": round(t_run, 1)},
        }
        print(f"{arm}: goals {t_goals:.1f} s, evaluate {t_run:.1f} s")
    table = pd.concat(tables, ignore_index=True)
    summary = pd.concat(summaries, ignore_index=True)
    summary = summary[["robot", *(c for c in summary.columns if c != "robot")]]
    table.to_parquet(args.out / "results.parquet")
    summary.to_csv(args.out / "summary.csv", index=False)
    text = "\n\n".join(
        f"{arm}\n{results.format_summary(s)}" for arm, s in zip(arms, summaries, strict=True)
    )
    (args.out / "summary_table.txt").write_text(text + "\n")
    md = markdown_table(summary)
    (args.out / "table.md").write_text(md + "\n")
    print(text)
    print(md)
    keys = (
        "success_rate", "success_lo", "success_hi", "t_converge_km_median", "max_dev_screw_median",
        "max_dev_line_median", "joint_travel_median", "peak_omega_median", "peak_v_median",
        *FAILURE_COLUMNS,
    )  # fmt: skip
    info = {
        "trials_per_arm": n,
        "duration_s": steps * defaults.DT,
        "steps": steps,
        "seed": args.seed,
        "settings": [{"controller": c, **g} for c, g in pairs],
        "arms": info_arms,
        "device": str(jax.devices()[0]),
        "per_arm_controller": {
            f"{r['robot']}/{r['controller']}": {k: float(r[k]) for k in keys if k in r}
            for _, r in summary.iterrows()
        },
    }
    files = [
        args.out / "results.parquet",
        args.out / "summary.csv",
        args.out / "summary_table.txt",
        args.out / "table.md",
        _common.write_json(args.out, "summary.json", info),
        *files,
    ]
    return {"files": files, "summary": summary, "table": table, "info": info}


if __name__ == "__main__":
    main()
