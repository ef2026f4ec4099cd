"""Sweep figures: a curve of many trials is drawn through few vertices without visible error."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from dqjax import plotting


def test_ecdf_of_many_values_is_thinned_within_its_resolution():
    rng = np.random.default_rng(0)
    values = np.r_[rng.lognormal(size=100_000), np.nan, np.inf]  # non-finite: not drawn
    fig, ax = plt.subplots()
    line = plotting.ecdf(ax, values)
    x, y = (np.asarray(a, float) for a in line.get_data())
    plt.close(fig)
    assert len(x) <= plotting.CURVE_POINTS + 1
    finite = np.sort(values[np.isfinite(values)])
    # the drawn steps pass through the exact ECDF (fractions of all 100,002 values) ...
    exact = np.searchsorted(finite, x[1:], side="right") / len(values)
    np.testing.assert_allclose(y[1:], exact, atol=1e-12)
    assert x[1] == finite[0] and x[-1] == finite[-1] and y[0] == 0.0
    # ... and between vertices the exact ECDF stays within 1/CURVE_POINTS of the drawn one
    grid = np.quantile(finite, np.linspace(0, 1, 20_001))
    drawn = y[np.searchsorted(x, grid, side="right") - 1]
    true = np.searchsorted(finite, grid, side="right") / len(values)
    assert np.max(np.abs(drawn - true)) <= 1.0 / plotting.CURVE_POINTS + 1e-9


def test_ecdf_of_few_values_is_exact():
    fig, ax = plt.subplots()
    line = plotting.ecdf(ax, [3.0, 1.0, 2.0, 2.0])
    x, y = (np.asarray(a, float) for a in line.get_data())
    plt.close(fig)
    np.testing.assert_array_equal(x, [1.0, 1.0, 2.0, 2.0, 3.0])
    np.testing.assert_array_equal(y, [0.0, 0.25, 0.5, 0.75, 1.0])
