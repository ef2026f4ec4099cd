"""Throughput of the dual-quaternion algebra: dqjax (jit) against plain numpy, same formulas.

Operations on ``--n`` random unit dual quaternions ``(n, 8)``:

- ``multiply``: ``a ∘ b``;
- ``log``: ``2 ln q̂ = (θℓ, dℓ + θm)``;
- ``screw_parameters``: ``(θ, d, ℓ, m)``;
- ``error+screw+log``: the controller's hot path, ``e = a ∘ b*`` then screw parameters and log;
- ``sclerp(τ=0.3)``: ``(b ∘ a*)^τ ∘ a`` (log, exp and two products).

The numpy side implements the same formulas (shortest-path flip, Taylor branch near θ = 0,
pure-translation branch) vectorised over the batch, so the ratio measures jit/XLA against numpy's
one-pass-per-operation evaluation, not different algorithms. Usage::

    python benchmarks/bench_algebra.py --n 1000000 --repeats 7
    python benchmarks/bench_algebra.py --n 10000000 --dtypes float32   # e.g. on a GPU

Writes ``benchmarks/results/bench_algebra.json`` (``--out`` to change).
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import (  # noqa: E402
    base_parser,
    hlo_op_counts,
    print_table,
    time_fn,
    write_result,
)

from dqjax import dq  # noqa: E402

# --- plain numpy implementation of the same formulas ----------------------------------------


def np_qmul(p, q):
    pw, pv = p[..., :1], p[..., 1:]
    qw, qv = q[..., :1], q[..., 1:]
    w = pw * qw - np.sum(pv * qv, axis=-1, keepdims=True)
    v = pw * qv + qw * pv + np.cross(pv, qv)
    return np.concatenate([w, v], axis=-1)


def np_qconj(q):
    return q * np.array([1, -1, -1, -1], dtype=q.dtype)


def np_multiply(p, q):
    pr, ps, qr, qs = p[..., :4], p[..., 4:], q[..., :4], q[..., 4:]
    return np.concatenate([np_qmul(pr, qr), np_qmul(pr, qs) + np_qmul(ps, qr)], axis=-1)


def np_conjugate(q):
    return q * np.array([1, -1, -1, -1, 1, -1, -1, -1], dtype=q.dtype)


def _np_shortest(q):
    return np.where(q[..., :1] < 0, -q, q)


def _np_translation(q):
    return 2 * np_qmul(q[..., 4:], np_qconj(q[..., :4]))[..., 1:]


def np_log(q):
    q = _np_shortest(q)
    w, v = q[..., 0], q[..., 1:4]
    t = _np_translation(q)
    thr = np.finfo(q.dtype).eps ** (1 / 3)
    n2 = np.sum(v * v, -1)
    small = n2 < thr * w * w
    n = np.sqrt(np.where(small, 1, n2))
    wl = np.where(small, 1, w)
    h = np.arctan2(n, wl)
    c1_l, k_l = 2 * h / n, h * wl / n
    g_l = (1 - k_l) / (4 * np.where(small, 1, h * h))
    ws = np.where(small, w, 1)
    rho2 = np.where(small, n2 / (ws * ws), 0)
    k_s = 1 - rho2 / 3 + rho2 * rho2 / 5
    h2 = k_s * k_s * rho2
    g_s = 1 / 12 + h2 / 180 + h2 * h2 / 1890
    c1 = np.where(small, 2 * k_s / ws, c1_l)
    k = np.where(small, k_s, k_l)
    g = np.where(small, g_s, g_l)
    om = c1[..., None] * v
    vel = k[..., None] * t + (g * np.sum(t * om, -1))[..., None] * om - 0.5 * np.cross(om, t)
    return np.concatenate([om, vel], axis=-1)


def np_screw_parameters(q):
    q = _np_shortest(q)
    w, rv = q[..., 0], q[..., 1:4]
    t = _np_translation(q)
    n2 = np.sum(rv * rv, -1)
    rotating = n2 > np.finfo(q.dtype).eps ** 2
    n = np.sqrt(np.where(rotating, n2, 1))
    theta = 2 * np.arctan2(np.where(rotating, n, 0), w)
    l_rot = rv / n[..., None]
    d_rot = np.sum(t * l_rot, -1)
    t_perp = t - d_rot[..., None] * l_rot
    m_rot = 0.5 * (w / n)[..., None] * t_perp - 0.5 * np.cross(l_rot, t)
    t2 = np.sum(t * t, -1)
    moving = t2 > np.finfo(q.dtype).tiny
    d_tr = np.sqrt(np.where(moving, t2, 0))
    e_z = np.array([0, 0, 1], dtype=q.dtype)
    l_tr = np.where(moving[..., None], t / np.where(moving, d_tr, 1)[..., None], e_z)
    r3 = rotating[..., None]
    return (
        theta,
        np.where(rotating, d_rot, d_tr),
        np.where(r3, l_rot, l_tr),
        np.where(r3, m_rot, 0),
    )


def np_exp(xi):
    om, v = xi[..., :3], xi[..., 3:]
    th2 = np.sum(om * om, -1)
    small = th2 < np.finfo(xi.dtype).eps ** (1 / 3)
    t2 = np.where(small, 1, th2)
    th = np.sqrt(t2)
    c_l, s_l = np.cos(0.5 * th), np.sin(0.5 * th)
    a_l = s_l / th
    b_l = (0.5 * c_l - a_l) / t2
    s2 = np.where(small, th2, 0)
    c = np.where(small, 1 - s2 / 8 + s2 * s2 / 384, c_l)
    a = np.where(small, 0.5 - s2 / 48 + s2 * s2 / 3840, a_l)
    b = np.where(small, -1 / 24 + s2 / 960 - s2 * s2 / 107520, b_l)
    wv = np.sum(om * v, -1)
    return np.concatenate(
        [
            c[..., None],
            a[..., None] * om,
            (-0.5 * a * wv)[..., None],
            a[..., None] * v + (b * wv)[..., None] * om,
        ],
        axis=-1,
    )


def np_sclerp(q0, q1, tau):
    rel = np_multiply(q1, np_conjugate(q0))
    return np_multiply(np_exp(tau * np_log(rel)), q0)


def np_pipeline(a, b):
    e = _np_shortest(np_multiply(a, np_conjugate(b)))
    return np_screw_parameters(e), np_log(e)


def jax_pipeline(a, b):
    e = dq.error(a, b)
    return dq.screw_parameters(e), dq.log(e)


# --- benchmark ------------------------------------------------------------------------------


def random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    r = rng.normal(size=(n, 4))
    r /= np.linalg.norm(r, axis=-1, keepdims=True)
    t = np.concatenate([np.zeros((n, 1)), rng.uniform(-1, 1, (n, 3))], axis=-1)
    return np.concatenate([r, 0.5 * np_qmul(t, r)], axis=-1)


OPS = {
    "multiply": (lambda a, b: dq.multiply(a, b), lambda a, b: np_multiply(a, b)),
    "log": (lambda a, b: dq.log(a), lambda a, b: np_log(a)),
    "screw_parameters": (lambda a, b: dq.screw_parameters(a), lambda a, b: np_screw_parameters(a)),
    "error+screw+log": (jax_pipeline, np_pipeline),
    "sclerp(τ=0.3)": (lambda a, b: dq.sclerp(a, b, 0.3), lambda a, b: np_sclerp(a, b, 0.3)),
}


def check_agreement(jax_out, np_out, dtype) -> float:
    """Largest difference between the two implementations (sanity check of the numpy port)."""
    diffs = [
        np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)))
        for x, y in zip(jax.tree.leaves(jax_out), jax.tree.leaves(np_out), strict=True)
    ]
    return float(max(diffs))


def main(argv=None) -> None:
    p = base_parser(__doc__.splitlines()[0])
    p.add_argument("--no-numpy", action="store_true", help="skip the numpy baseline (e.g. GPU)")
    args = p.parse_args(argv)
    rng = np.random.default_rng(0)
    a64, b64 = random_poses(rng, args.n), random_poses(rng, args.n)
    rows, hlo = [], {}
    for dtype in args.dtypes.split(","):
        a_np, b_np = a64.astype(dtype), b64.astype(dtype)
        a, b = jax.device_put(jnp.asarray(a_np)), jax.device_put(jnp.asarray(b_np))
        for name, (f_jax, f_np) in OPS.items():
            fj = jax.jit(f_jax)
            tj = time_fn(fj, a, b, repeats=args.repeats)
            row = {
                "op": name,
                "dtype": dtype,
                "n": args.n,
                "jax_ms": 1e3 * tj["median_s"],
                "jax_Mps": args.n / tj["median_s"] / 1e6,
                "jax_compile_s": tj["first_call_s"],
                "jax_timing": tj,
            }
            if not args.no_numpy:
                with np.errstate(all="ignore"):
                    tn = time_fn(f_np, a_np, b_np, repeats=max(1, min(args.repeats, 3)))
                    diff = check_agreement(fj(a, b), f_np(a_np, b_np), dtype)
                row.update(
                    numpy_ms=1e3 * tn["median_s"],
                    numpy_Mps=args.n / tn["median_s"] / 1e6,
                    ratio=tn["median_s"] / tj["median_s"],
                    max_abs_diff_jax_vs_numpy=diff,
                    numpy_timing=tn,
                )
            rows.append(row)
            small = jnp.asarray(a_np[:16]), jnp.asarray(b_np[:16])
            hlo[f"{name}/{dtype}"] = hlo_op_counts(f_jax, *small)
    cols = [
        ("op", "op", ""),
        ("dtype", "dtype", ""),
        ("jax_ms", "jax [ms]", ".2f"),
        ("jax_Mps", "jax [M/s]", ".1f"),
    ]
    if not args.no_numpy:
        cols += [
            ("numpy_ms", "numpy [ms]", ".1f"),
            ("numpy_Mps", "numpy [M/s]", ".2f"),
            ("ratio", "jax/numpy speed", ".1f"),
            ("max_abs_diff_jax_vs_numpy", "max |diff|", ".1e"),
        ]
    print(f"n = {args.n:,}, median of {args.repeats} runs (numpy: of ≤3)")
    print_table(rows, cols)
    print("transcendental ops in the compiled HLO (instruction counts):")
    for k, v in hlo.items():
        print(f"  {k:28s} " + " ".join(f"{op}={c}" for op, c in v.items() if c))
    path = write_result(
        "bench_algebra",
        {
            "n": args.n,
            "repeats": args.repeats,
            "dtypes": args.dtypes.split(","),
            "notes": args.notes,
            "rows": rows,
            "hlo_transcendental_counts": hlo,
        },
        args.out,
    )
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
