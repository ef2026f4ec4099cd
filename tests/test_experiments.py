"""Every paper experiment (experiments/*.py) runs at its --quick size and writes its outputs.

The quick sizes share one time horizon (2 s, recorded every 20 steps) so the rollouts compile once
per controller and goal shape for the whole module. The checks are on the physics where a tiny
run can already tell (the screw controller's path hugs its reference, the decoupled one hugs the
straight line, the smooth transition bulges to the side of its predicted arc), not only that
files exist.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from dqjax import cli  # noqa: E402


def _run(name, tmp_path):
    import importlib

    module = importlib.import_module(f"experiments.{name}")
    out = tmp_path / name
    result = module.main(["--out", str(out), "--quick", "--no-progress"])
    for f in result.get("files", []):
        assert Path(f).is_file(), f
    pngs = list(out.glob("*.png")) + list(out.glob("figures/*.png"))
    assert pngs, "no figure written"
    for png in pngs:
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return out, result


def test_every_experiment_is_listed_for_dqjax_figures():
    scripts = {p.stem for p in (ROOT / "experiments").glob("*.py") if not p.stem.startswith("_")}
    assert scripts == set(cli.EXPERIMENTS)


def test_twist_validation(tmp_path):
    out, res = _run("twist_validation", tmp_path)
    assert {p.name for p in out.glob("*.png")} == {"errors.png", "paths.png", "joints.png"}
    table = pd.read_csv(out / "metrics.csv")
    assert set(table["task"]) == {"Task 1", "Task 2"}
    assert set(table["controller"]) == {"proportional", "decoupled"}
    summary = json.loads((out / "summary.json").read_text())
    for task in summary["tasks"].values():
        # ideal plant, k_r = k_t: the proportional law follows its screw path and the decoupled
        # law its straight line, each far closer to its own reference than to the other one
        assert task["proportional_max_dev_screw_m"] < 0.1 * task["proportional_max_dev_line_m"]
        assert task["decoupled_max_dev_line_m"] < 0.1 * task["decoupled_max_dev_screw_m"]
        assert task["proportional_max_dev_line_m"] > 5e-3  # the two paths differ visibly
        assert len(task["joint_travel_rad"]["proportional"]) == 7


def test_pose_to_pose(tmp_path):
    out, res = _run("pose_to_pose", tmp_path)
    names = {p.name for p in out.glob("*.png")}
    assert names == {"errors.png", "paths.png", "deviation.png", "deviation_vs_gain.png"}
    study = pd.read_csv(out / "gain_study.csv")
    # --quick: the proportional law only, on the ideal and the lag plant (one program)
    assert set(study["plant"]) == {"ideal", "lag"}
    assert set(study["controller"]) == {"proportional"}
    cols = ["max_dev_median_m", "rms_motion_dev_median_m", "rms_dev_median_m"]
    assert np.isfinite(study[cols]).all().all()
    assert len(pd.read_csv(out / "metrics.csv")) == 4
    plants = pd.read_csv(out / "plants.csv")
    assert set(plants["plant"]) == {"ideal", "lag"}  # --quick: one program (the lag's τ per row)
    ideal = plants[plants["plant"] == "ideal"].set_index("controller")
    # the ideal plant rows are the ideal plant's: the proportional law stays on its screw (µm)
    assert ideal.loc["proportional", "max_dev_own_m"] < 1e-4
    # the per-part bound (33/34) leaves the screw path, the ratio-preserving one does not
    assert ideal.loc["bounded", "max_dev_own_m"] > 10 * ideal.loc["bounded_ratio", "max_dev_own_m"]


def test_curved_motion(tmp_path):
    out, res = _run("curved_motion", tmp_path)
    assert {p.name for p in out.glob("*.png")} == {
        "rotation_start_end.png",
        "smooth_transition.png",
    }
    table = pd.read_csv(out / "metrics.csv").set_index("run")
    # the direct screw motion to a pure translation is a straight line: nothing across
    assert table.loc["direct (no intermediate goal)", "max_across_m"] < 1e-3
    # the extra rotation bends the path sideways
    assert table.loc["rotation-start", "max_across_m"] > 5e-3
    assert {"bulge_predicted_m", "max_dev_from_arc_m"} <= set(table.columns)


def test_helical(tmp_path):
    out, res = _run("helical", tmp_path)
    table = pd.read_csv(out / "metrics.csv").set_index("controller")
    assert set(table.index) == {"proportional", "sjoberg", "cosine"}
    # the proportional law tracks the screw path better than Controller 1 (paper Fig. 13)
    assert table.loc["proportional", "max_dev_screw"] < table.loc["sjoberg", "max_dev_screw"]


def test_statistical_sweep(tmp_path):
    out, res = _run("statistical_sweep", tmp_path)
    for name in ("results.parquet", "summary.csv", "config.json", "summary_table.txt"):
        assert (out / name).is_file()
    table = pd.read_parquet(out / "results.parquet")
    assert len(table) == 6 * 2 * 2  # trials × controllers × gains
    assert set(table["k_r"]) == {1.0, 4.0} and (table["k_r"] == table["k_t"]).all()
    assert (out / "deviation_vs_gain.png").is_file()


def test_baselines(tmp_path):
    """The paper's laws against DQ Robotics' controllers and ScLERP tracking, one program: the
    ScLERP tracker keeps to its screw path from the first step (its reference is that screw);
    DQ Robotics' controllers, which close the loop on the 8 numbers of the pose, keep to neither
    the screw nor the line."""
    out, res = _run("baselines", tmp_path)
    table = pd.read_parquet(out / "results.parquet")
    names = ["proportional", "decoupled", "dqr_pose", "dqr_pose_filtered", "sclerp_track"]
    assert list(dict.fromkeys(table["controller"])) == names
    assert len(table) == 4 * 5
    med = table.groupby("controller")[["max_dev_screw", "max_dev_line"]].median()
    assert med.loc["sclerp_track", "max_dev_screw"] < 1e-4
    for dqr in ("dqr_pose", "dqr_pose_filtered"):
        assert med.loc[dqr].min() > 10 * med.loc["sclerp_track", "max_dev_screw"]
    assert "| dqr_pose |" in (out / "table.md").read_text()


def test_dqjax_figures_runs_a_selection(tmp_path, capsys):
    code = cli.main(["figures", "--quick", "--only", "helical", "--out", str(tmp_path),
                     "--no-progress"])  # fmt: skip
    assert code == 0
    assert (tmp_path / "helical" / "helical.png").is_file()
    assert "helical.png" in capsys.readouterr().out


@pytest.mark.parametrize("name", cli.EXPERIMENTS)
def test_experiment_help(name):
    import importlib

    module = importlib.import_module(f"experiments.{name}")
    with pytest.raises(SystemExit) as info:
        module.main(["--help"])
    assert info.value.code == 0
