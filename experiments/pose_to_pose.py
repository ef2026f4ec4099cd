"""Arbitrary pose-to-pose control (paper section 4.4.2, Figs. 5–7) and deviation against gain.

One random screw goal (seeded) is reached by the unbounded coupled law (proportional, eq. 31) and
the decoupled law at gain 0.1 (UB), and by the bounded coupled law (33/34) at gain 5 with bounds
0.1 rad/s and 0.1 m/s (B), as in the paper, and by its ratio-preserving variant (B ratio). Fig. 7
compares the four runs with horizon-free measures (the largest deviation from each law's own
reference and the RMS over the motion only, math.md §7) on three plants: the ideal plant, a
first-order joint-velocity lag (τ = 20 ms) and the ``"panda"`` plant (libfranka's rate limits and
the joint limits); see :func:`plant_comparison`. Then a gain study: the deviation of the
proportional, the decoupled and both bounded laws from their own references against the gain,
over a batch of random screw goals, on the same three plants; see :func:`gain_study`. The plant
comparison and the gain study use the library's default solve (flange frame, variable damping),
the recorded runs of Figs. 5–6 the paper's (constant z = 1e-3).

Written to ``--out``: ``errors.png`` (Fig. 5), ``paths.png`` (Fig. 6), ``deviation.png``
(Fig. 7, three plants), ``deviation_vs_gain.png``, ``metrics.csv`` (the four recorded runs, ideal
plant), ``plants.csv`` (the four runs on each plant), ``gain_study.csv`` (one row per plant ×
controller × gain: median and quartiles over the trials), ``summary.json``.
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from dqjax import plotting  # noqa: E402
from experiments import _common  # noqa: E402

NAME = "pose_to_pose"
RUNS = {
    "coupled UB (k = 0.1)": ("proportional", {"k_r": 0.1, "k_t": 0.1}),
    "decoupled UB (k = 0.1)": ("decoupled", {"k_r": 0.1, "k_t": 0.1}),
    "coupled B (k = 5, bound 0.1)": (
        "bounded",
        {"k_r": 5.0, "k_t": 5.0, "theta_mu": 0.1, "d_mu": 0.1},
    ),
    # the ratio-preserving variant: "the bound is applied after computing the control input"
    "coupled B ratio (k = 5, bound 0.1)": (
        "bounded_ratio",
        {"k_r": 5.0, "k_t": 5.0, "theta_mu": 0.1, "d_mu": 0.1},
    ),
}
COLORS = dict(zip(RUNS, ["tab:blue", "tab:red", "tab:green", "tab:olive"], strict=True))
TAU = 0.02  # s, the lag plant's time constant
# The plants compared: label -> (plant structure, lag τ). The ideal plant is the lag with τ = 0
# (the same update, q ← q + dt q̇), so the ideal and the lag rows share one compiled program.
PLANTS = {"ideal": ("lag", 0.0), "lag": ("lag", TAU), "panda": ("panda", 0.0)}
PLANT_LABELS = {
    "ideal": "ideal plant",
    "lag": f"lag τ = {TAU * 1e3:.0f} ms",
    "panda": "panda plant",
}
PLANT_COLORS = {"ideal": "tab:blue", "lag": "tab:orange", "panda": "tab:purple"}
# The solve of the plant comparison and the gain study: the library's default (flange frame,
# variable damping: no damping away from singularities), so that the deviations are the law's
# and the plant's; the paper's constant z = 1e-3 alone bends the paths by ~1-2 mm (math.md §6).
# The recorded runs of Figs. 5-6 keep the paper's solve (_common.record).
SOLVE = None
BOUNDS = {"theta_mu": 0.1, "d_mu": 0.1}  # the bounded laws' bounds in the gain study (as Fig. 5)
SCREW_RANGES = {"angle_range": (0.5, 1.5), "translation_range": (0.02, 0.1), "axis_offset": 0.1}


def random_trials(chain, n: int, seed: int, dtype):
    import jax
    import jax.numpy as jnp

    from dqjax import trials

    batch = trials.screw_goals(chain, jax.random.PRNGKey(seed), n, dtype=dtype, **SCREW_RANGES)
    return jnp.asarray(batch.q0, dtype), jnp.asarray(batch.goal, dtype)


def _own(controller: str) -> str:
    from dqjax.controllers import own_reference

    return own_reference(controller)


def _mixed_rollouts(chain, controllers, gains, q0, goal, steps, plants, solve):
    """Metrics of one batch of rows (``controllers[i]`` per row, ``gains`` per-row arrays) on
    each plant of ``plants``: one program per plant structure (the τ of the lag is per row).

    Returns ``{plant label: {metric: (R,) array}}``.
    """
    import jax.numpy as jnp

    from dqjax.loop import rollout

    names = tuple(dict.fromkeys(controllers))
    index = np.asarray([names.index(c) for c in controllers])
    out = {}
    for structure in dict.fromkeys(PLANTS[p][0] for p in plants):
        labels = [p for p in plants if PLANTS[p][0] == structure]
        taus = np.repeat([PLANTS[p][1] for p in labels], len(controllers))
        reps = len(labels)
        res = rollout(
            chain,
            names,
            {k: jnp.asarray(np.tile(v, reps), q0.dtype) for k, v in gains.items()},
            jnp.tile(q0, (reps, 1)),
            jnp.tile(goal, (reps, 1)),
            controller_index=np.tile(index, reps),
            plant=structure,
            plant_options={"tau": jnp.asarray(taus, q0.dtype)},
            steps=steps,
            solve=solve,
        )
        m = {k: np.asarray(v).reshape(reps, -1) for k, v in res.metrics.items()}
        for i, label in enumerate(labels):
            out[label] = {k: v[i] for k, v in m.items()}
    return out


def plant_comparison(chain, q0, goal, duration, plants=tuple(PLANTS)):
    """The four runs of Figs. 5–7 on every plant of :data:`PLANTS`, horizon-free measures.

    Columns: ``max_dev_own_m`` (the largest deviation from the law's own reference),
    ``rms_dev_own_motion_m`` (the RMS until the tolerance is first reached), the labelled extra
    ``rms_dev_own_horizon_m`` (over the whole ``duration``: it shrinks with every second a
    converged trial sits still), ``t_converge_s``, ``converged``. ``plants``: labels of
    :data:`PLANTS` (``--quick``: the ideal and the lag plant, one compiled program).
    """
    controllers = [ctrl for ctrl, _ in RUNS.values()]
    names = ("k_r", "k_t", "theta_mu", "d_mu")
    gains = {n: np.asarray([g.get(n, 1.0) for _, g in RUNS.values()]) for n in names}
    steps = max(1, int(round(duration / _common.DT)))
    metrics = _mixed_rollouts(
        chain,
        controllers,
        gains,
        np.tile(q0, (len(controllers), 1)),
        np.tile(goal, (len(controllers), 1)),
        steps,
        plants,
        SOLVE,
    )
    rows = []
    for plant, m in metrics.items():
        for i, (label, (ctrl, _)) in enumerate(RUNS.items()):
            ref = _own(ctrl)
            rows.append(
                {
                    "run": label,
                    "controller": ctrl,
                    "plant": plant,
                    "tau_s": PLANTS[plant][1],
                    "max_dev_own_m": float(m[f"max_dev_{ref}"][i]),
                    "rms_dev_own_motion_m": float(m[f"rms_dev_{ref}_motion"][i]),
                    "rms_dev_own_horizon_m": float(m[f"rms_dev_{ref}"][i]),
                    "t_converge_s": float(m["t_converge"][i]),
                    "converged": bool(m["converged"][i]),
                    "joint_limit_hits": int(m["joint_limit_hits"][i]),
                }
            )
    return pd.DataFrame(rows)


def gain_study(chain, gains, n_trials, seed, quick):
    """Path deviation against gain for the proportional, decoupled and both bounded laws
    (bounds :data:`BOUNDS`), on every plant of :data:`PLANTS`.

    All gains, laws and the ideal and lag plants run in one batch (one compile), the ``"panda"``
    plant in a second, for ``8/min(gains)`` seconds (2 s with ``quick``), so every unbounded law
    gets at least eight time constants. The maximum deviation and the RMS over the motion do not
    depend on how long a trial runs after it has converged, so they are the numbers compared
    across gains; the RMS over the whole run is kept as a labelled extra. ``quick`` runs the
    proportional law in float64 on one trial, on the ideal and the lag plant (one program).
    """
    import jax.numpy as jnp

    q0, goal = random_trials(chain, n_trials, seed + 1, jnp.float64 if quick else jnp.float32)
    duration = 2.0 if quick else 8.0 / min(gains)
    laws = ("proportional",) if quick else (
        "proportional", "decoupled", "bounded", "bounded_ratio"
    )  # fmt: skip
    G, N = len(gains), q0.shape[0]
    # rows: law-major, then gain, then trial
    controllers = [c for c in laws for _ in range(G * N)]
    k = np.tile(np.repeat(np.asarray(gains, float), N), len(laws))
    row_gains = {"k_r": k, "k_t": k}
    if any(law.startswith("bounded") for law in laws):  # a gain no law reads is an error
        row_gains |= {b: np.full(k.shape, v) for b, v in BOUNDS.items()}
    reps = len(laws) * G
    metrics = _mixed_rollouts(
        chain,
        controllers,
        row_gains,
        jnp.tile(q0, (reps, 1)),
        jnp.tile(goal, (reps, 1)),
        max(1, int(round(duration / _common.DT))),
        ("ideal", "lag") if quick else tuple(PLANTS),  # quick: one program
        SOLVE,
    )
    rows = []
    for plant, m0 in metrics.items():
        m = {key: v.reshape(len(laws), G, N) for key, v in m0.items()}
        for li, ctrl in enumerate(laws):
            ref = _own(ctrl)
            for g, kk in enumerate(gains):
                ok = ~m["diverged"][li, g]
                row = {
                    "plant": plant,
                    "tau_s": PLANTS[plant][1],
                    "controller": ctrl,
                    "reference": ref,
                    "gain": kk,
                    "duration_s": duration,
                    "n_trials": int(ok.sum()),
                    "converged_share": float(np.mean(m["converged"][li, g])),
                    "joint_limit_share": float(np.mean(m["joint_limit_hits"][li, g] > 0)),
                }
                for stat, key in (
                    ("max", f"max_dev_{ref}"),
                    ("rms_motion", f"rms_dev_{ref}_motion"),
                    ("rms", f"rms_dev_{ref}"),  # over the whole run: a labelled extra
                ):
                    dev = m[key][li, g][ok]
                    q25, med, q75 = (
                        np.quantile(dev, [0.25, 0.5, 0.75]) if ok.any() else [np.nan] * 3
                    )
                    row.update(
                        {
                            f"{stat}_dev_median_m": med,
                            f"{stat}_dev_q25_m": q25,
                            f"{stat}_dev_q75_m": q75,
                        }
                    )
                rows.append(row)
    return pd.DataFrame(rows)


def plot_plants(plants: pd.DataFrame):
    """Fig. 7 from :func:`plant_comparison`'s table: both measures, one bar per plant."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    width = 0.8 / len(PLANTS)
    for ax, col, what in (
        (axes[0], "max_dev_own_m", "largest deviation"),
        (axes[1], "rms_dev_own_motion_m", "RMS deviation over the motion"),
    ):
        for j, plant in enumerate(dict.fromkeys(plants["plant"])):
            vals = plants[plants["plant"] == plant].set_index("run").loc[list(RUNS), col]
            ax.bar(
                np.arange(len(RUNS)) + (j - (len(PLANTS) - 1) / 2) * width,
                vals.to_numpy() * 1e3,
                width,
                color=PLANT_COLORS[plant],
                label=PLANT_LABELS[plant],
            )
        ticks = [k.replace(" (", "\n(").replace(", ", ",\n") for k in RUNS]
        ax.set_xticks(range(len(RUNS)), ticks, fontsize=7)
        ax.set_yscale("log")
        ax.set_ylabel(f"{what} [mm]", fontsize=9)
        ax.set_title(f"{what} from the law's own reference", fontsize=9)
        ax.grid(axis="y", alpha=0.3, which="both")
    axes[0].legend(fontsize=8)
    fig.suptitle(
        "Fig. 7, horizon-free: deviation from the screw path (coupled) / straight line "
        "(decoupled), one goal, three plants",
        fontsize=10,
    )
    return fig


def plot_gain_study(study: pd.DataFrame):
    """The deviation against the gain from :func:`gain_study`'s table, one panel per law."""
    n_trials = int(study["n_trials"].max())
    laws = list(dict.fromkeys(study["controller"]))
    cols = min(2, len(laws))
    rows = -(-len(laws) // cols)
    fig, axes = plt.subplots(
        rows, cols, figsize=(5.2 * cols, 3.6 * rows), squeeze=False, constrained_layout=True
    )
    for ax, ctrl in zip(axes.flat, laws, strict=True):
        ref = "straight line" if ctrl == "decoupled" else "screw path"
        for plant in PLANTS:
            s = study[(study["controller"] == ctrl) & (study["plant"] == plant)]
            color = PLANT_COLORS[plant]
            ax.plot(s["gain"], s["max_dev_median_m"] * 1e3, "o-", color=color,
                    label=PLANT_LABELS[plant])  # fmt: skip
            ax.fill_between(
                s["gain"],
                s["max_dev_q25_m"] * 1e3,
                s["max_dev_q75_m"] * 1e3,
                color=color,
                alpha=0.2,
            )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("gain k = k_r = k_t [1/s]")
        ax.set_ylabel(f"max deviation from the {ref} [mm]", fontsize=9)
        bound = " (bounds 0.1)" if ctrl.startswith("bounded") else ""
        ax.set_title(f"{ctrl}{bound}", fontsize=9)
        ax.grid(alpha=0.3, which="both")
    axes[0][0].legend(fontsize=8)
    fig.suptitle(
        f"Path deviation against gain, median and quartiles over {n_trials} random goals\n"
        "(on the ideal plant a gain only rescales time)",
        fontsize=10,
    )
    return fig


def main(argv=None) -> dict:
    args = _common.parse_args(
        NAME,
        argv,
        __doc__.splitlines()[0],
        extra=lambda p: p.add_argument("--seed", type=int, default=3),
    )
    _common.enable_x64()
    import jax.numpy as jnp

    from dqjax.kinematics import forward_kinematics, panda

    chain = panda()
    q0, goal = random_trials(chain, 1, args.seed, jnp.float64)
    q0, goal = q0[0], goal[0]
    pose0 = forward_kinematics(chain, q0)
    duration = 2.0 if args.quick else 60.0
    samples = 97 if args.quick else 600
    # the four laws as one batch: one compiled program
    recs = _common.record_runs(chain, RUNS, q0, goal, duration=duration, samples=samples)
    rows = [
        {"run": label, "controller": ctrl, **gains, **_common.scalar_metrics(recs[label].metrics)}
        for label, (ctrl, gains) in RUNS.items()
    ]
    table = pd.DataFrame(rows)
    _common.write_csv(args.out, "metrics.csv", table)

    # Fig. 5: error-screw norm over time
    fig, ax = plt.subplots(figsize=(7, 4))
    plotting.plot_error_norms(
        ax,
        recs[next(iter(RUNS))].t,
        {k: r.error_norm for k, r in recs.items()},
        colors=COLORS,
        log=True,
        title="Pose error convergence, arbitrary pose-to-pose (Fig. 5)",
    )
    files = [plotting.savefig(fig, args.out / "errors.png")]

    # Fig. 6: paths with references
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    refs = {
        "screw path (coupled reference)": _common.screw_path(pose0, goal),
        "straight line (decoupled reference)": _common.line_path(pose0, goal),
    }
    plotting.plot_paths_3d(
        ax,
        {k: r.p for k, r in recs.items()},
        refs,
        colors={**COLORS, "screw path (coupled reference)": "0.35"},
        title="Flange paths, arbitrary pose-to-pose (Fig. 6)",
    )
    files.append(plotting.savefig(fig, args.out / "paths.png"))

    # Fig. 7: horizon-free deviation from each law's own reference, on every plant
    plants = plant_comparison(
        chain, q0, goal, duration, ("ideal", "lag") if args.quick else tuple(PLANTS)
    )
    _common.write_csv(args.out, "plants.csv", plants)
    fig = plot_plants(plants)
    files.append(plotting.savefig(fig, args.out / "deviation.png"))

    # Gain study: ideal, lag and panda plant, four laws
    gains = [1.0, 4.0] if args.quick else [0.3, 1.0, 3.0, 10.0, 30.0]
    n_trials = 1 if args.quick else 32
    study = gain_study(chain, gains, n_trials, args.seed, args.quick)
    _common.write_csv(args.out, "gain_study.csv", study)
    fig = plot_gain_study(study)
    files.append(plotting.savefig(fig, args.out / "deviation_vs_gain.png"))

    summary = {
        "seed": args.seed,
        "duration_s": duration,
        "runs": {
            r["run"]: {
                "max_dev_own_reference_m": r[
                    "max_dev_line" if ctrl == "decoupled" else "max_dev_screw"
                ],
                "rms_dev_own_reference_motion_m": r[
                    "rms_dev_line_motion" if ctrl == "decoupled" else "rms_dev_screw_motion"
                ],
                "rms_dev_own_reference_horizon_m": r[
                    "rms_dev_line" if ctrl == "decoupled" else "rms_dev_screw"
                ],
                "t_converge_s": r["t_converge"],
                "converged": r["converged"],
                "final_err_norm": r["final_err_norm"],
            }
            for r, ctrl in zip(rows, (c for c, _ in RUNS.values()), strict=True)
        },
        "plants": plants.to_dict(orient="records"),
        "gain_study": study.to_dict(orient="records"),
    }
    files.append(_common.write_json(args.out, "summary.json", summary))
    return {
        "files": files,
        "summary": summary,
        "table": table,
        "plants": plants,
        "gain_study": study,
    }


if __name__ == "__main__":
    main()
