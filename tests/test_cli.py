"""The `dqjax` command line: a real tiny sweep, resume after a stop, and the one-line errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pandas as pd
import pytest

from dqjax import cli, config, results
from dqjax.loop import METRIC_NAMES

# Every sweep here shares these settings, so the rollout compiles once per controller for the
# whole module (the compiled function is cached in-process).
TINY = [
    "--trials", "5", "--chunk-size", "2", "--controllers", "proportional,decoupled",
    "--goal", "configuration", "--duration", "0.1", "--no-progress", "--device", "cpu",
]  # fmt: skip

# The documented columns (docs/evaluator.md): those of dqjax.evaluate, plus the sweep's chunk.
TABLE_COLUMNS = [*results.table_columns(info=[]), "chunk"]
SUMMARY_COLUMNS = {
    "controller", "setting", "plant", "n_trials", "n_invalid", "n_diverged", "n_converged",
    "success_rate", "success_lo", "success_hi", "n_stat", "t_converge_median", "t_converge_lo",
    "t_converge_hi", "t_converge_q25", "t_converge_q75", "rms_dev_screw_median",
    "rms_dev_line_median", "joint_travel_median",
}  # fmt: skip
FIGURES = {"survival.png", "path_deviation.png", "joint_travel.png", "success_rate.png"}


def run_cli(argv, capsys):
    code = cli.main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("full")
    code = cli.main(["sweep", *TINY, "--out", str(out)])
    assert code == 0
    return out


def test_sweep_writes_every_documented_file(full_run):
    out = full_run
    table = pd.read_parquet(out / "results.parquet")
    assert list(table.columns) == TABLE_COLUMNS
    assert set(METRIC_NAMES) <= set(table.columns)
    assert len(table) == 5 * 2
    assert set(table["controller"]) == {"proportional", "decoupled"}
    assert (
        table.groupby("controller")["trial"].apply(sorted).map(list).tolist()
        == [list(range(5))] * 2
    )
    summary = pd.read_csv(out / "summary.csv")
    assert SUMMARY_COLUMNS <= set(summary.columns)
    assert summary["n_trials"].tolist() == [5, 5]
    assert {p.name for p in (out / "figures").glob("*.png")} == FIGURES
    stored = json.loads((out / "config.json").read_text())
    assert stored["trials"] == 5 and stored["goal"] == "configuration"
    assert stored["steps"] == round(0.1 * 970)
    assert len(list((out / "chunks").glob("chunk-*.parquet"))) == 3
    assert json.loads((out / "COMPLETE").read_text())["complete"] is True  # finished, figures too
    # the per-trial path metrics are finite and the joints moved
    assert table["joint_travel"].gt(0).all()
    assert table[["rms_dev_screw", "rms_dev_line"]].notna().all().all()


def test_resume_after_a_stop_gives_the_same_table(full_run, tmp_path, capsys):
    code, _, err = run_cli(["sweep", *TINY, "--out", str(tmp_path), "--stop-after-chunks", "1"],
                           capsys)  # fmt: skip
    assert code == 3 and "--resume" in err
    assert "estimate: 97 steps per trial, 970 trial-steps" in err and "peak memory" in err
    assert not (tmp_path / "results.parquet").exists()
    assert len(list((tmp_path / "chunks").glob("*.parquet"))) == 1
    assert not (tmp_path / "COMPLETE").exists()
    code, _, err = run_cli(["sweep", *TINY, "--out", str(tmp_path)], capsys)  # not --resume
    assert code == 2 and "incomplete" in err.splitlines()[-1] and "--resume" in err
    code, out, err = run_cli(["sweep", *TINY, "--out", str(tmp_path), "--resume"], capsys)
    assert code == 0 and "resuming: 1 of 3 chunks" in err
    assert "proportional" in out and "success" in out  # the summary table is printed
    a = pd.read_parquet(full_run / "results.parquet")
    b = pd.read_parquet(tmp_path / "results.parquet")
    pd.testing.assert_frame_equal(a, b)


def test_config_file_and_command_line_precedence(tmp_path, capsys):
    cfg = tmp_path / "sweep.toml"
    cfg.write_text('trials = 99\nplant = "lag"\ntau = 0.05\n[gains]\nk_r = [0.5, 1]\n')
    parser = cli.build_parser()
    args = parser.parse_args(["sweep", "--config", str(cfg), "--trials", "3", "--gain", "k_t=4"])
    resolved = cli._sweep_config(args)
    assert resolved.trials == 3  # the command line wins
    assert resolved.plant == "lag" and resolved.tau == 0.05  # from the file
    assert resolved.gains["k_r"] == (0.5, 1.0) and resolved.gains["k_t"] == (4.0,)
    args = parser.parse_args(["sweep", "--bounds", "0.3,0.05"])
    resolved = cli._sweep_config(args)
    assert resolved.gains["theta_mu"] == (0.3,) and resolved.gains["d_mu"] == (0.05,)


@pytest.mark.parametrize(
    "argv, words",
    [
        (["sweep", "--controllers", "pid"], ["unknown controller", "pid", "proportional"]),
        (["sweep", "--gain", "k_r=-1"], ["k_r", "positive"]),
        (["sweep", "--gain", "k_r"], ["NAME=V1,V2"]),
        (["sweep", "--gain", "kp=1"], ["unknown gain", "kp"]),
        (["sweep", "--trials", "0"], ["trials"]),
        (["sweep", "--trials", "many"], ["--trials", "invalid int"]),
        (["sweep", "--plant", "robot"], ["--plant", "ideal"]),
        (["sweep", "--dt", "0"], ["dt"]),
        (["sweep", "--angle-range", "1"], ["angle_range", "MIN,MAX"]),
        (["sweep", "--config", "/nonexistent/x.toml"], ["does not exist"]),
        (["sweep", "--out", "/proc/dqjax-no-such-place"], ["not writable"]),
        (["sweep", "--bogus"], ["unrecognized arguments", "--bogus"]),
        (["figures", "--only", "fig99"], ["unknown experiment", "fig99"]),
        (["frobnicate"], ["invalid choice"]),
    ],
)
def test_bad_arguments_give_one_line_errors(argv, words, capsys):
    code, out, err = run_cli(argv, capsys)
    assert code != 0
    assert "Traceback" not in err and "Traceback" not in out
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("dqjax: error:")
    for w in words:
        assert w in lines[0]


def test_bad_config_key_in_file(tmp_path, capsys):
    cfg = tmp_path / "bad.json"
    cfg.write_text(json.dumps({"trials": 3, "controler": ["proportional"]}))
    code, _, err = run_cli(["sweep", "--config", str(cfg)], capsys)
    assert code == 2 and "unknown config key" in err and "'controler'" in err
    assert len(err.strip().splitlines()) == 1


def test_resume_with_a_changed_config_is_refused(full_run, capsys):
    code, _, err = run_cli(
        ["sweep", *TINY, "--out", str(full_run), "--resume", "--seed", "7"], capsys
    )
    assert code == 2 and "differs from the stored one" in err and "seed" in err
    code, _, err = run_cli(["sweep", *TINY, "--out", str(full_run)], capsys)
    assert code == 2 and "already holds a sweep" in err


def test_a_folder_in_use_is_refused_with_its_holder(tmp_path, capsys):
    from dqjax.folder_lock import FolderLock

    with FolderLock(tmp_path):  # as another sweep running in this folder
        for extra in ([], ["--resume"], ["--overwrite"]):
            code, _, err = run_cli(["sweep", *TINY, "--out", str(tmp_path), *extra], capsys)
            last = err.strip().splitlines()[-1]
            assert code == 2 and last.startswith("dqjax: error:") and "Traceback" not in err
            assert "in use by another sweep" in last and f"pid {os.getpid()}@" in last
    assert sorted(p.name for p in tmp_path.iterdir()) == [".lock"]  # nothing written


def test_console_script_help_and_error():
    """The installed entry point: --help works, a bad argument prints one line, no traceback."""
    exe = [sys.executable, "-m", "dqjax.cli"]
    res = subprocess.run([*exe, "sweep", "--help"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0
    for option in ("--controllers", "--gain", "--bounds", "--plant", "--tau", "--trials", "--goal",
                   "--duration", "--dt", "--seed", "--device", "--chunk-size", "--out",
                   "--config", "--resume"):  # fmt: skip
        assert option in res.stdout
    res = subprocess.run([*exe, "sweep", "--trials", "-3"], capture_output=True, text=True,
                         timeout=120)  # fmt: skip
    assert res.returncode == 2
    assert res.stderr.strip().count("\n") == 0 and "Traceback" not in res.stderr
    assert "trials" in res.stderr


def test_exit_process_flushes_runs_atexit_and_keeps_the_status():
    """The command line ends with ``cli.exit_process`` (``os._exit`` after the ``atexit``
    handlers, skipping the interpreter's teardown): buffered output still arrives whole through
    a pipe, the handlers run, and the status is the process's."""
    code = (
        "import atexit, sys; from dqjax import cli; "
        "atexit.register(lambda: print('atexit ran', file=sys.stderr)); "
        "print('x' * 200000, end=''); sys.stderr.write('err'); cli.exit_process(3)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 3
    assert res.stdout == "x" * 200000
    assert res.stderr.startswith("err") and "atexit ran" in res.stderr


def test_config_dataclass_matches_the_cli_options():
    """Every setting of SweepConfig can be given on the command line."""
    parser = cli.build_parser()
    sweep_parser = parser._subparsers._group_actions[0].choices["sweep"]
    dests = {a.dest for a in sweep_parser._actions}
    assert set(config.FIELDS) - {"gains"} <= dests


def test_tied_gain_grid_runs(tmp_path, capsys):
    """`--gain k_all=...` reaches every controller as its own gains (k_r, k_t or k)."""
    argv = ["sweep", *TINY, "--out", str(tmp_path), "--gain", "k_all=1,3", "--no-figures"]
    argv += ["--plant", "ideal"]  # time rescaled by the gain: only on the ideal plant
    code, out, err = run_cli(argv, capsys)
    assert code == 0, err
    table = pd.read_parquet(tmp_path / "results.parquet")
    assert len(table) == 5 * 2 * 2
    assert (table["k_r"] == table["k_t"]).all()
    assert set(table["setting"]) == {"k_r=1 k_t=1", "k_r=3 k_t=3"}
    # a larger gain converges faster on the ideal plant (time rescaled): the error at the end of
    # the same horizon is smaller for every trial
    wide = table.pivot_table(index=["controller", "trial"], columns="k_r", values="final_err_norm")
    assert (wide[3.0] < wide[1.0]).all()


def test_sweep_equals_evaluate(full_run):
    """`dqjax sweep` is chunking and storage around `dqjax.evaluate`: for the same settings the
    two give the same table (but for the sweep's `chunk` column) and the same summary."""
    from dqjax import sweep

    stored = json.loads((full_run / "config.json").read_text())
    cfg = config.from_mapping(config.load_config_file(full_run / "config.json"))
    assert config.identity(cfg) == {
        k: v for k, v in stored.items() if k in config.FIELDS and k not in config.NON_IDENTITY
    }
    chain = sweep.robot_chain(cfg)
    settings = sweep.controller_settings(cfg)
    res = results.evaluate(
        chain,
        sweep.sample_trials(cfg, chain),
        settings=settings,
        plant=cfg.plant,
        dt=cfg.dt,
        steps=cfg.steps,
        # the sweep's batches (a chunk's trials × settings rows): its compiled program, read
        # back from the suite's compilation cache (chunking does not change a trial's numbers:
        # tests/test_results.py)
        chunk_size=min(cfg.chunk_size, cfg.trials) * len(settings),
        pad=True,
        seed=cfg.seed,
        tolerance=(cfg.pos_tol, cfg.rot_tol),
        damping=cfg.damping,
        backend=cfg.backend,
    )
    table = pd.read_parquet(full_run / "results.parquet").drop(columns="chunk")
    pd.testing.assert_frame_equal(table, res.table)
    summary = pd.read_csv(full_run / "summary.csv")
    expected = res.summary.copy()
    expected.to_csv(full_run / "expected_summary.csv", index=False)  # same CSV round trip
    pd.testing.assert_frame_equal(summary, pd.read_csv(full_run / "expected_summary.csv"))


@pytest.mark.parametrize("command", ["sweep", "tune", "figures"])
def test_help_shows_each_default_once(command, capsys):
    """`--help` names an option's default once, and never as "(default: None)"."""
    with pytest.raises(SystemExit):
        cli.main([command, "--help"])
    text = capsys.readouterr().out
    assert "(default: None)" not in text
    blocks = text.split("\n  -")[1:]  # one block per option
    assert len(blocks) > 3
    for block in blocks:
        assert block.count("default") <= 1, block


def test_a_library_bug_is_not_a_one_line_user_error(tmp_path, monkeypatch):
    """Only validation errors (dqjax.errors.InputError) become one line; a bug keeps its
    traceback, so it is reported instead of being mistaken for a bad argument."""
    from dqjax import sweep

    def broken(*args, **kwargs):
        raise ValueError("an internal inconsistency")  # a plain ValueError: not validation

    monkeypatch.setattr(sweep, "run_sweep", broken)
    with pytest.raises(ValueError, match="internal inconsistency"):
        cli.main(["sweep", *TINY, "--out", str(tmp_path / "x")])


def test_library_validation_error_is_one_line(tmp_path, capsys):
    bad = tmp_path / "arm.xml"
    bad.write_text("<mujoco><worldbody><body><geom size='0.1'/></body></worldbody></mujoco>")
    code, _, err = run_cli(["sweep", *TINY, "--robot", str(bad), "--out", str(tmp_path / "o")],
                           capsys)  # fmt: skip
    assert code == 2 and len(err.strip().splitlines()) >= 1
    assert err.strip().splitlines()[-1].startswith("dqjax: error: robot")
    assert "Traceback" not in err
    assert not (tmp_path / "o").exists()  # nothing written


# --- dqjax info, the device of a sweep, py.typed -------------------------------------------------

INFO_LINES = ("dqjax", "python", "jax", "jaxlib", "cuda plugin", "mujoco", "mjx", "devices cpu",
              "devices gpu", "compile cache", "cpu cores")  # fmt: skip
INFO_KEYS = {"versions", "cuda_plugins", "python", "package", "devices", "jax_platforms", "cache",
             "cores"}  # fmt: skip


def _check_info_text(text):
    lines = text.strip().splitlines()
    names = [line.split("  ")[0].strip() for line in lines]
    for item in INFO_LINES:
        assert item in names, (item, text)
    import jax
    import jaxlib

    by_name = {line.split("  ")[0].strip(): line for line in lines}
    assert jax.__version__ in by_name["jax"] and jaxlib.__version__ in by_name["jaxlib"]
    assert "× cpu" in by_name["devices cpu"] and "GiB" in by_name["devices cpu"]
    assert f"{os.cpu_count()} (os.cpu_count)" in by_name["cpu cores"]


def _check_info_json(info):
    assert INFO_KEYS <= set(info)
    assert {"dqjax", "jax", "jaxlib", "mujoco", "mjx"} <= set(info["versions"])
    assert all(info["versions"].values())
    cpu = [d for d in info["devices"] if d["platform"] == "cpu"]
    assert cpu and cpu[0]["count"] >= 1 and cpu[0]["memory_bytes"] > 0
    assert {"folder", "enabled", "exists", "files", "bytes"} <= set(info["cache"])
    assert info["cores"]["cpu_count"] == os.cpu_count()
    assert set(info["cores"]["affinity"]) <= set(range(os.cpu_count()))


def test_info_in_process(tmp_path, monkeypatch, capsys):
    """No cache folder yet (a path that does not exist): reported, not an error."""
    import jax

    monkeypatch.setenv("DQJAX_CACHE_DIR", str(tmp_path / "missing"))
    # the suite's own cache (conftest) is active in this process: `info` would report it
    previous = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None)
    try:
        _info_without_cache_folder(tmp_path, capsys)
    finally:
        jax.config.update("jax_compilation_cache_dir", previous)


def _info_without_cache_folder(tmp_path, capsys):
    code, out, err = run_cli(["info"], capsys)
    assert code == 0, err
    _check_info_text(out)
    assert "not created yet" in out and str(tmp_path / "missing") in out
    code, out, _ = run_cli(["info", "--json"], capsys)
    assert code == 0
    info = json.loads(out)
    _check_info_json(info)
    assert info["cache"]["exists"] is False and info["cache"]["folder"].startswith(str(tmp_path))


def test_info_console_script(tmp_path):
    """`python -m dqjax.cli info` as a new user runs it: the cache is enabled (and sized), and a
    machine without GPU says so instead of failing."""
    env = {**os.environ, "DQJAX_CACHE_DIR": str(tmp_path)}
    env.pop("XLA_FLAGS", None)
    (tmp_path / "x").mkdir()
    exe = [sys.executable, "-m", "dqjax.cli", "info"]
    res = subprocess.run(exe, capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 0, res.stderr
    _check_info_text(res.stdout)
    assert "enabled" in res.stdout and "Traceback" not in res.stderr
    res = subprocess.run([*exe, "--json"], capture_output=True, text=True, timeout=120,
                         env={**env, "JAX_PLATFORMS": "cpu", "DQJAX_CACHE_DIR": "off"})  # fmt: skip
    assert res.returncode == 0, res.stderr
    info = json.loads(res.stdout)
    _check_info_json(info)
    assert info["cache"]["folder"] is None and info["jax_platforms"] == "cpu"
    gpu = [d for d in info["devices"] if d["platform"] == "gpu"]
    assert gpu and gpu[0]["count"] == 0 and gpu[0]["error"]  # JAX_PLATFORMS=cpu: no GPU


def test_sweep_first_line_names_the_device(tmp_path, capsys):
    from dqjax.info_cli import device_label
    from dqjax.parallel import available_cores

    code, _, err = run_cli(["sweep", *TINY, "--out", str(tmp_path), "--stop-after-chunks", "0"],
                           capsys)  # fmt: skip
    assert code == 3
    first = err.splitlines()[0]
    assert first.startswith("dqjax sweep: 5 trials")
    assert f" on cpu ({len(available_cores())} cores) -> " in first  # TINY runs on --device cpu
    assert device_label().startswith(("cpu (", "gpu "))


def test_py_typed_is_in_the_package():
    """PEP 561: the package folder that is imported holds py.typed, and the build ships it."""
    import importlib.resources
    import tomllib
    from pathlib import Path

    import dqjax

    assert importlib.resources.files("dqjax").joinpath("py.typed").is_file()
    assert (Path(dqjax.__file__).parent / "py.typed").is_file()
    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    assert "py.typed" in pyproject["tool"]["setuptools"]["package-data"]["dqjax"]


def test_render_reruns_the_worst_trial_and_writes_a_gif(full_run, capsys):
    """`dqjax render` picks the worst row (largest deviation from the law's own reference), runs
    that trial again from config.json (the same numbers as the table) and writes a GIF."""
    from dqjax import render_cli

    table = pd.read_parquet(full_run / "results.parquet")
    row = render_cli.pick_row(table, "worst", controller="decoupled")
    sub = table[table["controller"] == "decoupled"]
    assert row["max_dev_line"] == sub["max_dev_line"].max()
    assert render_cli.pick_row(table, "trial=3", controller="decoupled")["trial"] == 3
    _, again, _ = render_cli.rerun_trial(full_run, row)
    for name in ("max_dev_line", "final_pos_err"):
        # float32 rounding: the sweep ran this trial in a batch of 10 rows, of two laws
        assert float(again.metrics[name][0]) == pytest.approx(row[name], rel=1e-3, abs=2e-6)
    out = full_run / "worst.gif"
    code, stdout, err = run_cli(
        ["render", "--sweep", str(full_run), "--which", "worst", "--controller", "decoupled",
         "--out", str(out), "--size", "64x48"], capsys)  # fmt: skip
    if code == 3:  # this machine cannot render; the message says what to install
        assert "install" in err
        pytest.skip(err.strip())
    assert code == 0 and out.is_file() and stdout.strip() == str(out)
    assert f"trial {row['trial']}, decoupled" in err
    for bad, match in ((["--which", "middle"], "worst, best or trial=N"),
                       (["--which", "trial=99"], "not in the table"),
                       (["--size", "big"], "WIDTHxHEIGHT")):  # fmt: skip
        code, _, err = run_cli(["render", "--sweep", str(full_run), *bad], capsys)
        assert code == 2 and match in err


@pytest.mark.skipif(
    __import__("jax").default_backend() != "cpu", reason="the default device is a CPU here"
)
def test_device_context_leaves_the_default_device_alone_when_it_is_the_default():
    """``--device cpu`` on a CPU machine changes no JAX setting: a default device is part of
    every jit cache key, and a function traced before would be traced again inside."""
    import jax
    import jax.numpy as jnp

    f = jax.jit(lambda x: 2.0 * x)
    f(jnp.ones(3, jnp.float32))
    size = f._cache_size()
    with cli.jax_context("cpu"):
        assert getattr(jax.config, "jax_default_device", None) is None
        f(jnp.ones(3, jnp.float32))
        assert f._cache_size() == size
    with pytest.raises(config.ConfigError, match="no GPU"):
        cli.jax_context("gpu")
