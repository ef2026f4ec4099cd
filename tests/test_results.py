"""Result tables: gain grids, summaries (vs numpy and scipy's Wilson interval), Parquet round trip,
and evaluate (reproducible, chunking-invariant, NaN-free, diverged trials counted but excluded)."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
from scipy.stats import binomtest

from dqjax import dq, results, trials
from dqjax.controllers import get_controller
from dqjax.kinematics import forward_kinematics, panda
from dqjax.loop import metric_names, rollout

STEPS = 300


@pytest.fixture(scope="module")
def chain():
    return panda()


def test_gain_settings_grid_and_filtering():
    s = results.gain_settings(
        "proportional", {"k_r": [1.0, 2.0], "k_t": 3.0, "theta_mu": [0.1, 0.2]}
    )
    assert s == [{"k_r": 1.0, "k_t": 3.0}, {"k_r": 2.0, "k_t": 3.0}]  # theta_mu dropped, deduped
    b = results.gain_settings("bounded", {"k_r": [1.0, 2.0], "theta_mu": [0.1, 0.2]})
    assert len(b) == 4 and all(set(x) == {"k_r", "k_t", "theta_mu", "d_mu"} for x in b)
    assert results.gain_settings("sjoberg") == [{"k": 1.0}]
    per = results.gain_settings(
        "cosine", {"cosine": [{"k": 2.0}, {"k": 4.0}], "sjoberg": {"k": 9.0}}
    )
    assert per == [{"k": 2.0}, {"k": 4.0}]
    with pytest.raises(ValueError, match="k_r"):
        results.gain_settings("proportional", {"k_r": -1.0})
    with pytest.raises(TypeError):
        results.gain_settings("proportional", 3.0)


@pytest.mark.parametrize("k,n", [(0, 10), (3, 10), (10, 10), (57, 120), (1, 1)])
def test_wilson_interval_vs_scipy(k, n):
    lo, hi = results.wilson_interval(k, n, 0.95)
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    np.testing.assert_allclose([lo, hi], [ci.low, ci.high], atol=1e-12)
    lo0, hi0 = results.wilson_interval(0, 0)
    assert (lo0, hi0) == (0.0, 1.0)


def _synthetic_table(rng, n=40):
    t = pd.DataFrame(
        {
            "trial": np.arange(n),
            "controller": np.where(np.arange(n) < n // 2, "a", "b"),
            "k_r": 1.0,
            "valid": rng.random(n) > 0.1,
            "diverged": rng.random(n) > 0.85,
            "converged": rng.random(n) > 0.3,
            "t_converge": rng.random(n),
            "final_pos_err": rng.random(n),
            "path_length": rng.random(n),
        }
    )
    return t


def test_summarize_vs_numpy():
    rng = np.random.default_rng(0)
    t = _synthetic_table(rng)
    s = results.summarize(t, by=["controller"])
    assert list(s["controller"]) == ["a", "b"]
    for _, row in s.iterrows():
        g = t[t["controller"] == row["controller"]]
        used = g[g["valid"] & ~g["diverged"]]
        conv = used[used["converged"]]
        assert row["n_trials"] == len(g)
        assert row["n_invalid"] == (~g["valid"]).sum()
        assert row["n_diverged"] == (g["valid"] & g["diverged"]).sum()
        assert row["n_stat"] == len(used)
        assert row["n_converged"] == len(conv)
        # one definition of success: every trial counts, invalid and diverged ones as failures
        assert row["success_rate"] == pytest.approx(len(conv) / len(g))
        ci = binomtest(len(conv), len(g)).proportion_ci(method="wilson")
        assert row["success_lo"] == pytest.approx(ci.low)
        assert row["success_hi"] == pytest.approx(ci.high)
        x = used["final_pos_err"].to_numpy()
        assert row["final_pos_err_median"] == pytest.approx(np.median(x))
        assert row["final_pos_err_q25"] == pytest.approx(np.quantile(x, 0.25))
        assert row["final_pos_err_q75"] == pytest.approx(np.quantile(x, 0.75))
        assert row["final_pos_err_mean"] == pytest.approx(np.mean(x))
        # t_converge over converged (and used) trials only
        assert row["t_converge_median"] == pytest.approx(np.median(conv["t_converge"]))
    # default grouping: the configuration columns, not trial/valid/metrics/gains (the `setting`
    # label names the gains)
    assert results.default_grouping(t) == ["controller"]
    assert results.default_grouping(t.assign(setting="k_r=1")) == ["controller", "setting"]
    with pytest.raises(ValueError, match="nope"):
        results.summarize(t, by=["nope"])


def test_parquet_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    t = _synthetic_table(rng)
    t["joint_limit_hits"] = np.arange(len(t), dtype=np.int32)
    path = results.write_parquet(t, tmp_path / "sub" / "table.parquet")
    back = results.read_parquet(path)
    pd.testing.assert_frame_equal(back, t)


@pytest.fixture(scope="module")
def small_trials(chain):
    tr = trials.configuration_goals(chain, __import__("jax").random.PRNGKey(7), 5, margin=0.3)
    # a NaN start in trial 4
    return dataclasses.replace(tr, q0=tr.q0.at[4].set(jnp.nan))


def _evaluate_small(chain, small_trials, **kw):
    """The evaluation every test here compares: 2 controllers × 2 gain settings × 5 trials."""
    return results.evaluate(
        chain,
        small_trials,
        controllers=("proportional", "decoupled"),
        gains={"k_r": [2.0, 4.0], "k_t": 3.0},
        steps=STEPS,
        chunk_size=4,
        seed=7,
        **kw,
    )


@pytest.fixture(scope="module")
def evaluated(chain, small_trials):
    return _evaluate_small(chain, small_trials)


def test_evaluate_table(evaluated, small_trials):
    table = evaluated.table
    assert len(table) == 2 * 2 * 5  # controllers × gain settings × trials
    for col in [
        "trial",
        "controller",
        "k_r",
        "k_t",
        "plant",
        "dt",
        "steps",
        "seed",
        "theta_0",
        "d_0",
        "q0_1",
        "q0_7",
        *metric_names(),
    ]:
        assert col in table.columns, col
    # the default plant is "panda" (its options: the limiter's mode and the lag tau)
    assert list(table.columns) == results.table_columns(
        plant_columns=["plant_mode", "plant_tau"],
        info=[],
    )
    assert list(table.columns) == list(results.TABLE_COLUMNS)
    assert set(table["plant"]) == {"panda"} and set(table["solve_frame"]) == {"flange"}
    # NaN-free, but for the gains a row's controller does not read and the pitch of a trial
    # without a rotation (here: the NaN start)
    assert not table.drop(columns=[*results.GAIN_COLUMNS, "pitch"]).isna().any().any()
    assert table.loc[table["trial"] != 4, "pitch"].notna().all()
    for _, row in table.drop_duplicates("controller").iterrows():
        reads = set(get_controller(row["controller"]).gain_names)
        for g in results.GAIN_COLUMNS:
            assert np.isnan(row[g]) == (g not in reads), (row["controller"], g)
    nan_rows = table[table["trial"] == 4]
    assert nan_rows["diverged"].all() and not nan_rows["converged"].any()
    assert not table[table["trial"] != 4]["diverged"].any()
    assert set(table["seed"]) == {7}
    # descriptors: theta_0 is the initial error angle in [0, π]
    assert ((table["theta_0"] >= 0) & (table["theta_0"] <= np.pi)).all()
    s = evaluated.summary
    assert len(s) == 4
    assert (s["n_trials"] == 5).all() and (s["n_diverged"] == 1).all() and (s["n_stat"] == 4).all()
    assert (s["success_rate"] <= 4 / 5).all()  # the diverged trial counts as a failure


def test_evaluate_matches_rollout_and_is_reproducible(chain, small_trials, evaluated):
    """Every controller and gain setting runs in one compiled batch (controllers as data), and
    chunking (with padding) does not change a trial's numbers: each row equals its controller's
    own rollout (float64); same seed, same table."""
    for controller in ("proportional", "decoupled"):
        rows = evaluated.table[
            (evaluated.table["controller"] == controller) & (evaluated.table["k_r"] == 4.0)
        ]
        direct = rollout(
            chain,
            controller,
            {"k_r": jnp.full(5, 4.0), "k_t": jnp.full(5, 3.0)},
            small_trials.q0,
            small_trials.goal,
            steps=STEPS,
        )
        for name, v in direct.metrics.items():
            np.testing.assert_allclose(
                rows[name].to_numpy(dtype=float),
                np.asarray(v, float),
                rtol=1e-10,
                atol=1e-13,
                err_msg=f"{controller}: {name}",
            )
    again = _evaluate_small(chain, small_trials)
    pd.testing.assert_frame_equal(again.table, evaluated.table)


def test_compile_only_starts_no_worker_processes(chain, small_trials, monkeypatch):
    """``evaluate(compile_only=True)`` compiles in this process: with ``workers`` it starts no
    worker processes (which would only be stopped again), and returns ``None``."""

    def no_workers(*args, **kwargs):
        raise AssertionError("worker processes started for a compile-only evaluation")

    monkeypatch.setattr(results, "_worker_pool", no_workers)
    assert _evaluate_small(chain, small_trials, workers=2, compile_only=True) is None


def test_evaluate_in_worker_processes_gives_the_same_table(chain, small_trials, evaluated):
    """Chunks run by two pinned worker processes (dqjax.parallel.CoreWorkers) give the table of
    the in-process evaluation, NaN trial included."""
    in_workers = _evaluate_small(chain, small_trials, workers=2)
    pd.testing.assert_frame_equal(in_workers.table, evaluated.table)
    with pytest.raises(ValueError, match="workers must be a non-negative integer"):
        results.evaluate(chain, small_trials, steps=STEPS, workers=-1)


def test_evaluate_from_seed_and_plants(chain):
    def run(seed):  # the same programs for every seed
        return results.evaluate(
            chain,
            3,
            controllers=("proportional",),
            steps=50,
            seed=seed,
            chunk_size=3,
            plant=["ideal", ("lag", {"tau": 0.03})],
        )

    a, b, c = run(3), run(3), run(4)
    pd.testing.assert_frame_equal(a.table, b.table)
    assert set(a.table["plant"]) == {"ideal", "lag"}
    assert set(a.table["plant_tau"]) == {0.0, 0.03}
    assert not np.allclose(c.table["q0_1"], a.table["q0_1"])
    with pytest.raises(TypeError, match="trials"):
        results.evaluate(chain, "abc")


def test_kaplan_meier_median_of_a_hand_worked_censored_sample():
    """times 1..6, converged at 1, 2, 4 and 6; censored at 3 and 5 (did not converge by then):
    S(1) = 5/6, S(2) = 4/6, S(4) = 4/6 · 2/3 = 4/9, S(6) = 0 — the median is 4."""
    t = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    event = np.array([True, True, False, True, False, True])
    times, s, (lo, hi) = results.kaplan_meier(t, event)
    np.testing.assert_allclose(s[np.searchsorted(times, [1, 2, 4, 6])], [5 / 6, 4 / 6, 4 / 9, 0])
    med, m_lo, m_hi = results.km_median(t, event)
    assert med == 4.0
    # the log-log band at t = 2 by hand: Greenwood V = Σ d/(n(n−d)), then
    # S^exp(±z √V / log S)
    v = 1 / (6 * 5) + 1 / (5 * 4)
    z = 1.959963984540054
    se = np.sqrt(v) / abs(np.log(4 / 6))
    band = sorted([(4 / 6) ** np.exp(z * se), (4 / 6) ** np.exp(-z * se)])
    k = np.searchsorted(times, 2.0)
    np.testing.assert_allclose([lo[k], hi[k]], band, rtol=1e-10)
    assert m_lo <= med <= m_hi
    # fewer than half converged: the median is beyond the horizon (inf), not a number
    assert results.km_median(t, np.array([True, False, False, False, False, False]))[0] == np.inf
    # survivorship: 3 of 10 converge fast; the survivors' median says 1 s, Kaplan-Meier > T
    t10 = np.r_[np.ones(3), np.full(7, 4.0)]
    ev10 = np.r_[np.ones(3, bool), np.zeros(7, bool)]
    assert np.median(t10[ev10]) == 1.0 and results.km_median(t10, ev10)[0] == np.inf


def test_summary_time_is_kaplan_meier_over_all_trials():
    rng = np.random.default_rng(5)
    t = _synthetic_table(rng).assign(steps=100, dt=0.01)
    t["t_converge"] = np.where(t["converged"], rng.random(len(t)), 1.0)
    s = results.summarize(t, by=["controller"])
    for _, row in s.iterrows():
        g = t[t["controller"] == row["controller"]]
        ok = (g["valid"] & ~g["diverged"] & g["converged"]).to_numpy()
        times = np.where(ok, g["t_converge"], 1.0)
        assert row["t_converge_km_median"] == results.km_median(times, ok)[0]


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_device_sigma_min_equals_numpy_svd(chain, dtype):
    """The accelerator's σ_min of the failure causes (run here on the CPU) against numpy's SVD,
    at random and at singular configurations (stretched elbow, σ_min ≈ 5e-4; aligned wrist)."""
    from dqjax.kinematics import geometric_jacobian

    rng = np.random.default_rng(3)
    q = rng.uniform(chain.lower, chain.upper, (64, chain.n_joints))
    q[0] = [0.1, 0.3, -0.2, -0.4620884638868407, 0.4, 1.5, 0.3]
    q[1] = [0.1, 0.3, -0.2, -1.5, -np.pi / 2, -0.24971, 0.3]
    got = np.asarray(results._sigma_min_program(chain, jnp.asarray(q, dtype)))
    J = np.asarray(geometric_jacobian(chain, np.asarray(q, "float64")))
    want = np.linalg.svd(J, compute_uv=False)[..., -1]
    assert got.dtype == dtype
    assert want[0] < 1e-3 and want[1] < 1e-3
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-5 if dtype == "float32" else 1e-12)


def test_each_failure_cause_is_produced_by_a_constructed_trial(chain):
    """A goal past a joint limit, a goal beyond reach (the arm stretches to its elbow
    singularity), a trial the sampler flagged unreachable, a NaN start, a normal goal and one
    too far for the horizon: the six causes, decided from recorded facts."""
    ready = np.asarray(trials.READY)
    q0 = np.tile(ready, (6, 1))
    qg = q0.copy()
    q0[0, 0] = 2.6
    qg[0] = q0[0]
    qg[0, 0] = 3.6  # joint 1 past its limit of 2.8973
    qg[4, 3] += 0.3  # reachable in time
    qg[5, 0] += 1.5  # reachable, not within the horizon
    goal = np.array(forward_kinematics(chain, jnp.asarray(qg)))
    goal[1] = np.asarray(dq.from_translation_rotation(jnp.asarray([1.5, 0.0, 0.4]), goal[1, :4]))
    q0[3, 0] = np.nan
    valid = np.ones(6, bool)
    valid[2] = False
    tr = trials.Trials(
        q0=jnp.asarray(q0), goal=jnp.asarray(goal), valid=jnp.asarray(valid),
        reason=jnp.zeros(6, jnp.int32), q_goal=jnp.asarray(qg), info={}, key=None,
        kind="constructed",
    )  # fmt: skip
    res = results.evaluate(
        chain, tr, controllers=("proportional",), gains={"k_r": 4.0, "k_t": 4.0}, steps=1500
    )
    t = res.table
    assert list(t["failure"]) == [
        "joint_limit", "singular", "unreachable", "diverged", "none", "timeout"
    ]  # fmt: skip
    assert t["limit_margin_final"][0] <= results.LIMIT_MARGIN  # the panda plant stops it there
    assert t["sigma_min_final"][1] < results.SINGULAR_SIGMA
    assert -0.6 < t["final_q_4"][1] < -0.4  # near the straight elbow (q4 ≈ −0.47 with its offsets)
    s = res.summary.iloc[0]
    assert (s["n_unreachable"], s["n_diverged"], s["n_joint_limit"]) == (1, 1, 1)
    assert (s["n_singular"], s["n_timeout"], s["n_converged"]) == (1, 1, 1)
    assert s["success_rate"] == pytest.approx(1 / 6)


def test_a_plants_own_metrics_stay_nan_in_other_plants_rows():
    """A mixed table (e.g. "ideal" and "mjx" rows): the "mjx" plant's torques are NaN in the
    ideal rows (not "zero torque"), while a non-finite ordinary metric is still written as 0."""
    table = pd.DataFrame(
        {
            "plant": ["ideal", "mjx"],
            "peak_torque_1": [np.nan, 12.5],
            "max_dev_screw": [np.nan, 1e-3],
            "k_r": [np.nan, 1.0],
        }
    )
    out = results._nan_free(table.copy(), {"peak_torque_1"})
    assert np.isnan(out["peak_torque_1"][0]) and out["peak_torque_1"][1] == 12.5
    assert out["max_dev_screw"][0] == 0.0
    assert np.isnan(out["k_r"][0])
