"""The component layer (docs/components.md): every array function equals its component kernel
packed and unpacked, the structural Hamilton product is the plain formula bit for bit, and no
module reaches into another module's private names."""

from __future__ import annotations

import ast
import functools
import importlib
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dqjax import controllers, dq, metrics, quat
from dqjax._numerics import on_components, stack, unstack
from dqjax.kinematics import api, dq_backend

ROOT = pathlib.Path(__file__).resolve().parents[1] / "dqjax"
# Being rewritten in parallel; they may still use the deprecated aliases until then.
B = 64


def _rng(dtype, seed=0):
    return np.random.default_rng(seed), np.dtype(dtype)


def _unit_quat(rng, dtype, n=B):
    q = rng.normal(size=(n, 4))
    return (q / np.linalg.norm(q, axis=-1, keepdims=True)).astype(dtype)


def _unit_dq(rng, dtype, n=B):
    r = _unit_quat(rng, np.float64, n)
    t = rng.normal(size=(n, 3))
    return np.asarray(dq.from_translation_rotation(t, r)).astype(dtype)


def _inputs(kinds, dtype, seed=0):
    rng, dtype = _rng(dtype, seed)
    out = []
    for k in kinds:
        if k == "q":
            out.append(_unit_quat(rng, dtype))
        elif k == "dq":
            out.append(_unit_dq(rng, dtype))
        else:
            out.append(rng.normal(size=(B, k)).astype(dtype))
    return [jnp.asarray(x) for x in out]


# (array form, component form, input kinds: "q" unit quaternion, "dq" unit dual quaternion, n an
# arbitrary n-vector).
PAIRS = [
    (quat.multiply, quat.mul_c, (4, 4)),
    (quat.conjugate, quat.conj_c, (4,)),
    (quat.rotate, quat.rotate_c, ("q", 3)),
    (quat.shortest, quat.shortest_c, (4,)),
    (quat.log, quat.log_c, ("q",)),
    (quat.exp, quat.exp_c, (3,)),
    (dq.multiply, dq.mul_c, (8, 8)),
    (dq.conjugate, dq.conj_c, (8,)),
    (dq.translation, dq.translation_c, ("dq",)),
    (dq.shortest, dq.shortest_c, (8,)),
    (dq.log, dq.log_c, ("dq",)),
    (dq.exp, dq.exp_c, (6,)),
    (dq.error, dq.error_c, ("dq", "dq")),
]


def _same(a, b):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize(
    "array_form, kernel, kinds", PAIRS, ids=lambda x: getattr(x, "__name__", "")
)
def test_array_form_is_packed_component_form(array_form, kernel, kinds, dtype):
    xs = _inputs(kinds, dtype)
    want = jax.jit(lambda *a: stack(kernel(*(unstack(x) for x in a))))(*xs)
    got = jax.jit(array_form)(*xs)
    assert got.dtype == np.dtype(dtype)
    _same(got, want)


def test_metrics_array_forms(dtype):
    pose, goal, pose0 = _inputs(("dq", "dq", "dq"), dtype, seed=1)
    pc, gc, p0c = unstack(pose), unstack(goal), unstack(pose0)
    err, err_c = metrics.pose_errors(pose, goal), metrics.pose_errors_c(pc, gc)
    for a, b in zip(err, err_c, strict=True):
        _same(a, b)
    ref, ref_c = metrics.screw_reference(pose0, goal), metrics.screw_reference_c(p0c, gc)
    _same(ref.xi0, stack(ref_c.xi0))
    _same(ref.theta0, ref_c.theta0)
    _same(ref.dist0, ref_c.dist0)
    _same(
        metrics.screw_reference_position(ref, err),
        stack(metrics.screw_reference_position_c(ref_c, err_c)),
    )
    p = dq.translation(pose)
    np.testing.assert_allclose(
        metrics.screw_deviation(ref, pose, err),
        metrics.screw_deviation_c(ref_c, unstack(p), err_c),
        rtol=0,
        atol=1e-6 if dtype == "float32" else 1e-14,  # norm over the last axis vs. component sum
    )
    p0, pg = dq.translation(pose0), dq.translation(goal)
    line, line_c = (
        metrics.line_reference(p0, pg),
        metrics.line_reference_c(unstack(p0), unstack(pg)),
    )
    _same(line.u, stack(line_c.u))
    _same(metrics.line_deviation(line, p), metrics.line_deviation_c(line_c, unstack(p)))


@pytest.mark.parametrize("name", list(controllers.PAPER_CONTROLLERS))  # baselines: test_baselines
def test_controller_array_forms(name, dtype):
    pose, goal = _inputs(("dq", "dq"), dtype, seed=2)
    c = controllers.CONTROLLERS[name]
    gains = controllers.validate_gains(
        c, {k: jnp.asarray(v, dtype) for k, v in c.default_gains.items()}
    )
    law_c = getattr(controllers, f"{name}_c")
    assert c.components is law_c
    want = stack(law_c(gains, unstack(pose), unstack(goal)))
    _same(c(gains, pose, goal), want)


def test_error_screw_array_form(dtype):
    pose, goal = _inputs(("dq", "dq"), dtype, seed=3)
    e = controllers.error_screw(pose, goal)
    e_c = controllers.error_screw_c(unstack(goal), unstack(pose))
    for field in ("q_e", "theta_l", "d_l", "theta_m"):
        _same(getattr(e, field), stack(getattr(e_c, field)))
    _same(e.theta, e_c.theta)
    _same(e.d, e_c.d)


def test_spatial_to_geometric_array_form(dtype):
    rng, dt = _rng(dtype, 4)
    J = jnp.asarray(rng.normal(size=(B, 6, 7)).astype(dt))
    p = jnp.asarray(rng.normal(size=(B, 3)).astype(dt))
    got = api.spatial_to_geometric(J, p)
    for i in range(7):
        col = api.spatial_to_geometric_c(unstack(J[..., :, i]), unstack(p))
        _same(got[..., :, i], stack(col))


def test_on_components_is_the_pattern(dtype):
    p, q = _inputs((4, 4), dtype)
    _same(on_components(quat.mul_c, p, q), stack(quat.mul_c(unstack(p), unstack(q))))


# --- the structural Hamilton product ------------------------------------------------------------


def _old_mul_c(p, q):
    """The plain formula that ``quat.mul_c`` replaced (before the structural rewrite)."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return (
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    )


def _old_conj_c(q):
    w, x, y, z = q
    return (w, -x, -y, -z)


@pytest.mark.parametrize("jit", [False, True])
def test_mul_c_is_bitwise_the_old_formula(dtype, jit):
    rng, dt = _rng(dtype, 5)
    p, q = (tuple(jnp.asarray(rng.normal(size=(1000,)).astype(dt)) for _ in range(4)) for _ in "pq")
    wrap = jax.jit if jit else (lambda f: f)
    _same(stack(wrap(quat.mul_c)(p, q)), stack(wrap(_old_mul_c)(p, q)))
    # p ∘ q* with the conjugate folded into the signs equals the product with conj_c: bit for bit
    # op by op; compiled, XLA:CPU may fuse another product into a multiply-add (1 ulp).
    conj = wrap(functools.partial(quat.mul_c, conj=True))(p, q)
    ref = wrap(lambda a, b: _old_mul_c(a, _old_conj_c(b)))(p, q)
    if jit:
        ulp = np.finfo(dt).eps * np.max(np.abs(stack(ref)))
        np.testing.assert_allclose(stack(conj), stack(ref), rtol=0, atol=2 * ulp)
    else:
        _same(stack(conj), stack(ref))
    _same(stack(wrap(quat.conj_c)(q)), stack(_old_conj_c(q)))


def test_mul_c_structural_values(dtype):
    rng, dt = _rng(dtype, 6)
    p = tuple(jnp.asarray(rng.normal(size=(16,)).astype(dt)) for _ in range(4))
    v = (0.0, 0.5, -1.0, 2.0)
    structural = (None, None, -1.0, 2.0)  # None = 0, floats = constants
    dense = tuple(jnp.full((16,), x, dt) for x in v)
    got = quat.mul_c(p, (None, *structural[1:]))
    want = quat.mul_c(p, dense[:1] + (jnp.zeros(16, dt), *dense[2:]))
    np.testing.assert_allclose(stack(got), stack(want), rtol=1e-6, atol=1e-6)
    # Constants times constants fold to constants; all-zero entries stay None.
    assert quat.mul_c((1.0, None, None, None), (None, 2.0, None, None)) == (None, 2.0, None, None)
    assert dq.conj_c((1.0, None, 2.0, None, None, None, None, 3.0))[2] == -2.0


def test_kinematics_components_match_arrays(dtype):
    """The structural kinematics equals the dense formula (no folded zero changed a value)."""
    from dqjax import kinematics

    chain = kinematics.panda()
    rng, dt = _rng(dtype, 7)
    q = jnp.asarray(rng.uniform(-2, 2, size=(B, 7)).astype(dt))
    pose, J = dq_backend.kinematics_arrays(chain.screws, chain.home, q)
    pose_t, J_t = dq_backend.kinematics_arrays(
        jnp.asarray(chain.screws), jnp.asarray(chain.home), q, unroll=False
    )
    tol = 2e-5 if dtype == "float32" else 1e-12
    np.testing.assert_allclose(pose, pose_t, atol=tol)
    np.testing.assert_allclose(J, J_t, atol=tol)


# --- the layer's bookkeeping and no reaching into private names ----------------------------------


MODULES = ["dqjax.quat", "dqjax.dq", "dqjax.metrics", "dqjax.controllers", "dqjax.kinematics.api"]


@pytest.mark.parametrize("name", MODULES)
def test_components_tuple(name):
    mod = importlib.import_module(name)
    assert mod.COMPONENTS, name
    for k in mod.COMPONENTS:
        assert not k.startswith("_") and callable(getattr(mod, k)), k
        assert k not in mod.__all__, k


def _module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(node: ast.ImportFrom, here: str) -> str:
    if not node.level:
        return node.module or ""
    base = here.split(".")[: -node.level]
    return ".".join(base + ([node.module] if node.module else []))


def _private_uses(src: str, here: str, label: str) -> list[str]:
    """``label:line: name`` for each use of another dqjax module's private name in the source
    ``src`` of module ``here``."""
    tree = ast.parse(src)
    modules: dict[str, str] = {}  # local name -> dqjax module
    found = []

    def foreign(mod: str) -> bool:
        return mod.startswith("dqjax") and mod != here and mod != "dqjax._numerics"

    def private(name: str) -> bool:
        # NamedTuple's _fields, _replace, _asdict, _make are its public API
        public = {"_fields", "_replace", "_asdict", "_make", "_field_defaults"}
        return name.startswith("_") and not name.startswith("__") and name not in public

    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            mod = _resolve(node, here)
            for a in node.names:
                sub = f"{mod}.{a.name}"
                if private(a.name) and foreign(mod) and sub != "dqjax._numerics":
                    found.append(f"{label}:{node.lineno}: from {mod} import {a.name}")
                modules[a.asname or a.name] = sub
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("dqjax"):
                    if a.asname:
                        modules[a.asname] = a.name
                    else:
                        modules[a.name.split(".")[0]] = a.name.split(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and private(node.attr):
            parts, base = [], node.value
            while isinstance(base, ast.Attribute):
                parts.append(base.attr)
                base = base.value
            if isinstance(base, ast.Name) and base.id in modules:
                mod = ".".join([modules[base.id], *reversed(parts)])
                if foreign(mod):
                    found.append(f"{label}:{node.lineno}: {mod}.{node.attr}")
    return found


def test_no_module_uses_another_modules_private_names():
    files = list(ROOT.rglob("*.py"))
    assert len(files) > 10
    bad = [u for p in files for u in _private_uses(p.read_text(), _module_name(p), str(p))]
    assert not bad, "\n".join(bad)


def test_scanner_catches_private_uses():
    src = (
        "import dqjax.kinematics.api\nfrom dqjax import dq\nfrom dqjax.quat import _x\n"
        "from dqjax._numerics import _y\nfrom . import _w\ndq._z\ndq.mul_c\n"
        "dqjax.kinematics.api._v\n"
    )
    uses = [u.split(": ", 1)[1] for u in _private_uses(src, "dqjax.metrics", "probe")]
    assert uses == [
        "from dqjax.quat import _x",
        "from dqjax import _w",
        "dqjax.dq._z",
        "dqjax.kinematics.api._v",
    ]
