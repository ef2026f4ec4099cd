"""A serial kinematic chain read from a MuJoCo model: joint screws, home pose and limits.

The chain is what every backend needs to evaluate the arm: the screw ``Ŝ_i = (u_i, p_i × u_i)`` of
each hinge in the base frame at ``q = 0`` (math.md §6), the flange pose ``q̂_home`` at ``q = 0``, and
the joints' position and velocity limits. Everything is read from the ``MjModel`` (joint axes
``xaxis`` and anchors ``xanchor`` and the site pose after ``mj_kinematics`` at ``qpos = 0``), so a
model is never typed in twice.

The shipped arms (:data:`ROBOTS`: the Franka Panda, the KUKA LWR 4 and the Barrett WAM, MJCF files
built from their published DH tables) load by name with :func:`robot`.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.resources
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

import jax
import mujoco
import numpy as np

from dqjax.errors import InputError, InputTypeError

__all__ = ["ROBOTS", "Chain", "chain_from_mujoco", "mjcf_path", "panda", "panda_mjcf_path", "robot"]


class _Static:
    """Wrap an object (an ``MjModel``) as static pytree data compared and hashed by identity."""

    __slots__ = ("obj",)

    def __init__(self, obj: Any):
        self.obj = obj

    def __eq__(self, other) -> bool:
        return isinstance(other, _Static) and other.obj is self.obj

    def __hash__(self) -> int:
        return id(self.obj)

    def __repr__(self) -> str:
        return f"<{type(self.obj).__name__}>"


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=[
        "screws",
        "home",
        "lower",
        "upper",
        "velocity_limit",
        "acceleration_limit",
        "jerk_limit",
    ],
    meta_fields=["n_joints", "joint_names", "site", "qpos_adr", "dof_adr", "body_id", "_mj"],
)
@dataclasses.dataclass(frozen=True, eq=False)
class Chain:
    """A serial chain of ``n`` hinge joints ending at a site (the "flange"); a JAX pytree.

    Array fields (pytree leaves, float64 numpy arrays as read; backends cast them to the dtype of
    ``q``, and ``jax.grad`` can reach them):

    - ``screws`` ``(n, 6)``: joint screws ``(u_i, p_i × u_i)`` at ``q = 0`` in the base frame, rows
      in joint order from the base; ``u_i`` the unit axis, ``p_i`` its anchor (math.md §6).
    - ``home`` ``(8,)``: the site's pose in the base frame at ``q = 0``, a unit dual quaternion
      ``(r, s)`` with ``r_w ≥ 0``.
    - ``lower``, ``upper`` ``(n,)``: joint position limits (rad); ``±inf`` for unlimited joints.
    - ``velocity_limit`` ``(n,)``: joint speed limits (rad/s); ``inf`` where the model has none.
    - ``acceleration_limit`` ``(n,)`` (rad/s²) and ``jerk_limit`` ``(n,)`` (rad/s³): the limits of
      the commanded joint motion (the ``"panda"`` plant's rate limiter); ``inf`` where the model
      has none.

    Static fields (pytree metadata): ``n_joints``; ``joint_names``; ``site``; ``qpos_adr`` and
    ``dof_adr`` (each joint's address in ``qpos`` / ``qvel``); ``body_id`` (the site's body); and
    the ``MjModel`` (``mj_model`` property) for the ``"mjx"`` backend and MuJoCo references.

    Build one with :func:`chain_from_mujoco` or :func:`panda`.
    """

    screws: Any
    home: Any
    lower: Any
    upper: Any
    velocity_limit: Any
    acceleration_limit: Any
    jerk_limit: Any
    n_joints: int
    joint_names: tuple[str, ...]
    site: str
    qpos_adr: tuple[int, ...]
    dof_adr: tuple[int, ...]
    body_id: int
    _mj: _Static

    @property
    def mj_model(self) -> mujoco.MjModel:
        """The ``MjModel`` the chain was read from."""
        return self._mj.obj

    @property
    def site_id(self) -> int:
        return mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_SITE, self.site)

    def __repr__(self) -> str:
        return f"Chain(n_joints={self.n_joints}, joints={self.joint_names}, site={self.site!r})"


def _name(model: mujoco.MjModel, obj, i: int) -> str:
    return mujoco.mj_id2name(model, obj, i) or f"#{i}"


def _dq_from_matrix_np(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Unit dual quaternion (float64 numpy, ``r_w ≥ 0``) of a rotation matrix and position."""
    r = np.empty(4)
    mujoco.mju_mat2Quat(r, np.ascontiguousarray(R, dtype=np.float64).reshape(9))
    r /= np.linalg.norm(r)
    if r[0] < 0:
        r = -r
    w, x, y, z = r
    tx, ty, tz = t
    # s = ½ (0, t) ∘ r
    s = 0.5 * np.array(
        [
            -(tx * x + ty * y + tz * z),
            tx * w + ty * z - tz * y,
            ty * w + tz * x - tx * z,
            tz * w + tx * y - ty * x,
        ]
    )
    return np.concatenate([r, s])


def _numeric_limits(model, value, name: str, n: int) -> np.ndarray:
    """Per-joint limits from a custom numeric field (by name), an array, or ``None`` (``inf``)."""
    if value is None:
        out = np.full(n, np.inf)
    elif isinstance(value, str):
        nid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, value)
        if nid < 0:
            out = np.full(n, np.inf)
        else:
            adr, size = int(model.numeric_adr[nid]), int(model.numeric_size[nid])
            out = np.array(model.numeric_data[adr : adr + size], dtype=np.float64)
    else:
        out = np.asarray(value, dtype=np.float64)
    if out.shape != (n,):
        raise InputError(f"{name} must give one value per chain joint ({n}), got shape {out.shape}")
    if np.any(out <= 0):
        raise InputError(f"{name} must be positive, got {out}")
    return out


def chain_from_mujoco(
    model: mujoco.MjModel,
    site: str = "flange",
    velocity_limit: str | np.ndarray | None = "velocity_limit",
    acceleration_limit: str | np.ndarray | None = "acceleration_limit",
    jerk_limit: str | np.ndarray | None = "jerk_limit",
) -> Chain:
    """Read the serial hinge chain from the world to ``site`` out of a MuJoCo model.

    Args:
        model: an ``mujoco.MjModel`` whose every joint is a hinge on the path from the world body
            to the body of ``site`` (bodies without joints are allowed anywhere; joints elsewhere,
            free/ball/slide joints, or equality constraints on the chain are not).
        site: name of the end site (the flange).
        velocity_limit: name of a custom numeric field with one speed limit (rad/s) per chain
            joint, or an array of ``n`` limits, or ``None`` (no limits: ``inf``). A missing
            numeric field also gives ``inf``.
        acceleration_limit, jerk_limit: the same for the joints' acceleration (rad/s²) and jerk
            (rad/s³) limits (custom numerics ``acceleration_limit`` and ``jerk_limit``).

    Returns:
        A :class:`Chain`; joints ordered from the base to the site.

    Raises:
        TypeError: ``model`` is not an ``MjModel``.
        ValueError: unknown site, a joint that is not a hinge, a joint off the path to the site
            (a branch), no joint at all, or velocity limits of the wrong size.
    """
    if not isinstance(model, mujoco.MjModel):
        raise InputTypeError(f"model must be a mujoco.MjModel, got {type(model).__name__}")
    site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site)
    if site_id < 0:
        sites = [_name(model, mujoco.mjtObj.mjOBJ_SITE, i) for i in range(model.nsite)]
        raise InputError(f"site {site!r} is not in the model; its sites are {sites}")
    body = int(model.site_bodyid[site_id])

    # Bodies from the site's body up to (not including) the world, then reversed: base first.
    path = []
    b = body
    while b != 0:
        path.append(b)
        b = int(model.body_parentid[b])
    path.reverse()

    joints: list[int] = []
    for b in path:
        start, num = int(model.body_jntadr[b]), int(model.body_jntnum[b])
        joints.extend(range(start, start + num))
    for j in range(model.njnt):
        jname = _name(model, mujoco.mjtObj.mjOBJ_JOINT, j)
        if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
            kind = mujoco.mjtJoint(model.jnt_type[j]).name
            raise InputError(
                f"model is not a serial hinge chain: joint {jname!r} is of type {kind}; "
                "only hinge joints are supported"
            )
        if j not in joints:
            jbody = _name(model, mujoco.mjtObj.mjOBJ_BODY, int(model.jnt_bodyid[j]))
            raise InputError(
                f"model is not a serial hinge chain to site {site!r}: joint {jname!r} (body "
                f"{jbody!r}) is not on the path from the world to the site (a branch)"
            )
    if not joints:
        raise InputError(f"model has no hinge joint on the path from the world to site {site!r}")
    n = len(joints)

    data = mujoco.MjData(model)
    data.qpos[:] = 0.0
    mujoco.mj_kinematics(model, data)
    axes = np.array(data.xaxis[joints], dtype=np.float64)
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    anchors = np.array(data.xanchor[joints], dtype=np.float64)
    screws = np.concatenate([axes, np.cross(anchors, axes)], axis=-1)
    home = _dq_from_matrix_np(data.site_xmat[site_id].reshape(3, 3), data.site_xpos[site_id])

    limited = np.asarray(model.jnt_limited[joints]).astype(bool)
    rng = np.asarray(model.jnt_range[joints], dtype=np.float64)
    lower = np.where(limited, rng[:, 0], -np.inf)
    upper = np.where(limited, rng[:, 1], np.inf)

    vel, acc, jerk = (
        _numeric_limits(model, value, name, n)
        for value, name in (
            (velocity_limit, "velocity_limit"),
            (acceleration_limit, "acceleration_limit"),
            (jerk_limit, "jerk_limit"),
        )
    )

    return Chain(
        screws=screws,
        home=home,
        lower=lower,
        upper=upper,
        velocity_limit=vel,
        acceleration_limit=acc,
        jerk_limit=jerk,
        n_joints=n,
        joint_names=tuple(_name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in joints),
        site=site,
        qpos_adr=tuple(int(model.jnt_qposadr[j]) for j in joints),
        dof_adr=tuple(int(model.jnt_dofadr[j]) for j in joints),
        body_id=body,
        _mj=_Static(model),
    )


ROBOTS: Mapping[str, str] = MappingProxyType(
    {
        "panda": "panda.xml",
        "kuka_lw4": "kuka_lw4.xml",
        "barrett_wam": "barrett_wam.xml",
    }
)
"""The shipped arms, name -> MJCF file in ``dqjax/assets`` (the one registry of robots: read by
:func:`robot`, ``SweepConfig.robot`` and ``dqjax sweep --robot``). Each file's header gives its
DH table, limits and sources; ``docs/kinematics.md`` lists them."""


def _robot_name(name) -> str:
    if not isinstance(name, str):
        raise InputTypeError(f"robot name must be a str, got {type(name).__name__}")
    if name not in ROBOTS:
        raise InputError(
            f"unknown robot {name!r}; the shipped robots are {', '.join(ROBOTS)} (an arm of your "
            "own: load its MJCF file with chain_from_mujoco)"
        )
    return name


def mjcf_path(name: str = "panda") -> str:
    """Path of a shipped arm's MJCF file (``dqjax/assets/<file>`` of :data:`ROBOTS`).

    Raises:
        ValueError: ``name`` is not in :data:`ROBOTS` (the message lists them).
    """
    return str(importlib.resources.files("dqjax").joinpath("assets", ROBOTS[_robot_name(name)]))


def panda_mjcf_path() -> str:
    """Path of the shipped Panda MJCF file (``dqjax/assets/panda.xml``)."""
    return mjcf_path("panda")


def is_concrete(chain: Chain) -> bool:
    """Whether the chain's data are concrete numpy arrays (not traced): such a chain can be a
    static argument of a compiled function, with its numbers folded in while tracing."""
    return all(isinstance(x, np.ndarray) for x in jax.tree_util.tree_leaves(chain))


def robot(name: str = "panda") -> Chain:
    """The :class:`Chain` of a shipped arm to its site ``"flange"``, by name; cached (the same
    object for every call with the same name).

    ``"panda"`` (Franka Emika Panda), ``"kuka_lw4"`` (KUKA LWR 4), ``"barrett_wam"`` (Barrett WAM,
    7 DoF): :data:`ROBOTS`; 7 hinges each, with their published position limits and, where
    published, speed, acceleration and jerk limits (``inf`` where not; ``docs/kinematics.md``).

    Raises:
        ValueError: unknown name (the message lists the shipped robots).
    """
    return _robot(_robot_name(name))


@functools.cache
def _robot(name: str) -> Chain:
    model = mujoco.MjModel.from_xml_path(mjcf_path(name))
    return chain_from_mujoco(model, site="flange")


def panda() -> Chain:
    """The :class:`Chain` of the shipped Franka Panda (7 hinges, site ``"flange"``); cached
    (``robot("panda")``)."""
    return robot("panda")
