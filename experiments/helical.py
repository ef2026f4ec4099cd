"""Coupled controllers and helical trajectories (paper section 4.5, Fig. 13).

A random screw goal with a large translation along its axis (a helix) is reached by the
proportional twist law (31, k_r = k_t = 1), Controller 1 of Sjøberg–Egeland (46, k = 1) and the
proportional twist cosine law (47, k = 1) on the ideal plant, and compared with the ideal screw
path ("screw extrapolation", math.md §7). Written to ``--out``: ``helical.png`` — (a) deviation
from the screw path over time, (b) the error-screw norm, (c) the 3-D paths against the screw
path; ``metrics.csv`` (one row per controller; ``*_z1e-6``: the same run with the damping of the
pseudo-inverse lowered from 1e-3 to 1e-6); ``summary.json``.
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

from dqjax import plotting  # noqa: E402
from experiments import _common  # noqa: E402

NAME = "helical"
RUNS = {
    "proportional twist (31)": ("proportional", {"k_r": 1.0, "k_t": 1.0}),
    "Controller 1, Sjøberg–Egeland (46)": ("sjoberg", {"k": 1.0}),
    "proportional twist cosine (47)": ("cosine", {"k": 1.0}),
}
COLORS = dict(zip(RUNS, ["tab:blue", "tab:purple", "tab:orange"], strict=True))
SCREW_RANGES = {"angle_range": (1.2, 1.6), "translation_range": (0.12, 0.18), "axis_offset": 0.05}


def main(argv=None) -> dict:
    args = _common.parse_args(
        NAME,
        argv,
        __doc__.splitlines()[0],
        extra=lambda p: p.add_argument("--seed", type=int, default=5),
    )
    _common.enable_x64()
    import jax
    import jax.numpy as jnp

    from dqjax import trials
    from dqjax.kinematics import forward_kinematics, panda

    chain = panda()
    batch = trials.screw_goals(
        chain, jax.random.PRNGKey(args.seed), 1, dtype=jnp.float64, **SCREW_RANGES
    )
    q0 = jnp.asarray(batch.q0, jnp.float64)[0]
    goal = jnp.asarray(batch.goal, jnp.float64)[0]
    pose0 = forward_kinematics(chain, q0)
    duration = 2.0 if args.quick else 10.0
    samples = 97 if args.quick else 500
    # the three laws as one batch (one compiled program), and the same with a 1000× smaller
    # damping of the pseudo-inverse (eq. 41; the same program)
    recs = _common.record_runs(chain, RUNS, q0, goal, duration=duration, samples=samples)
    lows = _common.record_runs(
        chain, RUNS, q0, goal, duration=duration, samples=samples, damping=1e-6
    )
    rows = []
    for label, (ctrl, gains) in RUNS.items():
        rec, low = recs[label], lows[label]
        rows.append(
            {
                "run": label,
                "controller": ctrl,
                **gains,
                **_common.scalar_metrics(rec.metrics),
                "max_dev_screw_z1e-6": float(low.metrics["max_dev_screw"]),
                "rms_dev_screw_z1e-6": float(low.metrics["rms_dev_screw"]),
                "rms_dev_screw_motion_z1e-6": float(low.metrics["rms_dev_screw_motion"]),
            }
        )
    table = pd.DataFrame(rows)
    _common.write_csv(args.out, "metrics.csv", table)

    fig = plt.figure(figsize=(15, 4.6))
    ax_a = fig.add_subplot(1, 3, 1)
    t = recs[next(iter(RUNS))].t
    for label, rec in recs.items():
        dev = _common.screw_deviation_over_time(rec.pose, goal)
        ax_a.plot(t, dev * 1e3, color=COLORS[label], label=label)
    ax_a.set_xlabel("time [s]")
    ax_a.set_ylabel("‖p − p_screw‖ [mm]")
    ax_a.set_title("(a) deviation from the ideal screw path")
    ax_a.grid(alpha=0.3)
    ax_a.legend(fontsize=7)
    ax_b = fig.add_subplot(1, 3, 2)
    plotting.plot_error_norms(
        ax_b, t, {k: r.error_norm for k, r in recs.items()}, colors=COLORS, title="(b) error norm"
    )
    ax_c = fig.add_subplot(1, 3, 3, projection="3d")
    plotting.plot_paths_3d(
        ax_c,
        {k: r.p for k, r in recs.items()},
        {"ideal screw path (screw extrapolation)": _common.screw_path(pose0, goal)},
        colors={**COLORS, "ideal screw path (screw extrapolation)": "k"},
        title="(c) flange paths",
    )
    fig.suptitle("Coupled controllers on a helical goal (Fig. 13)")
    files = [plotting.savefig(fig, args.out / "helical.png")]
    from dqjax import dq

    sp = dq.screw_parameters(dq.error(goal, pose0))
    summary = {
        "seed": args.seed,
        "duration_s": duration,
        "goal_screw": {"theta_rad": float(sp.theta), "d_m": float(sp.d)},
        "runs": {
            r["run"]: {
                "rms_dev_screw_motion_m": r["rms_dev_screw_motion"],  # horizon-free
                "rms_dev_screw_m": r["rms_dev_screw"],  # over the whole run (a labelled extra)
                "max_dev_screw_m": r["max_dev_screw"],
                "max_dev_screw_m_damping_1e-6": r["max_dev_screw_z1e-6"],
                "t_converge_s": r["t_converge"],
                "converged": r["converged"],
                "final_err_norm": r["final_err_norm"],
            }
            for r in rows
        },
    }
    files.append(_common.write_json(args.out, "summary.json", summary))
    return {"files": files, "summary": summary, "table": table}


if __name__ == "__main__":
    main()
