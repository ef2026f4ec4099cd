"""Figures of dqjax: sweep distributions and the paper's trajectory plots (matplotlib, Agg).

Every function takes numpy-convertible arrays and an output path or an ``Axes``; none needs JAX.
Conventions: positions in metres (axes labelled), time in seconds, angles in radians; a reference
path is drawn dashed in the colour of the path it belongs to.

Sweep figures (:func:`sweep_figures`) read the results table of ``dqjax.sweep`` (columns
``controller``, ``setting``, ``converged``, ``diverged``, ``t_converge``, ``rms_dev_screw``,
``rms_dev_line``, ``joint_travel``) and its summary (``success_rate``, ``success_lo``,
``success_hi``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

__all__ = [
    "CONTROLLER_COLORS",
    "controller_color",
    "savefig",
    "ecdf",
    "sweep_figures",
    "table_figures",
    "success_rate_figure",
    "plot_error_norms",
    "plot_paths_3d",
    "plot_joint_motion",
    "set_equal_3d",
]

CONTROLLER_COLORS = {
    "proportional": "tab:blue",
    "bounded": "tab:green",
    "bounded_ratio": "tab:olive",
    "bounded_ratio_origin": "tab:brown",
    "sjoberg": "tab:purple",
    "cosine": "tab:orange",
    "decoupled": "tab:red",
    # the baselines (dqjax.controllers.BASELINES)
    "dqr_pose": "tab:gray",
    "dqr_pose_filtered": "tab:pink",
    "sclerp_track": "tab:cyan",
}
_LINESTYLES = ["-", "--", ":", "-."]
DPI = 110
CURVE_POINTS = 2000
"""Most vertices of one step curve (ECDF, Kaplan–Meier) in a figure: a curve of more points is
drawn through that many of them, evenly spaced in rank, so its largest vertical error is
``1/CURVE_POINTS`` of the trials (under a pixel); a million-trial curve drew for seconds."""


def _thin(n: int, points: int = CURVE_POINTS) -> np.ndarray:
    """Indices ``0 … n−1`` of at most ``points`` vertices of a step curve, evenly spaced, with the
    first and the last."""
    if n <= points:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, points).round().astype(np.int64))


def _controller_order(table: pd.DataFrame) -> dict[str, int]:
    """The table's controllers in order of first appearance, numbered (their colour index).
    ``unique`` rather than a Python loop over the column: iterating a million-row string column
    element by element took most of a large sweep's figure time."""
    return {c: i for i, c in enumerate(pd.unique(table["controller"]))}


def controller_color(name: str, index: int = 0) -> str:
    """The colour of a controller in every figure (tab10 for names not in the table)."""
    return CONTROLLER_COLORS.get(name, f"C{index % 10}")


def savefig(fig, path: str | Path, dpi: int = DPI) -> Path:
    """Save ``fig`` as PNG (creating the folder), close it and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return path


def ecdf(ax, values, label: str | None = None, **kwargs):
    """Empirical CDF of the finite ``values`` on ``ax`` (a step line from 0 to the fraction)."""
    x = np.asarray(values, dtype=float)
    n_all = len(x)
    x = np.sort(x[np.isfinite(x)])
    if len(x) == 0 or n_all == 0:
        return None
    y = np.arange(1, len(x) + 1) / n_all
    keep = _thin(len(x))
    x, y = x[keep], y[keep]
    return ax.step(np.r_[x[0], x], np.r_[0.0, y], where="post", label=label, **kwargs)[0]


def _groups(table: pd.DataFrame):
    """(controller, setting, rows) in the table's order, with a line style per setting."""
    out = []
    style_of: dict[str, dict[str, str]] = {}
    for (ctrl, setting), sub in table.groupby(["controller", "setting"], sort=False):
        styles = style_of.setdefault(ctrl, {})
        styles.setdefault(setting, _LINESTYLES[len(styles) % len(_LINESTYLES)])
        out.append((ctrl, setting, sub, styles[setting]))
    return out


def _cdf_figure(table, panels, path, title):
    # a panel whose column the table lacks is drawn from its fallback column if one is given
    # (a table from another evaluator), else left out
    panels = [p for p in panels if p[0] in table.columns] or panels[:1]
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 3.8), squeeze=False)
    groups = _groups(table)
    ctrl_index = _controller_order(table)
    for ax, (column, xlabel, scale, mask_fn, log) in zip(axes[0], panels, strict=True):
        if column not in table.columns:
            ax.text(0.5, 0.5, f"no column {column!r}", ha="center", transform=ax.transAxes)
            continue
        for ctrl, setting, sub, ls in groups:
            values = sub[column].to_numpy(float) * scale
            values = np.where(mask_fn(sub), values, np.nan)
            ecdf(
                ax,
                values,
                label=f"{ctrl} ({setting})" if setting else ctrl,
                color=controller_color(ctrl, ctrl_index[ctrl]),
                linestyle=ls,
            )
        ax.set_xlabel(xlabel)
        ax.set_ylabel("fraction of trials")
        ax.set_ylim(0, 1.02)
        if log:
            ax.set_xscale("log")
        ax.grid(alpha=0.3)
    if axes[0, -1].get_legend_handles_labels()[0]:
        axes[0, -1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    else:
        axes[0, -1].text(
            0.5, 0.5, "no trial reached the tolerance", ha="center", transform=axes[0, -1].transAxes
        )
    fig.suptitle(title)
    return savefig(fig, path)


def _ok(sub):
    conv = sub["converged"].to_numpy(bool)
    div = sub["diverged"].to_numpy(bool) if "diverged" in sub else np.zeros(len(sub), bool)
    return conv & ~div


def _not_diverged(sub):
    return ~sub["diverged"].to_numpy(bool) if "diverged" in sub else np.ones(len(sub), bool)


def survival_figure(table: pd.DataFrame, path: str | Path) -> Path:
    """Kaplan–Meier curves per controller and setting: the fraction of trials not yet converged
    against time (every trial counts: non-converged, invalid and diverged ones are censored at
    the horizon), with the 95 % pointwise band (``dqjax.results.kaplan_meier``)."""
    from dqjax.results import kaplan_meier  # noqa: PLC0415

    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    ctrl_index = _controller_order(table)
    horizon = float((table["steps"] * table["dt"]).max()) if "steps" in table else None
    for ctrl, setting, sub, ls in _groups(table):
        ok = _ok(sub) & (sub["valid"].to_numpy(bool) if "valid" in sub else True)
        t_end = (
            sub["steps"].to_numpy(float) * sub["dt"].to_numpy(float)
            if "steps" in sub
            else np.full(len(sub), float(sub["t_converge"].max()))
        )
        times = np.where(ok, sub["t_converge"].to_numpy(float), t_end)
        t, s, (lo, hi) = kaplan_meier(times, ok)
        keep = _thin(len(t))
        t, s, lo, hi = t[keep], s[keep], lo[keep], hi[keep]
        t = np.concatenate([[0.0], t])
        s, lo, hi = (np.concatenate([[1.0], v]) for v in (s, lo, hi))
        color = controller_color(ctrl, ctrl_index[ctrl])
        label = f"{ctrl} ({setting})" if setting else ctrl
        ax.step(t, s, where="post", color=color, ls=ls, label=label)
        ax.fill_between(t, lo, hi, step="post", color=color, alpha=0.12, lw=0)
    if horizon:
        ax.axvline(horizon, color="0.5", lw=0.8, ls=":")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("fraction not yet converged")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("Survival: trials not yet converged (Kaplan-Meier, all trials)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    return savefig(fig, path)


def sweep_figures(table: pd.DataFrame, summary: pd.DataFrame, folder: str | Path) -> list[Path]:
    """The PNG figures of a sweep in ``folder``; returns their paths.

    ``survival.png`` (Kaplan–Meier: the fraction of all trials not yet converged against time,
    with its 95 % band; non-converged trials censored at the horizon), ``path_deviation.png``
    (CDFs of the largest deviation from the screw path and from the straight line: horizon-free),
    ``joint_travel.png`` (CDF of Σ∫|q̇_i| dt) (:func:`table_figures`, from the table alone) and
    ``success_rate.png`` (share of converged trials with 95 % Wilson intervals, from the summary:
    :func:`success_rate_figure`).
    """
    files = table_figures(table, folder)
    if files:
        files.append(success_rate_figure(summary, Path(folder) / "success_rate.png"))
    return files


def table_figures(table: pd.DataFrame, folder: str | Path) -> list[Path]:
    """The figures of :func:`sweep_figures` drawn from the table alone (survival, path deviation,
    joint travel), so that a sweep can draw them while its summary is computed."""
    folder = Path(folder)
    if len(table) == 0:
        return []
    return [
        survival_figure(table, folder / "survival.png"),
        _cdf_figure(
            table,
            [
                (
                    "max_dev_screw",
                    "largest deviation from the screw path [mm]",
                    1e3,
                    _not_diverged,
                    True,
                ),
                (
                    "max_dev_line",
                    "largest deviation from the straight line [mm]",
                    1e3,
                    _not_diverged,
                    True,
                ),
            ],
            folder / "path_deviation.png",
            "Path deviation from the two reference paths",
        ),
        _cdf_figure(
            table,
            [("joint_travel", "total joint travel Σ∫|q̇ᵢ|dt [rad]", 1.0, _not_diverged, False)],
            folder / "joint_travel.png",
            "Joint motion",
        ),
    ]


def success_rate_figure(summary: pd.DataFrame, path: str | Path) -> Path:
    """``success_rate.png`` of :func:`sweep_figures`: each setting's share of converged trials
    with its 95 % Wilson interval (from ``summary``)."""
    labels = [
        f"{r.controller} ({r.setting})" if getattr(r, "setting", "") else r.controller
        for r in summary.itertuples()
    ]
    fig, ax = plt.subplots(figsize=(7.5, 0.35 * len(labels) + 1.3))
    y = np.arange(len(labels))
    rate = 100 * summary["success_rate"].to_numpy(float)
    err = np.vstack(
        [
            rate - 100 * summary["success_lo"].to_numpy(float),
            100 * summary["success_hi"].to_numpy(float) - rate,
        ]
    )
    order = _controller_order(summary)
    colors = [controller_color(c, order[c]) for c in summary["controller"]]
    ax.barh(y, rate, xerr=err, color=colors, capsize=3, alpha=0.85)
    ax.set_yticks(y, labels, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, 105)
    ax.set_xlabel("converged trials [%] (95 % Wilson interval)")
    ax.set_title(f"Success rate ({int(summary['n_trials'].iloc[0])} trials per setting)")
    ax.grid(axis="x", alpha=0.3)
    return savefig(fig, Path(path))


# --------------------------------------------------------------------------------------------
# Trajectory figures (experiments)


def plot_error_norms(
    ax,
    t,
    curves: Mapping[str, np.ndarray],
    *,
    ylabel: str = "‖2 ln q̂_e‖ (rad, m)",
    colors: Mapping[str, str] | None = None,
    log: bool = False,
    title: str | None = None,
):
    """Error norms over time, one line per label (``curves[label]`` of shape ``(T,)``)."""
    for i, (label, y) in enumerate(curves.items()):
        color = (colors or {}).get(label, f"C{i % 10}")
        ax.plot(np.asarray(t), np.asarray(y), label=label, color=color)
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    if log:
        ax.set_yscale("log")
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def set_equal_3d(ax, points: np.ndarray) -> None:
    """Equal scaling of a 3-D axis around ``points`` (N, 3)."""
    points = np.asarray(points).reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    if len(points) == 0:
        return
    centre = 0.5 * (points.max(0) + points.min(0))
    half = 0.5 * max(float(np.max(points.max(0) - points.min(0))), 1e-3) * 1.1
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)


def plot_paths_3d(
    ax,
    paths: Mapping[str, np.ndarray],
    references: Mapping[str, np.ndarray] | None = None,
    *,
    colors: Mapping[str, str] | None = None,
    title: str | None = None,
    goal=None,
):
    """3-D flange paths (``(T, 3)`` in metres), each with its reference path dashed.

    A reference is drawn dashed in ``colors[label]`` (grey if none is given). The start of the
    first path (circle) and the goal position ``goal (3,)`` (cross; default: the end of the
    first reference, else of the first path) are marked.
    """
    references = references or {}
    colors = dict(colors or {})
    pts = []
    for i, (label, p) in enumerate(paths.items()):
        p = np.asarray(p)
        colors.setdefault(label, f"C{i % 10}")
        ax.plot(p[:, 0], p[:, 1], p[:, 2], color=colors[label], label=label, lw=1.8)
        pts.append(p)
    for j, (label, r) in enumerate(references.items()):
        r = np.asarray(r)
        ax.plot(
            r[:, 0],
            r[:, 1],
            r[:, 2],
            color=colors.get(label, "0.5" if j % 2 == 0 else "0.25"),
            ls="--",
            lw=1.2,
            label=label,
        )
        pts.append(r)
    if paths:
        first = np.asarray(next(iter(paths.values())))
        if goal is None:
            goal = np.asarray(next(iter(references.values())))[-1] if references else first[-1]
        ax.scatter(*first[0], color="k", marker="o", s=25, label="start")
        ax.scatter(*np.asarray(goal), color="k", marker="x", s=40, label="goal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    if pts:
        set_equal_3d(ax, np.concatenate(pts))
    if title:
        ax.set_title(title)
    ax.legend(fontsize=7, loc="upper left")


def plot_joint_motion(
    axes: Sequence,
    t,
    joints: Mapping[str, np.ndarray],
    *,
    colors: Mapping[str, str] | None = None,
    xlabel: bool = True,
    legend: bool = True,
    min_range: float = 0.01,
):
    """Joint motion ``q_i(t) − q_i(0)`` over time, one axis per joint (``joints[label]`` of shape
    ``(T, n)``); each axis spans at least ``±min_range`` rad."""
    for i, (label, q) in enumerate(joints.items()):
        q = np.asarray(q)
        color = (colors or {}).get(label, f"C{i % 10}")
        for j, ax in enumerate(axes):
            ax.plot(np.asarray(t), q[:, j] - q[0, j], color=color, label=label)
    for j, ax in enumerate(axes):
        ax.set_title(f"joint {j + 1}", fontsize=9)
        if xlabel:
            ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
        lo, hi = ax.get_ylim()
        if hi - lo < 2 * min_range:  # a joint that does not move: do not magnify rounding noise
            mid = 0.5 * (lo + hi)
            ax.set_ylim(mid - min_range, mid + min_range)
    axes[0].set_ylabel("q − q(0) [rad]")
    if legend:
        axes[0].legend(fontsize=7)
