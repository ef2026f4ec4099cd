"""Gradient-based gain tuning against a grid search, on random screw goals with a lagging plant.

For the proportional law (k_r, k_t) and the bounded law (k, θ_μ, d_μ with k_r = k_t = k), the
gains are tuned with Adam through the closed loop (``dqjax.tuning.tune``) on mini-batches of
random screw goals, with a first-order joint-velocity lag (τ = 50 ms). The objective is the
time-weighted integrated squared error screw, plus the mean squared deviation from the screw
reference (weight 100 m⁻²) and a penalty for exceeding the Panda's joint-velocity limits: faster
gains converge sooner but, through the lag, leave the screw path and saturate the joints, so
there is an interior optimum. A grid search over the same parameters, with the same objective on
the same held-out trials, gives the reference; the number of trial rollouts each method used is
reported (a gradient rollout costs about three forward rollouts).

Written to ``--out``: ``objective.png`` (objective against iteration, with the grid's best),
``history_<controller>.csv``, ``grid_<controller>.csv``, ``summary.json``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from experiments import _common  # noqa: E402

NAME = "gain_tuning"


def _weights():
    from dqjax.tuning import Objective

    return Objective(
        integrated_error=1.0, time_power=1.0, screw_deviation=100.0, velocity_penalty=0.01
    )


def _bounded_tied(controller_name):
    """The bounded law with one gain k = k_r = k_t (so the grid stays three-dimensional)."""
    return controller_name == "bounded"


def main(argv=None) -> dict:
    args = _common.parse_args(
        NAME,
        argv,
        __doc__.splitlines()[0],
        extra=lambda p: p.add_argument("--seed", type=int, default=0),
    )
    import jax
    import jax.numpy as jnp

    from dqjax import tuning
    from dqjax.kinematics import panda
    from dqjax.trials import configuration_goals, screw_goals

    chain = panda()
    quick = args.quick
    from dqjax import defaults

    dt = 0.01 if quick else defaults.DT
    steps = 30 if quick else 1500  # 1.5 s at 970 Hz
    plant, plant_options = "lag", {"tau": 0.05}
    weights = _weights()
    batch = 4 if quick else 128
    held = 4 if quick else 256  # quick: the notebook's held-out size (one program for both)
    iterations = 3 if quick else 60

    def sampler(chain, key, n):
        if quick:  # random-configuration goals: no reachability search to compile (CI)
            return configuration_goals(chain, key, n)
        return screw_goals(
            chain,
            key,
            n,
            angle_range=(0.2, 1.2),
            translation_range=(0.0, 0.15),
            iterations=60 if quick else 200,
            restarts=2 if quick else 8,
        )

    held_trials = sampler(chain, jax.random.PRNGKey(10_000 + args.seed), held)
    valid = np.asarray(held_trials.valid)
    q0_h = jnp.asarray(held_trials.q0)[valid].astype(jnp.float32)
    goal_h = jnp.asarray(held_trials.goal)[valid].astype(jnp.float32)

    setups = {
        "proportional": dict(
            start={"k_r": 0.5, "k_t": 0.5},
            grid={
                "k_r": np.geomspace(0.25, 16, 3 if quick else 9).tolist(),
                "k_t": np.geomspace(0.25, 16, 3 if quick else 9).tolist(),
            },
            fixed={},
        ),
        "bounded": dict(
            start={"k_r": 1.0, "k_t": 1.0, "theta_mu": 0.2, "d_mu": 0.05},
            grid={
                "k": np.geomspace(0.5, 16, 2 if quick else 6).tolist(),
                "theta_mu": np.geomspace(0.1, 2.0, 2 if quick else 6).tolist(),
                "d_mu": np.geomspace(0.02, 0.5, 2 if quick else 6).tolist(),
            },
            fixed={},
        ),
    }
    if quick:
        # The quick run (tests, CI) tunes one law: each law costs a gradient compilation.
        setups = {"proportional": setups["proportional"]}
    summary = {
        "dt": dt,
        "steps": steps,
        "plant": plant,
        "tau": plant_options["tau"],
        "held_out_trials": int(q0_h.shape[0]),
        "batch_size": batch,
        "iterations": iterations,
        "controllers": {},
    }
    fig, axes = plt.subplots(1, len(setups), figsize=(11, 4), squeeze=False)
    axes = axes[0]
    common = dict(plant=plant, plant_options=plant_options, dt=dt, steps=steps, weights=weights)
    for ax, (name, setup) in zip(axes, setups.items(), strict=True):
        tic = time.perf_counter()
        result = tuning.tune(
            chain,
            name,
            initial_gains=setup["start"],
            sampler=sampler,
            iterations=iterations,
            batch_size=batch,
            learning_rate=0.1,
            held_out=0,  # the held-out trials below are this script's own
            seed=args.seed,
            progress=not args.no_progress,
            **common,
        )
        t_tune = time.perf_counter() - tic
        tuned = result.gains
        # Held-out objective of the tuned gains (same trials as the grid).
        tuned_obj = float(
            tuning.objective(tuning.to_params(tuned), chain, name, q0_h, goal_h, **common)
        )
        start_obj = float(
            tuning.objective(
                tuning.to_params(result.initial_gains), chain, name, q0_h, goal_h, **common
            )
        )
        tic = time.perf_counter()
        grid = dict(setup["grid"])
        if _bounded_tied(name):
            # grid over k (tied k_r = k_t), θ_μ and d_μ
            import itertools

            import pandas as pd

            rows = []
            for k, th, dm in itertools.product(grid["k"], grid["theta_mu"], grid["d_mu"]):
                g = {"k_r": k, "k_t": k, "theta_mu": th, "d_mu": dm}
                rows.append(
                    {
                        **g,
                        "objective": float(
                            tuning.objective(
                                tuning.to_params(g), chain, name, q0_h, goal_h, **common
                            )
                        ),
                    }
                )
            grid_df = pd.DataFrame(rows).sort_values("objective", ignore_index=True)
            grid_df.attrs["n_rollouts"] = len(rows) * int(q0_h.shape[0])
        else:
            grid_df = tuning.grid_search(chain, name, grid, q0_h, goal_h, **common)
        t_grid = time.perf_counter() - tic
        best = grid_df.iloc[0]
        result.history.to_csv(args.out / f"history_{name}.csv", index=False)
        grid_df.to_csv(args.out / f"grid_{name}.csv", index=False)
        summary["controllers"][name] = {
            "initial_gains": result.initial_gains,
            "tuned_gains": tuned,
            "held_out_objective_initial": start_obj,
            "held_out_objective_tuned": tuned_obj,
            "grid_best_objective": float(best["objective"]),
            "grid_best_gains": {
                k: float(best[k])
                for k in best.index
                if k != "objective" and k in ("k_r", "k_t", "theta_mu", "d_mu")
            },
            "tuned_vs_grid_best": tuned_obj / float(best["objective"]) - 1.0,
            "rollouts_gradient": result.n_rollouts,
            "rollouts_grid": int(grid_df.attrs["n_rollouts"]),
            "seconds_tuning": t_tune,
            "seconds_grid": t_grid,
        }
        ax.plot(result.history["iteration"], result.history["objective"], label="Adam (mini-batch)")
        ax.axhline(float(best["objective"]), color="k", ls="--", label="grid best (held-out)")
        ax.axhline(tuned_obj, color="C1", ls=":", label="tuned (held-out)")
        ax.set_xlabel("iteration")
        ax.set_ylabel("objective (m², rad² with 1 m/rad)")
        ax.set_yscale("log")
        ax.set_title(f"{name}: {result.n_rollouts} vs {grid_df.attrs['n_rollouts']} rollouts")
        ax.legend(fontsize=8)
    fig.suptitle(f"Gain tuning through the closed loop (lag τ = {plant_options['tau']} s)")
    fig.tight_layout()
    fig.savefig(args.out / "objective.png", dpi=110)
    plt.close(fig)
    _common.write_json(args.out, "summary.json", summary)
    for name, s in summary["controllers"].items():
        print(
            f"{name:>13}: tuned {s['held_out_objective_tuned']:.4g} vs grid best "
            f"{s['grid_best_objective']:.4g} ({100 * s['tuned_vs_grid_best']:+.1f}%), "
            f"rollouts {s['rollouts_gradient']} vs {s['rollouts_grid']}"
        )
    return summary


if __name__ == "__main__":
    main()
