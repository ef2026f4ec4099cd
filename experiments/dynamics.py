"""What rigid-body dynamics change: the same random screw goals on the ideal, lag, ``"panda"``
(rate limits) and ``"mjx"`` (MJX rigid-body dynamics behind a joint-velocity servo) plants.

On random screw goals (``dqjax.trials.screw_goals``, seed 0; ``--trials``, default 2000;
``--quick``: 4), the proportional (coupled) and the decoupled law at gains k = k_r = k_t of
``--gains`` (default 3, 10, 30), 3 s per trial, on

- ``ideal`` (``q ← q + dt q̇_cmd``), ``lag`` (τ = 20 ms), ``panda`` (libfranka's rate limits and
  braking before the joint limits), and
- ``mjx`` at the servo gains ``--kv`` (default 100, the plant's default, and 30 N·m·s/rad):
  ``dqjax.mjx_plant``, the Panda's published masses, centres of mass and inertias, armature and
  damping, torque limits, ``τ = qfrc_bias + K_v (q̇_cmd − q̇)``.

All of it is one ``dqjax.evaluate`` (one compiled program per plant structure; the lag's τ and the
servo's K_v are per-row data), summarised by ``dqjax.results.summarize`` per controller × gain ×
plant: success with its Wilson interval, the Kaplan–Meier median time to converge, the median of
the largest deviation from the law's own reference (``dqjax.controllers.own_reference``: the
screw for the coupled law, the straight line for the decoupled one) and, on the ``mjx`` plant, of
the peak torques (the largest ``|τ|/τ_max`` over the joints, and the largest shoulder/elbow
(joints 1–4) and wrist (5–7) torque) and the share of trials whose servo saturated a torque.

Written to ``--out`` (default ``runs/dynamics``): ``table.parquet`` (every trial), ``summary.csv``,
``table.md`` (the EXPERIMENTS.md table) and ``summary.json``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `experiments` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from experiments import _common  # noqa: E402

NAME = "dynamics"
CONTROLLERS = ("proportional", "decoupled")
SUMMARY = (
    "max_dev_screw",
    "max_dev_line",
    "rms_dev_screw_motion",
    "rms_dev_line_motion",
    "peak_torque_ratio",
    "peak_torque_arm",
    "peak_torque_wrist",
    "any_torque_saturated",
    "joint_limit_hits",
)


def _extra(parser) -> None:
    parser.add_argument("--trials", type=int, default=None, help="random screw goals (2000)")
    parser.add_argument("--gains", type=float, nargs="+", default=None, help="k (3 10 30)")
    parser.add_argument("--kv", type=float, nargs="+", default=None, help="servo K_v (100 30)")
    parser.add_argument("--duration", type=float, default=None, help="seconds per trial (3)")
    parser.add_argument("--chunk-size", type=int, default=8192, help="rows per batch")


def _derived(table: pd.DataFrame) -> pd.DataFrame:
    """Per-trial columns of the table's own values (no statistics): the largest arm and wrist
    torque, whether any torque saturated."""
    arm = [f"peak_torque_{i}" for i in range(1, 5)]
    wrist = [f"peak_torque_{i}" for i in range(5, 8)]
    table = table.copy()
    table["peak_torque_arm"] = table[arm].max(axis=1)
    table["peak_torque_wrist"] = table[wrist].max(axis=1)
    table["any_torque_saturated"] = (table["torque_saturated"] > 0).astype(float)
    return table


def _plant_label(row) -> str:
    if row["plant"] == "lag":
        return f"lag τ = {row['plant_tau'] * 1e3:g} ms"
    if row["plant"] == "mjx":
        return f"mjx K_v = {row['plant_kv']:g}"
    return str(row["plant"])


def markdown(summary: pd.DataFrame) -> str:
    """The EXPERIMENTS.md table of a :func:`dqjax.results.summarize` summary."""
    from dqjax.controllers import own_reference

    lines = [
        "| controller | k | plant | success % [95 % CI] | t KM median s | max dev own ref mm "
        "[median, q25–q75] | peak τ/τ_max | peak τ 1–4 / 5–7 N·m | saturated % |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for _, r in summary.iterrows():
        ref = "max_dev_" + own_reference(r["controller"])
        mjx = r["plant"] == "mjx"
        dev = (
            f"{r[ref + '_median'] * 1e3:.3g} [{r[ref + '_q25'] * 1e3:.3g}–"
            f"{r[ref + '_q75'] * 1e3:.3g}]"
        )
        km = r["t_converge_km_median"]
        lines.append(
            f"| {r['controller']} | {r['k_r']:g} | {_plant_label(r)} | "
            f"{100 * r['success_rate']:.1f} [{100 * r['success_lo']:.1f}, "
            f"{100 * r['success_hi']:.1f}] | {'∞' if not np.isfinite(km) else f'{km:.2f}'} | "
            f"{dev} | "
            + (
                f"{r['peak_torque_ratio_median']:.2f} | {r['peak_torque_arm_median']:.1f} / "
                f"{r['peak_torque_wrist_median']:.1f} | "
                f"{100 * r['any_torque_saturated_mean']:.0f} |"
                if mjx
                else "– | – | – |"
            )
        )
    return "\n".join(lines) + "\n"


def figure(summary: pd.DataFrame, path: Path) -> Path:
    """Median largest deviation from the own reference against the gain, one line per plant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from dqjax.controllers import own_reference

    fig, axes = plt.subplots(1, len(CONTROLLERS), figsize=(5 * len(CONTROLLERS), 3.6))
    for ax, ctrl in zip(np.atleast_1d(axes), CONTROLLERS, strict=True):
        rows = summary[summary["controller"] == ctrl].copy()
        rows["label"] = rows.apply(_plant_label, axis=1)
        ref = "max_dev_" + own_reference(ctrl)
        for label, g in rows.groupby("label", sort=False):
            g = g.sort_values("k_r")
            ax.plot(g["k_r"], g[ref + "_median"] * 1e3, "o-", label=label)
        ax.set(xscale="log", yscale="log", xlabel="gain k", title=f"{ctrl} ({ref})")
        ax.set_ylabel("median max deviation [mm]")
        ax.grid(True, which="both", alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None) -> dict:
    args = _common.parse_args(NAME, argv, __doc__.splitlines()[0], extra=_extra)
    import jax

    from dqjax import results, trials
    from dqjax.kinematics import panda

    quick = args.quick
    chain = panda()
    n = args.trials or (4 if quick else 2000)
    ks = args.gains or ([10.0] if quick else [3.0, 10.0, 30.0])
    kvs = args.kv or ([100.0] if quick else [100.0, 30.0])
    duration = args.duration or (0.2 if quick else 3.0)
    steps = max(1, int(round(duration / _common.DT)))
    tr = trials.screw_goals(chain, jax.random.PRNGKey(0), n, dtype="float32")
    plants = [
        ("ideal", {}),
        ("lag", {"tau": 0.02}),
        ("panda", {}),
        *[("mjx", {"kv": kv}) for kv in kvs],
    ]
    tic = time.perf_counter()
    res = results.evaluate(
        chain,
        tr,
        controllers=CONTROLLERS,
        gains=[{"k_r": k, "k_t": k} for k in ks],  # k_r = k_t = k (a list: not a grid)
        settings=None,
        plant=plants,
        steps=steps,
        chunk_size=args.chunk_size,
        seed=0,
        progress=not args.no_progress,
        summary=False,
    )
    assert res is not None
    seconds = time.perf_counter() - tic
    table = _derived(res.table)
    by = ["controller", "k_r", "plant", "plant_tau", "plant_kv"]
    summary = results.summarize(table, by=by, metrics=SUMMARY)
    summary = summary[summary["k_r"].notna()]
    table.to_parquet(args.out / "table.parquet")
    summary.to_csv(args.out / "summary.csv", index=False)
    png = figure(summary, args.out / "deviation_vs_gain.png")
    md = markdown(summary)
    (args.out / "table.md").write_text(md)
    print(md)
    info = {
        "trials": n,
        "valid": int(np.asarray(tr.valid).sum()),
        "gains": ks,
        "kv": kvs,
        "duration_s": duration,
        "steps": steps,
        "dt": _common.DT,
        "controllers": list(CONTROLLERS),
        "plants": [p for p, _ in plants],
        "evaluate_seconds": seconds,
        "device": str(jax.devices()[0]),
        "files": [str(args.out / f) for f in ("table.parquet", "summary.csv", "table.md")]
        + [str(png)],
    }
    _common.write_json(args.out, "summary.json", info)
    print(f"{n} goals × {len(CONTROLLERS)} laws × {len(ks)} gains × {len(plants)} plants in "
          f"{seconds:.0f} s")  # fmt: skip
    return info


if __name__ == "__main__":
    main()
