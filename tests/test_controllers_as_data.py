"""Several controllers in one compiled rollout (``dqjax.rollout(chain, (c1, c2), ...,
controller_index=...)``): each row's numbers are those of its controller run alone."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dqjax import loop, trials
from dqjax.controllers import gain_table, gain_union
from dqjax.errors import InputError
from dqjax.kinematics import panda

STEPS = 40


@pytest.fixture(scope="module")
def chain():
    return panda()


def test_mixed_batch_equals_each_controller_alone_float32(chain):
    """A bounded law (spatial twist, bound violations counted), the decoupled law (geometric
    twist) and Controller 1, interleaved in one batch with per-row gains, on the panda plant;
    against each law's own rollout (float32: the same operations, so rounding-level agreement)."""
    tr = trials.configuration_goals(chain, jax.random.PRNGKey(5), 6, margin=0.3, dtype="float32")
    laws = ("bounded", "decoupled", "sjoberg")
    index = np.array([0, 1, 2, 1, 0, 2])
    k_r = np.array([2.0, 3.0, 1.0, 1.5, 4.0, 1.0], np.float32)
    k = np.array([1.0, 1.0, 2.5, 1.0, 1.0, 0.7], np.float32)
    bounds = {"theta_mu": 0.2, "d_mu": 0.05}  # tight: the bounded rows saturate
    mixed = loop.rollout(
        chain, laws, {"k_r": k_r, "k": k, **bounds}, tr.q0, tr.goal, steps=STEPS,
        controller_index=index,
    )  # fmt: skip
    alone = {
        "bounded": {"k_r": k_r, "k_t": 1.0, **bounds},
        "decoupled": {"k_r": k_r, "k_t": 1.0},
        "sjoberg": {"k": k},
    }
    for i, name in enumerate(laws):
        rows = index == i
        ref = loop.rollout(chain, name, alone[name], tr.q0, tr.goal, steps=STEPS)
        for metric, value in ref.metrics.items():
            np.testing.assert_allclose(
                np.asarray(mixed.metrics[metric])[rows],
                np.asarray(value)[rows],
                rtol=2e-5,
                atol=2e-6,
                err_msg=f"{name}: {metric}",
            )
    violations = np.asarray(mixed.metrics["bound_violations"])
    assert violations[index != 0].sum() == 0  # only bounded laws count violations
    # the bounds hold on the bounded rows (their own rollout counts none either)
    assert (violations[index == 0] == 0).all()
    assert np.asarray(mixed.metrics["peak_omega"])[index == 0].max() <= 0.2 * (1 + 1e-5)


def test_gain_union_and_per_controller_defaults():
    assert gain_union(("sjoberg", "bounded")) == ("k", "k_r", "k_t", "theta_mu", "d_mu")
    table = gain_table(("sjoberg", "bounded"))
    np.testing.assert_array_equal(table["theta_mu"], [0.1, 0.1])  # sjoberg: bounded's default
    np.testing.assert_array_equal(table["k"], [1.0, 1.0])


@pytest.mark.parametrize(
    "kwargs, words",
    [
        ({"controller_index": None}, ["controller_index is required"]),
        ({"controller_index": np.array([0, 2])}, ["controller_index", "[0, 1]"]),
        ({"controller_index": np.array([0.0, 1.0])}, ["controller_index", "integers"]),
        ({"controller_index": np.array([0, 1]), "gains": {"k": 1.0}}, ["unknown gain", "'k'"]),
        (
            {"controller_index": np.array([0, 1]), "gains": {"k_r": -1.0}},
            ["k_r", ">= 0"],
        ),
        ({"controller": ("proportional", "proportional")}, ["once"]),
        ({"controller": ()}, ["at least one"]),
        ({"controller": "proportional", "controller_index": np.array([1, 0])}, ["single"]),
    ],
)
def test_bad_mixed_batches_are_refused_naming_the_argument(chain, kwargs, words):
    q0 = jnp.zeros((2, 7), jnp.float32)
    goal = jnp.tile(jnp.asarray([1.0, 0, 0, 0, 0, 0, 0, 0], jnp.float32), (2, 1))
    args = {"controller": ("proportional", "decoupled"), "gains": {}, **kwargs}
    with pytest.raises(InputError) as info:
        loop.rollout(chain, args.pop("controller"), args.pop("gains"), q0, goal, steps=2, **args)
    for w in words:
        assert w in str(info.value)
