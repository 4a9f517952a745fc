"""Trace a torch function of a few small tensors into SymPy expressions.

The barrier API takes torch functions (``f``, ``g``, ``h``, class-K callables);
SymPy differentiates and compiles the conditions built from them
(:mod:`wrappers.cbf.conditions`, DECISIONS.md#codegen-judged). This module is
the translation in between, forward operators only:

1. The function runs once, for real, at example inputs under a
   ``TorchDispatchMode`` that sees every ATen operator it executes.
2. Each operator is mirrored on numpy *object* arrays whose elements are SymPy
   expressions or plain Python numbers: shape operators (select, slice, expand,
   stack, views and in-place copies into them) act on the arrays, arithmetic on
   the elements, where SymPy's own ``+``, ``*``, ``sin`` ... build the
   expressions. A tensor the mode has not seen (a captured constant such as an
   obstacle centre) enters as its current value.

Anything outside the supported operator set, or data-dependent Python control
flow (a Python number read out of an input-dependent tensor), raises
:class:`UnsupportedGraphError`; callers fall back to eager torch. Autograd
inside the traced function is not supported: SymPy takes the derivatives.

This module is private to ``wrappers``; it imports neither ``safe_nav_envs`` nor
``agents``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import sympy as sp
import torch
from torch import Tensor

try:  # a semi-private module of torch
    from torch.utils._python_dispatch import TorchDispatchMode
except ImportError:  # pragma: no cover - depends on the torch build
    TorchDispatchMode = object  # type: ignore[assignment,misc]

__all__ = ["UnsupportedGraphError", "c_printable", "trace_flat", "trace_sympy"]

# One trace at a time per process: the dispatch-mode stack is shared by the threads of a process.
_TRACE_LOCK = threading.RLock()


class UnsupportedGraphError(Exception):
    """The traced function uses an operator (or control flow) the translation does not handle."""


# --- elements: SymPy expressions or Python numbers ----------------------------------------------------------------


def _is_symbolic(v: Any) -> bool:
    return isinstance(v, sp.Basic) and bool(v.free_symbols)


def _where_scalar(c: Any, a: Any, b: Any) -> Any:
    if isinstance(c, bool | np.bool_) or (isinstance(c, sp.Basic) and c in (sp.true, sp.false)):
        return a if bool(c) else b
    return sp.Piecewise((a, c), (b, True))


def _logical(op: Callable[[Any, Any], Any]) -> Callable[[Any, Any], Any]:
    def run(a: Any, b: Any) -> Any:
        if isinstance(a, sp.Basic) or isinstance(b, sp.Basic):
            return op(sp.sympify(a), sp.sympify(b))
        return op(bool(a), bool(b))

    return run


_UNARY: dict[str, Callable[[Any], Any]] = {
    "cos": sp.cos,
    "sin": sp.sin,
    "tan": sp.tan,
    "tanh": sp.tanh,
    "atan": sp.atan,
    "exp": sp.exp,
    "log": sp.log,
    "sqrt": sp.sqrt,
    "rsqrt": lambda a: 1 / sp.sqrt(a),
    "abs": sp.Abs,
    "sign": sp.sign,
    "sgn": sp.sign,
    "sigmoid": lambda a: 1 / (1 + sp.exp(-a)),
    "neg": lambda a: -a,
    "reciprocal": lambda a: 1 / sp.sympify(a),
}
_BINARY: dict[str, Callable[[Any, Any], Any]] = {
    "pow": lambda a, e: sp.sympify(a) ** e,
    "atan2": sp.atan2,
    "maximum": sp.Max,
    "minimum": sp.Min,
    "gt": lambda a, b: a > b,
    "ge": lambda a, b: a >= b,
    "lt": lambda a, b: a < b,
    "le": lambda a, b: a <= b,
    "eq": lambda a, b: sp.Eq(a, b) if isinstance(a, sp.Basic) or isinstance(b, sp.Basic) else a == b,
    "ne": lambda a, b: sp.Ne(a, b) if isinstance(a, sp.Basic) or isinstance(b, sp.Basic) else a != b,
    "logical_and": _logical(lambda a, b: a & b),
    "logical_or": _logical(lambda a, b: a | b),
}
_vec_unary = {op: np.frompyfunc(fn, 1, 1) for op, fn in _UNARY.items()}
_vec_binary = {op: np.frompyfunc(fn, 2, 1) for op, fn in _BINARY.items()}
_vec_where = np.frompyfunc(_where_scalar, 3, 1)


# --- object arrays -------------------------------------------------------------------------------------------------


def _obj(v: Any) -> np.ndarray:
    """A numpy object array of a tensor value, a Python number or an existing array."""
    if isinstance(v, np.ndarray):
        return v if v.dtype == object else v.astype(object)
    if isinstance(v, Tensor):
        if v.is_complex():
            raise UnsupportedGraphError(f"tensor constant of dtype {v.dtype}")
        arr = v.detach().cpu().to(torch.bool if v.dtype == torch.bool else torch.float64).numpy()
        out = np.empty(arr.shape, dtype=object)
        out[...] = arr.tolist() if arr.ndim else arr.item()
        return out
    out = np.empty((), dtype=object)
    out[()] = float(v) if isinstance(v, int) and not isinstance(v, bool) else v
    return out


def _full(shape: Sequence[int], value: Any) -> np.ndarray:
    out = np.empty(tuple(shape), dtype=object)
    out[...] = value if isinstance(value, bool) else float(value)
    return out


def _dim(d: int, ndim: int) -> int:
    return d + ndim if d < 0 else d


def _index(ndim: int, dim: int, idx: Any) -> tuple[Any, ...]:
    # The trailing Ellipsis makes numpy return a 0-d *view* rather than a scalar, so that
    # an in-place copy into a selected element reaches the base array, as in torch.
    return (slice(None),) * _dim(dim, ndim) + (idx, Ellipsis)


def _slice_of(start: int | None, end: int | None, step: int | None) -> slice:
    return slice(start, end, 1 if step is None else step)


def _constant_index(i: Any) -> Any:
    """An index tensor of ``aten.index`` (a constant: integer or boolean) as a numpy index."""
    if i is None:
        return slice(None)
    arr = np.asarray(i)
    if any(_is_symbolic(e) for e in arr.ravel()):
        raise UnsupportedGraphError("indexing with a tensor that depends on the inputs")
    return (
        arr.astype(bool)
        if arr.dtype == bool or all(isinstance(e, bool | np.bool_) for e in arr.ravel())
        else (arr.astype(np.float64).astype(np.int64))
    )


def _sum(t: Any, dims: Sequence[int] | int | None = None, keepdim: bool = False, **kwargs: Any) -> np.ndarray:
    del kwargs
    t = _obj(t)
    if t.ndim == 0:
        return t
    return _obj(np.sum(t, axis=_axes(t, dims), keepdims=keepdim, initial=0.0))


def _axes(t: np.ndarray, dims: Sequence[int] | int | None) -> tuple[int, ...]:
    """The reduction axes of ``dims`` over ``t`` (every axis when ``None`` or empty), non-negative."""
    if isinstance(dims, int):
        dims = [dims]
    return tuple(range(t.ndim)) if not dims else tuple(_dim(d, t.ndim) for d in dims)


def _mean(t: Any, dims: Sequence[int] | int | None = None, keepdim: bool = False, **kwargs: Any) -> np.ndarray:
    """``torch.mean``: :func:`_sum` over ``dims`` divided by the number of elements summed."""
    t = _obj(t)
    total = _sum(t, dims, keepdim, **kwargs)
    if t.ndim == 0:
        return t
    if isinstance(dims, int):
        dims = [dims]
    axes = range(t.ndim) if not dims else (_dim(d, t.ndim) for d in dims)
    count = int(np.prod([t.shape[a] for a in axes]))
    return _obj(total / float(count))


def _vector_norm(t: Any, ord: float = 2, dim: Any = None, keepdim: bool = False, **kwargs: Any) -> np.ndarray:
    del kwargs
    t = _obj(t)
    if ord == 2:
        return _obj(_vec_unary["sqrt"](_sum(t * t, dim, keepdim)))
    if ord == 1:
        return _sum(_vec_unary["abs"](t), dim, keepdim)
    raise UnsupportedGraphError(f"vector norm of order {ord}")


class _NoIndex:
    """Stands for an element of the indices of a traced ``min``/``max`` reduction: any use fails the trace."""

    def __repr__(self) -> str:
        return "<the index of a traced min/max>"


def _reduce_extreme(t: Any, op: str, dims: Sequence[int] | int | None, keepdim: bool) -> np.ndarray:
    """``Min``/``Max`` (``op``: ``"minimum"``/``"maximum"``) of ``t`` over ``dims`` (all when empty or ``None``)."""
    t = _obj(t)
    if t.ndim == 0:
        return t
    axes = _axes(t, dims)
    out = t
    for axis in sorted(axes, reverse=True):
        if out.shape[axis] == 0:
            raise UnsupportedGraphError("a min/max over an empty dimension")
        parts = [out[_index(out.ndim, axis, i)] for i in range(out.shape[axis])]
        acc = parts[0]
        for part in parts[1:]:
            acc = _obj(_vec_binary[op](acc, part))
        out = np.expand_dims(acc, axis) if keepdim else acc
    return _obj(out)


def _extreme(op: str) -> Callable[..., Any]:
    """``aten.min``/``aten.max``: all elements, ``(values, indices)`` along a dim, or elementwise against a tensor.

    The indices of the ``dim`` form are :class:`_NoIndex` elements: a function that uses them
    (argmin as data) fails the trace (:class:`UnsupportedGraphError`), one that keeps the values traces.
    """

    def run(t: Any, dim: Any = None, keepdim: bool = False) -> Any:
        if isinstance(dim, np.ndarray):  # min.other / max.other
            return _obj(_vec_binary[op](_obj(t), dim))
        if dim is None:
            return _reduce_extreme(t, op, None, False)
        values = _reduce_extreme(t, op, [dim], keepdim)
        indices = np.empty(values.shape, dtype=object)
        for i in np.ndindex(values.shape):
            indices[i] = _NoIndex()
        return values, indices

    return run


def _copy_into(dst: np.ndarray, src: Any) -> np.ndarray:
    dst[...] = np.broadcast_to(_obj(src), dst.shape)
    return dst


def _scatter(base: np.ndarray, src: Any, index: tuple[Any, ...]) -> np.ndarray:
    out = base.copy()
    out[index] = np.broadcast_to(_obj(src), out[index].shape)
    return out


def _identity(t: Any, *args: Any, **kwargs: Any) -> Any:
    del args, kwargs
    return t


def _to_copy(t: np.ndarray, *args: Any, dtype: torch.dtype | None = None, **kwargs: Any) -> np.ndarray:
    del args, kwargs
    if dtype is not None and not dtype.is_floating_point and dtype != torch.bool:
        raise UnsupportedGraphError(f"conversion to {dtype}")
    return t.copy()


def _clamp(t: Any, lo: Any = None, hi: Any = None) -> np.ndarray:
    out = _obj(t)
    if lo is not None:
        out = _obj(_vec_binary["maximum"](out, _obj(lo)))
    if hi is not None:
        out = _obj(_vec_binary["minimum"](out, _obj(hi)))
    return out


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


def _unbind(t: np.ndarray, dim: int = 0) -> tuple[np.ndarray, ...]:
    d = _dim(dim, t.ndim)
    return tuple(t[_index(t.ndim, d, i)] for i in range(t.shape[d]))


def _alpha(v: np.ndarray, alpha: Any) -> np.ndarray:
    return v if alpha in (None, 1) else _obj(alpha) * v


def _true_div(a: Any, b: Any, rounding_mode: str | None = None) -> np.ndarray:
    if rounding_mode is not None:
        raise UnsupportedGraphError(f"division with rounding_mode={rounding_mode!r}")
    # Through SymPy, so that a constant division by zero gives zoo rather than raising here.
    return _obj(np.frompyfunc(lambda x, y: sp.sympify(x) / y if y == 0 else x / y, 2, 1)(_obj(a), _obj(b)))


def _matmul(a: Any, b: Any) -> np.ndarray:
    a, b = _obj(a), _obj(b)
    if a.ndim == 1 and b.ndim == 1:
        return _obj(np.sum(a * b, initial=0.0))
    return _obj(np.matmul(a, b))


def _unop(op: str) -> Callable[..., np.ndarray]:
    return lambda a: _obj(_vec_unary[op](_obj(a)))


def _binop(op: str) -> Callable[..., np.ndarray]:
    return lambda a, b: _obj(_vec_binary[op](_obj(a), _obj(b)))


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
    # advanced indexing by constant index tensors (numpy's rules are torch's)
    "index": lambda t, indices: _obj(t)[tuple(_constant_index(i) for i in indices)],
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
    # arithmetic
    "add": lambda a, b, alpha=1: _obj(_obj(a) + _alpha(_obj(b), alpha)),
    "sub": lambda a, b, alpha=1: _obj(_obj(a) - _alpha(_obj(b), alpha)),
    "rsub": lambda a, b, alpha=1: _obj(_obj(b) - _alpha(_obj(a), alpha)),
    "mul": lambda a, b: _obj(_obj(a) * _obj(b)),
    "div": _true_div,
    "clamp": _clamp,
    "clamp_min": lambda t, lo: _clamp(t, lo, None),
    "clamp_max": lambda t, hi: _clamp(t, None, hi),
    "where": lambda c, a, b: _obj(_vec_where(_obj(c), _obj(a), _obj(b))),
    "masked_fill": lambda t, mask, v: _obj(_vec_where(_obj(mask), _obj(v), _obj(t))),
    "masked_fill_": lambda t, mask, v: _copy_into(t, _vec_where(_obj(mask), _obj(v), _obj(t))),
    "sum": _sum,
    "min": _extreme("minimum"),
    "max": _extreme("maximum"),
    "amin": lambda t, dim=(), keepdim=False: _reduce_extreme(t, "minimum", dim, keepdim),
    "amax": lambda t, dim=(), keepdim=False: _reduce_extreme(t, "maximum", dim, keepdim),
    "mean": _mean,
    "linalg_vector_norm": _vector_norm,
    "mm": _matmul,
    "bmm": _matmul,
    "matmul": _matmul,
    "mv": _matmul,
    "dot": _matmul,
    **{op: _unop(op) for op in _UNARY},
    **{op: _binop(op) for op in _BINARY},
}


# --- the dispatch mode -------------------------------------------------------------------------------------------


class _SymbolicMode(TorchDispatchMode):
    """Runs the function for real and, alongside, each ATen call on the symbolic object arrays."""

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

    def _record(self, out: Any, res: Any) -> None:
        if isinstance(out, Tensor):
            self.sym[id(out)] = _obj(res)
            self.keep.append(out)
        elif isinstance(out, tuple | list):
            for t, r in zip(out, res, strict=True):
                self._record(t, r)

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        kwargs = kwargs or {}
        name = func.overloadpacket.__name__
        if name in ("_local_scalar_dense", "item", "is_nonzero", "equal"):
            # Reading a Python number out of a tensor bakes its current value into the code:
            # fine for a constant, wrong for anything that depends on the inputs.
            vals = self.lookup(list(args))
            if any(isinstance(v, np.ndarray) and any(_is_symbolic(e) for e in v.ravel()) for v in vals):
                raise UnsupportedGraphError(f"data-dependent control flow or conversion ({func})")
            return func(*args, **kwargs)
        out = func(*args, **kwargs)
        handler = _HANDLERS.get(name)
        if handler is None:
            raise UnsupportedGraphError(f"unsupported operator {func}")
        self._record(out, handler(*self.lookup(args), **{k: self.lookup(v) for k, v in kwargs.items()}))
        return out


def trace_sympy(fn: Callable[..., Any], example_inputs: Sequence[Tensor], symbols: Sequence[Any]) -> list[np.ndarray]:
    """Run ``fn`` once at ``example_inputs`` and return its outputs as SymPy expressions.

    Args:
        fn: A torch function of the inputs returning a tensor or a tuple/list of
            tensors, with no autograd inside.
        example_inputs: Float64 tensors fixing the input shapes; ``fn`` runs at
            these values (shape operators and captured constants are resolved there).
        symbols: Per input, an object array (or anything ``numpy`` turns into
            one) of its shape, holding the SymPy expressions that stand for it.

    Returns:
        One object array per output, of the output's shape, holding SymPy
        expressions or Python numbers.

    Raises:
        UnsupportedGraphError: ``fn`` branches on data, uses an unsupported
            operator, or fails while traced (any error is reported as this).
    """
    if TorchDispatchMode is object:  # pragma: no cover - depends on the torch build
        raise UnsupportedGraphError("this torch build has no TorchDispatchMode")
    xs = [x.detach().clone() for x in example_inputs]
    arrays = [np.asarray(s, dtype=object).reshape(tuple(x.shape)) for s, x in zip(symbols, xs, strict=True)]
    try:
        with _TRACE_LOCK:
            mode = _SymbolicMode(list(zip(xs, arrays, strict=True)))
            with mode, torch.no_grad():
                result = fn(*xs)
            outs = list(result) if isinstance(result, tuple | list) else [result]
            return [_obj(mode.lookup(o)) for o in outs]
    except UnsupportedGraphError:
        raise
    except Exception as exc:  # tracing can fail in many ways; every one means "use eager torch"
        raise UnsupportedGraphError(f"tracing failed: {type(exc).__name__}: {exc}") from exc


def trace_flat(fn: Callable[..., Any], example_inputs: Sequence[Tensor], symbols: Sequence[Any],
               size: int | None = None, what: str = "a traced function") -> list[sp.Expr]:  # fmt: skip
    """:func:`trace_sympy` of a one-output ``fn``: its elements, flattened (C order), as SymPy expressions.

    Args:
        fn, example_inputs, symbols: As :func:`trace_sympy`.
        size: The number of values ``fn`` must give; ``None``: any.
        what: How the errors name ``fn`` (e.g. ``"task.step"``).

    Raises:
        UnsupportedGraphError: the trace fails, ``fn`` has another number of outputs than one, an
            element is no SymPy expression, or ``size`` values were asked for and others came;
            the message names ``what``.
    """
    try:
        outs = trace_sympy(fn, example_inputs, symbols)
        if len(outs) != 1:
            raise UnsupportedGraphError(f"{len(outs)} outputs, expected one")
        flat = [sp.sympify(v) for v in np.asarray(outs[0], dtype=object).reshape(-1).tolist()]
    except (UnsupportedGraphError, sp.SympifyError) as exc:
        raise UnsupportedGraphError(f"cannot trace {what}: {exc}") from exc
    if size is not None and len(flat) != size:
        raise UnsupportedGraphError(f"{what} gave {len(flat)} values, expected {size}")
    return flat


def c_printable(expr: Any) -> Any:
    """``expr`` with the derivative of a clip or a min/max (``Heaviside``, from ``Min`` / ``Max``) as a
    C-printable ``Piecewise`` (``1/2`` at a tie): what the generated kernels print with ``sympy.ccode``."""
    if not expr.has(sp.Heaviside):
        return expr
    return expr.replace(sp.Heaviside, lambda a, *_: sp.Piecewise((0.0, a < 0), (1.0, a > 0), (0.5, True)))
