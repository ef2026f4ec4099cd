"""The ``"mjx"`` plant: the Panda's rigid-body dynamics, stepped with MuJoCo MJX, behind a
joint-velocity servo with gravity compensation (``docs/plants.md``).

The commanded joint velocity ``u = q̇_cmd`` reaches the joints as on the real robot's velocity
interface: at every physics step (``h = dt / substeps``), from the state at the start of that step,

    τ = clip(c(q, q̇) + K_v (u − q̇), −τ_max, τ_max)

with ``c(q, q̇)`` MuJoCo's bias force ``qfrc_bias`` (gravity, Coriolis and centrifugal terms:
the servo cancels all of them, not gravity alone — a velocity servo that left the velocity-
dependent terms to the feedback would bend fast motions more than the real controller does),
``K_v`` the servo gain (``params["kv"]``, N·m·s/rad, traced; default :data:`DEFAULT_KV`) and
``τ_max`` the published torque limits (the motors' ``ctrlrange`` in ``dqjax/assets/panda.xml``,
their one source). ``τ`` drives the MJCF's motors and MJX advances the state by one step of
MuJoCo's semi-implicit Euler integrator (joint damping implicit, as ``mj_step``):

    M(q) q̈ = τ − c(q, q̇) − D q̇,     q̇ ← q̇ + h q̈,     q ← q + h q̇

with ``M`` including the armature (0.1 kg·m²) and ``D`` the joint damping (1 N·m·s/rad), both
Menagerie's (``shared/design/panda_dynamics.md``). The step is ``mjx.step`` split in two: the
position and velocity stages (``mjx.fwd_position``, ``mjx.fwd_velocity``) give ``qfrc_bias``,
the servo sets ``ctrl``, then actuation, acceleration and ``mjx.euler`` finish it — the same
operations as ``mjx.step`` on that ``ctrl`` (a test compares with ``mujoco.mj_step`` in C).

The plant's model is a copy of the chain's ``MjModel`` with contacts and joint-limit constraints
disabled (``mjDSBL_CONTACT | mjDSBL_LIMIT``) and the Euler integrator; the chain's own model (its
kinematics) is not changed. The joint position limits are then the plant's: a joint whose step
would leave its range is stopped at the limit (position clipped, velocity zeroed, ``limit_hit``),
the hard stop of the other plants (MuJoCo's soft limit constraints would need MJX's iterative
constraint solver at every step, a ``while_loop`` that reverse-mode ``jax.grad`` cannot pass).

Steady state: with the joint damping ``D`` not compensated, a constant command is tracked at
``q̇ = K_v/(K_v + D) u`` (0.99 u at the default gain; the same ratio for every joint, so the
joint-space direction, hence the commanded path, is kept). The servo is explicit in ``q̇``: it is
stable for ``h K_v < 2 λ_min(M)`` and ``λ_min(M) ≥`` the armature, so ``K_v < 2·0.1/h ≈ 194``
N·m·s/rad at the default ``dt = 1/970`` s is stable in every configuration.

Gradients: every operation is differentiable (no ``while_loop``, no constraint solver). They are
zero, not wrong, through a saturated torque (the clip) and a joint stopped at its limit (its
state then depends on nothing upstream); elsewhere they are MJX's analytic ones.
"""

from __future__ import annotations

import copy
import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax import Array

from dqjax.errors import InputError, InputTypeError

__all__ = [
    "MjxState",
    "mjx_plant",
    "dynamics_model",
    "torque_limits",
    "DEFAULT_KV",
    "DEFAULT_SUBSTEPS",
    "PLANT_METRICS",
    "plant_metric_names",
]

DEFAULT_KV = 100.0
"""N·m·s/rad: the servo gain ``K_v`` of the ``"mjx"`` plant.

Chosen so that the servo is stable with a factor 2 of margin at the default control period in any
configuration (``h K_v / λ_min(M) ≤ 1``, ``λ_min(M) ≥`` the 0.1 kg·m² armature) and fast: the
velocity-error time constant ``M_ii/K_v`` is ≈ 1 ms at the wrist (joints 5–7, ``M_ii`` ≈ 0.1–0.13
kg·m²) and 5–40 ms at the shoulder and elbow (``M_ii`` ≈ 0.5–3.8 kg·m² from folded to
stretched), near the 20 ms first-order lag the paper's gain effect needs (math.md errata)."""

DEFAULT_SUBSTEPS = 1
"""Physics steps per control step (``h = dt / substeps``; 1: the physics at the control rate,
1.03 ms at the default ``dt = 1/970`` s, 1 ms with ``dt = 0.001``)."""


def plant_metric_names(n_joints: int) -> tuple[str, ...]:
    """The per-trial metrics the ``"mjx"`` plant adds to a rollout (``docs/plants.md``)."""
    return (*[f"peak_torque_{i + 1}" for i in range(n_joints)], "peak_torque_ratio",
            "torque_saturated")  # fmt: skip


PLANT_METRICS = plant_metric_names(7)
"""The Panda's: ``peak_torque_1`` … ``peak_torque_7`` (N·m, the largest ``|τ_i|`` applied),
``peak_torque_ratio`` (the largest ``|τ_i|/τ_max,i`` over the joints) and ``torque_saturated``
(Σ over physics steps and joints of "the servo asked for more than ``τ_max``")."""


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["q", "q_dot", "tau_peak", "torque_saturated"],
    meta_fields=[],
)
@dataclasses.dataclass(frozen=True)
class MjxState:
    """State of the ``"mjx"`` plant (a pytree; joint arrays ``(..., n)`` or ``(n, ...)``).

    Attributes:
        q: joint angles (rad).
        q_dot: joint velocities (rad/s) at the end of the last step (MuJoCo's ``qvel``).
        tau_peak: the largest ``|τ|`` (N·m) applied to each joint so far.
        torque_saturated: per joint, the physics steps whose servo torque was clipped (int32).
    """

    q: Array
    q_dot: Array
    tau_peak: Array
    torque_saturated: Array


def _actuators(model: mujoco.MjModel, chain) -> np.ndarray:
    """The actuator of each chain joint (index array ``(n,)``), checked to be a motor
    (``τ = ctrl``) with a torque limit (``ctrlrange``)."""
    joint_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in chain.joint_names]
    act = np.full(chain.n_joints, -1)
    for a in range(model.nu):
        if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
            continue
        j = int(model.actuator_trnid[a, 0])
        if j in joint_ids:
            act[joint_ids.index(j)] = a
    missing = [n for n, a in zip(chain.joint_names, act, strict=True) if a < 0]
    if missing:
        raise InputError(
            f"chain: the 'mjx' plant needs one motor actuator per joint in the MJCF; joints "
            f"{missing} have none (dqjax/assets/panda.xml has them)"
        )
    for i, a in enumerate(act):
        name = chain.joint_names[i]
        motor = (
            model.actuator_gaintype[a] == mujoco.mjtGain.mjGAIN_FIXED
            and model.actuator_biastype[a] == mujoco.mjtBias.mjBIAS_NONE
            and model.actuator_dyntype[a] == mujoco.mjtDyn.mjDYN_NONE
            and model.actuator_gainprm[a, 0] == 1.0
            and model.actuator_gear[a, 0] == 1.0
        )
        if not motor:
            raise InputError(
                f"chain: the actuator of joint {name!r} must be a <motor> with gear 1 (torque = "
                "ctrl) for the 'mjx' plant"
            )
        if not model.actuator_ctrllimited[a]:
            raise InputError(
                f"chain: the motor of joint {name!r} needs a ctrlrange (its torque limit, N·m)"
            )
    return act


def torque_limits(chain) -> tuple[np.ndarray, np.ndarray]:
    """``(τ_min, τ_max)`` ``(n,)`` of the chain's joints (N·m): the ``ctrlrange`` of their motors
    in the MJCF (Franka's published limits, ±87 N·m for joints 1–4, ±12 N·m for 5–7, in the
    shipped model; ``shared/design/panda_dynamics.md``)."""
    act = _actuators(chain.mj_model, chain)
    rng = np.asarray(chain.mj_model.actuator_ctrlrange[act], np.float64)
    return rng[:, 0].copy(), rng[:, 1].copy()


def dynamics_model(chain) -> mujoco.MjModel:
    """The plant's ``MjModel``: a copy of the chain's with contacts and joint-limit constraints
    disabled and the Euler integrator (the chain's own model is not changed). Its timestep is the
    physics step ``h`` of the run (set per call by the plant; this copy keeps the MJCF's)."""
    model = copy.deepcopy(chain.mj_model)
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONTACT)
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_LIMIT)
    model.opt.integrator = int(mujoco.mjtIntegrator.mjINT_EULER)
    return model


class _Model:
    """The plant's ``MjModel`` (compared by identity; hashable), for the memo of device models."""

    def __init__(self, model: mujoco.MjModel):
        self.obj = model


@functools.lru_cache(maxsize=16)
def _device(holder: _Model, dtype_name: str):
    # Built eagerly even inside a trace (a cached traced value would leak into the next
    # compilation as an escaped tracer), as dqjax.kinematics.mjx_backend does.
    from dqjax.kinematics.mjx_backend import put_model  # noqa: PLC0415

    with jax.ensure_compile_time_eval():
        return put_model(holder.obj, jnp.dtype(dtype_name))


def _cast(d, dtype):
    """The floating leaves of MJX data ``d`` in ``dtype``."""

    def cast(x):
        if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating):
            return x.astype(dtype)
        return x

    return jax.tree_util.tree_map(cast, d)


def _tree(model: mujoco.MjModel) -> tuple[tuple[int, int, tuple[int, ...]], ...]:
    """``(body, parent, hinge joints)`` of every body but the world, in tree order (static)."""
    out = []
    for b in range(1, model.nbody):
        start, num = int(model.body_jntadr[b]), int(model.body_jntnum[b])
        joints = tuple(range(start, start + num))
        for j in joints:
            if model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                raise InputError("chain: the 'mjx' plant supports hinge joints only")
        out.append((b, int(model.body_parentid[b]), joints))
    return tuple(out)


def _position_stage(m, d, tree):
    """``mjx.fwd_position`` of a model of hinge joints without tendons, contacts or constraints:
    the kinematics, then MJX's ``com_pos``, ``crb``, ``factor_m`` and ``transmission``.

    The kinematics are MJX's (``mjx.kinematics``: the same formulas, with MJX's own quaternion
    functions, body by body in tree order) with each body's frame computed once into memory
    (``dqjax._numerics.materialize``): XLA:CPU otherwise fuses the chain of quaternion products
    into each of its uses, which made ``mjx.kinematics`` ≈ 10 ms per arm and step on the
    development CPU, 25× the rest of the step. Geom and site frames, cameras and lights are not
    computed (the dynamics do not read them)."""
    from mujoco.mjx._src import math as mjm  # noqa: PLC0415
    from mujoco.mjx._src import support  # noqa: PLC0415

    from dqjax._numerics import materialize  # noqa: PLC0415

    mjx = _mjx()
    dtype = d.qpos.dtype
    nbody = len(tree) + 1
    pos = [m.body_pos[0]]
    quat = [m.body_quat[0]]
    anchors: dict[int, Array] = {}
    axes: dict[int, Array] = {}
    for b, parent, joints in tree:
        p = pos[parent] + mjm.rotate(m.body_pos[b], quat[parent])
        r = mjm.quat_mul(quat[parent], m.body_quat[b])
        for j in joints:
            adr = int(m.jnt_qposadr[j])
            anchor = mjm.rotate(m.jnt_pos[j], r) + p
            anchors[j], axes[j] = anchor, mjm.rotate(m.jnt_axis[j], r)
            r = mjm.quat_mul(r, mjm.axis_angle_to_quat(m.jnt_axis[j], d.qpos[adr] - m.qpos0[adr]))
            p = anchor - mjm.rotate(m.jnt_pos[j], r)
        p, r = materialize((p, r))
        pos.append(p)
        quat.append(r)
    xpos, xquat = jnp.stack(pos), jnp.stack(quat)
    xmat = jax.vmap(mjm.quat_to_mat)(xquat)
    xipos, ximat = jax.vmap(support.local_to_global)(xpos, xquat, m.body_ipos, m.body_iquat)
    njnt = len(anchors)
    xanchor = jnp.stack([anchors[j] for j in range(njnt)]).astype(dtype)
    xaxis = jnp.stack([axes[j] for j in range(njnt)]).astype(dtype)
    assert xpos.shape[0] == nbody
    d = d.replace(xanchor=xanchor, xaxis=xaxis, xpos=xpos, xquat=xquat, xmat=xmat)
    d = d.replace(xipos=xipos, ximat=ximat)
    d = mjx.com_pos(m, d)
    d = mjx.crb(m, d)
    d = mjx.factor_m(m, d)
    return mjx.transmission(m, d)


def _mjx():
    from dqjax.kinematics.mjx_backend import import_mjx as load  # noqa: PLC0415

    return load()


def _init(chain, q0, *, joint_axis: int = -1) -> MjxState:
    from dqjax.plants import init_state as init_q  # noqa: PLC0415

    base = init_q(chain, q0, joint_axis=joint_axis)
    zeros = jnp.zeros_like(base.q)
    return MjxState(
        q=base.q, q_dot=zeros, tau_peak=zeros, torque_saturated=jnp.zeros(zeros.shape, jnp.int32)
    )


def mjx_plant(
    chain=None,
    *,
    kv: float = DEFAULT_KV,
    substeps: int = DEFAULT_SUBSTEPS,
    kinematics: str = "chain",
):  # -> dqjax.plants.Plant
    """The Panda's rigid-body dynamics behind a joint-velocity servo (module docstring).

    Args:
        chain: a :class:`dqjax.kinematics.Chain` whose MJCF has the links' inertias and one motor
            (with a ``ctrlrange``) per joint (default: the shipped Panda,
            ``dqjax.kinematics.panda()``).
        kv: default servo gain ``K_v`` (N·m·s/rad, > 0; traced, ``params["kv"]``, scalar or per
            trial). Stable for ``K_v < 2·0.1 kg·m²/h`` (≈ 194 at ``dt = 1/970`` s, one substep).
        substeps: physics steps per control step (static; the servo torque is recomputed at each
            from the current ``q̇``, the command held).
        kinematics: the position stage of each physics step: ``"chain"`` (default: MJX's
            kinematics formulas with a fusion boundary per body, then MJX's ``com_pos``, ``crb``,
            ``factor_m``, ``transmission``; :func:`_position_stage`) or ``"mjx"``
            (``mjx.fwd_position`` itself: the same numbers, ≈ 25× slower per step on CPU).

    Returns:
        A :class:`dqjax.plants.Plant` named ``"mjx"``; its state is :class:`MjxState`, its ``info``
        flags ``velocity_saturated`` (``|q̇_cmd| > velocity_limit``; the command is not clipped),
        ``limit_hit`` (a joint stopped at its position limit) and ``torque_saturated``.
    """
    from dqjax.plants import DEFAULT_DT, Plant, check_command, per_joint  # noqa: PLC0415

    if chain is None:
        from dqjax.kinematics import panda as panda_chain  # noqa: PLC0415

        chain = panda_chain()
    for attr in ("mj_model", "joint_names", "qpos_adr", "dof_adr", "lower", "upper"):
        if not hasattr(chain, attr):
            raise InputTypeError(f"chain must have a {attr!r} attribute (a dqjax.kinematics.Chain)")
    if isinstance(kv, bool) or not (isinstance(kv, int | float) and np.isfinite(kv) and kv > 0):
        raise InputError(f"kv must be a finite number > 0 (N·m·s/rad), got {kv!r}")
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise InputError(f"substeps must be a positive integer, got {substeps!r}")
    if kinematics not in ("chain", "mjx"):
        raise InputError(f"kinematics must be 'chain' or 'mjx', got {kinematics!r}")
    act = _actuators(chain.mj_model, chain)
    holder = _Model(dynamics_model(chain))
    tree = _tree(holder.obj)
    if holder.obj.ntendon or holder.obj.neq:
        raise InputError("chain: the 'mjx' plant supports models without tendons or equalities")
    fast = kinematics == "chain"
    tau_lo, tau_hi = torque_limits(chain)
    qpos_adr, dof_adr = np.asarray(chain.qpos_adr), np.asarray(chain.dof_adr)
    defaults = {"kv": float(kv)}
    n = int(chain.n_joints)

    def physics(mx, d0, q, q_dot, u, kv_, h):
        """One trial ``(n,)``: ``substeps`` servo + MJX steps; returns the new ``(q, q̇)``, the
        largest ``|τ|`` and the clipped-torque and position-limit flags over the substeps."""
        mjx = _mjx()
        dtype = q.dtype
        m = mx.replace(opt=mx.opt.replace(timestep=h))
        lo, hi = jnp.asarray(tau_lo, dtype), jnp.asarray(tau_hi, dtype)
        lower, upper = jnp.asarray(chain.lower, dtype), jnp.asarray(chain.upper, dtype)
        peak = jnp.zeros_like(q)
        n_sat = jnp.zeros(q.shape, jnp.int32)
        hit_any = jnp.zeros(q.shape, bool)
        for _ in range(substeps):
            d = d0.replace(qpos=d0.qpos.at[qpos_adr].set(q), qvel=d0.qvel.at[dof_adr].set(q_dot))
            d = _position_stage(m, d, tree) if fast else mjx.fwd_position(m, d)
            d = _cast(mjx.fwd_velocity(m, d), dtype)
            servo = d.qfrc_bias[dof_adr] + kv_ * (u - q_dot)
            tau = jnp.clip(servo, lo, hi)
            d = d.replace(ctrl=d.ctrl.at[act].set(tau))
            # (MJX builds a few constants in the default float type, e.g. float64 with x64 on:
            # the data are cast back to the run's dtype, a no-op where they already have it)
            d = _cast(mjx.fwd_actuation(m, d), dtype)
            d = mjx.fwd_acceleration(m, d)
            d = d.replace(qacc=d.qacc_smooth)  # no constraints (contacts and limits disabled)
            d = _cast(mjx.euler(m, d), dtype)
            q_new, q_dot_new = d.qpos[qpos_adr], d.qvel[dof_adr]
            hit = (q_new < lower) | (q_new > upper)
            q = jnp.clip(q_new, lower, upper)
            q_dot = jnp.where(hit, 0.0, q_dot_new)
            peak = jnp.maximum(peak, jnp.abs(tau))
            n_sat = n_sat + ((servo < lo) | (servo > hi)).astype(jnp.int32)
            hit_any = hit_any | hit
        return q, q_dot, peak, n_sat, hit_any

    def step(params, state: MjxState, q_dot_cmd, dt=DEFAULT_DT, *, joint_axis: int = -1):
        params = defaults if params is None else {**defaults, **params}
        q_dot_cmd, _ = check_command(state, q_dot_cmd, dt, joint_axis)
        dtype = q_dot_cmd.dtype
        mx, d0 = _device(holder, jnp.dtype(dtype).name)

        def last(x):  # joints last
            return jnp.moveaxis(x, 0, -1) if joint_axis == 0 else x

        def back(x):
            return jnp.moveaxis(x, -1, 0) if joint_axis == 0 else x

        q, q_dot = last(state.q), last(state.q_dot)
        u = jnp.broadcast_to(last(q_dot_cmd), q.shape)
        batch = q.shape[:-1]
        size = int(np.prod(batch, dtype=np.int64))
        flat = [x.reshape(size, n) for x in (q, q_dot, u)]
        kv_ = jnp.broadcast_to(jnp.asarray(params["kv"], dtype), batch).reshape(size)
        h = jnp.broadcast_to(jnp.asarray(dt, dtype) / substeps, batch).reshape(size)
        # full float32 products on GPUs too (their default, TF32, would cost the dynamics the
        # accuracy math.md §9 asks of the kinematics)
        with jax.default_matmul_precision("highest"):
            outs = jax.vmap(lambda *a: physics(mx, d0, *a))(*flat, kv_, h)
        q_new, q_dot_new, peak, n_sat, hit = (back(x.reshape(*batch, n)) for x in outs)
        v_max = per_joint(chain.velocity_limit, dtype, joint_axis, q_dot_cmd.ndim)
        new = MjxState(
            q=q_new,
            q_dot=q_dot_new,
            tau_peak=jnp.maximum(state.tau_peak, peak),
            torque_saturated=state.torque_saturated + n_sat,
        )
        info = {
            "velocity_saturated": jnp.abs(q_dot_cmd) > v_max,
            "limit_hit": hit,
            "torque_saturated": n_sat > 0,
        }
        return new, info

    tau_max = np.maximum(np.abs(tau_lo), np.abs(tau_hi))

    def metrics(state: MjxState, *, joint_axis: int = 0) -> dict[str, Array]:
        """The plant's per-trial metrics (:func:`plant_metric_names`) from its final state."""
        peak = state.tau_peak if joint_axis == 0 else jnp.moveaxis(state.tau_peak, -1, 0)
        sat = state.torque_saturated
        sat = sat if joint_axis == 0 else jnp.moveaxis(sat, -1, 0)
        out = {f"peak_torque_{i + 1}": peak[i] for i in range(n)}
        limit = jnp.asarray(tau_max, peak.dtype).reshape((n,) + (1,) * (peak.ndim - 1))
        out["peak_torque_ratio"] = jnp.max(peak / limit, axis=0)
        out["torque_saturated"] = jnp.sum(sat, axis=0, dtype=jnp.int32)
        return out

    return Plant(
        name="mjx",
        init=functools.partial(_init, chain),
        step=step,
        chain=chain,
        default_params=tuple(defaults.items()),
        options=(("substeps", substeps), ("kinematics", kinematics)),
        metrics=metrics,
        metric_names=plant_metric_names(n),
    )
