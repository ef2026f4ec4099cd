"""The "mjx" kinematics backend against MuJoCo C and against the "dq" backend.

MJX on CPU compiles slowly (tens of seconds per dtype), so this module evaluates one small
batch per dtype once and every test reads from it.
"""

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TOL
from test_kinematics import READY, assert_same_pose, mj_reference

from dqjax.kinematics import (
    forward_kinematics,
    geometric_jacobian,
    kinematics,
    panda,
    spatial_jacobian,
)

pytestmark = pytest.mark.slow

_CACHE = {}


@pytest.fixture(scope="module")
def configs():
    rng = np.random.default_rng(11)
    chain = panda()
    return np.concatenate(
        [rng.uniform(chain.lower, chain.upper, (4, 7)), READY[None], np.zeros((1, 7))]
    ).reshape(2, 3, 7)


@pytest.fixture
def mjx_out(configs, dtype):
    if dtype not in _CACHE:
        chain = panda()
        q = jnp.asarray(configs, dtype)
        pose, J_s = kinematics(chain, q, backend="mjx")
        _CACHE[dtype] = dict(
            q=q,
            pose=pose,
            J_s=J_s,
            J_g=geometric_jacobian(chain, q, backend="mjx"),  # same compiled program
        )
    return _CACHE[dtype]


def test_mjx_shapes_and_dtypes(mjx_out, dtype):
    assert mjx_out["pose"].shape == (2, 3, 8)
    assert mjx_out["J_s"].shape == mjx_out["J_g"].shape == (2, 3, 6, 7)
    for k in ("pose", "J_s", "J_g"):
        assert mjx_out[k].dtype == jnp.dtype(dtype)
    assert bool(jnp.all(mjx_out["pose"][..., 0] >= 0))


def test_mjx_vs_mujoco_c(configs, mjx_out, dtype):
    T, J_s, J_g = mj_reference(panda(), configs)
    assert_same_pose(mjx_out["pose"].reshape(-1, 8), T, TOL[dtype])
    np.testing.assert_allclose(mjx_out["J_s"].reshape(-1, 6, 7), J_s, atol=TOL[dtype], rtol=0)
    np.testing.assert_allclose(mjx_out["J_g"].reshape(-1, 6, 7), J_g, atol=TOL[dtype], rtol=0)


def test_mjx_vs_dq(mjx_out, dtype):
    chain = panda()
    q = mjx_out["q"]
    pose_dq = forward_kinematics(chain, q).reshape(-1, 8)
    pose_mjx = mjx_out["pose"].reshape(-1, 8)
    # the same pose: q̂ = ±q̂' (r_w = 0 at the ready pose, so the sign is not normalisable)
    sign = np.sign(np.sum(np.asarray(pose_dq) * np.asarray(pose_mjx), axis=-1, keepdims=True))
    np.testing.assert_allclose(sign * pose_dq, pose_mjx, atol=TOL[dtype], rtol=0)
    np.testing.assert_allclose(spatial_jacobian(chain, q), mjx_out["J_s"], atol=TOL[dtype])
    np.testing.assert_allclose(geometric_jacobian(chain, q), mjx_out["J_g"], atol=TOL[dtype])


def test_mjx_unknown_backend_message():
    with pytest.raises(ValueError, match="'dq', 'mjx'"):
        forward_kinematics(panda(), jnp.zeros(7), backend="MJX")
