"""The closed loop as a fused multi-step GPU kernel (Pallas, Triton lowering).

``dqjax.rollout(..., kernel="pallas", steps_per_kernel=K)`` runs the same scan as the XLA path
(:mod:`dqjax.loop.rollout`), but each of its ``⌈(N+1)/K⌉`` iterations is one ``pallas_call``
that runs ``K`` iterations of :func:`dqjax.loop.step.step` for a block of trials with the whole
carry (joint and plant state, metric accumulators) in registers: the carry goes through HBM
once per ``K`` steps instead of several times per step (``docs/performance.md``, "The fused
kernel").

How. The carry, the per-trial inputs (references, the goal, per-trial gains and plant
parameters) and the scalars (``dt``, tolerances, damping) are flattened into ``(B,)`` rows
(joints-first ``(n, B)`` leaves split into ``n`` rows, booleans as int32); the batch is padded to
a multiple of the block (edge rows) and the grid runs one program per block. The kernel traces
:func:`~dqjax.loop.step.step` once (with the fusion boundaries off) and evaluates that jaxpr
with :func:`dqjax.loop.rows.eval_rows`, which keeps every joints-first value as ``n`` rows
(Triton has no ``(7, block)`` tensors): the kernel's arithmetic is the step's, operation for
operation, except that on the GPU each addition of a product is one fused multiply-add
(:class:`Pallas`'s ``contract``; XLA:GPU's fusions contract them too, XLA's Triton pipeline
would not). ``lax.fori_loop`` over the ``K`` steps (a trip count read from an input, so the last
call, which runs the remaining steps, is the same compiled kernel).

Recording every ``r`` steps works when ``r`` is a multiple of ``K`` (every recorded iteration is
then the first of a call, whose sample the kernel returns). Gradients: :func:`dqjax.rollout`'s
custom VJP recomputes the backward pass through the XLA path (its differentiable configuration),
so ``jax.grad`` of a pallas rollout equals that of an XLA rollout.

On CPU the kernel runs in Pallas's interpret mode (``interpret=True``; for tests: slow).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from dqjax.errors import InputError
from dqjax.loop import rows as R
from dqjax.loop.step import Carry, StepConfig, StepParams, step

__all__ = ["Pallas", "KERNELS", "as_kernel", "kernel_scan"]

KERNELS = ("xla", "pallas")
"""The rollout's kernels: ``"xla"`` (a ``lax.scan`` of XLA fusions, the reference and the CPU
path) and ``"pallas"`` (:class:`Pallas`)."""


class Pallas(NamedTuple):
    """Options of the fused kernel (static: they change the compiled program).

    Attributes:
        steps: ``K``, closed-loop steps per kernel call.
        block: trials per program (a power of two; Triton's tensors are).
        num_warps: Triton warps per program (``None``: Pallas's default, 4).
        num_stages: Triton pipeline stages (``None``: Pallas's default).
        interpret: run in Pallas's interpret mode (CPU; tests).
        reload_inputs: read the read-only per-trial inputs (references, goal, per-trial
            gains) from memory in every step instead of holding them in registers across the
            steps (≈ 30 fewer live values per trial, ≈ 30 cached loads per step: a remedy for
            register spills).
        contract: contract each addition, subtraction and joint-axis sum of a product into
            fused multiply-adds (:func:`dqjax.loop.rows.eval_rows`), as XLA:GPU's fusions do;
            XLA's Triton pipeline compiles the kernel's multiplications and additions
            separately (``mul.rn``/``add.rn``, which ptxas does not contract). ``None`` (the
            default): on the GPU (one PTX ``fma.rn`` each), not in the interpret mode (whose
            numbers are then the XLA:CPU path's, bit for bit); ``True`` contracts in the
            interpret mode too, with a float64 reference fma (tests; float32 trials with
            float64 enabled); ``False`` never.
    """

    steps: int = 50
    block: int = 128
    num_warps: int | None = None
    num_stages: int | None = None
    interpret: bool = False
    reload_inputs: bool = False
    contract: bool | None = None


def as_kernel(kernel, steps_per_kernel=None) -> Pallas | None:
    """``None`` for the XLA path, else validated :class:`Pallas` options from ``kernel``
    (``"xla"``, ``"pallas"`` or a ``Pallas``) and ``steps_per_kernel`` (overrides ``steps``)."""
    if kernel is None or (isinstance(kernel, str) and kernel == "xla"):
        if steps_per_kernel is not None:
            raise InputError("steps_per_kernel applies to kernel='pallas' only")
        return None
    if isinstance(kernel, str):
        if kernel != "pallas":
            raise InputError(f"kernel must be one of {KERNELS} or a Pallas, got {kernel!r}")
        kernel = Pallas()
    if not isinstance(kernel, Pallas):
        raise InputError(f"kernel must be one of {KERNELS} or a Pallas, got {kernel!r}")
    if steps_per_kernel is not None:
        kernel = kernel._replace(steps=steps_per_kernel)
    for name in ("steps", "block"):
        v = getattr(kernel, name)
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise InputError(f"Pallas {name} must be a positive integer, got {v!r}")
    if kernel.block & (kernel.block - 1):
        raise InputError(f"Pallas block must be a power of two, got {kernel.block}")
    return kernel._replace(steps=int(kernel.steps), block=int(kernel.block))


def check_config(cfg: StepConfig, chain_is_concrete: bool) -> None:
    """Raise ``InputError`` for what the kernel does not support."""
    if cfg.backend != "dq":
        raise InputError(f"kernel='pallas' needs backend='dq' (got {cfg.backend!r})")
    if cfg.sequence:
        raise InputError("kernel='pallas' does not support goal sequences (use kernel='xla')")
    if cfg.objective is not None:
        raise InputError("kernel='pallas' does not accumulate the tuning objective")
    other = [c.name for c in cfg.controllers if c.context or c.jacobian == "pose"]
    if other:
        raise InputError(
            f"kernel='pallas' runs the paper's twist laws (dqjax.controllers.PAPER_CONTROLLERS); "
            f"not {other} (use kernel='xla')"
        )
    if not chain_is_concrete:
        raise InputError("kernel='pallas' needs a concrete chain (numpy data), not a traced one")


class _Layout(NamedTuple):
    """Where the flat leaves come from: per leaf, ``(rows, is_bool)``; ``rows`` is ``n`` for a
    joints-first ``(n, B)`` leaf (split into ``n`` rows), 0 for a ``(B,)`` leaf."""

    treedef: Any
    leaves: tuple[tuple[int, bool], ...]


def _split(tree, n: int, B: int) -> tuple[list, _Layout]:
    """``tree``'s leaves as ``(B,)`` rows (booleans as int32)."""
    leaves, treedef = jax.tree.flatten(tree)
    flat: list = []
    layout: list = []
    for x in leaves:
        x = jnp.asarray(x)
        is_bool = x.dtype == jnp.bool_
        if is_bool:
            x = x.astype(jnp.int32)
        if x.shape == (n, B):
            flat.extend(x[i] for i in range(n))
            layout.append((n, is_bool))
        elif x.shape == (B,):
            flat.append(x)
            layout.append((0, is_bool))
        else:
            raise NotImplementedError(f"a carry leaf of shape {x.shape} (batch {B}, n = {n})")
    return flat, _Layout(treedef, tuple(layout))


def _join(flat, layout: _Layout):
    """Inverse of :func:`_split`: the tree from its rows."""
    it = iter(flat)
    leaves: list = []
    for rows, is_bool in layout.leaves:
        x = jnp.stack([next(it) for _ in range(rows)]) if rows else next(it)
        leaves.append(x != 0 if is_bool else x)
    return jax.tree.unflatten(layout.treedef, leaves)


def _pad(x, Bp: int):
    B = x.shape[0]
    return x if B == Bp else jnp.concatenate([x, jnp.broadcast_to(x[-1:], (Bp - B,))])


# PTX's fused multiply-add by dtype: (instruction, register constraint of LLVM's inline assembly)
_PTX_FMA = {
    np.dtype(np.float32): ("fma.rn.f32 $0, $1, $2, $3;", "f"),
    np.dtype(np.float64): ("fma.rn.f64 $0, $1, $2, $3;", "d"),
}


def _fma_of(opts: Pallas):
    """The kernel's ``fma`` (:class:`Pallas`'s ``contract``), or ``None``."""
    if opts.contract is False or (opts.contract is None and opts.interpret):
        return None
    return _fma_reference if opts.interpret else _fma_ptx


def _fma_reference(a, b, c):
    """``a·b + c`` with one rounding to float32 (the float32 product is exact in float64; the
    sum's double rounding differs from one rounding in about one case in 2²⁹), for the interpret
    mode's tests of the contraction: float32 operands with float64 enabled only."""
    if np.dtype(c.dtype) != np.dtype(np.float32) or not jax.config.read("jax_enable_x64"):
        raise InputError(
            "Pallas(contract=True, interpret=True) needs float32 operands and float64 enabled "
            "(jax.enable_x64) for its reference fma; got "
            f"{np.dtype(c.dtype)} with jax_enable_x64={jax.config.read('jax_enable_x64')}"
        )
    f64 = np.float64
    return (a.astype(f64) * b.astype(f64) + c.astype(f64)).astype(c.dtype)


def _fma_ptx(a, b, c):
    """``a·b + c`` rounded once, as one PTX ``fma.rn`` (operands of one shape and dtype)."""
    from jax.experimental.pallas import triton as pltriton  # noqa: PLC0415

    asm, reg = _PTX_FMA[np.dtype(c.dtype)]
    [out] = pltriton.elementwise_inline_asm(
        asm,
        args=[a, b, c],
        constraints=f"={reg},{reg},{reg},{reg}",
        pack=1,
        result_shape_dtypes=[jax.ShapeDtypeStruct(c.shape, c.dtype)],
    )
    return out


def _compiler_params(opts: Pallas):
    """Triton's compiler parameters: given always, since they select the Triton lowering (JAX's
    default GPU lowering of ``pallas_call`` is Mosaic GPU since 0.7)."""
    if opts.interpret:
        return None
    from jax.experimental.pallas import triton as pltriton  # noqa: PLC0415

    # CompilerParams (JAX ≥ 0.6), TritonCompilerParams before
    cls = getattr(pltriton, "CompilerParams", None) or getattr(pltriton, "TritonCompilerParams")  # noqa: B009
    kwargs = {}
    if opts.num_warps is not None:
        kwargs["num_warps"] = opts.num_warps
    if opts.num_stages is not None:
        kwargs["num_stages"] = opts.num_stages
    return cls(**kwargs)


def kernel_scan(
    cfg: StepConfig,
    chain,
    params: StepParams,
    carry: Carry,
    goal_final: tuple,
    steps: int,
    record_every: int | None,
    opts: Pallas,
):
    """The ``N + 1`` iterations of the loop (``N = steps``) as ``⌈(N+1)/K⌉`` kernel calls.

    Returns ``(carry, records)`` as the XLA scan of :func:`dqjax.loop.rollout._core`:
    ``records = (q (T, n, B), pose (T, 8, B), err (T, B))`` or ``None``."""
    from jax.experimental import pallas as pl  # noqa: PLC0415

    K, block = opts.steps, opts.block
    n, B = carry.state.q.shape
    R.check_sizes(n, block)
    if carry.segment is not None:
        raise InputError("kernel='pallas' does not support laws that read the segment start")
    r = record_every
    if r is not None and r % K:
        raise InputError(
            f"with kernel='pallas', record_every={r} must be a multiple of steps_per_kernel={K}"
        )
    Bp = -(-B // block) * block
    # No CPU fusion boundaries in a GPU kernel (Triton cannot lower their loops); the interpret
    # mode (XLA:CPU) keeps them, as the XLA path, for its compile time and its numbers.
    kcfg = cfg._replace(boundaries=cfg.boundaries and opts.interpret, accelerator_boundaries=False)

    dyn = (carry.state, carry.goal_index, carry.acc, carry.solve)
    dyn_flat, dyn_layout = _split(dyn, n, B)
    fixed_flat, fixed_layout = _split((carry.refs, tuple(goal_final)), n, B)
    p_leaves, p_def = jax.tree.flatten(params)
    p_leaves = [jnp.asarray(x) for x in p_leaves]
    for x in p_leaves:
        if x.shape not in ((), (B,)):
            raise NotImplementedError(f"a step parameter of shape {x.shape} (batch {B})")
    p_scalar = [x.ndim == 0 for x in p_leaves]
    dtype = carry.state.q.dtype

    n_dyn, n_fixed, n_par = len(dyn_flat), len(fixed_flat), len(p_leaves)
    recording = r is not None
    n_rec = n + 8 + 1 if recording else 0

    def one_step(dyn_vals, fixed_vals, par_vals, k):
        """One step on blocks (``(n, block)`` joint arrays): traced once into a jaxpr."""
        state, index, acc, solve = jax.tree.unflatten(dyn_layout.treedef, dyn_vals)
        refs, gf = jax.tree.unflatten(fixed_layout.treedef, fixed_vals)
        prm = jax.tree.unflatten(p_def, par_vals)
        c = Carry(state, index, acc, refs, k, None, solve)
        with kcfg.trace_context():
            new, out = step(kcfg, chain, prm, None, gf, steps, c)
        new_leaves = jax.tree.leaves((new.state, new.goal_index, new.acc, new.solve))
        return new_leaves, [out.q, *out.pose, out.err_norm]

    def block_aval(layout_leaf, dt):
        rows, _ = layout_leaf
        return jax.ShapeDtypeStruct((rows, block) if rows else (block,), dt)

    dyn_leaf_dtypes = [jnp.asarray(x).dtype for x in jax.tree.leaves(dyn)]
    fixed_leaf_dtypes = [jnp.asarray(x).dtype for x in jax.tree.leaves((carry.refs, goal_final))]
    par_avals = [
        jax.ShapeDtypeStruct(() if s else (block,), x.dtype)
        for s, x in zip(p_scalar, p_leaves, strict=True)
    ]
    avals = (
        [block_aval(lf, dt) for lf, dt in zip(dyn_layout.leaves, dyn_leaf_dtypes, strict=True)],
        [block_aval(lf, dt) for lf, dt in zip(fixed_layout.leaves, fixed_leaf_dtypes, strict=True)],
        par_avals,
        jax.ShapeDtypeStruct((), jnp.int32),
    )

    @functools.cache
    def traced():
        closed = jax.make_jaxpr(one_step)(*avals)
        return closed.jaxpr, closed.consts

    def as_tree_vals(flat, layout):
        """Flat rows → the leaves of ``layout`` (joint leaves as Rows, booleans as bool)."""
        it = iter(flat)
        out = []
        for rows, is_bool in layout.leaves:
            if rows:
                parts = [next(it) for _ in range(rows)]
                out.append(R.Rows([p != 0 for p in parts] if is_bool else parts))
            else:
                v = next(it)
                out.append(v != 0 if is_bool else v)
        return out

    def to_flat(values, layout):
        flat = []
        for v, (rows, is_bool) in zip(values, layout.leaves, strict=True):
            parts = list(v.rows) if rows else [v]
            if rows and len(parts) != rows:
                raise AssertionError("joint rows lost")
            flat.extend(p.astype(jnp.int32) if is_bool else p for p in parts)
        return flat

    def dqjax_closed_loop(*refs):  # the name profilers show (Pallas names the kernel after it)
        ins, outs = refs[: n_dyn + n_fixed + n_par + 2], refs[n_dyn + n_fixed + n_par + 2 :]
        dyn_refs = ins[:n_dyn]
        fixed_refs = ins[n_dyn : n_dyn + n_fixed]
        par_refs = ins[n_dyn + n_fixed : n_dyn + n_fixed + n_par]
        k0 = ins[-2][0]
        count = ins[-1][0]

        def inputs():
            fixed = as_tree_vals([x[...] for x in fixed_refs], fixed_layout)
            par = [x[0] if s else x[...] for x, s in zip(par_refs, p_scalar, strict=True)]
            return fixed, par

        held = None if opts.reload_inputs else inputs()  # loaded once, kept across the steps
        fma = _fma_of(opts)
        jaxpr, consts = traced()

        def body(i, c):
            flat, rec = c
            fixed_vals, par_vals = inputs() if held is None else held
            dyn_vals = as_tree_vals(flat, dyn_layout)
            args = [*dyn_vals, *fixed_vals, *par_vals, k0 + i]
            res = R.eval_rows(jaxpr, consts, args, n, fma)
            new_vals, sample = res[: len(dyn_vals)], res[len(dyn_vals) :]
            new_flat = to_flat(new_vals, dyn_layout)
            if recording:
                q_rows = list(sample[0].rows)
                now = [*q_rows, *sample[1:]]
                first = i == 0
                rec = [jnp.where(first, a, b) for a, b in zip(now, rec, strict=True)]
            return new_flat, rec

        flat0 = [x[...] for x in dyn_refs]
        rec0 = [jnp.zeros((block,), dtype) for _ in range(n_rec)]
        flat, rec = lax.fori_loop(0, count, body, (flat0, rec0))
        for ref, v in zip(outs, [*flat, *rec], strict=True):
            ref[...] = v.astype(ref.dtype)

    row_spec = pl.BlockSpec((block,), lambda i: (i,))
    one_spec = pl.BlockSpec((1,), lambda i: (0,))
    in_specs = (
        [row_spec] * (n_dyn + n_fixed)
        + [one_spec if s else row_spec for s in p_scalar]
        + [one_spec, one_spec]
    )
    out_shape = [jax.ShapeDtypeStruct((Bp,), x.dtype) for x in dyn_flat]
    out_shape += [jax.ShapeDtypeStruct((Bp,), dtype)] * n_rec
    call = pl.pallas_call(
        dqjax_closed_loop,
        out_shape=out_shape,
        grid=(Bp // block,),
        in_specs=in_specs,
        out_specs=[row_spec] * len(out_shape),
        input_output_aliases={i: i for i in range(n_dyn)},
        interpret=opts.interpret,
        compiler_params=_compiler_params(opts),
        name="dqjax_closed_loop",
    )

    dyn_flat = [_pad(x, Bp) for x in dyn_flat]
    fixed_flat = [_pad(x, Bp) for x in fixed_flat]
    par_in = [x.reshape(1) if s else _pad(x, Bp) for x, s in zip(p_leaves, p_scalar, strict=True)]
    total = steps + 1
    n_calls = -(-total // K)
    rec0 = None
    if recording:
        assert r is not None
        T = steps // r + 1
        rec0 = (
            jnp.zeros((T, n, Bp), dtype),
            jnp.zeros((T, 8, Bp), dtype),
            jnp.zeros((T, Bp), dtype),
        )

    def outer(c, j):
        flat, rec = c
        k0 = j * K
        count = jnp.minimum(K, total - k0)
        res = call(*flat, *fixed_flat, *par_in, k0.reshape(1), count.reshape(1))
        new_flat, sample = list(res[:n_dyn]), list(res[n_dyn:])
        if recording:
            slot, write = k0 // r, (k0 % r) == 0
            q_s, pose_s, err_s = jnp.stack(sample[:n]), jnp.stack(sample[n : n + 8]), sample[-1]

            def put(buf, value):
                current = lax.dynamic_index_in_dim(buf, slot, keepdims=False)
                value = jnp.where(write, value.astype(buf.dtype), current)
                return lax.dynamic_update_index_in_dim(buf, value, slot, axis=0)

            rec = (put(rec[0], q_s), put(rec[1], pose_s), put(rec[2], err_s))
        return (new_flat, rec), None

    (flat, rec), _ = lax.scan(outer, (dyn_flat, rec0), jnp.arange(n_calls, dtype=jnp.int32))
    flat = [x[:B] for x in flat]
    state, index, acc, solve = _join(flat, dyn_layout)
    k_end = jnp.asarray(total, jnp.int32)
    out = Carry(state, index, acc, carry.refs, k_end, None, solve)
    records: Any = None if rec is None else tuple(x[..., :B] for x in rec)
    return out, records
