"""Twist control validation, Tasks 1 and 2 (paper section 4.4.1, Figs. 2–4).

Both tasks start at the same pose; Task 1's goal is reached by rotating only joint 3, Task 2's by
rotating only joint 4 (``dqjax.trials.task1/task2``). The proportional twist law (31) and the
decoupled law (40, corrected) run with k_r = k_t = 1 on the ideal plant. Written to ``--out``:

- ``errors.png`` (Fig. 2): position and rotation error norms over time;
- ``paths.png`` (Fig. 3): 3-D flange paths with the predicted screw arc and the straight line;
- ``joints.png`` (Fig. 4): joint motion q_i(t) − q_i(0) per joint;
- ``metrics.csv``: one row per task × controller (deviations, joint travel per joint, ...);
- ``summary.json``: the claims checked (screw path followed by the proportional law, straight
  line by the decoupled law, joints moved).
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a script: make `experiments` importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from dqjax import plotting  # noqa: E402
from experiments import _common  # noqa: E402

NAME = "twist_validation"
CONTROLLERS = {"proportional": "proportional twist (31)", "decoupled": "decoupled (40)"}
COLORS = {"proportional": "tab:blue", "decoupled": "tab:red"}
GAINS = {"k_r": 1.0, "k_t": 1.0}


def tasks(chain, dtype):
    """``{name: (q0, goal)}`` of the paper's Tasks 1 and 2."""
    import jax.numpy as jnp

    from dqjax import trials

    out = {}
    for name, fn in (("Task 1", trials.task1), ("Task 2", trials.task2)):
        task = fn(chain, dtype=dtype)
        q0 = jnp.asarray(task.q0, dtype).reshape(-1)  # a batch of one trial
        goal = jnp.asarray(task.goal, dtype).reshape(-1)
        out[name] = (q0, goal)
    return out


def main(argv=None) -> dict:
    args = _common.parse_args(NAME, argv, __doc__.splitlines()[0])
    _common.enable_x64()
    import jax.numpy as jnp

    from dqjax.kinematics import forward_kinematics, panda

    chain = panda()
    duration = 2.0 if args.quick else 8.0
    samples = 97 if args.quick else 400
    runs = {}
    rows = []
    for task, (q0, goal) in tasks(chain, jnp.float64).items():
        pose0 = forward_kinematics(chain, q0)
        # both laws as one batch (one compiled program for both tasks), and the same runs with
        # a 1000× smaller damping z of the pseudo-inverse (eq. 41): how much of the deviation
        # from the reference paths is due to the damping (the same program)
        laws = {ctrl: (ctrl, GAINS) for ctrl in CONTROLLERS}
        recs = _common.record_runs(chain, laws, q0, goal, duration=duration, samples=samples)
        lows = _common.record_runs(
            chain, laws, q0, goal, duration=duration, samples=samples, damping=1e-6
        )
        for ctrl in CONTROLLERS:
            runs[task, ctrl] = recs[ctrl]
            m = _common.scalar_metrics(recs[ctrl].metrics)
            rows.append(
                {
                    "task": task,
                    "controller": ctrl,
                    **GAINS,
                    **m,
                    "max_dev_screw_z1e-6": float(lows[ctrl].metrics["max_dev_screw"]),
                    "max_dev_line_z1e-6": float(lows[ctrl].metrics["max_dev_line"]),
                }
            )
        runs[task, "screw"] = _common.screw_path(pose0, goal)
        runs[task, "line"] = _common.line_path(pose0, goal)
    table = pd.DataFrame(rows)
    _common.write_csv(args.out, "metrics.csv", table)
    task_names = list(dict.fromkeys(table["task"]))

    # Fig. 2: error norms
    fig, axes = plt.subplots(2, len(task_names), figsize=(11, 6.5), squeeze=False)
    for j, task in enumerate(task_names):
        for i, (kind, label) in enumerate(
            (("pos_err", "‖p_d − p‖ [m]"), ("rot_err", "rotation error θ_e [rad]"))
        ):
            curves = {CONTROLLERS[c]: getattr(runs[task, c], kind) for c in CONTROLLERS}
            colors = {CONTROLLERS[c]: COLORS[c] for c in CONTROLLERS}
            plotting.plot_error_norms(
                axes[i, j],
                runs[task, "proportional"].t,
                curves,
                ylabel=label,
                colors=colors,
                title=f"{task}: {'position' if i == 0 else 'orientation'} error",
            )
    fig.suptitle("Twist control validation: pose error convergence, k_r = k_t = 1 (Fig. 2)")
    files = [plotting.savefig(fig, args.out / "errors.png")]

    # Fig. 3: 3-D paths
    fig = plt.figure(figsize=(11, 5))
    for j, task in enumerate(task_names):
        ax = fig.add_subplot(1, len(task_names), j + 1, projection="3d")
        paths = {CONTROLLERS[c]: runs[task, c].p for c in CONTROLLERS}
        refs = {
            f"{CONTROLLERS['proportional']} reference: screw arc": runs[task, "screw"],
            f"{CONTROLLERS['decoupled']} reference: straight line": runs[task, "line"],
        }
        colors = {CONTROLLERS[c]: COLORS[c] for c in CONTROLLERS}
        colors.update({k: COLORS[c] for k, c in zip(refs, CONTROLLERS, strict=True)})
        plotting.plot_paths_3d(ax, paths, refs, colors=colors, title=task)
    fig.suptitle("Flange paths and their predicted references (Fig. 3)")
    files.append(plotting.savefig(fig, args.out / "paths.png"))

    # Fig. 4: joint motion
    n = runs[task_names[0], "proportional"].q.shape[-1]
    fig, axes = plt.subplots(
        len(task_names), n, figsize=(2.2 * n, 2.7 * len(task_names)), constrained_layout=True
    )
    axes = np.atleast_2d(axes)
    for j, task in enumerate(task_names):
        plotting.plot_joint_motion(
            axes[j],
            runs[task, "proportional"].t,
            {CONTROLLERS[c]: runs[task, c].q for c in CONTROLLERS},
            colors={CONTROLLERS[c]: COLORS[c] for c in CONTROLLERS},
            xlabel=j == len(task_names) - 1,
            legend=j == 0,
        )
        axes[j, 0].set_ylabel(f"{task}\nq − q(0) [rad]")
    fig.suptitle("Joint motion per joint (Fig. 4)")
    files.append(plotting.savefig(fig, args.out / "joints.png"))

    summary = {"duration_s": duration, "gains": GAINS, "tasks": {}}
    for task in task_names:
        sub = table[table["task"] == task].set_index("controller")
        travel = {
            c: [float(sub.loc[c, f"joint_travel_{i + 1}"]) for i in range(n)] for c in CONTROLLERS
        }
        summary["tasks"][task] = {
            # RMS over the motion only (horizon-free, math.md §7); the plain RMS is over the
            # whole run and shrinks with every second a converged trial sits still
            "proportional_rms_dev_screw_motion_m": float(
                sub.loc["proportional", "rms_dev_screw_motion"]
            ),
            "decoupled_rms_dev_line_motion_m": float(sub.loc["decoupled", "rms_dev_line_motion"]),
            "proportional_rms_dev_screw_m": float(sub.loc["proportional", "rms_dev_screw"]),
            "proportional_max_dev_screw_m": float(sub.loc["proportional", "max_dev_screw"]),
            "decoupled_rms_dev_line_m": float(sub.loc["decoupled", "rms_dev_line"]),
            "decoupled_max_dev_line_m": float(sub.loc["decoupled", "max_dev_line"]),
            "proportional_rms_dev_line_m": float(sub.loc["proportional", "rms_dev_line"]),
            "proportional_max_dev_line_m": float(sub.loc["proportional", "max_dev_line"]),
            "decoupled_max_dev_screw_m": float(sub.loc["decoupled", "max_dev_screw"]),
            "damping_1e-6": {
                "proportional_max_dev_screw_m": float(
                    sub.loc["proportional", "max_dev_screw_z1e-6"]
                ),
                "decoupled_max_dev_line_m": float(sub.loc["decoupled", "max_dev_line_z1e-6"]),
            },
            "t_converge_s": {c: float(sub.loc[c, "t_converge"]) for c in CONTROLLERS},
            "converged": {c: bool(sub.loc[c, "converged"]) for c in CONTROLLERS},
            "joint_travel_rad": travel,
            "joints_moved_over_0.01rad": {
                c: [i + 1 for i, v in enumerate(travel[c]) if v > 0.01] for c in CONTROLLERS
            },
        }
    files.append(_common.write_json(args.out, "summary.json", summary))
    return {"files": files, "summary": summary, "table": table}


if __name__ == "__main__":
    main()
