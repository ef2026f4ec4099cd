"""Robot-arm kinematics from a MuJoCo model: chains, backends, damped least squares, limits.

    chain = panda()                                   # the shipped Franka Panda
    chain = robot("kuka_lw4")                         # a shipped arm by name (ROBOTS)
    chain = chain_from_mujoco(mj_model, site="flange")
    pose, J_s = kinematics(chain, q)                  # (..., 8), (..., 6, n)
    q_dot = damped_solve(J_s, xi)                     # q̇ = Jᵀ (J Jᵀ + z I)⁻¹ ξ

See ``docs/kinematics.md``.
"""

from dqjax.kinematics.api import (
    BACKENDS,
    forward_kinematics,
    geometric_jacobian,
    geometric_to_spatial,
    kinematics,
    spatial_jacobian,
    spatial_to_geometric,
)
from dqjax.kinematics.chain import (
    ROBOTS,
    Chain,
    chain_from_mujoco,
    mjcf_path,
    panda,
    panda_mjcf_path,
    robot,
)
from dqjax.kinematics.limits import (
    clamp_to_limits,
    clamp_velocity,
    limit_violations,
    sample_configurations,
    velocity_violations,
)
from dqjax.kinematics.solve import DEFAULT_DAMPING, damped_solve

__all__ = [
    "BACKENDS",
    "Chain",
    "ROBOTS",
    "DEFAULT_DAMPING",
    "chain_from_mujoco",
    "clamp_to_limits",
    "clamp_velocity",
    "damped_solve",
    "forward_kinematics",
    "geometric_jacobian",
    "geometric_to_spatial",
    "kinematics",
    "limit_violations",
    "mjcf_path",
    "panda",
    "panda_mjcf_path",
    "robot",
    "sample_configurations",
    "spatial_jacobian",
    "spatial_to_geometric",
    "velocity_violations",
]
