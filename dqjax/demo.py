"""The README's main job (for now): a ScLERP between two poses, printed as a table."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from dqjax import dq, quat


def main() -> None:
    q0 = dq.from_translation_rotation(jnp.array([0.3, 0.0, 0.5]), quat.identity())
    r1 = quat.from_axis_angle(jnp.array([0.0, 0.0, 1.0]), jnp.pi / 2)
    q1 = dq.from_translation_rotation(jnp.array([0.5, 0.2, 0.4]), r1)
    theta, d, l, m = dq.screw_parameters(dq.error(q1, q0))
    print(f"screw from q0 to q1: theta={float(theta):.4f} rad, d={float(d):.4f} m,")
    print(f"  axis l={np.round(np.asarray(l), 4)}, moment m={np.round(np.asarray(m), 4)}")
    taus = jnp.linspace(0.0, 1.0, 6)
    path = dq.sclerp(q0, q1, taus)
    pos = np.asarray(dq.translation(path))
    ang = np.asarray(2 * jnp.arctan2(jnp.linalg.norm(path[:, 1:4], axis=-1), path[:, 0]))
    print(f"{'tau':>5} {'x [m]':>8} {'y [m]':>8} {'z [m]':>8} {'angle [rad]':>12}")
    for tau, p, a in zip(np.asarray(taus), pos, ang, strict=True):
        print(f"{tau:5.2f} {p[0]:8.4f} {p[1]:8.4f} {p[2]:8.4f} {a:12.4f}")


if __name__ == "__main__":
    main()
