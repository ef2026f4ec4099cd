"""Sweep machinery: config loading/validation, chunks, resume, summary statistics.

Most tests use a fake evaluator (numbers derived from the trial index) so that the chunk and
resume logic is tested in milliseconds; ``test_real_sweep_*`` runs the real rollout at a tiny size.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
import sweep_fakes
from scipy import stats

from dqjax import config, results, sweep
from dqjax.config import ConfigError, SweepConfig
from dqjax.controllers import get_controller

# ------------------------------------------------------------------------------------------------
# A fake evaluator: deterministic per (trial, setting), independent of the chunking.

CALLS: list[tuple[int, int]] = []


def fake_context(cfg):
    return {"settings": sweep.controller_settings(cfg)}


def fake_evaluate(cfg, ctx, start, stop):
    CALLS.append((start, stop))
    return sweep_fakes.fake_rows(cfg.seed, ctx["settings"], start, stop)


def small(tmp_path, **kw):
    values = dict(trials=10, chunk_size=3, controllers=["proportional", "decoupled"], out=tmp_path)
    values.update(kw)
    values["out"] = str(values["out"])
    return config.from_mapping(values)


def run(cfg, **kw):
    return sweep.run_sweep(
        cfg,
        progress=False,
        context_builder=fake_context,
        evaluate_chunk=fake_evaluate,
        log=lambda msg: None,
        **kw,
    )


# ------------------------------------------------------------------------------------------------
# Config


def test_config_defaults_are_valid_and_roundtrip_json(tmp_path):
    cfg = SweepConfig()
    config.validate(cfg)
    path = tmp_path / "c.json"
    path.write_text(json.dumps(config.to_dict(cfg)))
    again = config.from_mapping(config.load_config_file(path))
    assert again == cfg
    assert cfg.steps == round(cfg.duration * 970)


def test_config_toml(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(
        'controllers = ["proportional", "cosine"]\ntrials = 7\nplant = "lag"\ntau = 0.05\n'
        "angle_range = [0.2, 0.4]\n[gains]\nk_r = [0.5, 2]\nk = [3]\n"
    )
    cfg = config.from_mapping(config.load_config_file(path))
    assert cfg.controllers == ("proportional", "cosine")
    assert cfg.trials == 7 and cfg.plant == "lag" and cfg.tau == 0.05
    assert cfg.angle_range == (0.2, 0.4)
    assert cfg.gains["k_r"] == (0.5, 2.0) and cfg.gains["k"] == (3.0,)
    assert "k_t" not in cfg.gains  # not given: each controller's own default


@pytest.mark.parametrize(
    "values, words",
    [
        ({"controllers": ["nope"]}, ["unknown controller", "nope", "proportional"]),
        ({"gains": {"k_r": [-1]}}, ["k_r", "positive"]),
        ({"gains": {"k_r": [0]}}, ["k_r", "positive"]),
        ({"gains": {"kx": [1]}}, ["unknown gain", "kx"]),
        ({"trials": 0}, ["trials"]),
        ({"trials": 2.5}, ["trials", "integer"]),
        ({"chunk_size": 0}, ["chunk_size"]),
        ({"plant": "real"}, ["plant", "ideal"]),
        ({"goal": "x"}, ["goal", "screw"]),
        ({"dt": 0}, ["dt"]),
        ({"duration": -1}, ["duration"]),
        ({"angle_range": [1, 0.5]}, ["angle_range"]),
        ({"angle_range": [0, 4]}, ["angle_range", "pi"]),
        ({"tau": "abc"}, ["tau", "number"]),
        ({"bogus": 1}, ["unknown config key", "bogus"]),
    ],
)
def test_config_errors_name_the_setting(values, words):
    with pytest.raises(ConfigError) as info:
        config.from_mapping(values)
    msg = str(info.value)
    assert "\n" not in msg
    for w in words:
        assert w in msg


def test_config_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        config.load_config_file(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("trials = = 3")
    with pytest.raises(ConfigError, match="cannot be parsed"):
        config.load_config_file(bad)
    yaml = tmp_path / "c.yaml"
    yaml.write_text("trials: 3")
    with pytest.raises(ConfigError, match=".toml or .json"):
        config.load_config_file(yaml)


def test_gain_grid_is_per_controller():
    cfg = config.from_mapping(
        {
            "controllers": ["proportional", "bounded", "cosine"],
            "gains": {"k_r": [1, 2], "k_t": [1], "theta_mu": [0.1, 0.2, 0.3], "k": [5]},
        }
    )
    settings = sweep.controller_settings(cfg)
    count = {}
    for name, gains in settings:
        count[name] = count.get(name, 0) + 1
        from dqjax.controllers import get_controller

        assert set(gains) == set(get_controller(name).gain_names)
    # proportional reads k_r, k_t: 2 settings, not 2 × 3 (theta_mu does not apply to it)
    assert count == {"proportional": 2, "bounded": 6, "cosine": 1}
    assert {g["k"] for n, g in settings if n == "cosine"} == {5.0}


# ------------------------------------------------------------------------------------------------
# Chunks and resume


def test_sweep_writes_every_file(tmp_path):
    cfg = small(tmp_path)
    res = run(cfg)
    assert res.complete
    for name in ("config.json", "results.parquet", "summary.csv"):
        assert (tmp_path / name).is_file()
    assert len(list((tmp_path / "chunks").glob("chunk-*.parquet"))) == cfg.n_chunks == 4
    pngs = {p.name for p in (tmp_path / "figures").glob("*.png")}
    assert pngs == {
        "survival.png",
        "path_deviation.png",
        "joint_travel.png",
        "success_rate.png",
    }
    table = pd.read_parquet(tmp_path / "results.parquet")
    assert len(table) == 10 * 2  # trials × settings
    assert sorted(table["trial"].unique()) == list(range(10))
    stored = json.loads((tmp_path / "config.json").read_text())
    assert stored["trials"] == 10 and stored["steps"] == cfg.steps
    assert not list(tmp_path.rglob(".*tmp*"))  # no temporary files left behind


def test_resume_after_stop_gives_the_same_table(tmp_path):
    full = run(small(tmp_path / "a")).table
    CALLS.clear()
    cfg = small(tmp_path / "b")
    part = run(cfg, stop_after=2)
    assert not part.complete and CALLS == [(0, 3), (3, 6)]
    assert not (tmp_path / "b" / "results.parquet").exists()
    CALLS.clear()
    res = run(cfg, resume=True)
    assert res.complete
    assert CALLS == [(6, 9), (9, 10)]  # only the missing chunks are computed
    pd.testing.assert_frame_equal(res.table, full)
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "b" / "results.parquet"), full)


def test_resume_recomputes_a_deleted_or_broken_chunk(tmp_path):
    cfg = small(tmp_path)
    full = run(cfg).table
    sweep.chunk_path(tmp_path, 3).unlink()
    sweep.chunk_path(tmp_path, 1).write_bytes(b"not parquet")
    CALLS.clear()
    res = run(cfg, resume=True)
    assert sorted(CALLS) == [(3, 6), (9, 10)]
    pd.testing.assert_frame_equal(res.table, full)


def test_resume_with_other_config_is_refused(tmp_path):
    run(small(tmp_path), stop_after=1)
    with pytest.raises(ConfigError, match="seed: stored 0, now 1"):
        run(small(tmp_path, seed=1), resume=True)
    # device and output folder do not change the numbers: allowed
    run(small(tmp_path, device="cpu"), resume=True)


def test_existing_sweep_needs_resume_or_overwrite(tmp_path):
    run(small(tmp_path))
    with pytest.raises(ConfigError, match="already holds a sweep"):
        run(small(tmp_path))
    res = run(small(tmp_path, trials=4), overwrite=True)
    assert len(res.table) == 8
    assert len(list((tmp_path / "chunks").glob("*.parquet"))) == 2


def test_unwritable_folder(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(ConfigError, match="not writable"):
        run(small(blocker / "sub"))


# ------------------------------------------------------------------------------------------------
# Summary statistics against scipy


def test_summary_intervals_match_scipy():
    rng = np.random.default_rng(3)
    n = 400
    conv = rng.random(n) < 0.7
    t = rng.exponential(2.0, n)
    table = pd.DataFrame(
        {
            "controller": "proportional",
            "setting": "k_r=1",
            "converged": conv,
            "diverged": np.r_[np.zeros(n - 5, bool), np.ones(5, bool)],
            "t_converge": t,
        }
    )
    s = results.summarize(table).iloc[0]
    ok = conv & ~table["diverged"].to_numpy()
    ci = stats.binomtest(int(ok.sum()), n).proportion_ci(method="wilson")
    assert s["success_rate"] == pytest.approx(ok.mean())
    assert s["success_lo"] == pytest.approx(ci.low, abs=1e-9)
    assert s["success_hi"] == pytest.approx(ci.high, abs=1e-9)
    assert s["n_diverged"] == 5
    assert s["t_converge_median"] == pytest.approx(np.median(t[ok]))
    # the order-statistic interval brackets the median and covers ~95 % of the binomial mass
    lo, hi = s["t_converge_lo"], s["t_converge_hi"]
    x = np.sort(t[ok])
    k_lo, k_hi = np.searchsorted(x, lo), np.searchsorted(x, hi)
    coverage = stats.binom(len(x), 0.5).cdf(k_hi - 1) - stats.binom(len(x), 0.5).cdf(k_lo - 1)
    assert lo < s["t_converge_median"] < hi
    assert 0.94 < coverage < 0.97


@pytest.mark.parametrize("n", [1, 2, 3, 10, 401])
@pytest.mark.parametrize("non_finite", [None, np.inf, np.nan])
def test_summary_quartiles_and_mean_are_numpys(n, non_finite):
    """The summary's median, quartiles and mean (order statistics of one sort) equal numpy's
    ``median``/``quantile``/``mean`` of the same rows, non-finite values as numpy treats them
    (the median and its interval over the finite values)."""
    rng = np.random.default_rng(n)
    x = rng.lognormal(size=n)
    if non_finite is not None:
        x[rng.integers(n)] = non_finite
    table = pd.DataFrame({"controller": "proportional", "converged": True, "joint_travel": x})
    s = results.summarize(table).iloc[0]
    finite = x[np.isfinite(x)]
    np.testing.assert_array_equal(
        [s["joint_travel_median"], s["joint_travel_q25"], s["joint_travel_q75"]],
        [np.median(finite) if finite.size else np.nan, *np.quantile(x, [0.25, 0.75])],
    )
    assert s["joint_travel_mean"] == np.mean(x) or np.isnan(np.mean(x))


@pytest.mark.parametrize("shuffled", [False, True], ids=["contiguous-groups", "interleaved"])
def test_summary_groups_match_a_pandas_groupby(shuffled):
    """Each group's counts, Kaplan–Meier median and metric medians equal those computed from a
    plain ``pandas`` groupby (first-appearance order, a missing key its own group), whether a
    group's rows are contiguous (a sweep's table) or interleaved with other groups'."""
    rng = np.random.default_rng(7)
    n = 600
    table = pd.DataFrame(
        {
            "controller": rng.choice(["a", "b", "c"], n),
            "plant": rng.choice(["ideal", None], n),
            "valid": rng.random(n) < 0.9,
            "diverged": rng.random(n) < 0.05,
            "converged": rng.random(n) < 0.6,
            "t_converge": rng.exponential(1.0, n),
            "steps": 100,
            "dt": 0.02,
            "failure": rng.choice(["none", "singular", "timeout"], n),
            "joint_travel": rng.lognormal(size=n),
            "tau": np.where(np.arange(n) == 17, np.nan, 0.02),  # constant but for one row
        }
    )
    if not shuffled:
        table = table.sort_values(["controller", "plant"], kind="stable", na_position="last")
        table = table.reset_index(drop=True)
    by = ["controller", "plant", "dt", "tau"]  # dt constant: no group of its own
    s = results.summarize(table, by=by)
    groups = list(table.groupby(by, sort=False, dropna=False))
    assert len(s) == len(groups)
    for (key, g), (_, row) in zip(groups, s.iterrows(), strict=True):
        same = [(a == b) or (pd.isna(a) and pd.isna(b)) for a, b in zip(row[by], key, strict=True)]
        assert all(same), (key, tuple(row[by]))
        ok = g["valid"] & ~g["diverged"]
        conv = ok & g["converged"]
        assert row["n_trials"] == len(g) and row["n_converged"] == conv.sum()
        assert row["n_invalid"] == (~g["valid"]).sum() and row["n_stat"] == ok.sum()
        assert row["n_singular"] == (g["failure"] == "singular").sum()
        assert row["joint_travel_median"] == np.median(g.loc[ok, "joint_travel"])
        km = results.km_median(np.where(conv, g["t_converge"], 2.0), conv.to_numpy())
        assert row["t_converge_km_median"] == km[0]


def test_summary_handles_empty_groups():
    table = pd.DataFrame(
        {
            "controller": ["a", "a"],
            "setting": ["", ""],
            "converged": [False, False],
            "t_converge": [1.0, 2.0],
        }
    )
    s = results.summarize(table).iloc[0]
    assert s["success_rate"] == 0 and s["success_lo"] == 0
    assert math.isnan(s["t_converge_median"])  # no converged trial
    text = results.format_summary(results.summarize(table))
    assert "a" in text and "0.0" in text


def test_k_all_ties_the_gains_of_every_controller():
    cfg = config.from_mapping(
        {"controllers": ["proportional", "sjoberg", "bounded"], "gains": {"k_all": [0.5, 2]}}
    )
    settings = sweep.controller_settings(cfg)
    assert len(settings) == 6
    for name, g in settings:
        tied = [g[k] for k in ("k_r", "k_t", "k") if k in g]
        assert tied and len(set(tied)) == 1 and tied[0] in (0.5, 2.0)
        assert "k_all" not in g  # a grid shorthand, not a gain
        if name == "bounded":  # bounds are not tied to the gain: the controller's defaults
            defaults = get_controller("bounded").default_gains
            assert g["theta_mu"] == defaults["theta_mu"] and g["d_mu"] == defaults["d_mu"]
    assert results.setting_label(settings[0][1]) == "k_r=0.5 k_t=0.5"


def test_fusion_boundaries_are_a_speed_setting_of_the_sweep():
    cfg = config.from_mapping({"fusion_boundaries": "everywhere"})
    config.validate(cfg)
    assert sweep._evaluate_kwargs(cfg, [])["fusion_boundaries"] == "everywhere"
    assert sweep._evaluate_kwargs(SweepConfig(), [])["fusion_boundaries"] is True
    assert (
        sweep._evaluate_kwargs(SweepConfig(fusion_boundaries="none"), [])["fusion_boundaries"]
        is False
    )
    # not part of the numbers' identity: a resumed sweep may change it, like the device
    assert config.identity(cfg) == config.identity(SweepConfig())
    with pytest.raises(ConfigError, match="fusion_boundaries"):
        config.validate(config.from_mapping({"fusion_boundaries": "gpu"}))
    with pytest.raises(ConfigError, match="fusion_boundaries"):
        config.from_mapping({"fusion_boundaries": True})


def _chunk_tables(rng, n_trials=23, chunk=7, controllers=("sjoberg", "proportional"), gains=2):
    """Chunk tables as a sweep writes them: per chunk, one run per (controller, setting) of the
    chunk's trials in order; the settings in the chunk as ``evaluate`` lists them."""
    settings = [(c, g) for c in controllers for g in range(gains)]
    tables = []
    for start in range(0, n_trials, chunk):
        trials = np.arange(start, min(start + chunk, n_trials))
        rows = [
            pd.DataFrame({"trial": trials, "controller": c, "setting_index": g,
                          "x": rng.normal(size=len(trials))})
            for c, g in settings
        ]  # fmt: skip
        tables.append(pd.concat(rows, ignore_index=True))
    return tables


@pytest.mark.parametrize("case", ["sweep-chunks", "interleaved", "repeated-keys", "one-table"])
def test_merge_equals_concatenating_and_sorting(case, monkeypatch):
    """``sweep._merge`` (runs of rows put in order) gives the table of the stable sort of the
    concatenated chunks (``sweep._order``), also where its runs do not apply (trials of two
    tables interleaved, keys repeated: the sort is done instead) — and the sweep's order is
    the controllers as configured, then the setting, then the trial."""
    rng = np.random.default_rng(0)
    cfg = config.from_mapping({"controllers": ["proportional", "sjoberg"], "out": "x"})
    tables = _chunk_tables(rng)
    if case == "interleaved":  # chunk 0 takes odd trials of chunk 1's span
        tables[0] = tables[0].assign(trial=tables[0]["trial"] * 2 + 1)
    elif case == "repeated-keys":
        tables[2] = tables[1].assign(x=rng.normal(size=len(tables[1])))
    elif case == "one-table":
        tables = [pd.concat(tables, ignore_index=True).sample(frac=1.0, random_state=1)]
    sorted_ = []
    order = sweep._order
    monkeypatch.setattr(sweep, "_order", lambda t, c: sorted_.append(1) or order(t, c))
    merged = sweep._merge(tables, cfg)
    assert bool(sorted_) == (case in ("interleaved", "repeated-keys", "one-table")), case
    expected = order(pd.concat(tables, ignore_index=True), cfg)
    pd.testing.assert_frame_equal(merged, expected)
    # the order itself, from a plain Python sort of the rows' keys (stable: chunk order)
    rank = {"proportional": 0, "sjoberg": 1}
    rows = [r for t in tables for r in t.itertuples(index=False)]
    rows.sort(key=lambda r: (rank[r.controller], r.setting_index, r.trial))
    assert list(merged["x"]) == [r.x for r in rows]
    assert len(merged) == sum(len(t) for t in tables)
