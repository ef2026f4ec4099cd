"""dqjax: dual-quaternion screw controllers and batched, differentiable robot-arm trials in JAX.

Modules:
    dqjax.dual   dual numbers and dual vectors (eqs. 2–10)
    dqjax.quat   rotation quaternions (w, x, y, z)
    dqjax.dq     unit dual quaternions: poses, screws, exp/log, ScLERP, error (eqs. 11–25)
"""

from dqjax import dq, dual, quat

__all__ = ["dq", "dual", "quat"]
__version__ = "0.1.0"
