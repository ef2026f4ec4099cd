"""``dqjax render``: a video of one trial of a finished sweep (its worst, its best, or trial N).

    dqjax render --sweep runs/demo --which worst
    dqjax render --sweep runs/demo --which trial=17 --controller decoupled --out t17.mp4

The trial is run again from the sweep's ``config.json`` (the same trials, drawn from the seed;
the same plant, solve, gains and horizon), recorded, and drawn by :func:`dqjax.rendering.render`.
``worst`` is the row with the largest deviation from its law's own reference (``max_dev_screw``
for the coupled laws, ``max_dev_line`` for the decoupled one: the horizon-free measure of the
summary), ``best`` the converged row with the smallest; ``--controller`` and ``--setting-index``
restrict the rows first. Exit status 3 (and one line naming what to install) where the machine
cannot render.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["add_parser", "run", "pick_row", "rerun_trial"]


def add_parser(sub) -> argparse.ArgumentParser:
    """Add the ``render`` subcommand to an argparse subparsers object."""
    p = sub.add_parser(
        "render",
        help="a GIF/MP4 of one trial of a finished sweep (worst, best or trial=N)",
        description=(
            "Run one trial of a finished sweep again, recorded, and write a GIF or MP4 of the arm "
            "with the screw path, the straight line and the flange's path."
        ),
    )
    p.add_argument("--sweep", required=True, help="the sweep's output folder (with config.json)")
    p.add_argument("--which", default="worst", help="worst, best or trial=N (default: worst)")
    p.add_argument("--controller", default=None, help="only rows of this controller")
    p.add_argument("--setting-index", type=int, default=None, help="only rows of this setting")
    p.add_argument("--out", default=None, help="output .gif or .mp4 (default: in the sweep folder)")
    p.add_argument("--fps", type=float, default=25.0, help="frames per second (default: 25)")
    p.add_argument("--speed", type=float, default=1.0, help="trial seconds per video second")
    p.add_argument("--size", default="480x360", help="WIDTHxHEIGHT in pixels (default: 480x360)")
    return p


def pick_row(table, which: str, controller: str | None = None, setting_index: int | None = None):
    """The table row that ``which`` (``worst``, ``best``, ``trial=N``) names, after the filters.

    Raises:
        ValueError: an unknown ``which``, or no row left.
    """
    from dqjax.errors import InputError  # noqa: PLC0415

    rows = table
    if controller is not None:
        rows = rows[rows["controller"] == controller]
    if setting_index is not None:
        rows = rows[rows["setting_index"] == setting_index]
    if not len(rows):
        raise InputError(
            f"no rows for controller={controller!r}, setting_index={setting_index!r}; the table "
            f"has controllers {sorted(set(table['controller']))}"
        )
    from dqjax.controllers import own_reference  # noqa: PLC0415

    def own_of(name: str) -> str:
        try:
            return own_reference(name)
        except ValueError:  # a controller this version does not register: the screw
            return "screw"

    own = np.array([f"max_dev_{own_of(c)}" for c in rows["controller"]])
    dev = np.where(own == "max_dev_line", rows["max_dev_line"], rows["max_dev_screw"])
    if which == "worst":
        dev = np.where(np.isfinite(dev), dev, np.inf)
        return rows.iloc[int(np.argmax(dev))]
    if which == "best":
        ok = rows["converged"].to_numpy(bool) & np.isfinite(dev)
        if not ok.any():
            raise InputError("no trial of these rows converged: there is no best one")
        return rows.iloc[int(np.argmin(np.where(ok, dev, np.inf)))]
    if which.startswith("trial="):
        try:
            n = int(which.partition("=")[2])
        except ValueError:
            raise InputError(f"--which trial=N needs an integer N, got {which!r}") from None
        hit = rows[rows["trial"] == n]
        if not len(hit):
            raise InputError(f"trial {n} is not in the table (trials 0 … {table['trial'].max()})")
        return hit.iloc[0]
    raise InputError(f"--which must be worst, best or trial=N, got {which!r}")


def rerun_trial(folder: str | Path, row, samples: int = 250) -> tuple[Any, Any, Any]:
    """Run the sweep's trial of ``row`` again, recorded about ``samples`` times (every ``r``
    steps, ``r`` the largest divisor of the step count that keeps at least ``samples``); returns
    ``(chain, rollout, goal)`` (batch of one)."""
    import jax  # noqa: PLC0415

    from dqjax import config, sweep  # noqa: PLC0415

    cfg = config.from_mapping(config.load_config_file(Path(folder) / sweep.CONFIG_FILE))
    with contextlib.ExitStack() as stack:
        if cfg.dtype == "float64":
            stack.enter_context(jax.enable_x64(True))
        return _rerun(cfg, row, samples)


def _rerun(cfg, row, samples):
    import jax.numpy as jnp  # noqa: PLC0415

    from dqjax import sweep  # noqa: PLC0415
    from dqjax.kinematics.solve import Solve  # noqa: PLC0415
    from dqjax.loop import rollout  # noqa: PLC0415

    target = max(1, cfg.steps // max(samples, 1))
    record_every = max(d for d in range(1, target + 1) if cfg.steps % d == 0)
    chain = sweep.robot_chain(cfg)
    trials = sweep.sample_trials(cfg, chain)
    i = int(row["trial"])
    name, gains = sweep.controller_settings(cfg)[int(row["setting_index"])]
    dtype = jnp.float64 if cfg.dtype == "float64" else jnp.float32
    q0 = jnp.asarray(trials.q0[i : i + 1], dtype)
    goal = jnp.asarray(trials.goal[i : i + 1], dtype)
    out = rollout(
        chain, name, gains, q0, goal,
        plant=cfg.plant, plant_options=sweep.plant_options_of(cfg), dt=cfg.dt, steps=cfg.steps,
        record_every=record_every, tolerance=(cfg.pos_tol, cfg.rot_tol), damping=cfg.damping,
        solve=Solve(cfg.solve_frame, cfg.damping_scheme, cfg.epsilon, cfg.lambda2_max),
        backend=cfg.backend,
    )  # fmt: skip
    return chain, out, goal


def run(args) -> int:
    """Run ``dqjax render`` with parsed arguments; returns the exit status."""
    import pandas as pd  # noqa: PLC0415

    from dqjax import config, sweep  # noqa: PLC0415
    from dqjax.errors import InputError  # noqa: PLC0415
    from dqjax.rendering import RenderingUnavailable, render  # noqa: PLC0415

    folder = Path(args.sweep)
    table_path = folder / "results.parquet"
    if not (folder / sweep.CONFIG_FILE).is_file() or not table_path.is_file():
        raise config.ConfigError(
            f"--sweep {str(folder)!r}: not a finished sweep folder (needs config.json and "
            "results.parquet)"
        )
    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise InputError(f"--size must be WIDTHxHEIGHT, e.g. 480x360, got {args.size!r}") from None
    row = pick_row(pd.read_parquet(table_path), args.which, args.controller, args.setting_index)
    chain, out, goal = rerun_trial(folder, row)
    label = args.which.replace("=", "-")
    path = Path(args.out or folder / "figures" / f"{label}-{row['controller']}-{row['trial']}.gif")
    print(
        f"trial {row['trial']}, {row['controller']} {row['setting'] or '(default gains)'}: "
        f"converged={bool(row['converged'])}, max_dev_screw={row['max_dev_screw'] * 1e3:.3f} mm, "
        f"max_dev_line={row['max_dev_line'] * 1e3:.3f} mm (re-run: "
        f"{float(out.metrics['max_dev_screw'][0]) * 1e3:.3f}, "
        f"{float(out.metrics['max_dev_line'][0]) * 1e3:.3f} mm)",
        file=sys.stderr,
    )
    try:
        render(
            chain, np.asarray(out.q[0]), path, goal=np.asarray(goal[0]), t=np.asarray(out.t),
            fps=args.fps, speed=args.speed, width=width, height=height,
        )  # fmt: skip
    except RenderingUnavailable as exc:  # the machine lacks OpenGL: one line, what to install
        print(f"dqjax render: {exc}", file=sys.stderr)
        return 3
    print(path)
    return 0
