"""Shared random samplers and hypothesis strategies of poses for the tests.

Everything here is plain numpy in float64 and independent of dqjax, so the samples can serve as
references: a pose is built from an axis, an angle and a translation with the formulas of
``docs/conventions.md`` (``q̂ = r + ε ½ t ∘ r``) written again in numpy.

Kinds of samples (``KINDS``), each a known trouble spot of dual-quaternion code:

- ``generic``: uniform rotation, translation in a 1 m cube;
- ``near_identity``: rotation angle 10⁻¹⁰ … 10⁻² rad about a random axis, offset translation;
- ``pure_translation``: rotation exactly the identity, non-zero translation;
- ``zero``: the identity pose (no motion at all);
- ``near_pi``: angle π − (10⁻⁹ … 10⁻²);
- ``pi``: angle exactly π (``r_w = 0``);
- ``tiny_translation``: generic rotation with a translation of 10⁻⁹ … 10⁻⁴ m.

Samples come with a random overall sign (``q̂`` and ``−q̂`` are the same pose) unless asked not to.
"""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

KINDS = (
    "generic",
    "near_identity",
    "pure_translation",
    "zero",
    "near_pi",
    "pi",
    "tiny_translation",
)


def quat_mul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product of ``(w, x, y, z)`` quaternions in numpy, broadcasting."""
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def pose(t: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Unit dual quaternion ``(r, ½ t ∘ r)`` (numpy, float64) of position ``t``, rotation ``r``."""
    t = np.asarray(t, dtype=np.float64)
    r = np.asarray(r, dtype=np.float64)
    t4 = np.concatenate([np.zeros_like(t[..., :1]), t], axis=-1)
    return np.concatenate([r, 0.5 * quat_mul(t4, r)], axis=-1)


def pose_translation(q: np.ndarray) -> np.ndarray:
    """Position ``2 s ∘ r*`` of numpy dual quaternions."""
    return 2.0 * quat_mul(q[..., 4:], quat_conj(q[..., :4]))[..., 1:]


def unit_vectors(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def axis_angle_quat(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """``(cos(θ/2), sin(θ/2) axis)`` in numpy."""
    half = 0.5 * np.asarray(angle)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)


def sample_angles(rng: np.random.Generator, n: int, kind: str) -> np.ndarray:
    if kind in ("generic", "tiny_translation"):
        return rng.uniform(0.0, np.pi, n)
    if kind == "near_identity":
        return 10.0 ** rng.uniform(-10.0, -2.0, n)
    if kind in ("pure_translation", "zero"):
        return np.zeros(n)
    if kind == "near_pi":
        return np.pi - 10.0 ** rng.uniform(-9.0, -2.0, n)
    if kind == "pi":
        return np.full(n, np.pi)
    raise ValueError(f"unknown kind {kind!r}; expected one of {KINDS}")


def sample_translations(rng: np.random.Generator, n: int, kind: str) -> np.ndarray:
    if kind == "zero":
        return np.zeros((n, 3))
    if kind == "tiny_translation":
        return unit_vectors(rng, n) * 10.0 ** rng.uniform(-9.0, -4.0, (n, 1))
    return rng.uniform(-1.0, 1.0, (n, 3))


def sample_poses(
    rng: np.random.Generator, n: int, kind: str = "generic", random_sign: bool = True
) -> np.ndarray:
    """``n`` unit dual quaternions ``(n, 8)`` (float64) of one kind."""
    angle = sample_angles(rng, n, kind)
    r = axis_angle_quat(unit_vectors(rng, n), angle)
    if kind == "pi":
        r[:, 0] = 0.0  # cos(π/2) is 6e-17 in floating point; make it exact
    if kind in ("pure_translation", "zero"):
        r = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    q = pose(sample_translations(rng, n, kind), r)
    if random_sign:
        q = q * rng.choice([-1.0, 1.0], size=(n, 1))
    return q


def mixed_poses(
    rng: np.random.Generator, n_per_kind: int, kinds=KINDS, random_sign: bool = True
) -> np.ndarray:
    """``n_per_kind`` samples of each kind, concatenated: ``(len(kinds) * n_per_kind, 8)``."""
    return np.concatenate([sample_poses(rng, n_per_kind, k, random_sign) for k in kinds])


def edge_case_poses() -> dict[str, np.ndarray]:
    """Named single poses (8,) at the places where formulas have branches or singularities."""
    rng = np.random.default_rng(1234)
    ax = unit_vectors(rng, 1)[0]
    t = np.array([0.3, -0.2, 0.5])
    return {
        "zero": pose(np.zeros(3), [1.0, 0.0, 0.0, 0.0]),
        "pure_translation": pose(t, [1.0, 0.0, 0.0, 0.0]),
        "tiny_rotation": pose(t, axis_angle_quat(ax, 1e-9)),
        "small_rotation": pose(t, axis_angle_quat(ax, 0.05)),  # float32 Taylor branch of log
        "rotation_only": pose(np.zeros(3), axis_angle_quat(ax, 1.0)),
        "generic": pose(t, axis_angle_quat(ax, 2.0)),
        "near_pi": pose(t, axis_angle_quat(ax, np.pi - 1e-3)),
        "pi": pose(t, np.concatenate([[0.0], ax])),
    }


# Hypothesis strategies ----------------------------------------------------------------------

_finite = dict(allow_nan=False, allow_infinity=False)


@st.composite
def unit_vector(draw) -> np.ndarray:
    v = np.array(draw(st.lists(st.floats(-1.0, 1.0, **_finite), min_size=3, max_size=3)))
    n = np.linalg.norm(v)
    return v / n if n > 1e-3 else np.array([0.0, 0.0, 1.0])


@st.composite
def angle(draw) -> float:
    """An angle in [0, π], with extra weight on 0, tiny, near-π and exactly π."""
    return draw(
        st.one_of(
            st.floats(0.0, np.pi, **_finite),
            st.sampled_from([0.0, 1e-12, 1e-8, 1e-4, 0.07, np.pi - 1e-6, np.pi - 1e-3, np.pi]),
            st.floats(-10.0, -1.0).map(lambda e: 10.0**e),
            st.floats(-10.0, -1.0).map(lambda e: np.pi - 10.0**e),
        )
    )


@st.composite
def translation(draw) -> np.ndarray:
    """A position in the 2 m cube, or exactly zero, or tiny."""
    t = np.array(draw(st.lists(st.floats(-2.0, 2.0, **_finite), min_size=3, max_size=3)))
    return draw(st.sampled_from([t, np.zeros(3), 1e-7 * t]))


@st.composite
def poses(draw, random_sign: bool = True) -> np.ndarray:
    """A unit dual quaternion (8,) float64 covering generic, near-identity, pure-translation,
    zero-motion, near-π and π samples."""
    a = draw(angle())
    r = axis_angle_quat(draw(unit_vector()), a)
    if a == np.pi:
        r[0] = 0.0
    q = pose(draw(translation()), r)
    if random_sign and draw(st.booleans()):
        q = -q
    return q
