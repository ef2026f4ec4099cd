"""A Panda that could really make the motion, and a solve that does not bend the paths.

Three results on random screw goals (``dqjax.trials.screw_goals``; 2,000 trials, ``--quick``: 6):

1. **The solve.** The coupled proportional law's RMS deviation from its screw and the decoupled
   law's from its straight line (over the motion, until the trial first enters the tolerance:
   horizon-free; and the largest deviation), on the ideal plant, with the paper's solve (``J_s``,
   constant z = 1e-3) and with the default solve (flange frame, variable damping: zero unless
   σ_min(J) < ε; ``dqjax.kinematics.solve.Solve``). Target: median ≤ 0.05 mm each, no divergence.
2. **The limits.** Every controller-gain pair on the ideal and on the ``"panda"`` plant
   (libfranka's joint rate limits and the joint position limits): success (converged), median time
   to converge (over all trials, a trial that never converges counted at the horizon: the median
   is then a lower bound of the censored median), median deviation from the law's own reference,
   the share of trials stopped at a position limit (by the last-resort hard stop: the plant
   brakes before the limit), the share of steps the rate limiter changed.
3. **The check.** A subset recorded at every step in float64 on the ``"panda"`` plant at the
   largest gain: joint position, velocity, acceleration and jerk (differences of q) against the
   limits, in every trial (the plant brakes before a position limit, so this includes the trials
   that head for one; the columns ``*_free`` / ``*_stopped`` split them by the last-resort hard
   stop, which should never act).

Written to ``--out``: ``solve.csv``, ``limits.csv``, ``check.csv``, ``summary.json``.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `experiments` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from dqjax.controllers import own_reference  # noqa: E402
from experiments import _common  # noqa: E402

NAME = "panda_limits"
# the law's own reference (dqjax.controllers.own_reference: the screw for the coupled laws, the
# straight line for the decoupled one); the RMS over the motion only (until the trial first enters
# the tolerance: horizon-free, math.md §7)
REFERENCE = {
    c: f"rms_dev_{own_reference(c)}_motion" for c in ("proportional", "bounded_ratio", "decoupled")
}


def _max_dev(ctrl: str) -> str:
    """The largest deviation from the law's own reference (the other horizon-free measure)."""
    return f"max_dev_{own_reference(ctrl)}"


BOUNDS = {"theta_mu": 0.5, "d_mu": 0.1}  # the paper's bounds (rad/s, m/s)


def _extra(parser) -> None:
    parser.add_argument("--trials", type=int, default=None, help="random screw goals (2000)")
    parser.add_argument("--check-trials", type=int, default=None, help="recorded subset (64)")


def _gains(ctrls, k, dtype):
    """The gains of a batch of the laws ``ctrls``: ``k_r = k_t = k``, and the paper's bounds if
    the bounded law is one of them (the other laws ignore them)."""
    import jax.numpy as jnp

    k = jnp.asarray(k, dtype)
    g = {"k_r": k, "k_t": k}
    if "bounded_ratio" in ctrls:
        g.update({n: jnp.asarray(v, dtype) for n, v in BOUNDS.items()})
    return g


def _run(chain, ctrls, ks, q0, goal, steps, **kwargs) -> dict[str, dict[str, np.ndarray]]:
    """One rollout of every law in ``ctrls`` × every gain in ``ks`` × every trial, as one mixed
    batch ``(C, G, trials)`` (:func:`_common.rollout_laws`); ``{ctrl: {metric: (G, trials)}}``.
    """
    import jax.numpy as jnp

    G = len(ks)
    res = _common.rollout_laws(
        chain,
        ctrls,
        _gains(ctrls, np.asarray(ks)[:, None], q0.dtype),
        jnp.broadcast_to(q0, (G, *q0.shape)),
        jnp.broadcast_to(goal, (G, *goal.shape)),
        steps=steps,
        **kwargs,
    )
    metrics = {k: np.asarray(v) for k, v in res.metrics.items()}
    return {c: {k: v[i] for k, v in metrics.items()} for i, c in enumerate(ctrls)}


SOLVE_LAWS = ("proportional", "decoupled")
"""The laws of the solve table (the coupled law on its screw, the decoupled one on its line)."""


def solve_rows(label: str, runs: dict, g: int = 0) -> list[dict]:
    """The solve table's rows of the :data:`SOLVE_LAWS` runs (ideal plant) at gain index ``g``."""
    rows = []
    for ctrl in SOLVE_LAWS:
        m = runs[ctrl]
        dev = m[REFERENCE[ctrl]][g] * 1e3
        rows.append(
            {
                "solve": label,
                "controller": ctrl,
                "reference": REFERENCE[ctrl].split("_")[2],
                "median_rms_dev_mm": float(np.median(dev)),
                "p90_rms_dev_mm": float(np.percentile(dev, 90)),
                "median_max_dev_mm": float(np.median(m[_max_dev(ctrl)][g]) * 1e3),
                "diverged": int(m["diverged"][g].sum()),
                "converged": float(m["converged"][g].mean()),
            }
        )
    return rows


def limits_runs(chain, q0, goal, steps, ks, controllers) -> dict[str, dict]:
    """Every law × gain on the ideal and the ``"panda"`` plant with the default solve: one
    program per plant."""
    return {p: _run(chain, controllers, ks, q0, goal, steps, plant=p) for p in ("ideal", "panda")}


def solve_table(chain, q0, goal, steps, ideal_runs: dict, ks, quick=False) -> pd.DataFrame:
    """The paper's solve against the default one (k = 1, ideal plant); the default solve's rows
    are those of the limits table's ideal-plant run (``ideal_runs``, the same trials and law)."""
    from dqjax.kinematics.solve import PAPER_SOLVE

    rows = []
    if not quick:
        paper = _run(chain, SOLVE_LAWS, [1.0], q0, goal, steps, plant="ideal", solve=PAPER_SOLVE)
        rows += solve_rows("paper (J_s, z = 1e-3)", paper)
    rows += solve_rows("default (flange, variable)", ideal_runs, g=list(ks).index(1.0))
    return pd.DataFrame(rows)


def limits_table(runs: dict, steps, ks, controllers) -> pd.DataFrame:
    rows = []
    horizon = steps * _common.DT
    for ctrl in controllers:
        for plant in ("ideal", "panda"):
            m = runs[plant][ctrl]
            for g, k in enumerate(ks):
                conv = m["converged"][g]
                t = np.where(conv, m["t_converge"][g], horizon)
                rows.append(
                    {
                        "controller": ctrl,
                        "k": k,
                        "plant": plant,
                        "converged": float(conv.mean()),
                        "median_t_converge_s": float(np.median(t)),
                        "median_rms_dev_mm": float(np.median(m[REFERENCE[ctrl]][g]) * 1e3),
                        "median_rms_dev_converged_mm": float(
                            np.median(m[REFERENCE[ctrl]][g][conv]) * 1e3 if conv.any() else np.nan
                        ),
                        "median_max_dev_mm": float(np.median(m[_max_dev(ctrl)][g]) * 1e3),
                        "stopped_at_position_limit": float((m["joint_limit_hits"][g] > 0).mean())
                        if plant == "panda"
                        else np.nan,
                        "would_cross_position_limit": float((m["joint_limit_hits"][g] > 0).mean())
                        if plant == "ideal"
                        else np.nan,
                        "rate_limited_joint_steps": float(
                            m["rate_limited"][g].mean() / (7 * steps)
                        ),
                        "diverged": int(m["diverged"][g].sum()),
                    }
                )
    return pd.DataFrame(rows)


def _over(x, limit, rows) -> int:
    """Trials (of ``rows``) in which a joint's ``|x|`` exceeds its limit (relative slack 1e-6)."""
    return int(np.any(np.abs(x[rows]) > limit * (1 + 1e-6) + 1e-9, axis=(1, 2)).sum())


def check_table(chain, q0, goal, steps, k, controllers, modes) -> pd.DataFrame:
    """Limits checked on trajectories recorded at every step (float64); the laws of one mode as
    one mixed batch (one program per mode)."""
    dt = _common.DT
    rows = []
    runs = {
        mode: _common.rollout_laws(
            chain,
            controllers,
            _gains(controllers, k, q0.dtype),
            q0,
            goal,
            steps=steps,
            record_every=1,
            plant="panda",
            plant_options={"mode": mode},
        )
        for mode in modes
    }
    for i, ctrl in enumerate(controllers):
        for mode in modes:
            res = runs[mode]
            q = np.asarray(res.q[i])
            v = np.diff(q, axis=1) / dt
            a = np.diff(v, axis=1) / dt
            j = np.diff(a, axis=1) / dt
            stopped = np.asarray(res.metrics["joint_limit_hits"][i]) > 0
            free = ~stopped
            over = _over

            out_of_range = (q < chain.lower - 1e-12) | (q > chain.upper + 1e-12)
            rows.append(
                {
                    "controller": ctrl,
                    "mode": mode,
                    "k": k,
                    "trials": int(q.shape[0]),
                    "stopped_at_position_limit": int(stopped.sum()),
                    "position_exceeded": int(np.any(out_of_range, axis=(1, 2)).sum()),
                    "velocity_exceeded": over(v, chain.velocity_limit, slice(None)),
                    "acceleration_exceeded": over(a, chain.acceleration_limit, slice(None)),
                    "jerk_exceeded": over(j, chain.jerk_limit, slice(None)),
                    "near_position_limit": int(
                        np.any(
                            np.minimum(q - chain.lower, chain.upper - q) < 1e-2, axis=(1, 2)
                        ).sum()
                    ),
                    "acceleration_exceeded_free": over(a, chain.acceleration_limit, free),
                    "jerk_exceeded_free": over(j, chain.jerk_limit, free),
                    "acceleration_exceeded_stopped": over(a, chain.acceleration_limit, stopped),
                    "max_velocity_ratio": float(np.max(np.abs(v) / chain.velocity_limit)),
                    "max_accel_ratio": float(np.max(np.abs(a) / chain.acceleration_limit)),
                    "max_jerk_ratio": float(np.max(np.abs(j) / chain.jerk_limit)),
                    "max_accel_ratio_free": float(
                        np.max(np.abs(a[free]) / chain.acceleration_limit) if free.any() else 0
                    ),
                    "max_jerk_ratio_free": float(
                        np.max(np.abs(j[free]) / chain.jerk_limit) if free.any() else 0
                    ),
                    "median_rms_dev_free_mm": float(
                        np.median(np.asarray(res.metrics[REFERENCE[ctrl]][i])[free]) * 1e3
                        if free.any()
                        else np.nan
                    ),
                }
            )
    return pd.DataFrame(rows)


def _figure(limits: pd.DataFrame, path: Path) -> None:
    """Success and median deviation per controller and gain, ideal against ``"panda"`` plant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    pairs = dict.fromkeys(zip(limits.controller, limits.k, strict=True))
    labels = [f"{c}\nk={k:g}" for c, k in pairs]
    x = np.arange(len(labels))
    for i, plant in enumerate(("ideal", "panda")):
        d = limits[limits.plant == plant]
        axes[0].bar(x + (i - 0.5) * 0.4, d.converged, 0.4, label=plant)
        axes[1].bar(x + (i - 0.5) * 0.4, d.median_rms_dev_mm, 0.4, label=plant)
    axes[0].set_ylabel("converged (share of trials)")
    axes[1].set_ylabel("median RMS deviation over the motion\nfrom the law's reference [mm]")
    axes[1].set_yscale("log")
    for ax in axes:
        ax.set_xticks(x, labels, fontsize=7)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> dict:
    args = _common.parse_args(NAME, argv, __doc__.splitlines()[0], extra=_extra)
    quick = args.quick
    _common.enable_x64()  # float32 trials stay float32; the recorded check runs in float64
    import jax
    import jax.numpy as jnp

    from dqjax import trials
    from dqjax.kinematics import panda

    chain = panda()
    n = args.trials or (6 if quick else 2000)
    n_check = args.check_trials or (3 if quick else 64)
    duration = 1.0 if quick else 8.0
    steps = max(1, int(round(duration / _common.DT)))
    ks = [1.0, 10.0] if quick else [1.0, 3.0, 10.0]
    if quick:
        steps = check_steps = 200
    tic = time.perf_counter()
    tr = trials.screw_goals(chain, jax.random.PRNGKey(0), n, dtype="float32")
    valid = np.asarray(tr.valid)
    q0, goal = jnp.asarray(tr.q0)[valid], jnp.asarray(tr.goal)[valid]
    # quick: the two laws of the solve table (their default-solve rows come from this run)
    controllers = SOLVE_LAWS if quick else tuple(REFERENCE)
    runs = limits_runs(chain, q0, goal, steps, ks, controllers)
    solve = solve_table(chain, q0, goal, steps, runs["ideal"], ks, quick)
    limits = limits_table(runs, steps, ks, controllers)
    tr64 = trials.screw_goals(chain, jax.random.PRNGKey(1), n_check, dtype="float64")
    v64 = np.asarray(tr64.valid)
    if not quick:
        check_steps = max(1, int(round(3.0 / _common.DT)))
    check = check_table(
        chain,
        jnp.asarray(tr64.q0)[v64],
        jnp.asarray(tr64.goal)[v64],
        check_steps,
        max(ks),
        ("proportional",) if quick else tuple(REFERENCE),
        ("scale",) if quick else ("scale", "clip"),
    )
    for name, df in (("solve", solve), ("limits", limits), ("check", check)):
        df.to_csv(args.out / f"{name}.csv", index=False)
    _figure(limits, args.out / "limits.png")
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        print(solve.to_string(index=False))
        print(limits.to_string(index=False))
        print(check.to_string(index=False))
    default = solve[solve.solve.str.startswith("default")]
    summary = {
        "trials": int(valid.sum()),
        "duration_s": duration,
        "gains": ks,
        "check_trials": int(v64.sum()),
        "check_duration_s": check_steps * _common.DT,
        "solve": solve.to_dict(orient="records"),
        "claims": {
            "deviation_at_most_0.05_mm": bool((default.median_rms_dev_mm <= 0.05).all()),
            "no_divergence": bool((default.diverged == 0).all() and (limits.diverged == 0).all()),
            "no_position_or_velocity_limit_exceeded": bool(
                (check.position_exceeded == 0).all() and (check.velocity_exceeded == 0).all()
            ),
            "no_acceleration_or_jerk_limit_exceeded": bool(
                (check.acceleration_exceeded == 0).all() and (check.jerk_exceeded == 0).all()
            ),
            "no_stop_at_a_position_limit": bool((check.stopped_at_position_limit == 0).all()),
            "no_acceleration_or_jerk_limit_exceeded_without_a_stop": bool(
                (check.acceleration_exceeded_free == 0).all()
                and (check.jerk_exceeded_free == 0).all()
            ),
        },
        "seconds": time.perf_counter() - tic,
        "files": [
            str(args.out / f) for f in ("solve.csv", "limits.csv", "check.csv", "limits.png")
        ],
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


if __name__ == "__main__":
    main()
