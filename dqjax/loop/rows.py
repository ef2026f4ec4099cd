"""Joint arrays as rows: evaluate a traced function with its joints-first ``(n, …)`` arrays split
into ``n`` separate rows (the form the Pallas kernel of :mod:`dqjax.loop.kernel` needs).

The closed-loop step (:func:`dqjax.loop.step.step`) keeps joint vectors joints-first, ``(n, B)``.
Inside a Pallas kernel with the Triton lowering every array must have a power-of-two size and
there is no slicing, stacking of more than two arrays, or reduction over booleans: a ``(7, 128)``
array cannot exist there. :func:`eval_rows` evaluates the step's jaxpr with every value whose
leading axis is the joint axis (size ``n``) held as a :class:`Rows` (a tuple of the ``n`` values
without that axis): element-wise primitives run row by row, reductions over the joint axis
become a fold over the rows (``and``/``or``/``min``/``max``/``add``), ``x[i]`` picks a row,
``jnp.stack`` of ``n`` rows is the tuple itself, and broadcasts along the joint axis repeat one
value. Everything else is bound unchanged, so the kernel runs the very same operations as the
XLA path, joint by joint; nested jaxprs (``jit``, ``custom_jvp``, ``custom_vjp``, ``remat``) are
inlined (the kernel is not differentiated).

Two primitives that the Triton lowering lacks are also replaced by exact element-wise forms:
``round`` (to nearest even, ``dqjax._numerics.sincos``'s range reduction) by a ``floor`` with
the tie rule (:func:`round_even`) and ``reduce_and``/``reduce_or`` over other axes (none in the
step) by ``min``/``max`` on integers.

Multiply-adds, optionally (``fma``): XLA's Triton pipeline compiles a kernel's ``a * b + c`` as
a separate multiplication and addition (``mul.rn``/``add.rn``, which ptxas does not contract;
Nsight Compute counted no FFMA in the kernel on an H100, 2026-12-24), where XLA:GPU's own
fusions contract them. Given an ``fma(a, b, c)`` (the kernel passes one PTX ``fma.rn``),
:func:`eval_rows` turns every addition or subtraction of a product into one: ``p + c``,
``c + p``, ``c - p`` (as ``fma(-a, b, c)``), ``p - c`` (as ``fma(a, b, -c)``), and a sum over
the joint axis of a product into a chain of them (``Σᵢ aᵢbᵢ``: a dot product, in the rows'
order). The product itself is formed only for its other uses. One rounding instead of two, as
LLVM's contraction on NVPTX does for XLA:GPU's fusions (products with several uses included).

The joint axis is recognised by its size: a value is joint-shaped when its leading axis has
``n`` entries. The caller chooses a row length (the kernel's block) different from ``n``
(:func:`check_sizes`), so that a ``(B,)`` row is never mistaken for a joint vector.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jcore

from dqjax.errors import InputError

__all__ = ["Rows", "eval_rows", "contractible", "check_sizes", "round_even"]


class Rows:
    """A joints-first array ``(n, *shape)`` held as ``n`` arrays of ``shape``."""

    __slots__ = ("rows",)

    def __init__(self, rows):
        self.rows = tuple(rows)

    def __len__(self) -> int:
        return len(self.rows)

    def __repr__(self) -> str:
        return f"Rows({len(self.rows)} × {[np.shape(r) for r in self.rows[:1]]})"


def check_sizes(n: int, row: int) -> None:
    """The joint count ``n`` and the row length must differ (joint axes are found by size)."""
    if n < 2 or n == row:
        raise InputError(
            f"the Pallas kernel needs a joint count n ≥ 2 different from the block size; got "
            f"n = {n}, block = {row}"
        )


def round_even(x):
    """``round(x)`` to nearest, ties to even (``lax.round`` with ``TO_NEAREST_EVEN``), in
    element-wise arithmetic that Triton lowers: ``f = floor(x)``, ``d = x − f`` (exact where it
    matters), up where ``d > ½`` or ``d = ½`` and ``f`` is odd; zeros keep the sign of ``x``.
    (The shorter ``(|x| + 2^(p−1)) − 2^(p−1)`` is folded to ``|x|`` by XLA's simplifier.)"""
    dtype = jnp.result_type(x)
    f = jnp.floor(x)
    d = x - f
    odd = (f - 2.0 * jnp.floor(0.5 * f)) != 0
    r = jnp.where((d > 0.5) | ((d == 0.5) & odd), f + 1.0, f)
    return jnp.where(r == 0, x * 0.0, r).astype(dtype)


_TRACER: Any = getattr(jax.core, "Tracer", None)
if _TRACER is None:  # pragma: no cover - should jax.core stop exporting it
    from jax._src.core import Tracer as _TRACER


def _is_tracer(x) -> bool:
    return isinstance(x, _TRACER)


def _const(x):
    """A concrete value as numpy."""
    return np.asarray(x)


def _literal(a):
    """A concrete argument of a traced operation: a kernel may not capture array constants, so
    a uniform one (a single element, or ``zeros_like``) becomes a broadcast scalar (a literal)."""
    if _is_tracer(a) or np.ndim(a) == 0:
        return a
    a = np.asarray(a)
    first = a.reshape(-1)[:1].reshape(())
    if not np.array_equal(a, np.broadcast_to(first, a.shape), equal_nan=True):
        raise NotImplementedError(f"a non-uniform array constant of shape {a.shape} in the kernel")
    return lax.broadcast_in_dim(first, a.shape, ())


def _bind(prim, args, params):
    """``prim.bind`` (eagerly, to numpy, when no argument is traced)."""
    if not any(_is_tracer(a) for a in args):
        with jax.ensure_compile_time_eval():
            out = prim.bind(*args, **params)
        return [_const(o) for o in out] if prim.multiple_results else _const(out)
    args = [_literal(a) for a in args]
    if prim.name == "select_n":  # the cases must have one shape
        shape = jnp.broadcast_shapes(*(np.shape(a) for a in args))
        args = [jnp.broadcast_to(a, shape) for a in args]
    return prim.bind(*args, **params)


# Primitives are compared by name (stable across JAX versions; their objects move between modules).
_FOLD = {
    "reduce_sum": lambda a, b: a + b,
    "reduce_max": jnp.maximum,
    "reduce_min": jnp.minimum,
    "reduce_and": jnp.logical_and,
    "reduce_or": jnp.logical_or,
}
_BOOL_REDUCE = ("reduce_and", "reduce_or")


def _fold(prim, rows):
    return functools.reduce(_FOLD[prim.name], rows)


def _reduce_bool(prim, x, axes):
    """``reduce_and``/``reduce_or`` (not lowered by Triton) as ``min``/``max`` on integers."""
    as_int = jnp.asarray(x).astype(jnp.int32)
    out = jnp.min(as_int, axis=axes) if prim.name == "reduce_and" else jnp.max(as_int, axis=axes)
    return out != 0


def _is_call(eqn) -> bool:
    """A call-like equation whose jaxpr :func:`eval_rows` inlines."""
    return eqn.primitive.name in _CALLS and _subjaxpr(eqn) is not None


def _subjaxpr(eqn):
    """The jaxpr (and consts) of a call-like equation, or ``None``."""
    p = eqn.params
    for name in ("jaxpr", "call_jaxpr", "fun_jaxpr"):
        j = p.get(name)
        if isinstance(j, jcore.ClosedJaxpr):
            return j.jaxpr, j.consts
        if isinstance(j, jcore.Jaxpr):
            return j, ()
    return None


_CALLS = {"pjit", "jit", "closed_call", "core_call", "custom_jvp_call", "custom_vjp_call",
          "custom_vjp_call_jaxpr", "remat", "checkpoint", "custom_lin"}  # fmt: skip


class _Platform:
    """The value of ``platform_index`` (a ``dqjax._numerics.materialize`` boundary follows)."""


def _boundary(values: list) -> list:
    """A ``materialize`` fusion boundary on ``values`` (rows included): the library's own, so
    that the interpret mode (XLA:CPU) compiles the kernel with the XLA path's boundaries."""
    from dqjax._numerics import _materialize  # noqa: PLC0415

    flat, where = [], []
    for v in values:
        parts = list(v.rows) if isinstance(v, Rows) else [v]
        where.append((isinstance(v, Rows), len(parts)))
        flat.extend(parts)
    traced = [i for i, x in enumerate(flat) if _is_tracer(x)]
    done = _materialize([flat[i] for i in traced], False) if traced else []  # CPU boundary only
    for i, x in zip(traced, done, strict=True):
        flat[i] = x
    out, pos = [], 0
    for is_rows, count in where:
        out.append(Rows(flat[pos : pos + count]) if is_rows else flat[pos])
        pos += count
    return out


def eval_rows(jaxpr: jcore.Jaxpr, consts, args, n: int, fma=None, _nested=False) -> list:
    """Evaluate ``jaxpr`` on ``args`` with joint-shaped values (leading axis ``n``) as
    :class:`Rows`; ``args`` may already hold ``Rows``. Returns the outputs (``Rows`` where
    joint-shaped).

    A ``materialize`` boundary (``platform_index`` and ``cond``, present when the jaxpr was
    traced with the CPU fusion boundaries on: the interpret mode) is placed again on the rows.

    ``fma``: ``None`` (every operation as traced), or ``fma(a, b, c) -> a·b + c`` on arrays of
    one shape and floating dtype, which then takes each product that an addition, subtraction
    or joint-axis sum uses (:func:`contractible`); products pass into and out of nested jaxprs
    unformed (``_nested``: this jaxpr is one), so a product computed in one function and added
    in its caller contracts too."""
    env: dict[Any, Any] = {}
    fused = contractible(jaxpr, n, _nested) if fma is not None else frozenset()

    def joint(aval) -> bool:
        shape: tuple = getattr(aval, "shape", ())
        return len(shape) >= 1 and shape[0] == n

    def read(v):
        if isinstance(v, jcore.Literal):
            return v.val
        return env[v]

    def write(v, value):
        if joint(v.aval) and not isinstance(value, Rows | _Product):
            if _is_tracer(value):
                raise NotImplementedError(
                    f"a joint-shaped value {v.aval} was produced outside the row form"
                )
            a = np.asarray(value)
            value = Rows(a[i] for i in range(n))
        env[v] = value

    for v, c in zip(jaxpr.constvars, consts, strict=True):
        write(v, c if _is_tracer(c) else np.asarray(c))
    for v, a in zip(jaxpr.invars, args, strict=True):
        write(v, a)

    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        if eqn.primitive.name == "mul" and eqn.outvars[0] in fused:  # formed only if needed
            a, b = (_formed(x) for x in ins)
            env[eqn.outvars[0]] = _Product(a, b, eqn.outvars[0].aval, n, joint)
            continue
        if eqn.primitive.name == "neg" and isinstance(ins[0], _Product):  # −(a·b) = (−a)·b
            p = ins[0]
            env[eqn.outvars[0]] = _Product(_neg(p.a), p.b, p.aval, n, joint)
            continue
        if any(isinstance(x, _Product) for x in ins) and not _is_call(eqn):
            outs = _contract(eqn, ins, n, joint, fma)
        else:
            outs = _eval_eqn(eqn, ins, n, joint, fma)
        for v, o in zip(eqn.outvars, outs, strict=True):
            write(v, o)
    outs = [read(v) for v in jaxpr.outvars]
    return outs if _nested else [_formed(x) for x in outs]


_FLOATS = (np.dtype(np.float32), np.dtype(np.float64))


def _contracts(eqn, n: int | None) -> bool:
    """Whether ``eqn`` takes a product into an ``fma``: an ``add`` or a ``sub``, or (rows) a
    ``reduce_sum`` over the joint axis alone (its fold over the rows, as a chain of fmas)."""
    name = eqn.primitive.name
    if name in ("add", "sub"):
        return True
    shape: tuple = getattr(eqn.invars[0].aval, "shape", ()) if eqn.invars else ()
    return (
        name == "reduce_sum"
        and n is not None
        and tuple(eqn.params["axes"]) == (0,)
        and len(shape) >= 1
        and shape[0] == n
    )


def contractible(jaxpr: jcore.Jaxpr, n: int | None = None, outputs: bool = False) -> frozenset:
    """The outputs of ``jaxpr``'s ``mul`` equations (float32/float64) that an equation of the
    same jaxpr adds, subtracts, negates (``−(a·b)`` is kept as ``(−a)·b``: exact) or (with the
    joint count ``n``) sums over the joint axis, or that a nested jaxpr takes, or (``outputs``)
    that ``jaxpr`` returns: the products :func:`eval_rows` keeps unformed. Each contracting
    use becomes an fma (as LLVM's aggressive contraction on NVPTX does); the multiplication
    itself is formed only for other uses, if any."""
    contracted = {
        v
        for eqn in jaxpr.eqns
        if _contracts(eqn, n) or _is_call(eqn) or eqn.primitive.name == "neg"
        for v in eqn.invars
        if isinstance(v, jcore.Var)
    }
    if outputs:
        contracted.update(v for v in jaxpr.outvars if isinstance(v, jcore.Var))
    return frozenset(
        eqn.outvars[0]
        for eqn in jaxpr.eqns
        if eqn.primitive.name == "mul"
        and np.dtype(getattr(eqn.outvars[0].aval, "dtype", "int32")) in _FLOATS
        and eqn.outvars[0] in contracted
    )


class _Product:
    """``a * b`` (a ``mul`` of the jaxpr), formed on first use by an equation that does not
    contract it."""

    __slots__ = ("a", "b", "aval", "n", "joint", "value")

    def __init__(self, a, b, aval, n: int, joint):
        self.a, self.b, self.aval, self.n, self.joint = a, b, aval, n, joint
        self.value = None

    def factors(self, i: int) -> tuple[Any, Any]:
        """Row ``i`` of both factors (of a joint-shaped product)."""
        ndim = len(self.aval.shape)
        return _row(self.a, i, ndim), _row(self.b, i, ndim)

    def formed(self):
        if self.value is None:
            if not self.joint(self.aval):
                self.value = _bind(lax.mul_p, [self.a, self.b], {})
            else:
                self.value = Rows(
                    _bind(lax.mul_p, list(self.factors(i)), {}) for i in range(self.n)
                )
        return self.value


def _formed(x):
    return x.formed() if isinstance(x, _Product) else x


def _contract(eqn, ins, n: int, joint, fma) -> list:
    """An equation with a :class:`_Product` operand: ``add``/``sub`` as one ``fma`` (per row),
    a joint-axis ``reduce_sum`` as a chain of them; any other, on the formed product."""
    name, out = eqn.primitive.name, eqn.outvars[0].aval
    dtype = np.dtype(out.dtype)
    if name == "reduce_sum" and _contracts(eqn, n):
        p = ins[0]
        acc = _bind(lax.mul_p, list(p.factors(0)), {})
        for i in range(1, n):
            a, b = p.factors(i)
            acc = _fma_full(fma, a, b, acc, out.shape, dtype)
        return [acc]
    if name not in ("add", "sub"):
        return _eval_eqn(eqn, [_formed(x) for x in ins], n, joint, fma)
    x, y = ins
    sub = name == "sub"
    if isinstance(x, _Product):  # p + y, p - y; the other operand, if also a product, is formed
        p, c, neg_p = x, _formed(y), False
        if sub:
            c = _neg(c)
    else:  # y + p, y - p
        p, c, neg_p = y, x, sub
    a, b = (_neg(p.a) if neg_p else p.a), p.b
    if not joint(out):
        return [_fma_full(fma, a, b, c, out.shape, dtype)]
    shape, ndim = out.shape[1:], len(out.shape)
    return [
        Rows(
            _fma_full(fma, _row(a, i, ndim), _row(b, i, ndim), _row(c, i, ndim), shape, dtype)
            for i in range(n)
        )
    ]


def _neg(x):
    if isinstance(x, Rows):
        return Rows(_neg(r) for r in x.rows)
    return -x if _is_tracer(x) else np.negative(x)


def _fma_full(fma, a, b, c, shape, dtype):
    """``fma`` on operands broadcast to ``shape`` (concrete ones as literals); all concrete:
    the product and the sum, as traced."""
    if not any(_is_tracer(v) for v in (a, b, c)):
        return _bind(lax.add_p, [_bind(lax.mul_p, [a, b], {}), c], {})

    def full(v):
        if _is_tracer(v):
            v = v.astype(dtype)
            return v if v.shape == tuple(shape) else jnp.broadcast_to(v, shape)
        v = np.asarray(v, dtype)
        if v.shape == tuple(shape):
            return _literal(v)
        return lax.broadcast_in_dim(jnp.asarray(v.reshape(()), dtype), tuple(shape), ())

    return fma(full(a), full(b), full(c))


def _row(x, i: int, ndim: int):
    """Row ``i`` of an input of a joint-shaped element-wise result of rank ``ndim``."""
    if isinstance(x, Rows):
        return x.rows[i]
    if np.ndim(x) == ndim:  # broadcast along the joints: its leading axis is 1
        if np.shape(x)[0] != 1:
            raise NotImplementedError(f"cannot take row {i} of an array of shape {np.shape(x)}")
        return x[0] if not _is_tracer(x) else lax.squeeze(x, (0,))
    return x  # a scalar


def _eval_eqn(eqn, ins, n: int, joint, fma=None) -> list:
    prim, params = eqn.primitive, eqn.params
    if prim.name == "platform_index":
        return [_Platform()]
    if prim.name == "cond" and isinstance(ins[0], _Platform):
        # the identity branch (the other one holds the CPU loop), then the boundary itself
        plain = [
            b
            for b in params["branches"]
            if not any(e.primitive.name == "while" for e in b.jaxpr.eqns)
        ]
        outs = eval_rows(plain[0].jaxpr, plain[0].consts, ins[1:], n, fma)
        return _boundary(outs)
    sub = _subjaxpr(eqn) if prim.name in _CALLS else None
    if sub is not None:
        jaxpr, consts = sub
        num_consts = params.get("num_consts", 0) if prim.name == "custom_vjp_call" else 0
        return eval_rows(
            jaxpr, consts, ins[num_consts:] if num_consts else ins, n, fma, fma is not None
        )
    has_rows = any(isinstance(x, Rows) for x in ins)
    multiple = prim.multiple_results
    if not has_rows:
        if prim.name == "round":
            return [round_even(ins[0]) if _is_tracer(ins[0]) else _bind(prim, ins, params)]
        if prim.name in _BOOL_REDUCE and _is_tracer(ins[0]):
            return [_reduce_bool(prim, ins[0], params["axes"])]
        if prim.name == "stack" and params.get("axis", None) == 0 and joint(eqn.outvars[0].aval):
            return [Rows(ins)]
        if (
            prim.name == "broadcast_in_dim"
            and joint(eqn.outvars[0].aval)
            and 0 not in params["broadcast_dimensions"]
        ):
            shape = params["shape"][1:]
            dims = tuple(d - 1 for d in params["broadcast_dimensions"])
            row = _bind(prim, ins, {**params, "shape": shape, "broadcast_dimensions": dims})
            return [Rows([row] * n)]
        if prim.name == "concatenate" and params["dimension"] == 0 and joint(eqn.outvars[0].aval):
            if all(np.shape(x)[0] == 1 for x in ins):
                return [Rows(_row(x, 0, np.ndim(x)) for x in ins)]
        out = _bind(prim, ins, params)
        return list(out) if multiple else [out]
    # some input holds rows
    x = ins[0]
    if prim.name == "slice" and isinstance(x, Rows):
        start, limit = params["start_indices"], params["limit_indices"]
        strides = params["strides"]
        shape = eqn.invars[0].aval.shape
        rest_full = all(
            s == 0 and lim == d for s, lim, d in zip(start[1:], limit[1:], shape[1:], strict=True)
        )
        if limit[0] - start[0] == 1 and rest_full and (strides is None or set(strides) == {1}):
            r = x.rows[start[0]]
            return [lax.expand_dims(r, (0,)) if _is_tracer(r) else np.asarray(r)[None]]
        raise NotImplementedError(f"slice of joint rows {params}")
    if prim.name == "unstack" and isinstance(x, Rows):
        # JAX >= 0.11 binds ``unstack`` for tuple unpacking of an array (a, b, c = x)
        axis = params["axis"]
        if axis == 0:
            return list(x.rows)
        sub_params = {**params, "axis": axis - 1}
        per_row = [_bind(prim, [r], sub_params) for r in x.rows]
        return [Rows(r[j] for r in per_row) for j in range(len(eqn.outvars))]
    if prim.name == "stack" and params["axis"] > 0 and all(isinstance(v, Rows) for v in ins):
        sub_params = {**params, "axis": params["axis"] - 1}
        row_groups = zip(*(v.rows for v in ins), strict=True)
        return [Rows(_bind(prim, list(rs), sub_params) for rs in row_groups)]
    if prim.name == "squeeze" and isinstance(x, Rows):
        if 0 in params["dimensions"]:
            raise NotImplementedError("squeeze of the joint axis")
        dims = tuple(d - 1 for d in params["dimensions"])
        return [Rows(_bind(prim, [r], {"dimensions": dims}) for r in x.rows)]
    if prim.name == "reshape" and isinstance(x, Rows):
        new = params["new_sizes"]
        if new[0] != n or params.get("dimensions") is not None:
            raise NotImplementedError(f"reshape of joint rows to {new}")
        return [Rows(_bind(prim, [r], {**params, "new_sizes": tuple(new[1:])}) for r in x.rows)]
    if prim.name == "broadcast_in_dim" and isinstance(x, Rows):
        dims = params["broadcast_dimensions"]
        if not dims or dims[0] != 0 or params["shape"][0] != n:
            raise NotImplementedError(f"broadcast of joint rows {params}")
        sub_params = {
            **params,
            "shape": tuple(params["shape"][1:]),
            "broadcast_dimensions": tuple(d - 1 for d in dims[1:]),
        }
        return [Rows(_bind(prim, [r], sub_params) for r in x.rows)]
    if prim.name in _FOLD and isinstance(x, Rows):
        axes = tuple(params["axes"])
        rest = tuple(a - 1 for a in axes if a != 0)
        if 0 in axes:
            rows = x.rows
            if rest:
                rows = [_eval_eqn_reduce(prim, r, rest, params) for r in rows]
            return [_fold(prim, rows)]
        return [Rows(_eval_eqn_reduce(prim, r, rest, params) for r in x.rows)]
    if prim.name == "convert_element_type" or all(
        isinstance(v, Rows) or np.ndim(v) in (0, len(eqn.outvars[0].aval.shape)) for v in ins
    ):
        out_avals = [v.aval for v in eqn.outvars]
        if not all(joint(a) for a in out_avals):
            raise NotImplementedError(f"{prim} of joint rows to {out_avals}")
        ndim = len(out_avals[0].shape)
        per_row = [_bind(prim, [_row(v, i, ndim) for v in ins], params) for i in range(n)]
        if multiple:
            return [Rows(r[j] for r in per_row) for j in range(len(out_avals))]
        return [Rows(per_row)]
    raise NotImplementedError(
        f"no row form for {prim} on {[getattr(v, 'aval', v) for v in eqn.invars]}"
    )


def _eval_eqn_reduce(prim, x, axes, params):
    if prim.name in _BOOL_REDUCE and _is_tracer(x):
        return _reduce_bool(prim, x, axes)
    return _bind(prim, [x], {**params, "axes": axes})
