"""``make demo`` (``dqjax.demo``): its settings let every law finish, and the benchmark runs them.

The first test runs the demo's gain, bounds and horizon (read from ``dqjax.demo``) on a small
sample of goals drawn like the demo's (screw angle 0.1–1.5 rad, translation up to 0.1 m, axis
0.2–0.6 m from the flange) from the ready pose, without the sampler's IK check (it costs more to
compile than the rollout): every law must reach most of the goals the proportional law reaches
within the horizon. With the earlier settings (k = 2, bounds 0.5 rad/s and 0.1 m/s) the bounded
laws reached 5–43 % of them, so the test tells a horizon that decides the table from one that
does not.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np

from dqjax import cli, config, defaults, demo, dq, trials
from dqjax.controllers import CONTROLLERS, PAPER_CONTROLLERS
from dqjax.kinematics import forward_kinematics, panda
from dqjax.loop import rollout

ROOT = Path(__file__).resolve().parents[1]


def _screw_goals_from_ready(chain, n: int, seed: int):
    """``n`` goals: random screws (the demo sampler's ranges) applied to the ready pose."""
    q0 = np.asarray(trials.READY, np.float32)
    pose0 = np.asarray(forward_kinematics(chain, q0), np.float64)
    p0 = np.asarray(dq.translation(pose0))
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    across = rng.normal(size=(n, 3))
    across -= (across * axis).sum(1, keepdims=True) * axis
    across /= np.linalg.norm(across, axis=1, keepdims=True)
    distance = rng.uniform(0.2, 0.6, n)  # the sweep's default axis_distance
    theta = rng.uniform(0.1, 1.5, n)  # angle_range
    d = rng.uniform(-0.1, 0.1, n)  # translation_range, either sign
    moment = np.cross(p0 + distance[:, None] * across, axis)
    screw = np.asarray(dq.from_screw_parameters(theta, d, axis, moment))
    goal = np.asarray(dq.multiply(screw, np.broadcast_to(pose0, (n, 8))), np.float32)
    return np.broadcast_to(q0, (n, q0.size)), goal


def test_demo_settings_let_every_controller_finish():
    chain = panda()
    n = 24
    q0, goal = _screw_goals_from_ready(chain, n, seed=0)
    names = PAPER_CONTROLLERS  # the demo's laws (`--controllers all`)
    k = np.float32(demo.GAIN)
    gains = {"k_r": k, "k_t": k, "k": k}
    gains |= {"theta_mu": np.float32(demo.BOUNDS[0]), "d_mu": np.float32(demo.BOUNDS[1])}
    out = rollout(
        chain,
        names,
        gains,
        np.tile(q0, (len(names), 1)),
        np.tile(goal, (len(names), 1)),
        controller_index=np.repeat(np.arange(len(names)), n),
        steps=round(demo.DURATION / defaults.DT),  # the demo's plant: the sweep's, "panda"
    )
    converged = np.asarray(out.metrics["converged"]).reshape(len(names), n)
    reached = converged[names.index("proportional")]
    assert reached.mean() >= 2 / 3, reached  # not a vacuous sample: most goals are reachable
    share = {name: converged[i][reached].mean() for i, name in enumerate(names)}
    assert min(share.values()) >= 0.75, share


def _bench_sweep():
    spec = importlib.util.spec_from_file_location(
        "bench_sweep_for_test", ROOT / "benchmarks" / "bench_sweep.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault(spec.name, module)
    spec.loader.exec_module(module)
    return module


def _resolved(argv: list[str]) -> dict:
    return config.identity(cli._sweep_config(cli.build_parser().parse_args(argv)))


def test_bench_sweep_demo_job_is_the_demos_sweep(monkeypatch):
    seen: list[list[str]] = []
    monkeypatch.setattr(demo.cli, "setup_process", lambda: None)  # JAX has started already
    monkeypatch.setattr(demo.cli, "main", lambda argv: seen.append(list(argv)) or 0)
    assert demo.main([]) == 0
    (demo_argv,) = seen
    bench = _bench_sweep()
    bench_argv = ["sweep", *bench.job_arguments("demo"), "--device", "cpu", "--out", "x"]
    assert _resolved(bench_argv) == _resolved(demo_argv)
    cfg = cli._sweep_config(cli.build_parser().parse_args(demo_argv))
    assert cfg.controllers == PAPER_CONTROLLERS and cfg.plant == "panda"
    assert (cfg.trials, cfg.duration) == (demo.TRIALS, demo.DURATION)
    assert cfg.gains["k_all"] == (demo.GAIN,)
    assert (cfg.gains["theta_mu"], cfg.gains["d_mu"]) == ((demo.BOUNDS[0],), (demo.BOUNDS[1],))


def test_every_controller_has_its_own_colour():
    # the demo's figures draw every registered law: two with one colour cannot be told apart
    from matplotlib.colors import to_hex

    from dqjax import plotting

    colours = [to_hex(plotting.controller_color(n, i)) for i, n in enumerate(CONTROLLERS)]
    assert len(set(colours)) == len(colours), dict(zip(CONTROLLERS, colours, strict=True))
