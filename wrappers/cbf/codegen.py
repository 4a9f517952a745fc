"""Compile a traced torch function of a few scalars into straight-line Python.

The CBF filter evaluates the same small function, the barrier conditions
``x -> (h, a, b)``, once per control step. Eager torch pays a few microseconds
of dispatch per operator, and the autograd graph of a higher-order barrier has
hundreds of operators (most of them multiplications by the zeros of a sparse
``g(x)``). This module turns such a function into plain Python arithmetic on
floats, which runs in a few microseconds:

1. The function runs once at example inputs of a fixed shape under a
   ``TorchDispatchMode`` that sees every ATen operator it executes (including
   the backward operators of any ``torch.autograd.grad`` call inside it). The
   slower alternative ``tracer="make_fx"`` first records an FX graph.
2. Each operator is mirrored on numpy *object* arrays whose elements are
   symbolic scalars (:class:`_Expr`) or plain floats. Shape operators (select,
   slice, expand, stack, views and in-place copies into them) are resolved at
   compile time; arithmetic builds a hash-consed expression DAG, which gives
   common-subexpression elimination for free, and constant folding removes
   every ``0 * x`` and ``x + 0`` of the sparse Jacobians (the quadrotor's four
   third-order walls shrink from about 1,100 ATen calls to 98 scalar operations).
3. The DAG is emitted as Python source, once with ``math`` for single states
   and once with ``numpy`` for batches, and compiled with ``exec``.

Anything outside the supported operator set, or any data-dependent Python
control flow in the traced function (a Python number read out of an
input-dependent tensor), raises :class:`UnsupportedGraphError`; callers fall
back to eager torch. ``0 * x`` is folded to ``0`` even where ``x`` could be
inf or NaN; callers check the outputs for finiteness.

This module is private to ``wrappers``; it imports neither ``safe_nav_envs`` nor
``agents``.
"""

from __future__ import annotations

import math
import operator
import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

try:  # a semi-private module of torch; without it only the make_fx tracer is available
    from torch.utils._python_dispatch import TorchDispatchMode
except ImportError:  # pragma: no cover - depends on the torch build
    TorchDispatchMode = object  # type: ignore[assignment,misc]

__all__ = ["CompiledScalarFunction", "UnsupportedGraphError", "compile_scalar_function"]


class UnsupportedGraphError(Exception):
    """The traced graph uses an operator (or control flow) this compiler does not handle."""


# --- symbolic scalars ----------------------------------------------------------------------------------------------

_Scalar = Any  # an _Expr, a float or a bool


class _Expr:
    """A hash-consed symbolic scalar: an operator name and its arguments (``_Expr`` or constants)."""

    __slots__ = ("args", "key", "op", "uid")

    def __init__(self, op: str, args: tuple[Any, ...], key: tuple[Any, ...], uid: int) -> None:
        self.op = op
        self.args = args
        self.key = key
        self.uid = uid

    # numpy object arrays call these elementwise.
    def __add__(self, other: _Scalar) -> _Scalar:
        return _add(self, other)

    def __radd__(self, other: _Scalar) -> _Scalar:
        return _add(other, self)

    def __mul__(self, other: _Scalar) -> _Scalar:
        return _mul(self, other)

    def __rmul__(self, other: _Scalar) -> _Scalar:
        return _mul(other, self)

    def __sub__(self, other: _Scalar) -> _Scalar:
        return _sub(self, other)

    def __rsub__(self, other: _Scalar) -> _Scalar:
        return _sub(other, self)

    def __neg__(self) -> _Scalar:
        return _neg(self)

    def __bool__(self) -> bool:
        # A symbolic value has no truth value: the graph branches on data.
        raise UnsupportedGraphError("data-dependent branch on a symbolic scalar")


class _Builder:
    """The hash-consing table of one compilation."""

    def __init__(self) -> None:
        self.table: dict[tuple[Any, ...], _Expr] = {}

    def make(self, op: str, *args: _Scalar) -> _Expr:
        key = (op, *(a.uid if isinstance(a, _Expr) else ("c", type(a).__name__, a) for a in args))
        found = self.table.get(key)
        if found is None:
            found = _Expr(op, args, key, len(self.table))
            self.table[key] = found
        return found


_BUILDER: _Builder | None = None  # the table of the compilation in progress, guarded by _COMPILE_LOCK
# One compilation at a time per process: the builder is module state that the dispatch mode's ops reach.
_COMPILE_LOCK = threading.RLock()


def _mk(op: str, *args: _Scalar) -> _Expr:
    assert _BUILDER is not None
    return _BUILDER.make(op, *args)


def _is_const(v: _Scalar) -> bool:
    return not isinstance(v, _Expr)


def _ordered(a: _Scalar, b: _Scalar) -> tuple[_Scalar, _Scalar]:
    """Canonical operand order of a commutative operator, so that ``a*b`` and ``b*a`` share one node."""
    if isinstance(a, _Expr) and isinstance(b, _Expr):
        return (a, b) if a.uid <= b.uid else (b, a)
    return (b, a) if isinstance(a, _Expr) else (a, b)  # constants first


def _add(a: _Scalar, b: _Scalar) -> _Scalar:
    if _is_const(a) and _is_const(b):
        return float(a) + float(b)
    if _is_const(a) and a == 0:
        return b
    if _is_const(b) and b == 0:
        return a
    return _mk("add", *_ordered(a, b))


def _sub(a: _Scalar, b: _Scalar) -> _Scalar:
    if _is_const(a) and _is_const(b):
        return float(a) - float(b)
    if _is_const(b) and b == 0:
        return a
    if _is_const(a) and a == 0:
        return _neg(b)
    if a is b:
        return 0.0
    return _mk("sub", a, b)


def _mul(a: _Scalar, b: _Scalar) -> _Scalar:
    if _is_const(a) and _is_const(b):
        return float(a) * float(b)
    a, b = _ordered(a, b)
    if _is_const(a):
        if a == 0:
            return 0.0
        if a == 1:
            return b
        if a == -1:
            return _neg(b)
    return _mk("mul", a, b)


def _div(a: _Scalar, b: _Scalar) -> _Scalar:
    if _is_const(a) and _is_const(b):
        return _py_div(float(a), float(b))
    if _is_const(a) and a == 0:
        return 0.0
    if _is_const(b) and b == 1:
        return a
    if _is_const(b) and b != 0:
        return _mul(1.0 / float(b), a)
    return _mk("div", a, b)


def _neg(a: _Scalar) -> _Scalar:
    if _is_const(a):
        return -float(a)
    if a.op == "neg":
        return a.args[0]
    return _mk("neg", a)


_UNARY_CONST: dict[str, Callable[[float], float]] = {}  # filled below with the runtime helpers


def _unary(op: str, a: _Scalar) -> _Scalar:
    if _is_const(a):
        return _UNARY_CONST[op](float(a))
    return _mk(op, a)


def _binary(op: str, a: _Scalar, b: _Scalar) -> _Scalar:
    if _is_const(a) and _is_const(b):
        return _BINARY_CONST[op](a, b)
    return _mk(op, a, b)


def _where(c: _Scalar, a: _Scalar, b: _Scalar) -> _Scalar:
    if _is_const(c):
        return a if c else b
    if a is b or (_is_const(a) and _is_const(b) and a == b):
        return a
    return _mk("where", c, a, b)


# --- runtime helpers: torch semantics (inf/NaN, never an exception) on Python floats --------------------------------


def _py_div(a: float, b: float) -> float:
    if b == 0:
        if a == 0 or a != a:
            return math.nan
        return math.copysign(math.inf, a) * math.copysign(1.0, b)
    return a / b


def _py_sqrt(a: float) -> float:
    return math.sqrt(a) if a >= 0 else math.nan


def _py_log(a: float) -> float:
    if a > 0:
        return math.log(a)
    return -math.inf if a == 0 else math.nan


def _py_cos(a: float) -> float:
    # math.cos raises on +-inf where torch gives NaN; NaN sends the caller to its eager fallback.
    return math.cos(a) if math.isfinite(a) else math.nan


def _py_sin(a: float) -> float:
    return math.sin(a) if math.isfinite(a) else math.nan


def _py_tan(a: float) -> float:
    return math.tan(a) if math.isfinite(a) else math.nan


def _py_exp(a: float) -> float:
    try:
        return math.exp(a)
    except OverflowError:
        return math.inf


def _py_pow(a: float, e: float) -> float:
    try:
        out = a**e
    except (OverflowError, ZeroDivisionError):
        return math.inf
    return out if isinstance(out, float | int) else math.nan  # a negative base to a fractional power


def _py_rsqrt(a: float) -> float:
    return _py_div(1.0, _py_sqrt(a))


def _py_sign(a: float) -> float:
    return float(a > 0) - float(a < 0)


def _py_max(a: float, b: float) -> float:
    return a if (a != a or a >= b) else b


def _py_min(a: float, b: float) -> float:
    return a if (a != a or a <= b) else b


def _py_sigmoid(a: float) -> float:
    return 1.0 / (1.0 + _py_exp(-a))


_UNARY_CONST.update(
    {
        "cos": _py_cos,
        "sin": _py_sin,
        "tan": _py_tan,
        "tanh": math.tanh,
        "atan": math.atan,
        "exp": _py_exp,
        "log": _py_log,
        "sqrt": _py_sqrt,
        "rsqrt": _py_rsqrt,
        "abs": abs,
        "sign": _py_sign,
        "sigmoid": _py_sigmoid,
    }
)
_BINARY_CONST: dict[str, Callable[[Any, Any], Any]] = {
    "pow": _py_pow,
    "atan2": math.atan2,
    "maximum": _py_max,
    "minimum": _py_min,
    "gt": operator.gt,
    "ge": operator.ge,
    "lt": operator.lt,
    "le": operator.le,
    "eq": operator.eq,
    "ne": operator.ne,
    "and": lambda a, b: bool(a) and bool(b),
    "or": lambda a, b: bool(a) or bool(b),
}

_vec_unary = {op: np.frompyfunc(lambda a, op=op: _unary(op, a), 1, 1) for op in _UNARY_CONST}
_vec_binary = {op: np.frompyfunc(lambda a, b, op=op: _binary(op, a, b), 2, 1) for op in _BINARY_CONST}
_vec_add = np.frompyfunc(_add, 2, 1)
_vec_sub = np.frompyfunc(_sub, 2, 1)
_vec_mul = np.frompyfunc(_mul, 2, 1)
_vec_div = np.frompyfunc(_div, 2, 1)
_vec_neg = np.frompyfunc(_neg, 1, 1)
_vec_where = np.frompyfunc(_where, 3, 1)


# --- the ATen interpreter on object arrays -----------------------------------------------------------------------


def _obj(v: Any) -> np.ndarray:
    """A numpy object array of a tensor value, a Python number or an existing object array."""
    if isinstance(v, np.ndarray):
        return v if v.dtype == object else v.astype(object)
    if isinstance(v, Tensor):
        if v.is_complex() or v.dtype not in (torch.float64, torch.float32, torch.float16, torch.bfloat16, torch.bool):
            if v.dtype in (torch.int64, torch.int32, torch.int16, torch.int8, torch.uint8):
                return np.asarray(v.detach().cpu().numpy().astype(np.float64), dtype=object)
            raise UnsupportedGraphError(f"tensor constant of dtype {v.dtype}")
        arr = v.detach().cpu().to(torch.float64 if v.dtype != torch.bool else torch.bool).numpy()
        out = np.empty(arr.shape, dtype=object)
        out[...] = arr.tolist() if arr.ndim else arr.item()
        return out
    out = np.empty((), dtype=object)
    out[()] = float(v) if isinstance(v, int | float) and not isinstance(v, bool) else v
    return out


def _full(shape: Sequence[int], value: Any) -> np.ndarray:
    out = np.empty(tuple(shape), dtype=object)
    out[...] = float(value) if not isinstance(value, bool) else value
    return out


def _dim(d: int, ndim: int) -> int:
    return d + ndim if d < 0 else d


def _index(ndim: int, dim: int, idx: Any) -> tuple[Any, ...]:
    # The trailing Ellipsis makes numpy return a 0-d *view* rather than a scalar, so that
    # an in-place copy into a selected element reaches the base array, as in torch.
    return (slice(None),) * _dim(dim, ndim) + (idx, Ellipsis)


def _slice_of(start: int | None, end: int | None, step: int | None) -> slice:
    return slice(start, end, 1 if step is None else step)


def _reduce_sum(t: np.ndarray, dims: Sequence[int] | None, keepdim: bool) -> np.ndarray:
    if t.ndim == 0:
        return t
    axes = tuple(range(t.ndim)) if not dims else tuple(_dim(d, t.ndim) for d in dims)
    out = np.empty([s for i, s in enumerate(t.shape) if i not in axes], dtype=object)
    moved = np.moveaxis(t, axes, tuple(range(-len(axes), 0))).reshape((*out.shape, -1))
    for idx in np.ndindex(out.shape):
        acc: _Scalar = 0.0
        for v in moved[idx]:
            acc = _add(acc, v)
        out[idx] = acc
    if keepdim:
        for a in sorted(axes):
            out = np.expand_dims(out, a)
    return out


def _vector_norm(
    t: np.ndarray, ord: float = 2, dim: Sequence[int] | int | None = None, keepdim: bool = False, **kw: Any
) -> np.ndarray:
    dims = [dim] if isinstance(dim, int) else dim
    t = _obj(t)
    if ord == 2:
        return _obj(_vec_unary["sqrt"](_reduce_sum(_vec_mul(t, t), dims, keepdim)))
    if ord == 1:
        return _reduce_sum(_obj(_vec_unary["abs"](t)), dims, keepdim)
    raise UnsupportedGraphError(f"vector norm of order {ord}")


def _matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    if a.ndim == 1 and b.ndim == 1:
        return _reduce_sum(_vec_mul(a, b), None, False)
    a2 = a[None, :] if a.ndim == 1 else a
    b2 = b[:, None] if b.ndim == 1 else b
    prod = _vec_mul(a2[..., :, :, None], b2[..., None, :, :])  # (..., n, k, m)
    out = _reduce_sum(prod, [-2], False)
    if a.ndim == 1:
        out = out[..., 0, :]
    if b.ndim == 1:
        out = out[..., 0]
    return out


def _copy_into(dst: np.ndarray, src: Any) -> np.ndarray:
    dst[...] = np.broadcast_to(_obj(src), dst.shape)
    return dst


def _scatter(base: np.ndarray, src: Any, index: tuple[Any, ...]) -> np.ndarray:
    out = base.copy()
    out[index] = np.broadcast_to(_obj(src), out[index].shape)
    return out


def _alpha(v: np.ndarray, alpha: Any) -> np.ndarray:
    return v if alpha in (None, 1) else _vec_mul(_obj(alpha), v)


def _identity(t: Any, *args: Any, **kwargs: Any) -> Any:
    del args, kwargs
    return t


def _to_copy(t: np.ndarray, *args: Any, dtype: torch.dtype | None = None, **kwargs: Any) -> np.ndarray:
    del args, kwargs
    if dtype is not None and not dtype.is_floating_point and dtype != torch.bool:
        raise UnsupportedGraphError(f"conversion to {dtype}")
    return t.copy()


def _clamp(t: np.ndarray, lo: Any = None, hi: Any = None) -> np.ndarray:
    out = t
    if lo is not None:
        out = _vec_binary["maximum"](out, _obj(lo))
    if hi is not None:
        out = _vec_binary["minimum"](out, _obj(hi))
    return _obj(out)


def _expand(t: np.ndarray, sizes: Sequence[int], **kwargs: Any) -> np.ndarray:
    del kwargs
    lead = len(sizes) - t.ndim
    shape = [t.shape[i - lead] if s == -1 else s for i, s in enumerate(sizes)]
    return np.broadcast_to(t, shape)


def _squeeze(t: np.ndarray, dims: Any = None) -> np.ndarray:
    if dims is None:
        return t.reshape([s for s in t.shape if s != 1])
    dims = [dims] if isinstance(dims, int) else list(dims)
    axes = tuple(_dim(d, t.ndim) for d in dims if t.ndim and t.shape[_dim(d, t.ndim)] == 1)
    return np.squeeze(t, axes) if axes else t


def _select_backward(grad: np.ndarray, sizes: Sequence[int], dim: int, index: int) -> np.ndarray:
    out = _full(sizes, 0.0)
    out[_index(len(sizes), dim, index)] = grad
    return out


def _slice_backward(
    grad: np.ndarray, sizes: Sequence[int], dim: int, start: int | None, end: int | None, step: int | None
) -> np.ndarray:
    out = _full(sizes, 0.0)
    out[_index(len(sizes), dim, _slice_of(start, end, step))] = grad
    return out


def _unbind(t: np.ndarray, dim: int = 0) -> tuple[np.ndarray, ...]:
    d = _dim(dim, t.ndim)
    return tuple(t[_index(t.ndim, d, i)] for i in range(t.shape[d]))


def _true_div(a: Any, b: Any, rounding_mode: str | None = None) -> np.ndarray:
    if rounding_mode is not None:
        raise UnsupportedGraphError(f"division with rounding_mode={rounding_mode!r}")
    return _obj(_vec_div(_obj(a), _obj(b)))


def _binop(vec: np.ufunc) -> Callable[..., np.ndarray]:
    def run(a: Any, b: Any, **kwargs: Any) -> np.ndarray:
        del kwargs
        return _obj(vec(_obj(a), _obj(b)))

    return run


def _cmp(op: str) -> Callable[..., np.ndarray]:
    def run(a: Any, b: Any) -> np.ndarray:
        return _obj(_vec_binary[op](_obj(a), _obj(b)))

    return run


def _unop(op: str) -> Callable[..., np.ndarray]:
    def run(a: Any) -> np.ndarray:
        return _obj(_vec_unary[op](_obj(a)))

    return run


_HANDLERS: dict[str, Callable[..., Any]] = {
    # no-ops for values
    "detach": _identity,
    "alias": _identity,
    "lift_fresh": _identity,
    "contiguous": _identity,
    "view_as": lambda t, other: t.reshape(other.shape),
    "clone": lambda t, **kw: t.copy(),
    "lift_fresh_copy": lambda t: t.copy(),
    "_to_copy": _to_copy,
    "to": _to_copy,
    "copy": lambda dst, src, *a: _copy_into(dst.copy(), src),
    "copy_": lambda dst, src, *a: _copy_into(dst, src),
    "fill_": lambda t, v: _copy_into(t, v),
    "zero_": lambda t: _copy_into(t, 0.0),
    # shapes and views (numpy views, so later in-place copies reach the base, as in torch)
    "select": lambda t, dim, idx: t[_index(t.ndim, dim, idx)],
    "slice": lambda t, dim=0, start=None, end=None, step=1: t[_index(t.ndim, dim, _slice_of(start, end, step))],
    "unsqueeze": lambda t, dim: np.expand_dims(t, _dim(dim, t.ndim + 1)),
    "squeeze": _squeeze,
    "expand": _expand,
    "view": lambda t, shape: t.reshape(shape),
    "_unsafe_view": lambda t, shape: t.reshape(shape),
    "reshape": lambda t, shape: t.reshape(shape),
    "t": lambda t: t.T,
    "transpose": lambda t, d0, d1: np.swapaxes(t, d0, d1),
    "permute": lambda t, dims: np.transpose(t, dims),
    "stack": lambda ts, dim=0: np.stack([_obj(t) for t in ts], axis=dim),
    "cat": lambda ts, dim=0: np.concatenate([_obj(t) for t in ts if _obj(t).size or _obj(t).ndim > 1], axis=dim),
    "unbind": _unbind,
    "select_backward": _select_backward,
    "slice_backward": _slice_backward,
    "select_scatter": lambda base, src, dim, idx: _scatter(base, src, _index(base.ndim, dim, idx)),
    "slice_scatter": lambda base, src, dim=0, start=None, end=None, step=1: _scatter(
        base, src, _index(base.ndim, dim, _slice_of(start, end, step))
    ),
    # constants
    "zeros_like": lambda t, **kw: _full(t.shape, 0.0),
    "ones_like": lambda t, **kw: _full(t.shape, 1.0),
    "full_like": lambda t, v, **kw: _full(t.shape, v),
    "zeros": lambda size, **kw: _full(size, 0.0),
    "ones": lambda size, **kw: _full(size, 1.0),
    "full": lambda size, v, **kw: _full(size, v),
    "new_zeros": lambda t, size, **kw: _full(size, 0.0),
    "new_ones": lambda t, size, **kw: _full(size, 1.0),
    "new_full": lambda t, size, v, **kw: _full(size, v),
    "scalar_tensor": lambda v, **kw: _full((), v),
    "eye": lambda n, m=None, **kw: _obj(np.eye(n, n if m is None else m)),
    "_efficientzerotensor": lambda size, **kw: _full(size, 0.0),
    # arithmetic
    "add": lambda a, b, alpha=1: _obj(_vec_add(_obj(a), _alpha(_obj(b), alpha))),
    "sub": lambda a, b, alpha=1: _obj(_vec_sub(_obj(a), _alpha(_obj(b), alpha))),
    "rsub": lambda a, b, alpha=1: _obj(_vec_sub(_obj(b), _alpha(_obj(a), alpha))),
    "mul": _binop(_vec_mul),
    "div": _true_div,
    "neg": lambda a: _obj(_vec_neg(_obj(a))),
    "reciprocal": lambda a: _obj(_vec_div(_obj(1.0), _obj(a))),
    "pow": lambda a, e: _obj(_vec_binary["pow"](_obj(a), _obj(e))),
    "atan2": _cmp("atan2"),
    "maximum": _cmp("maximum"),
    "minimum": _cmp("minimum"),
    "clamp": _clamp,
    "clamp_min": lambda t, lo: _clamp(t, lo, None),
    "clamp_max": lambda t, hi: _clamp(t, None, hi),
    "where": lambda c, a, b: _obj(_vec_where(_obj(c), _obj(a), _obj(b))),
    "masked_fill": lambda t, mask, v: _obj(_vec_where(_obj(mask), _obj(v), _obj(t))),
    "masked_fill_": lambda t, mask, v: _copy_into(t, _vec_where(_obj(mask), _obj(v), _obj(t))),
    "gt": _cmp("gt"),
    "ge": _cmp("ge"),
    "lt": _cmp("lt"),
    "le": _cmp("le"),
    "eq": _cmp("eq"),
    "ne": _cmp("ne"),
    "logical_and": _cmp("and"),
    "logical_or": _cmp("or"),
    "sum": lambda t, dims=None, keepdim=False, **kw: _reduce_sum(_obj(t), dims, keepdim),
    "linalg_vector_norm": _vector_norm,
    "mm": lambda a, b: _matmul(a, b),
    "bmm": lambda a, b: _matmul(a, b),
    "matmul": lambda a, b: _matmul(a, b),
    "mv": lambda a, b: _matmul(a, b),
    "dot": lambda a, b: _matmul(a, b),
    # backward formulas autograd emits for some activations
    "tanh_backward": lambda grad, out: _obj(_vec_mul(_obj(grad), _vec_sub(_obj(1.0), _vec_mul(_obj(out), _obj(out))))),
    "sigmoid_backward": lambda grad, out: _obj(
        _vec_mul(_obj(grad), _vec_mul(_obj(out), _vec_sub(_obj(1.0), _obj(out))))
    ),
    **{op: _unop(op) for op in _UNARY_CONST},
}
_HANDLERS["sgn"] = _HANDLERS["sign"]


def _interpret(gm: torch.fx.GraphModule, inputs: Sequence[np.ndarray]) -> Any:
    env: dict[torch.fx.Node, Any] = {}
    feed = iter(inputs)

    def load(a: Any) -> Any:
        return torch.fx.node.map_arg(a, lambda n: env[n])

    for node in gm.graph.nodes:
        if node.op == "placeholder":
            env[node] = next(feed)
        elif node.op == "get_attr":
            env[node] = _obj(getattr(gm, node.target))
        elif node.op == "call_function":
            target = node.target
            if target is operator.getitem:
                seq, idx = load(node.args)
                env[node] = seq[idx]
                continue
            packet = getattr(target, "overloadpacket", None)
            name = getattr(packet, "__name__", str(target))
            handler = _HANDLERS.get(name)
            if handler is None:
                raise UnsupportedGraphError(f"unsupported operator {target}")
            out = handler(*load(node.args), **load(node.kwargs))
            env[node] = out if isinstance(out, np.ndarray | tuple | list) else _obj(out)
        elif node.op == "output":
            return load(node.args[0])
        else:
            raise UnsupportedGraphError(f"unsupported graph node kind {node.op}")
    raise UnsupportedGraphError("graph without output")


# --- code emission ---------------------------------------------------------------------------------------------------

_PY_INFIX = {"add": "+", "sub": "-", "mul": "*", "gt": ">", "ge": ">=", "lt": "<", "le": "<=", "eq": "==", "ne": "!="}
_PY_CALL = {
    "cos": "_cos",
    "sin": "_sin",
    "tan": "_tan",
    "tanh": "_tanh",
    "atan": "_atan",
    "exp": "_exp",
    "log": "_log",
    "sqrt": "_sqrt",
    "rsqrt": "_rsqrt",
    "abs": "abs",
    "sign": "_sign",
    "sigmoid": "_sigmoid",
    "div": "_div",
    "pow": "_pow",
    "atan2": "_atan2",
    "maximum": "_max",
    "minimum": "_min",
}
_PY_GLOBALS: dict[str, Any] = {
    "_cos": _py_cos,
    "_sin": _py_sin,
    "_tan": _py_tan,
    "_tanh": math.tanh,
    "_atan": math.atan,
    "_exp": _py_exp,
    "_log": _py_log,
    "_sqrt": _py_sqrt,
    "_rsqrt": _py_rsqrt,
    "_sign": _py_sign,
    "_sigmoid": _py_sigmoid,
    "_div": _py_div,
    "_pow": _py_pow,
    "_atan2": math.atan2,
    "_max": _py_max,
    "_min": _py_min,
    "_inf": math.inf,
    "_nan": math.nan,
}
_NP_GLOBALS: dict[str, Any] = {
    "_np": np,
    "_cos": np.cos,
    "_sin": np.sin,
    "_tan": np.tan,
    "_tanh": np.tanh,
    "_atan": np.arctan,
    "_exp": np.exp,
    "_log": np.log,
    "_sqrt": np.sqrt,
    "_rsqrt": lambda a: 1.0 / np.sqrt(a),
    "abs": np.abs,
    "_sign": np.sign,
    "_sigmoid": lambda a: 1.0 / (1.0 + np.exp(-a)),
    "_div": np.divide,
    "_pow": np.power,
    "_atan2": np.arctan2,
    "_max": np.maximum,
    "_min": np.minimum,
    "_where": np.where,
    "_and": np.logical_and,
    "_or": np.logical_or,
    "_inf": math.inf,
    "_nan": math.nan,
}


def _literal(v: Any) -> str:
    if isinstance(v, bool):
        return repr(v)
    v = float(v)
    if math.isnan(v):
        return "_nan"
    if math.isinf(v):
        return "_inf" if v > 0 else "(-_inf)"
    return repr(v)


def _emit(outputs: Sequence[_Scalar], inputs: Sequence[Sequence[_Expr]], vectorised: bool) -> str:
    names: dict[int, str] = {}
    for group, args in enumerate(inputs):
        for i, e in enumerate(args):
            names[e.uid] = f"i{group}_{i}"
    lines: list[str] = []
    for group, args in enumerate(inputs):
        if vectorised:
            lines.extend(f"    i{group}_{i} = a{group}[..., {i}]" for i in range(len(args)))
        elif args:
            lines.append(f"    {', '.join(f'i{group}_{i}' for i in range(len(args)))}, = a{group}")

    def ref(v: _Scalar) -> str:
        return names[v.uid] if isinstance(v, _Expr) else _literal(v)

    # Iterative post-order DFS: the DAGs can be deep enough to hit the recursion limit.
    for out in outputs:
        if not isinstance(out, _Expr):
            continue
        stack: list[tuple[_Expr, bool]] = [(out, False)]
        while stack:
            e, done = stack.pop()
            if e.uid in names:
                continue
            if not done:
                stack.append((e, True))
                stack.extend((a, False) for a in e.args if isinstance(a, _Expr) and a.uid not in names)
                continue
            srcs = [ref(a) for a in e.args]
            if e.op in _PY_INFIX:
                expr = f"{srcs[0]} {_PY_INFIX[e.op]} {srcs[1]}"
            elif e.op == "neg":
                expr = f"-{srcs[0]}"
            elif e.op == "where":
                expr = (
                    f"_where({srcs[0]}, {srcs[1]}, {srcs[2]})"
                    if vectorised
                    else f"({srcs[1]} if {srcs[0]} else {srcs[2]})"
                )
            elif e.op in ("and", "or"):
                expr = f"_{e.op}({srcs[0]}, {srcs[1]})" if vectorised else f"({srcs[0]} {e.op} {srcs[1]})"
            elif e.op in _PY_CALL:
                expr = f"{_PY_CALL[e.op]}({', '.join(srcs)})"
            else:  # pragma: no cover - every op the builder makes is listed above
                raise UnsupportedGraphError(f"no emitter for {e.op}")
            name = f"t{len(names)}"
            names[e.uid] = name
            lines.append(f"    {name} = {expr}")
    head = f"def _compiled({', '.join(f'a{g}' for g in range(len(inputs)))}):"
    lines.append(f"    return ({''.join(ref(o) + ', ' for o in outputs)})")
    return "\n".join([head, *lines])


class CompiledScalarFunction:
    """A function of small fixed-shape float tensors, compiled to Python and numpy code.

    Attributes:
        in_shapes: The input shapes it was traced for.
        out_shapes: The shapes of its outputs.
        num_ops: Number of scalar operations after simplification.
        source: The generated single-input Python source (for inspection).
    """

    def __init__(
        self,
        py: Callable[..., tuple[float, ...]],
        vec: Callable[..., tuple[Any, ...]],
        in_shapes: list[tuple[int, ...]],
        out_shapes: list[tuple[int, ...]],
        num_ops: int,
        source: str,
    ) -> None:
        self._py = py
        self._vec = vec
        self.in_shapes = in_shapes
        self.out_shapes = out_shapes
        self.num_ops = num_ops
        self.source = source
        self._sizes = [int(np.prod(s)) for s in out_shapes]

    def flat(self, *inputs: Sequence[float]) -> tuple[float, ...]:
        """Evaluate at one point given flat float sequences; returns all outputs flattened, concatenated."""
        return self._py(*inputs)

    def __call__(self, *inputs: np.ndarray) -> list[np.ndarray]:
        """Evaluate at one point: inputs of ``in_shapes`` -> float64 outputs of ``out_shapes``."""
        flat = self._py(*(np.asarray(x, dtype=np.float64).ravel().tolist() for x in inputs))
        return self._split(np.asarray(flat, dtype=np.float64), ())

    def batch(self, *inputs: np.ndarray) -> list[np.ndarray]:
        """Evaluate at a batch: inputs ``(B, *in_shape)`` -> outputs ``(B, *out_shape)``."""
        arrs = [np.asarray(x, dtype=np.float64).reshape(x.shape[0], -1) for x in inputs]
        batch = arrs[0].shape[0]
        with np.errstate(all="ignore"):
            flat = self._vec(*arrs)
        cols = np.stack([np.broadcast_to(np.asarray(v, dtype=np.float64), (batch,)) for v in flat], axis=-1)
        return self._split(cols, (batch,))

    def _split(self, flat: np.ndarray, lead: tuple[int, ...]) -> list[np.ndarray]:
        out, start = [], 0
        for shape, size in zip(self.out_shapes, self._sizes, strict=True):
            out.append(flat[..., start : start + size].reshape(lead + shape))
            start += size
        return out


class _SymbolicMode(TorchDispatchMode):
    """Runs the function for real and, alongside, each ATen call on the symbolic object arrays.

    Cheaper than ``make_fx`` (no FX graph, no proxies): about 20x faster to build the
    barrier conditions of the quadrotor. Any tensor the mode has not seen (a captured
    constant such as an obstacle centre) enters as its current value.
    """

    def __init__(self, inputs: Sequence[tuple[Tensor, np.ndarray]]) -> None:
        super().__init__()
        self.sym: dict[int, Any] = {id(t): a for t, a in inputs}
        # Strong references, so that no id() is reused while the trace runs.
        self.keep: list[Tensor] = [t for t, _ in inputs]

    def lookup(self, v: Any) -> Any:
        if isinstance(v, Tensor):
            found = self.sym.get(id(v))
            return _obj(v) if found is None else found
        if isinstance(v, list | tuple):
            return type(v)(self.lookup(a) for a in v)
        return v

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        kwargs = kwargs or {}
        name = func.overloadpacket.__name__
        if name in ("_local_scalar_dense", "item", "is_nonzero", "equal"):
            # Reading a Python number out of a tensor bakes its current value into the code:
            # fine for a constant, wrong for anything that depends on the inputs.
            vals = self.lookup(list(args))
            if any(isinstance(v, np.ndarray) and any(isinstance(e, _Expr) for e in v.ravel()) for v in vals):
                raise UnsupportedGraphError(f"data-dependent control flow or conversion ({func})")
            return func(*args, **kwargs)
        out = func(*args, **kwargs)
        handler = _HANDLERS.get(name)
        if handler is None:
            raise UnsupportedGraphError(f"unsupported operator {func}")
        res = handler(*self.lookup(args), **{k: self.lookup(v) for k, v in kwargs.items()})
        if isinstance(out, Tensor):
            self.sym[id(out)] = res if isinstance(res, np.ndarray) else _obj(res)
            self.keep.append(out)
        elif isinstance(out, tuple | list):
            for t, r in zip(out, res, strict=True):
                if isinstance(t, Tensor):
                    self.sym[id(t)] = r if isinstance(r, np.ndarray) else _obj(r)
                    self.keep.append(t)
        return out


def _symbolic_inputs(example_inputs: Sequence[Tensor]) -> list[tuple[np.ndarray, list[_Expr]]]:
    inputs = []
    for g, x in enumerate(example_inputs):
        arr = np.empty(tuple(x.shape), dtype=object)
        flat_syms = [_mk("in", g, i) for i in range(int(np.prod(x.shape)))]
        if flat_syms:
            arr.reshape(-1)[...] = flat_syms
        inputs.append((arr, flat_syms))
    return inputs


def _trace_dispatch(fn: Callable[..., Any], example_inputs: Sequence[Tensor], arrays: list[np.ndarray]) -> Any:
    xs = [x.detach().clone() for x in example_inputs]
    mode = _SymbolicMode(list(zip(xs, arrays, strict=True)))
    with mode:
        result = fn(*xs)
    outs = list(result) if isinstance(result, tuple | list) else [result]
    return [mode.lookup(o) for o in outs]


def _trace_make_fx(fn: Callable[..., Any], example_inputs: Sequence[Tensor], arrays: list[np.ndarray]) -> Any:
    from torch.fx.experimental.proxy_tensor import make_fx

    try:
        gm = make_fx(fn)(*example_inputs)
    except UnsupportedGraphError:
        raise
    except Exception as exc:  # tracing can fail in many ways; every one means "use eager torch"
        raise UnsupportedGraphError(f"tracing failed: {type(exc).__name__}: {exc}") from exc
    result = _interpret(gm, arrays)
    return list(result) if isinstance(result, tuple | list) else [result]


def _build_sources(
    fn: Callable[..., Any], example_inputs: Sequence[Tensor], tracer: str
) -> tuple[str, str, int, list[np.ndarray]]:
    """Trace ``fn`` into the table of ``_BUILDER``; returns (python source, numpy source, ops, outputs)."""
    try:
        inputs = _symbolic_inputs(example_inputs)
        use_dispatch = tracer == "dispatch" and TorchDispatchMode is not object
        trace = _trace_dispatch if use_dispatch else _trace_make_fx
        outs = trace(fn, example_inputs, [a for a, _ in inputs])
        out_arrs = [_obj(o) for o in outs]
        flat_outs = [v for o in out_arrs for v in o.reshape(-1).tolist()]
        syms = [s for _, s in inputs]
        py_src = _emit(flat_outs, syms, vectorised=False)
        vec_src = _emit(flat_outs, syms, vectorised=True)
    except UnsupportedGraphError:
        raise
    except Exception as exc:
        raise UnsupportedGraphError(f"compilation failed: {type(exc).__name__}: {exc}") from exc
    return py_src, vec_src, py_src.count("\n    t"), out_arrs


def compile_scalar_function(
    fn: Callable[..., Any], example_inputs: Sequence[Tensor], tracer: str = "dispatch"
) -> CompiledScalarFunction:
    """Trace ``fn`` at ``example_inputs`` (float64 tensors) and compile it to straight-line code.

    Args:
        fn: A torch function of the inputs returning a tensor or a tuple/list of tensors;
            it may call ``torch.autograd.grad``.
        example_inputs: Float64 tensors fixing the input shapes.
        tracer: ``"dispatch"`` (a ``TorchDispatchMode`` that evaluates symbolically while
            the function runs; fast) or ``"make_fx"`` (trace an FX graph first, then
            interpret it).

    Returns:
        The compiled function.

    Raises:
        UnsupportedGraphError: The function branches on data or uses an unsupported operator
            (any tracing error is reported as this).
    """
    global _BUILDER
    with _COMPILE_LOCK:
        outer, _BUILDER = _BUILDER, _Builder()  # a nested compilation restores the outer table
        try:
            py_src, vec_src, num_ops, out_arrs = _build_sources(fn, example_inputs, tracer)
        finally:
            _BUILDER = outer
    py_ns: dict[str, Any] = dict(_PY_GLOBALS)
    exec(compile(py_src, "<cbf-compiled>", "exec"), py_ns)
    vec_ns: dict[str, Any] = dict(_NP_GLOBALS)
    exec(compile(vec_src, "<cbf-compiled-batch>", "exec"), vec_ns)
    return CompiledScalarFunction(
        py_ns["_compiled"],
        vec_ns["_compiled"],
        [tuple(x.shape) for x in example_inputs],
        [tuple(o.shape) for o in out_arrs],
        num_ops,
        py_src,
    )
