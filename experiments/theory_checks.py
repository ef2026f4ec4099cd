"""Theory checks: the paper's closed forms against the runs (issue "Statistics a reviewer would
accept", item 5).

Seven checks, each written as a figure and a number (``summary.json``, ``*.csv``):

1. **Controller 1 (eq. 46) against its closed form.** ``ξ̂_e = −λ̂ (ℓ_e + ε m_e)`` with
   ``λ_r = k sin θ_e``, ``λ_t = k d_e cos²(θ_e/2)`` keeps the error screw axis (math.md §4), so
   with perfect twist tracking ``θ̇ = −k sin θ`` and ``ḋ = −k d cos²(θ/2)``. Dividing,
   ``d(ln d)/dθ = cos²(θ/2)/sin θ = cos²(θ/2)/(2 sin(θ/2) cos(θ/2)) = ½ cot(θ/2)``, whose
   integral is ``ln d = ln sin(θ/2) + C``: ``d_e = d_0 sin(θ_e/2)/sin(θ_0/2)`` all along the run.
   In time: ``u = tan(θ/2)`` obeys ``u̇ = ½ sec²(θ/2) θ̇ = −k u``, so
   ``θ_e(t) = 2 atan(tan(θ_0/2) e^{−kt})``. (The proportional law keeps ``d/θ`` constant, so
   Controller 1 leaves the screw path although its error axis stays put.) Ideal plant, damping
   z = 1e-7, float64; the largest ``|d_e − d_0 sin(θ_e/2)/sin(θ_0/2)|`` is reported.
2. **Bulge of the rotation-start / rotation-end paths (math.md §8, section 4.4.3.1).** For a pure
   translation D (no rotation between start and goal) and an added rotation α about n ⊥ D, the
   leg between the two goals is the displacement (p_0, R_add R_0) → (p_d, R_0) (rotation-start)
   or (p_0, R_0) → (p_d, R_add R_0) (rotation-end): a rotation by ∓α about an axis parallel to n
   with translation D ⊥ n. Its screw has no translation along the axis (``d = D·n = 0``), so the
   screw path is a circular arc of angle α in the plane ⊥ n through p_0 and p_d: a chord D of a
   circle of radius ``r = D/(2 sin(α/2))``, whose sagitta is
   ``r (1 − cos(α/2)) = (D/2)(1 − cos(α/2))/sin(α/2) = (D/2) tan(α/4)`` (0 < α < π; the other
   leg is a rotation in place). So the issue's ``(D/2) tan(α/4)`` is right. The smooth
   transition's middle leg is the same construction with the rotation 2θ: bulge
   ``(d/2) tan(θ/2)`` (math.md §8). Measured: the rollout's ``max_dev_line`` (the largest distance
   of the flange from the chord start → goal, at every step), proportional law k = 1 (written as
   the bounded law with bounds 10⁶, which never saturate: the same law), ideal plant, z = 1e-7,
   goals switched at ‖2 ln q̂_e‖ < 1e-4.
3. **A goal without rotation, both laws.** With θ_e = 0 the proportional law's twist is
   ``ω = 0``, ``ṗ = v_O = k (p_d − p)``, the decoupled law's exactly the same: both paths are the
   straight line. Reported: the largest distance between the two recorded paths (same dt, same
   samples) and each one's ``max_dev_line``, at z = 1e-7 and at the paper's z = 1e-3. (The
   proportional runs of checks 3 and 6 ride in the goal-sequence batch of checks 2/4 as the
   bounded law with bounds 1e6 on the lag plant with τ = 0 — the same arithmetic as the
   proportional law on the ideal plant — so that no program compiles for them.)
4. **Figs. 11/12 at both gains named by the paper** (the text's 1.0 and the captions' 5.0):
   the smooth transition (bounded law, bounds 0.1) at k = 1 and 5, ideal plant and 20 ms lag,
   paper damping z = 1e-3; bulge and largest distance from the predicted arc (as
   ``curved_motion.py``).
5. **Eq. (40) as printed against the corrected law.** The decoupled law with the orientation
   error printed in the paper, ``θ_e = 2 ln(q_d* ∘ q)`` used as a base-frame ω (a
   :class:`dqjax.controllers.Controller` built here, :data:`DECOUPLED_FAMILY`, whose gain
   ``k_p`` weighs the printed error and ``k_r`` the corrected one, so that one compiled rollout
   runs both), against the corrected base-frame error ``2 ln(r_d ∘ r*)`` of math.md §5 (the
   shipped ``"decoupled"``; the full run checks that the family's corrected member has the
   shipped law's paths); rotation error over time on a few goals. Near the goal the printed
   error is the *negative* of the needed rotation (``r_d* ∘ r`` is the current orientation
   relative to the desired one), so it drives the error
   away from 0, towards π.
6. **Joint travel over random goals**: the proportional and the decoupled laws' total joint
   travel over random screw goals (ideal plant, k = 1, z = 1e-3), median and quartiles of each
   and of the per-trial difference, beside Task 1 (twist validation).
7. **Deviation stratified by axis distance, |pitch| and θ_0**: random screw goals with
   ``axis_distance = (0, 0.6)`` m (:func:`dqjax.trials.screw_goals`), ``dqjax.evaluate`` (ideal
   plant, k = 1, z = 1e-3 and 1e-7), converged trials: the proportional law's ``max_dev_screw``
   and the decoupled law's ``max_dev_line``, each one's deviation from the other reference, and
   the ``screw_bulge``, binned (equal-count bins) by each descriptor.

Written to ``--out``: ``controller1_closed_form.png``, ``bulge_closed_form.png``,
``translation_both_laws.png``, ``smooth_transition_gains.png``, ``eq40_printed.png``,
``random_goals.png`` (items 6 and 7), ``summary.json`` (every number), ``bulge.csv``,
``smooth_transition_gains.csv``, ``random_goals.csv`` (the evaluate table), ``strata.csv``.
``--quick``: 2 s recorded runs; checks 6-7 on a dozen random-configuration goals (no IK check
to compile; 8 s each).
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from dqjax import dq, plotting, quat  # noqa: E402
from dqjax.controllers import Controller  # noqa: E402
from experiments import _common  # noqa: E402
from experiments.curved_motion import arc_deviation, plane_coords  # noqa: E402

NAME = "theory_checks"
DPI = 80  # small PNGs (docs/figures)
LOW_Z = 1e-7  # damping that does not bend the path (math.md §6)
PAPER_Z = 1e-3  # the paper's damping
TAU = 0.02  # s, the lag plant
DELTA = (0.0, 0.3, 0.0)  # m, the pure translation of checks 2 and 4 (as curved_motion.py)
NO_BOUND = 1e6  # bounds that never saturate: the bounded law is then the proportional law


def _decoupled_family(gains, pose, goal):
    """The decoupled law (40) with either orientation error: ``ω = k_r 2 ln(r_d ∘ r*) +
    k_p 2 ln(r_d* ∘ r)``, ``ṗ = k_t (p_d − p)``; returns ``(ω, ṗ)`` for the geometric Jacobian.

    ``k_p = 0`` is the corrected law of math.md §5 (the shipped ``"decoupled"``; the full run checks
    that the paths agree); ``k_r = 0, k_p = k`` the error as printed, ``θ_e = 2 ln(q_d* ∘ q)``,
    taken as a base-frame ω. One law for both, so one compiled rollout serves both."""
    import jax.numpy as jnp

    pose, goal = jnp.asarray(pose), jnp.asarray(goal)
    k_r, k_p, k_t = (jnp.asarray(gains[n], pose.dtype)[..., None] for n in ("k_r", "k_p", "k_t"))
    r, r_d = pose[..., :4], goal[..., :4]
    corrected = quat.log(quat.multiply(r_d, quat.conjugate(r)))
    printed = quat.log(quat.multiply(quat.conjugate(r_d), r))
    v = dq.translation(goal) - dq.translation(pose)
    return jnp.concatenate([k_r * corrected + k_p * printed, k_t * v], axis=-1)


DECOUPLED_FAMILY = Controller(
    name="decoupled_printed_or_corrected",
    law=_decoupled_family,
    jacobian="geometric",
    default_gains={"k_r": 1.0, "k_p": 0.0, "k_t": 1.0},
    gain_names=("k_r", "k_p", "k_t"),
    equation="40 (as printed: k_p; corrected: k_r)",
    doc="decoupled, orientation error 2 ln(r_d ∘ r*) (k_r) or 2 ln(q_d* ∘ q) (k_p) as base-frame ω",
)
CORRECTED = {"k_r": 1.0, "k_p": 0.0, "k_t": 1.0}
PRINTED = {"k_r": 0.0, "k_p": 1.0, "k_t": 1.0}


def _quartiles(x) -> dict[str, float]:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if not x.size:
        return {"median": float("nan"), "q25": float("nan"), "q75": float("nan"), "n": 0}
    q25, med, q75 = np.quantile(x, [0.25, 0.5, 0.75])
    return {"median": float(med), "q25": float(q25), "q75": float(q75), "n": int(x.size)}


def _pad(arrays, size):
    """Repeat the last row of each array up to ``size`` rows (one compiled batch shape)."""
    import jax.numpy as jnp

    out = []
    for a in arrays:
        a = jnp.asarray(a)
        extra = size - a.shape[0]
        out.append(jnp.concatenate([a, jnp.repeat(a[-1:], extra, axis=0)]) if extra > 0 else a)
    return out


def _screw_series(pose, goal):
    """θ_e(t), d_e(t) of recorded poses ``(B, T, 8)`` to goals ``(B, 8)``."""
    import jax.numpy as jnp

    sp = dq.screw_parameters(dq.error(jnp.asarray(goal)[:, None, :], jnp.asarray(pose)))
    return np.asarray(sp.theta), np.asarray(sp.d)


def random_trials(chain, n, seed, **ranges):
    import jax
    import jax.numpy as jnp

    from dqjax import trials

    return trials.screw_goals(chain, jax.random.PRNGKey(seed), n, dtype=jnp.float64, **ranges)


def check_random_goals(chain, args, steps):
    """Items 6 and 7: ``dqjax.evaluate`` of both laws on random screw goals."""
    import jax
    import jax.numpy as jnp

    from dqjax import evaluate, trials

    n = 12 if args.quick else args.trials
    if args.quick:  # random-configuration goals: no IK check to compile (a smoke test)
        sets: dict = {"random configurations (quick)": None}
    else:  # the range, and the sweep's sampler (axis within 0.1 m of the flange)
        sets = {
            "axis distance 0-0.6 m": {"axis_distance": (0.0, 0.6)},
            "axis within 0.1 m (sweep sampler)": {"axis_offset": 0.1},
        }
    tables, trial_sets = [], {}
    for i, (label, ranges) in enumerate(sets.items()):
        if ranges is None:
            key = jax.random.PRNGKey(args.seed)
            tr = trials.configuration_goals(chain, key, n, dtype=jnp.float64)
        else:
            tr = random_trials(chain, n, args.seed + i, **ranges)
        trial_sets[label] = tr
        for z in (PAPER_Z, LOW_Z) if i == 0 else (PAPER_Z,):
            res = evaluate(
                chain,
                tr,
                controllers=("proportional", "decoupled"),
                gains={"k_r": 1.0, "k_t": 1.0},
                plant="ideal",
                steps=steps,
                damping=z,
                chunk_size=n,
                seed=args.seed + i,
                summary=False,
            )
            tables.append(res.table.assign(goal_set=label))
    return pd.concat(tables, ignore_index=True), trial_sets


def _joint_travel(table, label):
    sub = table[(table["goal_set"] == label) & (table["damping"] == PAPER_Z)]
    wide = sub.pivot(index="trial", columns="controller", values="joint_travel")
    ok = sub.groupby("trial")["failure"].apply(lambda f: bool((f == "none").all()))
    wide = wide[ok.reindex(wide.index).to_numpy(bool)]
    diff = wide["decoupled"] - wide["proportional"]
    return wide, {
        "proportional_rad": _quartiles(wide["proportional"]),
        "decoupled_rad": _quartiles(wide["decoupled"]),
        "difference_decoupled_minus_proportional_rad": _quartiles(diff),
        "share_decoupled_more": float(np.mean(diff > 0)) if len(diff) else float("nan"),
        "n_both_converged": int(len(wide)),
        "n_trials": int(sub["trial"].nunique()),
    }


STRATA = {
    "axis_distance": "axis distance [m]",
    "abs_pitch": "|pitch| = |d_0/θ_0| [m/rad]",
    "theta_0": "θ_0 [rad]",
}
SERIES = {  # (controller, metric): label
    ("proportional", "max_dev_screw"): "proportional: from its screw path",
    ("decoupled", "max_dev_line"): "decoupled: from its straight line",
    ("proportional", "max_dev_line"): "proportional: from the line",
    ("decoupled", "max_dev_screw"): "decoupled: from the screw path",
}


def strata(table, n_bins):
    """Medians and quartiles of the deviations in equal-count bins of each descriptor."""
    rows = []
    sub = table[(table["failure"] == "none")].copy()
    sub["abs_pitch"] = sub["pitch"].abs()
    for z, zsub in sub.groupby("damping"):
        for desc in STRATA:
            base = zsub[zsub["controller"] == "proportional"]
            edges = np.unique(np.quantile(base[desc].dropna(), np.linspace(0, 1, n_bins + 1)))
            if len(edges) < 2:
                continue
            for b in range(len(edges) - 1):
                lo, hi = edges[b], edges[b + 1]
                inside = (zsub[desc] >= lo) & ((zsub[desc] < hi) | (b == len(edges) - 2))
                row = {"damping": z, "descriptor": desc, "bin_lo": lo, "bin_hi": hi}
                bins = zsub[inside]
                row["centre"] = float(np.median(bins[desc])) if len(bins) else np.nan
                for (ctrl, metric), _ in SERIES.items():
                    vals = bins.loc[bins["controller"] == ctrl, metric]
                    q = _quartiles(vals)
                    row.update({f"{ctrl}_{metric}_{k}": v for k, v in q.items()})
                bulge = bins.loc[bins["controller"] == "proportional", "screw_bulge"]
                row.update({f"screw_bulge_{k}": v for k, v in _quartiles(bulge).items()})
                rows.append(row)
    return pd.DataFrame(rows)


def main(argv=None) -> dict:
    def extra(p):
        p.add_argument("--seed", type=int, default=11)
        p.add_argument("--trials", type=int, default=300, help="random goals of checks 6-7")

    args = _common.parse_args(NAME, argv, __doc__.splitlines()[0], extra=extra)
    _common.enable_x64()
    import jax.numpy as jnp

    from dqjax import goals, metrics, trials
    from dqjax.kinematics import forward_kinematics, panda

    chain = panda()
    quick = args.quick
    # every recorded run: one horizon and sampling (the laws' paths are compared sample by sample)
    dur = 2.0 if quick else 60.0
    samples = 97 if quick else 1200
    out = args.out
    summary: dict = {"seed": args.seed, "quick": quick}
    files = []

    # ---- 6/7 first: random goals (their converged trials also give the goals of 1 and 5)
    steps = int(round(8.0 / _common.DT))  # evaluate: cheap next to its compile, also quick
    table, trial_sets = check_random_goals(chain, args, steps)
    _common.write_csv(out, "random_goals.csv", table)
    main_set = next(iter(trial_sets))
    tr = trial_sets[main_set]
    ok = table[
        (table["goal_set"] == main_set)
        & (table["damping"] == PAPER_Z)
        & (table["controller"] == "proportional")
    ].set_index("trial")
    conv = ok.index[ok["failure"] == "none"].to_numpy()
    pool = conv if len(conv) >= 4 else ok.index.to_numpy()

    # ---- 1: Controller 1 closed form. Goals: the converged random goals with the largest |d_0|
    n1 = 2 if quick else 4
    pick1 = ok.loc[pool].sort_values("d_0", key=np.abs, ascending=False).index[:n1].to_numpy()
    q0_1 = jnp.asarray(tr.q0)[pick1]
    goal_1 = jnp.asarray(tr.goal)[pick1]
    k1 = 1.0
    rec1 = {
        z: _common.record(
            chain, "sjoberg", {"k": k1}, q0_1, goal_1, duration=dur, samples=samples, damping=z
        )
        for z in (LOW_Z, PAPER_Z)
    }
    c1 = {}
    fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(10, 3.8))
    for z, rec in rec1.items():
        theta, d = _screw_series(rec.pose, goal_1)
        th0, d0 = theta[:, :1], d[:, :1]
        d_cf = d0 * np.sin(theta / 2) / np.sin(th0 / 2)
        th_cf = 2 * np.arctan(np.tan(th0 / 2) * np.exp(-k1 * rec.t[None]))
        dev_d = np.max(np.abs(d - d_cf), axis=1)
        c1[f"z={z:g}"] = {
            "theta_0_rad": th0[:, 0],
            "d_0_m": d0[:, 0],
            "max_abs_d_minus_closed_form_m": dev_d,
            "max_rel_d_minus_closed_form": dev_d / np.abs(d0[:, 0]),
            "max_abs_theta_minus_closed_form_rad": np.max(np.abs(theta - th_cf), axis=1),
            "max_dev_screw_m": rec.metrics["max_dev_screw"],
        }
        if z != LOW_Z:
            continue
        for i in range(len(pick1)):
            color = f"C{i}"
            ax_a.plot(theta[i], d[i] * 1e3, ".", ms=3, color=color)
            grid = np.linspace(0, th0[i, 0], 100)
            ax_a.plot(
                grid,
                d0[i, 0] * np.sin(grid / 2) / np.sin(th0[i, 0] / 2) * 1e3,
                "-",
                color=color,
                lw=1,
                label=f"θ_0 = {th0[i, 0]:.2f}, d_0 = {d0[i, 0] * 1e3:.0f} mm",
            )
            ax_b.plot(rec.t, theta[i], ".", ms=3, color=color)
            ax_b.plot(rec.t, th_cf[i], "-", color=color, lw=1)
    ax_a.set_xlabel("θ_e [rad]")
    ax_a.set_ylabel("d_e [mm]")
    ax_a.set_title("d_e against θ_e: recorded (dots), d_0 sin(θ/2)/sin(θ_0/2) (lines)", fontsize=8)
    ax_a.legend(fontsize=7)
    ax_a.grid(alpha=0.3)
    ax_b.set_xlabel("time [s]")
    ax_b.set_ylabel("θ_e [rad]")
    ax_b.set_title("θ_e(t): recorded, 2 atan(tan(θ_0/2) e^{−kt})", fontsize=8)
    ax_b.grid(alpha=0.3)
    fig.suptitle(f"Controller 1 (46), k = {k1:g}, ideal plant, z = {LOW_Z:g}", fontsize=9)
    files.append(plotting.savefig(fig, out / "controller1_closed_form.png", dpi=DPI))
    summary["1_controller1"] = c1

    # ---- 2 + 4: goal sequences, one compiled batch (bounded law on the lag plant, τ per trial)
    q_r = jnp.asarray(trials.READY, jnp.float64)
    pose_r = forward_kinematics(chain, q_r)
    p0 = dq.translation(pose_r)
    p_d = p0 + jnp.asarray(DELTA, jnp.float64)
    goal_t = dq.from_translation_rotation(p_d, dq.rotation(pose_r))
    D = float(jnp.linalg.norm(p_d - p0))
    # single goals: pure translations from the ready pose (3), Task 1 (6), rotations (5: the
    # converged random goals with the largest θ_0)
    deltas = [(0.0, 0.3, 0.0), (0.15, -0.15, -0.1), (-0.1, 0.0, 0.2)][: 2 if quick else 3]
    r0 = dq.rotation(pose_r)
    goals_t = jnp.stack([dq.from_translation_rotation(p0 + jnp.asarray(dl), r0) for dl in deltas])
    nt = len(deltas)
    task = trials.task1(chain, dtype=jnp.float64)
    q_task, goal_task = jnp.asarray(task.q0).reshape(1, 7), jnp.asarray(task.goal).reshape(1, 8)
    q_single = jnp.concatenate([jnp.broadcast_to(q_r, (nt, 7)), q_task])  # 3 and Task 1
    g_single = jnp.concatenate([goals_t, goal_task])
    ns = nt + 1
    # the proportional law on these: in the goal-sequence batch below (goal repeated 3 times,
    # bounds 1e6, τ = 0: the same law on the ideal plant), so that no program compiles for it
    alphas = (
        [np.pi / 4, np.pi / 2]
        if quick
        else [np.pi / 8, np.pi / 4, 3 * np.pi / 8, np.pi / 2, 3 * np.pi / 4]
    )
    tilts2 = [np.pi / 8, np.pi / 4] if quick else [np.pi / 16, np.pi / 8, np.pi / 4, 3 * np.pi / 8]
    rows2, seqs2 = [], []
    for a in alphas:
        for kind, fn in (
            ("rotation-start", goals.rotation_start),
            ("rotation-end", goals.rotation_end),
        ):
            s = fn(pose_r, goal_t, a)
            seqs2.append(jnp.concatenate([s, s[-1:]]))  # 3 goals: the last one repeated
            rows2.append({"strategy": kind, "angle_rad": a, "predicted_m": D / 2 * np.tan(a / 4)})
    for th in tilts2:
        seqs2.append(goals.smooth_transition(pose_r, p_d, th))
        rows2.append(
            {
                "strategy": "smooth transition",
                "angle_rad": th,
                "predicted_m": D / 2 * np.tan(th / 2),
            }
        )
    tilts4 = [np.pi / 4] if quick else [np.pi / 8, np.pi / 4]
    rows4, seqs4 = [], []
    for th in tilts4:
        for k in (1.0, 5.0):
            for plant, tau in (("ideal", 0.0), ("lag", TAU)):
                seqs4.append(goals.smooth_transition(pose_r, p_d, th))
                rows4.append({"tilt_rad": th, "k": k, "plant": plant, "tau_s": tau})
    B = max(len(seqs2), len(seqs4)) + ns
    single_seqs = jnp.repeat(g_single[:, None, :], 3, axis=1)

    def run_seq(seqs, gains, taus, z, goal_tol):
        """The rows ``seqs`` (from the ready pose), then the single goals (proportional law)."""
        n = len(seqs)
        q0s = jnp.concatenate([jnp.broadcast_to(q_r, (n, 7)), q_single])
        seq = jnp.concatenate([jnp.stack(seqs), single_seqs])
        lin = [
            np.concatenate([np.asarray(v, float), c * np.ones(ns)])
            for v, c in zip(gains, (1.0, 1.0, NO_BOUND, NO_BOUND), strict=True)
        ]
        tau = np.concatenate([np.asarray(taus, float), np.zeros(ns)])
        q0s, seq, tau, *g = _pad([q0s, seq, tau, *lin], B)
        names = ("k_r", "k_t", "theta_mu", "d_mu")
        rec = _common.record(
            chain,
            "bounded",
            dict(zip(names, g, strict=True)),
            q0s,
            seq,
            duration=dur,
            samples=samples,
            plant="lag",
            plant_options={"tau": tau},
            damping=z,
            goal_tolerance=goal_tol,
        )
        return rec, rec.rows(slice(n, n + ns))

    n2 = len(seqs2)
    one = np.ones(n2)
    rec2, prop_low = run_seq(
        seqs2, [one, one, NO_BOUND * one, NO_BOUND * one], np.zeros(n2), LOW_Z, 1e-4
    )
    bulge = pd.DataFrame(rows2)
    bulge["measured_m"] = rec2.metrics["max_dev_line"][:n2]
    bulge["error_m"] = bulge["measured_m"] - bulge["predicted_m"]
    bulge["final_pos_err_m"] = rec2.metrics["final_pos_err"][:n2]
    bulge["final_rot_err_rad"] = rec2.metrics["final_rot_err"][:n2]
    _common.write_csv(out, "bulge.csv", bulge)
    summary["2_bulge"] = {
        "D_m": D,
        "rows": bulge.to_dict(orient="records"),
        "max_abs_error_m": {
            s: float(g["error_m"].abs().max()) for s, g in bulge.groupby("strategy")
        },
    }
    fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(10, 3.8))
    grid = np.linspace(0.01, 0.8 * np.pi, 200)
    ax_a.plot(grid, D / 2 * np.tan(grid / 4) * 1e3, "k-", lw=1, label="(D/2) tan(α/4)")
    for kind, mk in (("rotation-start", "o"), ("rotation-end", "x")):
        s = bulge[bulge["strategy"] == kind]
        ax_a.plot(s["angle_rad"], s["measured_m"] * 1e3, mk, label=f"{kind}, measured")
    ax_a.set_xlabel("added rotation α [rad]")
    ax_a.set_ylabel("bulge [mm]")
    ax_a.set_title(f"Rotation-start / -end, D = {D:g} m, proportional k = 1", fontsize=8)
    grid = np.linspace(0.01, 0.45 * np.pi, 200)
    ax_b.plot(grid, D / 2 * np.tan(grid / 2) * 1e3, "k-", lw=1, label="(d/2) tan(θ/2)")
    s = bulge[bulge["strategy"] == "smooth transition"]
    ax_b.plot(s["angle_rad"], s["measured_m"] * 1e3, "o", color="C2", label="measured")
    ax_b.set_xlabel("maximum tilt θ [rad]")
    ax_b.set_title("Smooth transition's arc, proportional k = 1", fontsize=8)
    for ax in (ax_a, ax_b):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(
        f"Bulge from the chord against the closed form (ideal plant, z = {LOW_Z:g})", fontsize=9
    )
    files.append(plotting.savefig(fig, out / "bulge_closed_form.png", dpi=DPI))

    n4 = len(seqs4)
    k4 = np.asarray([r["k"] for r in rows4])
    bnd = 0.1 * np.ones(n4)
    rec4, prop_paper = run_seq(
        seqs4, [k4, k4, bnd, bnd], [r["tau_s"] for r in rows4], PAPER_Z, None
    )
    u = np.asarray((p_d - p0) / D)
    n_axis = np.asarray(goals.default_axis(p0, p_d))
    y_dir = np.cross(n_axis, u)
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, r in enumerate(rows4):
        centre, radius, n_vec, _ = goals.arc_in_space(p0, p_d, r["tilt_rad"])
        p = rec4.p[i]
        along, across = plane_coords(p, p0, u, y_dir)
        mid = (along > 0.05 * D) & (along < 0.95 * D)
        dev = arc_deviation(p[mid], centre, radius, n_vec) if mid.any() else np.array([np.nan])
        r.update(
            {
                "bulge_predicted_m": D / 2 * np.tan(r["tilt_rad"] / 2),
                "bulge_measured_m": float(rec4.metrics["max_dev_line"][i]),
                "max_dev_from_arc_m": float(np.max(dev)),
                "rms_dev_from_arc_m": float(np.sqrt(np.mean(dev**2))),
                "converged": bool(rec4.metrics["converged"][i]),
                "t_converge_s": float(rec4.metrics["t_converge"][i]),
            }
        )
        style = "-" if r["plant"] == "ideal" else "--"
        color = f"C{tilts4.index(r['tilt_rad']) * 2 + (r['k'] == 5.0)}"
        ax.plot(
            along,
            across * 1e3,
            style,
            color=color,
            lw=1.2,
            label=f"θ = {r['tilt_rad']:.2f}, k = {r['k']:g}, {r['plant']}",
        )
    for th in tilts4:
        centre, radius, _, _ = goals.arc_in_space(p0, p_d, th)
        c_al, c_ac = plane_coords(np.asarray(centre)[None], p0, u, y_dir)
        phi = np.linspace(0, 2 * np.pi, 600)
        xs, ys = c_al[0] + float(radius) * np.cos(phi), c_ac[0] + float(radius) * np.sin(phi)
        keep = (ys >= 0) & (xs >= 0) & (xs <= D)
        order = np.argsort(xs[keep])
        ax.plot(xs[keep][order], ys[keep][order] * 1e3, "k:", lw=1)
    ax.set_xlabel("along p_d − p_0 [m]")
    ax.set_ylabel("across [mm]")
    ax.set_title(
        "Smooth transition, bounded law (bounds 0.1), k = 1 and 5; dotted: predicted arc",
        fontsize=8,
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6)
    files.append(plotting.savefig(fig, out / "smooth_transition_gains.png", dpi=DPI))
    st = pd.DataFrame(rows4)
    _common.write_csv(out, "smooth_transition_gains.csv", st)
    summary["4_smooth_transition_gains"] = st.to_dict(orient="records")

    # ---- 3 + 5 (+ Task 1): the decoupled law, corrected and as printed, in one batch
    n5 = 2 if quick else 3
    pick5 = ok.loc[pool].sort_values("theta_0", ascending=False).index[:n5].to_numpy()
    q0_5, goal_5 = jnp.asarray(tr.q0)[pick5], jnp.asarray(tr.goal)[pick5]
    q_dec = jnp.concatenate([q_single, q0_5, q0_5])
    g_dec = jnp.concatenate([g_single, goal_5, goal_5])
    fam = {k: np.asarray([CORRECTED[k]] * (ns + n5) + [PRINTED[k]] * n5) for k in CORRECTED}
    rec_fam = {
        z: _common.record(
            chain, DECOUPLED_FAMILY, fam, q_dec, g_dec, duration=dur, samples=samples, damping=z
        )
        for z in (LOW_Z, PAPER_Z)
    }
    rec_p = {LOW_Z: prop_low, PAPER_Z: prop_paper}
    rec_d = {z: r.rows(slice(0, ns + n5)) for z, r in rec_fam.items()}
    rec_pr = rec_fam[LOW_Z].rows(slice(ns + n5, ns + 2 * n5))
    if not quick:  # the corrected member is the shipped "decoupled" law: same paths
        shipped = _common.record(
            chain,
            "decoupled",
            {"k_r": 1.0, "k_t": 1.0},
            q_dec[: ns + n5],
            g_dec[: ns + n5],
            duration=dur,
            samples=samples,
            damping=LOW_Z,
        )
        summary["decoupled_family_vs_shipped_max_path_difference_m"] = float(
            np.max(np.linalg.norm(shipped.p - rec_d[LOW_Z].p, axis=-1))
        )

    c3 = {}
    fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(10, 3.8))
    for z in (LOW_Z, PAPER_Z):
        a, b = rec_p[z], rec_d[z]
        gap = np.linalg.norm(a.p[:nt] - b.p[:nt], axis=-1)
        c3[f"z={z:g}"] = {
            "deltas_m": deltas,
            "max_distance_between_paths_m": np.max(gap, axis=1),
            "proportional_max_dev_line_m": a.metrics["max_dev_line"][:nt],
            "decoupled_max_dev_line_m": b.metrics["max_dev_line"][:nt],
        }
        for i in range(nt):
            ref = metrics.line_reference(a.p[i, 0], np.asarray(dq.translation(goals_t[i])))
            style = "-" if z == LOW_Z else "--"
            ax_a.semilogy(
                a.t,
                np.maximum(np.asarray(metrics.line_deviation(ref, a.p[i])), 1e-12),
                style,
                color=f"C{i}",
                lw=1,
                label=f"goal {i + 1}, z = {z:g}",
            )
            ax_b.semilogy(a.t, np.maximum(gap[i], 1e-18), style, color=f"C{i}", lw=1)
    ax_a.set_xlabel("time [s]")
    ax_a.set_ylabel("proportional law: distance from the line [m]")
    ax_a.set_title("Distance from the straight line (no rotation to do)", fontsize=8)
    ax_a.legend(fontsize=6)
    ax_b.set_xlabel("time [s]")
    ax_b.set_ylabel("‖p_proportional − p_decoupled‖ [m]")
    ax_b.set_title("Distance between the two laws' paths (same dt, same samples)", fontsize=8)
    for ax in (ax_a, ax_b):
        ax.grid(alpha=0.3, which="both")
    fig.suptitle(
        "Pure translation: proportional (31) and decoupled (40), k = 1, ideal plant", fontsize=9
    )
    files.append(plotting.savefig(fig, out / "translation_both_laws.png", dpi=DPI))
    summary["3_translation_both_laws"] = c3

    fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(10, 3.8))
    dec = rec_d[LOW_Z]
    for i in range(n5):
        j = nt + 1 + i
        ax_a.plot(
            rec_pr.t,
            rec_pr.rot_err[i],
            "-",
            color=f"C{i}",
            lw=1.2,
            label=f"goal {i + 1} as printed",
        )
        ax_a.plot(
            dec.t, dec.rot_err[j], "--", color=f"C{i}", lw=1.2, label=f"goal {i + 1} corrected"
        )
        ax_b.semilogy(rec_pr.t, np.maximum(rec_pr.pos_err[i], 1e-9), "-", color=f"C{i}", lw=1.2)
        ax_b.semilogy(dec.t, np.maximum(dec.pos_err[j], 1e-9), "--", color=f"C{i}", lw=1.2)
    ax_a.axhline(np.pi, color="k", lw=0.8, ls=":")
    ax_a.set_xlabel("time [s]")
    ax_a.set_ylabel("rotation error θ_e [rad]")
    ax_a.set_title(
        "Rotation error: 2 ln(q_d* ∘ q) as base-frame ω (solid) vs 2 ln(r_d ∘ r*)", fontsize=8
    )
    ax_a.legend(fontsize=6)
    ax_b.set_xlabel("time [s]")
    ax_b.set_ylabel("position error [m]")
    ax_b.set_title("Position error (the translation part is the same law)", fontsize=8)
    for ax in (ax_a, ax_b):
        ax.grid(alpha=0.3)
    fig.suptitle(
        "Decoupled law (40): orientation error as printed against corrected (math.md §5)",
        fontsize=9,
    )
    files.append(plotting.savefig(fig, out / "eq40_printed.png", dpi=DPI))
    summary["5_eq40"] = {
        "theta_0_rad": dec.rot_err[nt + 1 :, 0],
        "printed_final_rot_err_rad": rec_pr.metrics["final_rot_err"],
        "printed_max_rot_err_rad": np.max(rec_pr.rot_err, axis=1),
        "printed_final_pos_err_m": rec_pr.metrics["final_pos_err"],
        "corrected_final_rot_err_rad": dec.metrics["final_rot_err"][nt + 1 :],
        "corrected_max_dev_line_m": dec.metrics["max_dev_line"][nt + 1 :],
        "printed_joint_limit_hits": rec_pr.metrics["joint_limit_hits"],
    }

    # ---- 6: joint travel; 7: strata
    c6 = {
        "task1_paper_z": {
            "proportional_rad": float(rec_p[PAPER_Z].metrics["joint_travel"][nt]),
            "decoupled_rad": float(rec_d[PAPER_Z].metrics["joint_travel"][nt]),
        }
    }
    wides = {}
    for label in trial_sets:
        wides[label], c6[label] = _joint_travel(table, label)
    summary["6_joint_travel"] = c6
    strat = strata(table[table["goal_set"] == main_set], 3 if quick else 6)
    _common.write_csv(out, "strata.csv", strat)
    summary["7_strata"] = strat.to_dict(orient="records")
    summary["7_n"] = {
        f"z={z:g}": {
            "trials": int(g["trial"].nunique()),
            "converged_both": int(
                (g.groupby("trial")["failure"].apply(lambda f: (f == "none").all())).sum()
            ),
            "failures_proportional": g.loc[g["controller"] == "proportional", "failure"]
            .value_counts()
            .to_dict(),
            "failures_decoupled": g.loc[g["controller"] == "decoupled", "failure"]
            .value_counts()
            .to_dict(),
        }
        for z, g in table[table["goal_set"] == main_set].groupby("damping")
    }

    fig, axes = plt.subplots(1, 4, figsize=(16, 3.8))
    for ax, desc in zip(axes[:3], STRATA, strict=True):
        s = strat[(strat["descriptor"] == desc) & (strat["damping"] == PAPER_Z)]
        for i, ((ctrl, metric), label) in enumerate(SERIES.items()):
            col = f"{ctrl}_{metric}"
            style = "o-" if i < 2 else "s--"
            ax.plot(s["centre"], s[f"{col}_median"] * 1e3, style, color=f"C{i}", ms=4, label=label)
            ax.fill_between(
                s["centre"], s[f"{col}_q25"] * 1e3, s[f"{col}_q75"] * 1e3, color=f"C{i}", alpha=0.15
            )
        ax.plot(s["centre"], s["screw_bulge_median"] * 1e3, "k:", label="screw_bulge")
        s7 = strat[(strat["descriptor"] == desc) & (strat["damping"] == LOW_Z)]
        ax.plot(
            s7["centre"],
            s7["proportional_max_dev_screw_median"] * 1e3,
            "^:",
            color="C0",
            ms=3,
            label=f"proportional, own, z = {LOW_Z:g}",
        )
        ax.set_yscale("log")
        ax.set_xlabel(STRATA[desc])
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("max deviation [mm], median and quartiles")
    axes[0].legend(fontsize=6)
    w = wides[main_set]
    ax = axes[3]
    data = [w["proportional"], w["decoupled"], w["decoupled"] - w["proportional"]]
    if len(w):
        ax.boxplot(data, whis=(5, 95), showfliers=False)
    ax.set_xticks([1, 2, 3], ["proportional", "decoupled", "difference"], fontsize=7)
    ax.set_ylabel("total joint travel [rad]")
    ax.set_title("Joint travel (5-95 % whiskers)", fontsize=8)
    ax.grid(alpha=0.3)
    n_conv = summary["7_n"][f"z={PAPER_Z:g}"]["converged_both"]
    fig.suptitle(
        f"{n_conv} converged random screw goals, axis distance 0-0.6 m, ideal plant, "
        f"k = 1, z = {PAPER_Z:g} (triangles: z = {LOW_Z:g})",
        fontsize=9,
    )
    files.append(plotting.savefig(fig, out / "random_goals.png", dpi=DPI))

    files.append(_common.write_json(out, "summary.json", summary))
    return {"files": files, "summary": summary, "table": table, "strata": strat, "bulge": bulge}


if __name__ == "__main__":
    main()
