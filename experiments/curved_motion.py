"""Curved motion without final rotation (paper section 4.4.3, Figs. 8–12).

The task is a pure translation of the flange (start: the ready pose; goal: the same orientation,
``DELTA`` away in the horizontal plane). A screw controller sent straight to the goal moves on the
straight line; intermediate goals (``dqjax.goals``) bend the path:

- rotation-start and rotation-end (4.4.3.1, Figs. 8–9): an extra rotation ``R_add`` of π/2 about
  the default axis n ⊥ (p_d − p_0) (vertical here), at the start or at the end; unbounded
  proportional law, gain 1.0 (as in the paper's text);
- smooth transition (4.4.3.2, Figs. 11–12) with maximum tilt π/8 and π/4: bounded law (33/34),
  gain 5.0 (the captions; the text says 1.0) with bounds 0.1 rad/s and 0.1 m/s. Its middle
  segment should be the arc of math.md §8 (``dqjax.goals.arc_in_space``): radius d/(2 sin θ),
  bulge (d/2) tan(θ/2).

Goals switch when ‖2 ln q̂_e‖ < 1e-2. Paths are drawn in the plane of the motion (along u =
(p_d − p_0)/d and across, towards n × u). Written to ``--out``: ``rotation_start_end.png`` (Figs.
8–9), ``smooth_transition.png`` (Figs. 11–12), ``metrics.csv``, ``summary.json`` (measured and
predicted bulge, deviation from the predicted arc).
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

NAME = "curved_motion"
DELTA = (0.0, 0.3, 0.0)  # m: the translation of the task (base frame)
R_ADD = np.pi / 2  # rad: the extra rotation of rotation-start / rotation-end
TILTS = {"π/8": np.pi / 8, "π/4": np.pi / 4}
UNBOUNDED = ("proportional", {"k_r": 1.0, "k_t": 1.0})
BOUNDED = ("bounded", {"k_r": 5.0, "k_t": 5.0, "theta_mu": 0.1, "d_mu": 0.1})


def plane_coords(p, p0, u, y):
    """Coordinates of points ``p (..., 3)`` in the motion plane: (along u, across y) [m]."""
    rel = np.asarray(p) - np.asarray(p0)
    return rel @ np.asarray(u), rel @ np.asarray(y)


def arc_deviation(p, centre, radius, n):
    """Distance of points ``p (T, 3)`` from the circle (centre, radius, normal n) [m]."""
    rel = np.asarray(p) - np.asarray(centre)
    normal = rel @ np.asarray(n)
    inplane = rel - normal[:, None] * np.asarray(n)
    return np.hypot(np.linalg.norm(inplane, axis=1) - float(radius), normal)


def main(argv=None) -> dict:
    args = _common.parse_args(NAME, argv, __doc__.splitlines()[0])
    _common.enable_x64()
    import jax.numpy as jnp

    from dqjax import dq, goals, trials
    from dqjax.kinematics import forward_kinematics, panda

    chain = panda()
    q0 = jnp.asarray(trials.READY, jnp.float64)
    pose0 = forward_kinematics(chain, q0)
    p0 = dq.translation(pose0)
    p_d = p0 + jnp.asarray(DELTA, jnp.float64)
    goal = dq.from_translation_rotation(p_d, dq.rotation(pose0))
    d = float(jnp.linalg.norm(p_d - p0))
    u = np.asarray((p_d - p0) / d)
    n_axis = np.asarray(goals.default_axis(p0, p_d))
    y_dir = np.cross(n_axis, u)

    quick = args.quick
    dur_ub = 2.0 if quick else 16.0
    dur_b = 2.0 if quick else 45.0
    samples = 97 if quick else 800

    # --quick: gain 5 instead of 1, so that the 2 s run gets past the first goal (no recompile)
    unbounded = (UNBOUNDED[0], {"k_r": 5.0, "k_t": 5.0}) if quick else UNBOUNDED
    k_ub = unbounded[1]["k_r"]
    recs = {}
    recs["direct (no intermediate goal)"] = _common.record(
        chain, *unbounded, q0, goal, duration=dur_ub, samples=samples
    )
    for label, fn in (
        ("rotation-start", goals.rotation_start),
        ("rotation-end", goals.rotation_end),
    ):
        seq = fn(pose0, goal, R_ADD)
        recs[label] = _common.record(chain, *unbounded, q0, seq, duration=dur_ub, samples=samples)
    # both tilts in one batch: q0 (2, 7), goal sequences (2, 3, 8)
    tilts = jnp.asarray(list(TILTS.values()), jnp.float64)
    seqs = goals.smooth_transition(
        jnp.broadcast_to(pose0, (2, 8)), jnp.broadcast_to(p_d, (2, 3)), tilts
    )
    rec_b = _common.record(
        chain, *BOUNDED, jnp.broadcast_to(q0, (2, 7)), seqs, duration=dur_b, samples=samples
    )

    rows = []
    for label, rec in recs.items():
        m = _common.scalar_metrics(rec.metrics)
        along, across = plane_coords(rec.p, p0, u, y_dir)
        rows.append(
            {
                "run": label,
                "controller": unbounded[0],
                **unbounded[1],
                "max_across_m": float(np.max(np.abs(across))),
                "max_rot_err_rad": float(np.max(rec.rot_err)),
                **m,
            }
        )
    arcs = {}
    for i, (tname, tilt) in enumerate(TILTS.items()):
        label = f"smooth transition, tilt {tname}"
        m = _common.scalar_metrics(rec_b.metrics, i)
        centre, radius, n_vec, _ = goals.arc_in_space(p0, p_d, tilt)
        _, _, bulge = goals.arc_geometry(d, tilt)
        p = rec_b.p[i]
        along, across = plane_coords(p, p0, u, y_dir)
        # the middle segment: where the flange is between the start and the goal along u
        mid = (along > 0.05 * d) & (along < 0.95 * d)
        dev_arc = arc_deviation(p[mid], centre, radius, n_vec) if mid.any() else np.array([np.nan])
        arcs[label] = (np.asarray(centre), float(radius), float(bulge))
        rows.append(
            {
                "run": label,
                "controller": BOUNDED[0],
                **BOUNDED[1],
                "tilt_rad": float(tilt),
                "bulge_predicted_m": float(bulge),
                "max_across_m": float(np.max(across)),
                "max_dev_from_arc_m": float(np.max(dev_arc)),
                "rms_dev_from_arc_m": float(np.sqrt(np.mean(dev_arc**2))),
                "max_rot_err_rad": float(np.max(rec_b.rot_err[i])),
                **m,
            }
        )
    table = pd.DataFrame(rows)
    _common.write_csv(args.out, "metrics.csv", table)

    # Figs. 8-9: rotation at the start / end
    colors = {
        "direct (no intermediate goal)": "0.4",
        "rotation-start": "tab:blue",
        "rotation-end": "tab:orange",
    }
    fig, (ax_p, ax_e) = plt.subplots(1, 2, figsize=(12, 4.5))
    for label, rec in recs.items():
        along, across = plane_coords(rec.p, p0, u, y_dir)
        ax_p.plot(along, across, color=colors[label], label=label)
    ax_p.plot([0, d], [0, 0], "k--", lw=1, label="straight line")
    ax_p.plot([0, d], [0, 0], "ko", ms=4)
    ax_p.set_aspect("equal", adjustable="datalim")
    ax_p.set_xlabel("along p_d − p_0 [m]")
    ax_p.set_ylabel("across, towards n × u [m]")
    ax_p.set_title(f"Flange path in the plane of motion, proportional law k = {k_ub:g} (Fig. 8)")
    ax_p.grid(alpha=0.3)
    ax_p.legend(fontsize=8)
    plotting.plot_error_norms(
        ax_e,
        recs["rotation-start"].t,
        {k: r.error_norm for k, r in recs.items()},
        colors=colors,
        log=True,
        ylabel="‖2 ln q̂_e‖ to the final goal (rad, m)",
        title="Error-screw norm (Fig. 9)",
    )
    files = [plotting.savefig(fig, args.out / "rotation_start_end.png")]

    # Figs. 11-12: smooth transition
    fig, (ax_p, ax_e) = plt.subplots(1, 2, figsize=(12, 4.5))
    curves = {}
    for i, (label, (centre, radius, bulge)) in enumerate(arcs.items()):
        color = f"C{i}"
        along, across = plane_coords(rec_b.p[i], p0, u, y_dir)
        ax_p.plot(along, across, color=color, lw=2, label=label)
        c_al, c_ac = plane_coords(centre[None], p0, u, y_dir)
        phi = np.linspace(0, 2 * np.pi, 400)
        xs, ys = c_al[0] + radius * np.cos(phi), c_ac[0] + radius * np.sin(phi)
        keep = (ys >= -1e-9) & (xs >= 0) & (xs <= d)
        order = np.argsort(xs[keep])
        ax_p.plot(
            xs[keep][order],
            ys[keep][order],
            "--",
            color=color,
            lw=1.2,
            label=f"predicted arc (bulge {bulge * 1e3:.1f} mm)",
        )
        curves[label] = rec_b.error_norm[i]
    ax_p.plot([0, d], [0, 0], "k:", lw=1, label="straight line")
    ax_p.set_aspect("equal", adjustable="datalim")
    ax_p.set_xlabel("along p_d − p_0 [m]")
    ax_p.set_ylabel("across, towards n × u [m]")
    ax_p.set_title("Smooth transition, bounded law k = 5, bounds 0.1 (Fig. 11)")
    ax_p.grid(alpha=0.3)
    ax_p.legend(fontsize=8)
    plotting.plot_error_norms(
        ax_e,
        rec_b.t,
        curves,
        log=True,
        ylabel="‖2 ln q̂_e‖ to the final goal (rad, m)",
        title="Error-screw norm (Fig. 12)",
    )
    files.append(plotting.savefig(fig, args.out / "smooth_transition.png"))

    summary = {
        "translation_m": list(DELTA),
        "R_add_rad": R_ADD,
        "durations_s": {"unbounded": dur_ub, "bounded": dur_b},
        "runs": table.set_index("run").to_dict(orient="index"),
    }
    files.append(_common.write_json(args.out, "summary.json", summary))
    return {"files": files, "summary": summary, "table": table}


if __name__ == "__main__":
    main()
