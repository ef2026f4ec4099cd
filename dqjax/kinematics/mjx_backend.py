"""The ``"mjx"`` backend: the same outputs as ``"dq"``, computed by MuJoCo MJX.

For each configuration: ``qpos`` is set (joints off the chain stay at 0), ``mjx.kinematics`` and
``mjx.com_pos`` run, the flange pose is read from ``site_xpos`` / ``site_xmat``, and ``mjx.jac``
gives the translational and rotational Jacobians of the flange point and of the point at the base
origin (attached to the flange body). Rows are reordered to ``(ω, v)`` and the chain's dof columns
are picked. Batches are flattened and ``vmap``-ed.

MJX on CPU is slow (hundreds of µs per arm); it is the reference engine, and on a GPU its speed is
close to the ``"dq"`` backend's.
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from dqjax import quat

__all__ = ["kinematics"]


def import_mjx():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from mujoco import mjx
    return mjx


def _device_model(chain, dtype):
    """``mjx.Model`` and ``mjx.Data`` of the chain's ``MjModel`` with floating arrays in
    ``dtype``: a pure function of the model and the dtype, memoised (:func:`_build`)."""
    return _build(chain._mj, jnp.dtype(dtype).name)


@functools.lru_cache(maxsize=16)
def _build(mj, dtype_name: str):
    # Keyed by the model object (``chain._mj`` compares by identity and keeps it alive) and the
    # dtype: the memo holds data of that model, it decides nothing else about a program. Built
    # eagerly even when first called inside a trace (jit): a cached traced value would leak into
    # the next compilation (another batch shape) as an escaped tracer.
    with jax.ensure_compile_time_eval():
        return put_model(mj.obj, jnp.dtype(dtype_name))


def put_model(mj_model, dtype):
    mjx = import_mjx()
    mx = mjx.put_model(mj_model, impl="jax")

    def cast(x):
        if isinstance(x, (jax.Array, np.ndarray)) and jnp.issubdtype(x.dtype, jnp.floating):
            return jnp.asarray(x, dtype)
        return x

    mx = jax.tree_util.tree_map(cast, mx)
    d0 = jax.tree_util.tree_map(cast, mjx.make_data(mx, impl="jax"))
    return mx, d0


def kinematics(chain, q: Array) -> tuple[Array, Array, Array]:
    """Flange pose ``(..., 8)``, spatial ``(..., 6, n)`` and geometric ``(..., 6, n)`` Jacobians.

    The pose has ``r_w ≥ 0`` (it may differ in sign from the ``"dq"`` backend's: same pose).
    """
    mjx = import_mjx()
    dtype = q.dtype
    mx, d0 = _device_model(chain, dtype)
    site_id, body_id = chain.site_id, chain.body_id
    qpos_adr = jnp.asarray(chain.qpos_adr)
    dof_adr = jnp.asarray(chain.dof_adr)
    batch = q.shape[:-1]
    n = q.shape[-1]

    def one(qi):
        d = d0.replace(qpos=jnp.zeros_like(d0.qpos).at[qpos_adr].set(qi))
        d = mjx.kinematics(mx, d)
        d = mjx.com_pos(mx, d)
        p = d.site_xpos[site_id]
        R = d.site_xmat[site_id].reshape(3, 3)
        jacp_f, jacr = mjx.jac(mx, d, p, body_id)  # (nv, 3) each
        jacp_o, _ = mjx.jac(mx, d, jnp.zeros(3, dtype), body_id)
        w = jacr[dof_adr].T  # (3, n)
        J_s = jnp.concatenate([w, jacp_o[dof_adr].T], axis=0)
        J_g = jnp.concatenate([w, jacp_f[dof_adr].T], axis=0)
        r = quat.from_matrix(R)
        t = jnp.concatenate([jnp.zeros((1,), p.dtype), p])
        pose = jnp.concatenate([r, 0.5 * quat.multiply(t, r)])
        return pose.astype(dtype), J_s.astype(dtype), J_g.astype(dtype)

    flat = q.reshape((-1, n))
    pose, J_s, J_g = jax.vmap(one)(flat)
    return pose.reshape((*batch, 8)), J_s.reshape((*batch, 6, n)), J_g.reshape((*batch, 6, n))
