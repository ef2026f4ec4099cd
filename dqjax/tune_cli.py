"""``dqjax tune``: gradient-based gain tuning from the command line (see ``dqjax.tuning``).

    dqjax tune --controller proportional --plant lag --tau 0.05 --iterations 50 --out runs/tune

Writes into ``--out``: ``history.csv`` (objective and gains per iteration), ``held_out.csv``
(initial against tuned gains on held-out trials, with every objective term), ``result.json``
(the tuned gains and the resolved configuration) and ``objective.png``; prints a summary.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from dqjax import defaults
from dqjax.cli import DefaultsFormatter
from dqjax.config import ConfigError

__all__ = ["add_parser", "run"]


def _pair(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected LOW,HIGH, got {text!r}") from exc
    return lo, hi


def _gain_value(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    try:
        return name.strip(), float(value) if sep else float("nan")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}") from exc


def add_parser(sub) -> argparse.ArgumentParser:
    """Add the ``tune`` subcommand to an argparse subparsers object."""
    p = sub.add_parser(
        "tune",
        help="tune a controller's gains by gradient descent through the closed loop",
        description=(
            "Tune gains with Adam on mini-batches of random screw goals; compare the tuned and "
            "the initial gains on held-out trials."
        ),
        formatter_class=DefaultsFormatter,
    )
    a = p.add_argument
    a("--controller", default="proportional", help="controller name")
    a(
        "--tune",
        default=None,
        metavar="LIST",
        help="gains to tune (none given: the law's gains except the bounds theta_mu, d_mu, "
        "which stay fixed unless named here)",
    )
    a(
        "--gain",
        action="append",
        type=_gain_value,
        default=[],
        metavar="NAME=VALUE",
        help="initial (or fixed) gain value; repeatable",
    )
    a(
        "--plant",
        default="panda",
        choices=("panda", "ideal", "lag", "mjx"),
        help="joint plant (panda: libfranka's rate limits and the joint limits; mjx: rigid-body "
        "dynamics behind a velocity servo)",
    )
    a(
        "--kv",
        type=float,
        default=None,
        help="mjx plant: joint-velocity servo gain K_v [N m s/rad] (dqjax.mjx_plant.DEFAULT_KV)",
    )
    a(
        "--tau",
        type=float,
        default=None,
        help="lag time constant (s): plant 'lag' (0.05 if not given) or a lag after the panda "
        "plant's rate limiter (0 if not given)",
    )
    a(
        "--rate-limit",
        default="scale",
        choices=("scale", "clip"),
        help="panda plant: direction-preserving scaling or per-joint clipping",
    )
    a("--duration", type=float, default=1.5, help="horizon of each trial (s)")
    a("--dt", type=float, default=defaults.DT, help="time step (s)")
    a("--iterations", type=int, default=50, help="optimiser iterations")
    a("--batch-size", type=int, default=128, help="trials per iteration")
    a("--learning-rate", type=float, default=0.1, help="Adam step on log-gains")
    a("--held-out", type=int, default=256, help="held-out trials for the comparison")
    a(
        "--angle-range",
        type=_pair,
        default=(0.2, 1.2),
        metavar="LOW,HIGH",
        help="screw angle of the random goals (rad)",
    )
    a(
        "--translation-range",
        type=_pair,
        default=(0.0, 0.15),
        metavar="LOW,HIGH",
        help="translation along the screw axis (m)",
    )
    a("--w-integrated", type=float, default=1.0, help="weight: integrated error")
    a("--time-power", type=float, default=1.0, help="time weight exponent of the integral")
    a("--w-terminal", type=float, default=0.0, help="weight: terminal error")
    a("--w-screw-dev", type=float, default=100.0, help="weight: screw-path deviation (1/m²)")
    a("--w-line-dev", type=float, default=0.0, help="weight: straight-line deviation (1/m²)")
    a("--w-travel", type=float, default=0.0, help="weight: joint travel (1/rad)")
    a("--w-velocity", type=float, default=0.01, help="weight: joint-velocity-limit penalty")
    a("--w-twist", type=float, default=0.0, help="weight: twist-bound penalty")
    a(
        "--twist-limits",
        type=_pair,
        default=(1.0, 0.5),
        metavar="OMEGA,V",
        help="twist bounds for --w-twist (rad/s, m/s)",
    )
    a("--dtype", choices=("float32", "float64"), default="float32", help="floating point type")
    a("--seed", type=int, default=0, help="seed of the trials and mini-batches")
    a("--out", default="runs/tune", metavar="DIR", help="output folder")
    a("--no-progress", action="store_true", help="no progress bar")
    return p


def run(args) -> int:
    """Run ``dqjax tune`` with parsed arguments; returns the exit status."""
    from dqjax.cli import jax_context

    _check(args)
    with jax_context("auto", args.dtype):
        return _run(args)


def _check(args) -> None:
    """The options' values; a bad one raises a one-line ``ConfigError``."""
    from dqjax.controllers import CONTROLLERS

    if args.controller not in CONTROLLERS:
        raise ConfigError(
            f"--controller: unknown controller {args.controller!r}; valid: {', '.join(CONTROLLERS)}"
        )
    for name in ("iterations", "batch_size", "held_out"):
        if getattr(args, name) < 1:
            raise ConfigError(f"--{name.replace('_', '-')} must be >= 1")
    for name in ("duration", "dt", "learning_rate"):
        if not (getattr(args, name) > 0 and math.isfinite(getattr(args, name))):
            raise ConfigError(f"--{name.replace('_', '-')} must be > 0")
    if args.tau is not None and not (args.tau >= 0 and math.isfinite(args.tau)):
        raise ConfigError("--tau must be >= 0")
    for name, value in args.gain:
        if not (value > 0 and math.isfinite(value)):
            raise ConfigError(f"--gain {name}: the value must be > 0, got {value}")
    try:
        from dqjax import tuning

        tuning.Objective(twist_limits=tuple(args.twist_limits))
    except ValueError as exc:
        raise ConfigError(f"--twist-limits: {exc}") from None


def _run(args) -> int:
    import jax.numpy as jnp

    from dqjax import tuning
    from dqjax.controllers import get_controller
    from dqjax.kinematics import panda
    from dqjax.trials import screw_goals

    controller = get_controller(args.controller)
    initial = dict(args.gain)
    allowed = set(controller.gain_names) | {"damping"}
    for name in [*initial, *(n.strip() for n in (args.tune or "").split(",") if n.strip())]:
        if name not in allowed:
            raise ConfigError(
                f"gain {name!r}: not a gain of {controller.name!r} (its gains: "
                f"{', '.join(sorted(allowed))})"
            )
    tunable = tuple(n.strip() for n in args.tune.split(",")) if args.tune else None
    weights = tuning.Objective(
        integrated_error=args.w_integrated,
        time_power=args.time_power,
        terminal_error=args.w_terminal,
        screw_deviation=args.w_screw_dev,
        line_deviation=args.w_line_dev,
        joint_travel=args.w_travel,
        velocity_penalty=args.w_velocity,
        twist_penalty=args.w_twist,
        twist_limits=tuple(args.twist_limits),
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    dtype = jnp.float64 if args.dtype == "float64" else jnp.float32
    steps = max(1, int(round(args.duration / args.dt)))

    def sampler(chain, key, n):
        return screw_goals(
            chain, key, n, angle_range=args.angle_range, translation_range=args.translation_range
        )

    plant_options: dict = {}
    if args.plant == "lag":
        plant_options = {"tau": 0.05 if args.tau is None else args.tau}
    elif args.plant == "panda":
        plant_options = {"mode": args.rate_limit, "tau": 0.0 if args.tau is None else args.tau}
    elif args.plant == "mjx" and args.kv is not None:
        plant_options = {"kv": args.kv}
    result = tuning.tune(
        panda(),
        controller,
        tunable=tunable,
        initial_gains=initial,
        sampler=sampler,
        plant=args.plant,
        plant_options=plant_options,
        dt=args.dt,
        steps=steps,
        weights=weights,
        iterations=args.iterations,
        batch_size=args.batch_size,
        learning_rate=args.learning_rate,
        held_out=args.held_out,
        seed=args.seed,
        dtype=dtype,
        progress=not args.no_progress,
    )
    result.history.to_csv(out / "history.csv", index=False)
    result.held_out.to_csv(out / "held_out.csv", index=False)
    config = {
        k: (list(v) if isinstance(v, tuple) else v)
        for k, v in vars(args).items()
        if k not in ("func",)
    }
    (out / "result.json").write_text(
        json.dumps(
            {
                "tuned_gains": result.gains,
                "initial_gains": result.initial_gains,
                "n_rollouts": result.n_rollouts,
                "steps": steps,
                "config": config,
            },
            indent=2,
            default=str,
        )
        + "\n"
    )
    _plot(result, out / "objective.png", controller.name)
    held = result.held_out.set_index("gains")["objective"]
    print(f"controller {controller.name}, {result.n_rollouts} trial rollouts")
    print(f"{'':>8} " + " ".join(f"{k:>10}" for k in result.gains))
    print(f"{'initial':>8} " + " ".join(f"{result.initial_gains[k]:10.4g}" for k in result.gains))
    print(f"{'tuned':>8} " + " ".join(f"{v:10.4g}" for v in result.gains.values()))
    print(f"held-out objective: initial {held['initial']:.5g} -> tuned {held['tuned']:.5g}")
    print(f"outputs in {out}")
    return 0


def _plot(result, path: Path, name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(result.history["iteration"], result.history["objective"], label="mini-batch")
    held = result.held_out.set_index("gains")["objective"]
    ax.axhline(held["initial"], color="k", ls=":", label="held-out, initial gains")
    ax.axhline(held["tuned"], color="C1", ls="--", label="held-out, tuned gains")
    ax.set_xlabel("iteration")
    ax.set_ylabel("objective")
    ax.set_yscale("log")
    ax.set_title(f"Gain tuning: {name}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
