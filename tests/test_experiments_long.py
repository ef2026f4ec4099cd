"""Two of the longest experiments (theory checks, Panda limits) at their --quick size: a file of
their own, so that ``pytest -n 2 --dist loadfile`` can give them to another worker than the rest
of ``test_experiments.py`` (in one file they were the suite's critical path). The third, gain
tuning, runs in tests/test_notebooks.py, before the notebook that compiles the same programs."""

from __future__ import annotations

import json

import pandas as pd
from test_experiments import _run  # the same runner and output checks (tests/ is on sys.path)


def test_theory_checks(tmp_path):
    out, res = _run("theory_checks", tmp_path)
    assert {p.name for p in out.glob("*.png")} == {
        "controller1_closed_form.png",
        "bulge_closed_form.png",
        "translation_both_laws.png",
        "smooth_transition_gains.png",
        "eq40_printed.png",
        "random_goals.png",
    }
    s = json.loads((out / "summary.json").read_text())
    # Controller 1 keeps d_e = d_0 sin(θ_e/2)/sin(θ_0/2) (ideal plant, z = 1e-7), from t = 0 on
    c1 = s["1_controller1"]["z=1e-07"]
    assert max(c1["max_rel_d_minus_closed_form"]) < 0.02
    # a goal without rotation: both laws on the same (straight) path
    c3 = s["3_translation_both_laws"]["z=1e-07"]
    assert max(c3["max_distance_between_paths_m"]) < 1e-4
    assert max(c3["proportional_max_dev_line_m"]) < 1e-3
    table = pd.read_csv(out / "random_goals.csv")
    assert {"axis_distance", "pitch", "theta_0", "screw_bulge", "failure"} <= set(table.columns)
    assert set(pd.read_csv(out / "bulge.csv")["strategy"]) == {
        "rotation-start",
        "rotation-end",
        "smooth transition",
    }


def test_panda_limits(tmp_path):
    out, summary = _run("panda_limits", tmp_path)
    for name in ("solve.csv", "limits.csv", "check.csv", "summary.json"):
        assert (out / name).exists()
    claims = summary["claims"]
    assert claims["no_divergence"]
    assert claims["no_position_or_velocity_limit_exceeded"]
    assert claims["no_acceleration_or_jerk_limit_exceeded_without_a_stop"]
    assert claims["no_acceleration_or_jerk_limit_exceeded"]
