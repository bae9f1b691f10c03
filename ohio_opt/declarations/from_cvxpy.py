"""Translation of a cvxpy problem into the ingredients of an ``ImplicitPolicy``.

``translate_cvxpy`` returns the CasADi SX symbols and expressions (state, goal, action,
objective, constraints, params, auxiliaries) that ``ImplicitPolicy.from_cvxpy`` declares
the policy with; this module does not build the declaration itself.

The expression tree is walked atom by atom. Every cvxpy expression of shape ``()``,
``(n,)`` or ``(m, n)`` becomes a CasADi matrix of shape ``(1, 1)``, ``(n, 1)`` or
``(m, n)``; elementwise operations broadcast like numpy (as cvxpy does), ``@`` follows
numpy's rules for 1-D operands, and the atoms that only select, stack or reorder elements
(indexing, stacking, reshaping, transposing, promoting, diagonals) are evaluated by cvxpy
itself on element positions, so their semantics are cvxpy's own. Matrix-valued leaves are
flattened in column-major (Fortran) order, cvxpy's default.

The decision variables split into the *action* (what ``action=`` names: whole variables or
index expressions of them, such as the first move ``U[:, 0]`` of a plan) and the
*auxiliaries* (every other element of every variable of the problem), see
:class:`ohio_opt.ImplicitPolicy`.

The piecewise-linear atoms (``abs``, ``norm1``, ``norm_inf``, ``pnorm``, ``maximum``,
``max``, ``minimum``, ``min`` and so ``pos``/``neg``) of the decision variables are not
passed to CasADi as ``fabs``/``fmax`` (nonsmooth, which a Newton-type solver gets wrong):
each is replaced by the standard epigraph reformulation, an extra auxiliary ``t`` with
linear rows (``t >= e`` and ``t >= -e`` for ``|e|``; ``t >= e_i`` for a maximum; ``t <=
e_i`` for a minimum) standing for the atom's value. The rewrite is exact where the
objective (or the constraint's left side) grows with a convex atom, or shrinks with a
concave one, as cvxpy's DCP rules require (``problem.is_dcp()``); an atom anywhere else
(maximised, subtracted, in an equality, inside a non-monotone function) is refused with a
DeclarationError naming it. So an L1-tracking LP stays an LP and a QP with an L1 term a QP.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import casadi as ca
import numpy as np

from ..errors import DeclarationError

__all__ = ["translate_cvxpy", "SUPPORTED_ATOMS"]

SUPPORTED_ATOMS = (
    "Variable", "Parameter", "Constant", "AddExpression (+, -)", "NegExpression",
    "multiply (*, elementwise and scalar)", "MulExpression (@)", "DivExpression (/)",
    "index", "special_index", "Sum (with axis)", "Promote", "broadcast_to", "reshape",
    "transpose", "Hstack", "Vstack", "Concatenate", "diag_vec", "diag_mat", "upper_tri",
    "Trace", "quad_over_lin (sum_squares)", "QuadForm", "abs", "Power (power, square, "
    "sqrt)", "norm1", "norm_inf", "Pnorm (norm, pnorm; of decisions p = 1, 2, inf; "
    "norm(e, 2) <= b with b free of decisions)",
    "maximum (pos)", "minimum (neg)", "max", "min",
)
"""The cvxpy atoms (class names) ``from_cvxpy`` translates."""

_SUPPORTED_TEXT = ", ".join(SUPPORTED_ATOMS)


def _shape2(shape: tuple[int, ...]) -> tuple[int, int]:
    if len(shape) == 0:
        return (1, 1)
    if len(shape) == 1:
        return (int(shape[0]), 1)
    if len(shape) == 2:
        return (int(shape[0]), int(shape[1]))
    raise DeclarationError(
        f"cvxpy expressions of {len(shape)} dimensions are not supported by from_cvxpy; "
        f"use expressions of at most 2 dimensions."
    )


def _size(shape: tuple[int, ...]) -> int:
    return int(np.prod(shape)) if shape else 1


def _as_shape(x: Any, shape: tuple[int, ...]) -> Any:
    """Reshape (column-major) or repeat a scalar to the CasADi shape of a cvxpy shape."""
    r, c = _shape2(shape)
    if x.shape == (r, c):
        return x
    if x.numel() == 1 and r * c != 1:
        return ca.repmat(x, r, c)
    if x.numel() != r * c:  # pragma: no cover - guarded by the atoms' own shape rules
        raise DeclarationError(f"internal: cannot shape {x.shape} as {shape}.")
    return ca.reshape(x, r, c)


def _positions(shape: tuple[int, ...], offset: int = 0) -> np.ndarray:
    """Column-major positions ``offset + k`` of the elements of an array of ``shape``."""
    return (np.arange(_size(shape), dtype=float) + offset).reshape(shape, order="F")


def _gather(flat: Any, picked: Any, shape: tuple[int, ...]) -> Any:
    """Elements ``flat[picked]`` (column-major) shaped as the cvxpy ``shape``."""
    idx = np.rint(np.asarray(picked, dtype=float)).astype(int).reshape(-1, order="F")
    if idx.size != _size(shape):  # pragma: no cover - cvxpy's numeric keeps the size
        raise DeclarationError(f"internal: {idx.size} positions for shape {shape}.")
    out = flat[idx.tolist()] if idx.size else type(flat)(0, 1)
    return _as_shape(out, shape)


def _broadcast(x: Any, shape: tuple[int, ...], target: tuple[int, ...]) -> Any:
    """Broadcast a translated operand of cvxpy ``shape`` to ``target`` like numpy."""
    if tuple(shape) == tuple(target):
        return x
    if _size(shape) == 1:
        return _as_shape(x, target)
    picked = np.broadcast_to(_positions(shape), target)
    return _gather(ca.vec(x), picked, target)


def _axis(e: Any) -> int | None:
    axis = getattr(e, "axis", None)
    ndim = len(e.args[0].shape)
    if axis is None:
        return None
    if isinstance(axis, tuple | list):
        axes = sorted({int(a) % max(ndim, 1) for a in axis})
        if len(axes) == ndim:
            return None
        if len(axes) != 1:  # pragma: no cover - at most 2 dimensions
            raise DeclarationError(f"cvxpy {type(e).__name__} over axes {axis} is not supported.")
        axis = axes[0]
    axis = int(axis) % max(ndim, 1)
    return None if ndim <= 1 else axis


def _reduce(x: Any, e: Any, fn: Callable[[Any], Any]) -> Any:
    """Apply a vector -> scalar ``fn`` over all elements or along ``e.axis``."""
    axis = _axis(e)
    if axis is None:
        out = fn(ca.vec(x))
    elif axis == 0:  # one value per column
        out = ca.horzcat(*[fn(x[:, j]) for j in range(x.shape[1])])
    else:  # one value per row
        out = ca.vertcat(*[fn(x[i, :].T) for i in range(x.shape[0])])
    return _as_shape(out, e.shape)


def _owners(e: Any) -> np.ndarray:
    """For each element of ``e.args[0]`` (column-major), the output element it reduces into."""
    shape = tuple(e.args[0].shape)
    axis = _axis(e)
    n = _size(shape)
    if axis is None:
        return np.zeros(n, dtype=int)
    r, c = _shape2(shape)
    grid = np.broadcast_to(np.arange(c)[None, :] if axis == 0 else np.arange(r)[:, None],
                           (r, c))
    return grid.reshape(-1, order="F").astype(int)


def _exponent(e: Any) -> float:
    p = e.p
    value = getattr(p, "value", p)
    return float(value)


class _Translator:
    """Walk a cvxpy expression tree into CasADi, given the CasADi form of every leaf.

    With ``epigraph=False`` every atom becomes the CasADi expression of its value
    (``fabs``, ``fmax``, ...). With ``epigraph=True`` the piecewise-linear atoms of the
    decision variables become new auxiliaries (``self.auxiliaries``) with linear rows
    (``self.rows``), see the module doc; ``direction`` then says how the expression being
    translated moves the minimised objective or the ``<= 0`` constraint it sits in (+1
    nondecreasing, -1 nonincreasing, 0 neither or unknown).
    """

    def __init__(self, leaves: dict[int, Any], *, epigraph: bool = False,
                 problem: Any = None) -> None:
        self.leaves = leaves
        self.epigraph = epigraph
        self.problem = problem
        self.auxiliaries: list[Any] = []
        self.rows: list[Any] = []
        self._done: dict[int, Any] = {}

    def __call__(self, e: Any, direction: int = 0) -> Any:
        import cvxpy as cp
        import scipy.sparse as sp
        from cvxpy.atoms.affine.add_expr import AddExpression
        from cvxpy.atoms.affine.binary_operators import DivExpression, MulExpression, multiply
        from cvxpy.atoms.affine.broadcast_to import broadcast_to
        from cvxpy.atoms.affine.concatenate import Concatenate
        from cvxpy.atoms.affine.diag import diag_mat, diag_vec
        from cvxpy.atoms.affine.hstack import Hstack
        from cvxpy.atoms.affine.index import index, special_index
        from cvxpy.atoms.affine.promote import Promote
        from cvxpy.atoms.affine.reshape import reshape
        from cvxpy.atoms.affine.sum import Sum
        from cvxpy.atoms.affine.trace import Trace as trace
        from cvxpy.atoms.affine.transpose import transpose
        from cvxpy.atoms.affine.unary_operators import NegExpression
        from cvxpy.atoms.affine.upper_tri import upper_tri
        from cvxpy.atoms.affine.vstack import Vstack
        from cvxpy.atoms.elementwise.abs import abs as cp_abs
        from cvxpy.atoms.elementwise.maximum import maximum
        from cvxpy.atoms.elementwise.minimum import minimum
        from cvxpy.atoms.elementwise.power import Power
        from cvxpy.atoms.max import max as cp_max
        from cvxpy.atoms.min import min as cp_min
        from cvxpy.atoms.norm1 import norm1
        from cvxpy.atoms.norm_inf import norm_inf
        from cvxpy.atoms.pnorm import Pnorm
        from cvxpy.atoms.quad_form import QuadForm
        from cvxpy.atoms.quad_over_lin import quad_over_lin

        _shape2(e.shape)
        if isinstance(e, cp.Variable | cp.Parameter):
            try:
                return self.leaves[e.id]
            except KeyError:  # pragma: no cover - every leaf is registered up front
                raise DeclarationError(f"cvxpy leaf {e.name()} was not declared.") from None
        if isinstance(e, cp.Constant):
            value = e.value
            if sp.issparse(value):
                value = value.toarray()
            return ca.DM(np.asarray(value, dtype=float).reshape(_shape2(e.shape), order="F"))
        if getattr(e, "is_complex", lambda: False)():
            raise DeclarationError(
                f"complex cvxpy expressions ({type(e).__name__}) are not supported by "
                f"from_cvxpy; use real variables and parameters."
            )
        piecewise = (cp_abs, norm1, norm_inf, Pnorm, maximum, minimum, cp_max, cp_min)
        supported_nonaffine = (quad_over_lin, QuadForm, Power, *piecewise)
        selection = (index, special_index, reshape, transpose, Promote, broadcast_to, Hstack,
                     Vstack, Concatenate, diag_vec, diag_mat, upper_tri)
        known = (AddExpression, NegExpression, MulExpression, DivExpression, Sum, trace,
                 *selection, *supported_nonaffine)
        if not isinstance(e, known):
            raise DeclarationError(
                f"the cvxpy atom {type(e).__name__} is not supported by from_cvxpy; the "
                f"supported atoms are: {_SUPPORTED_TEXT}. Rewrite the problem with them, or "
                f"write the controller with CasADi expressions and ImplicitPolicy directly."
            )
        if self.epigraph:
            args = [self(a, _child_direction(e, i, direction)) for i, a in enumerate(e.args)]
        else:
            args = [self(a) for a in e.args]
        shapes = [tuple(a.shape) for a in e.args]
        out: Any
        if (self.epigraph and isinstance(e, piecewise) and e.variables()
                and not (isinstance(e, Pnorm) and _exponent(e) == 2)):
            return self._epigraph(e, args, shapes, direction)
        if isinstance(e, selection):
            # Pure selections: cvxpy evaluates the atom on 1-based element positions
            # (0 marks an inserted zero, as off the diagonal of diag_vec).
            offsets = np.cumsum([0] + [_size(s) for s in shapes])
            values = [_positions(s, 1 + int(o)) for s, o in zip(shapes, offsets, strict=False)]
            picked = e.numeric(values)
            if sp.issparse(picked):
                picked = picked.toarray()
            flat = ca.vertcat(ca.DM(1, 1), *[ca.vec(a) for a in args])  # [0] is a zero
            return _gather(flat, np.asarray(picked), e.shape)
        if isinstance(e, AddExpression):
            out = _broadcast(args[0], shapes[0], e.shape)
            for a, s in zip(args[1:], shapes[1:], strict=True):
                out = out + _broadcast(a, s, e.shape)
        elif isinstance(e, NegExpression):
            out = -args[0]
        elif isinstance(e, multiply):  # before MulExpression: multiply subclasses it
            out = _broadcast(args[0], shapes[0], e.shape) * _broadcast(args[1], shapes[1],
                                                                       e.shape)
        elif isinstance(e, DivExpression):
            out = _broadcast(args[0], shapes[0], e.shape) / _broadcast(args[1], shapes[1],
                                                                       e.shape)
        elif isinstance(e, MulExpression):  # matrix product, numpy's rules for 1-D operands
            lhs, rhs = args
            if len(shapes[0]) == 0 or len(shapes[1]) == 0:
                out = lhs * rhs
            else:
                if len(shapes[0]) == 1:
                    lhs = ca.reshape(lhs, 1, lhs.numel())
                out = ca.mtimes(lhs, rhs)
        elif isinstance(e, Sum):
            axis = _axis(e)
            x = args[0]
            out = ca.sum1(ca.vec(x)) if axis is None else (ca.sum1(x) if axis == 0
                                                            else ca.sum2(x))
        elif isinstance(e, trace):
            x = args[0]
            out = ca.sum1(ca.diag(x))
        elif isinstance(e, quad_over_lin):
            if getattr(e, "axis", None) is not None:
                raise DeclarationError(
                    "cvxpy quad_over_lin with an axis is not supported by from_cvxpy; sum "
                    "sum_squares over slices instead."
                )
            out = ca.sumsqr(args[0]) / args[1]
        elif isinstance(e, QuadForm):
            x, P = args
            out = ca.mtimes([ca.vec(x).T, P, ca.vec(x)])
        elif isinstance(e, cp_abs):
            out = ca.fabs(args[0])
        elif isinstance(e, maximum | minimum):
            fn = ca.fmax if isinstance(e, maximum) else ca.fmin
            out = _broadcast(args[0], shapes[0], e.shape)
            for a, sh in zip(args[1:], shapes[1:], strict=True):
                out = fn(out, _broadcast(a, sh, e.shape))
        elif isinstance(e, cp_max):
            out = _reduce(args[0], e, ca.mmax)
        elif isinstance(e, cp_min):
            out = _reduce(args[0], e, ca.mmin)
        elif isinstance(e, norm1):
            out = _reduce(args[0], e, lambda v: ca.sum1(ca.fabs(v)))
        elif isinstance(e, norm_inf):
            out = _reduce(args[0], e, lambda v: ca.mmax(ca.fabs(v)))
        elif isinstance(e, Pnorm):
            p = _exponent(e)
            if p == 2:
                out = _reduce(args[0], e, ca.norm_2)
            elif p == 1:
                out = _reduce(args[0], e, lambda v: ca.sum1(ca.fabs(v)))
            else:
                out = _reduce(args[0], e, lambda v: ca.sum1(ca.fabs(v) ** p) ** (1.0 / p))
        else:  # Power
            p = _exponent(e)
            out = args[0] if p == 1 else args[0] ** p
        return _as_shape(out, e.shape)

    def _epigraph(self, e: Any, args: list[Any], shapes: list[tuple[int, ...]],
                  direction: int) -> Any:
        """The auxiliary standing for a piecewise-linear atom, and its linear rows."""
        from cvxpy.atoms.elementwise.abs import abs as cp_abs
        from cvxpy.atoms.elementwise.maximum import maximum
        from cvxpy.atoms.elementwise.minimum import minimum
        from cvxpy.atoms.max import max as cp_max
        from cvxpy.atoms.min import min as cp_min
        from cvxpy.atoms.norm_inf import norm_inf
        from cvxpy.atoms.pnorm import Pnorm

        name = type(e).__name__
        concave = isinstance(e, minimum | cp_min)
        p = _exponent(e) if isinstance(e, Pnorm) else None
        if p is not None and p not in (1, np.inf):
            raise DeclarationError(
                f"cvxpy pnorm with p = {p:g} of decision variables is not supported by "
                f"from_cvxpy: only p = 1 and p = inf (rewritten into linear rows) and p = 2 "
                f"are; use one of those."
            )
        if direction != (-1 if concave else 1):
            dcp = "" if self.problem is None else (
                f" (problem.is_dcp() is {bool(self.problem.is_dcp())})")
            kind, grows = ("concave", "shrinks") if concave else ("convex", "grows")
            raise DeclarationError(
                f"the cvxpy atom {name} ({str(e)[:60]!r}) appears where the problem is not "
                f"convex in it{dcp}: it is {kind}, and from_cvxpy rewrites it exactly into "
                f"linear rows (an epigraph auxiliary) only where the minimised objective, or "
                f"the left side of a <= constraint, {grows} with it, as cvxpy's DCP rules "
                f"require. Here it is maximised, subtracted, equated, scaled by a weight of "
                f"unknown sign (declare such a cvxpy Parameter with nonneg=True) or inside a "
                f"non-monotone function; rewrite the problem in DCP form."
            )
        if e.id in self._done:
            return self._done[e.id]

        def new(n: int) -> Any:
            t = ca.SX.sym(f"{name}_epigraph", n)
            self.auxiliaries.append(t)
            return t

        if isinstance(e, maximum | minimum):
            t = new(_size(e.shape))
            for a, sh in zip(args, shapes, strict=True):
                gap = ca.vec(_broadcast(a, sh, e.shape)) - t
                self.rows.append(gap >= 0 if concave else gap <= 0)
            out = t
        elif isinstance(e, cp_max | cp_min):
            t = new(_size(e.shape))
            gap = ca.vec(args[0]) - ca.vec(t[_owners(e).tolist()])
            self.rows.append(gap >= 0 if concave else gap <= 0)
            out = t
        elif isinstance(e, norm_inf) or p == np.inf:
            t = new(_size(e.shape))
            x, tt = ca.vec(args[0]), ca.vec(t[_owners(e).tolist()])
            self.rows += [x - tt <= 0, -x - tt <= 0]
            out = t
        else:  # abs, norm1, pnorm: an elementwise bound t >= |x| first
            x = ca.vec(args[0])
            t = new(x.numel())
            self.rows += [x - t <= 0, -x - t <= 0]
            if isinstance(e, cp_abs):
                out = t
            else:
                owners = _owners(e)
                terms = t if p in (None, 1) else t ** p
                sums = [ca.sum1(terms[np.flatnonzero(owners == k).tolist()])
                        for k in range(_size(e.shape))]
                out = ca.vertcat(*sums)
                if p not in (None, 1):
                    out = out ** (1.0 / p)
        out = _as_shape(out, e.shape)
        self._done[e.id] = out
        return out


def _child_direction(e: Any, i: int, direction: int) -> int:
    """How argument ``i`` of ``e`` moves the root, given how ``e`` does (see _Translator)."""
    if direction == 0:
        return 0
    if e.is_incr(i):
        return direction
    if e.is_decr(i):
        return -direction
    return 0


def _leaf_list(leaves: Any, name: str) -> list[Any]:
    import cvxpy as cp

    if isinstance(leaves, cp.Parameter):
        return [leaves]
    if isinstance(leaves, Sequence) and not isinstance(leaves, str):
        out = list(leaves)
        if out and all(isinstance(x, cp.Parameter) for x in out):
            return out
        got = [type(x).__name__ for x in out]
    else:
        got = [type(leaves).__name__]
    raise DeclarationError(f"{name} must be a cvxpy Parameter or a list of them, got {got}.")


def _stack(leaves: Any, name: str) -> tuple[Any, dict[int, Any]]:
    """One SX vector for a list of parameters (each flattened column-major)."""
    items = _leaf_list(leaves, name)
    sizes = [_size(x.shape) for x in items]
    for x in items:
        _shape2(x.shape)
    sym = ca.SX.sym(name, sum(sizes))
    mapping: dict[int, Any] = {}
    start = 0
    for x, n in zip(items, sizes, strict=True):
        mapping[x.id] = _as_shape(sym[start : start + n], x.shape)
        start += n
    return sym, mapping


def _action_items(action: Any) -> list[tuple[Any, np.ndarray]]:
    """``(variable, column-major element positions)`` for each part of ``action=``."""
    import cvxpy as cp
    from cvxpy.atoms.affine.index import index, special_index

    items = [action] if not (isinstance(action, Sequence) and not isinstance(action, str)) \
        else list(action)
    if not items:
        raise DeclarationError("action= is empty; name the variable(s) the controller applies.")
    out = []
    for it in items:
        if isinstance(it, cp.Variable):
            out.append((it, np.arange(_size(it.shape))))
            continue
        if isinstance(it, index | special_index) and isinstance(it.args[0], cp.Variable):
            var = it.args[0]
            picked = np.asarray(it.numeric([_positions(var.shape)]), dtype=float)
            out.append((var, np.rint(picked).astype(int).reshape(-1, order="F")))
            continue
        raise DeclarationError(
            f"action= must be cvxpy Variables or index expressions of one (such as U[:, 0], "
            f"the first move of a plan), or a list of them; got {type(it).__name__} "
            f"{str(it)[:60]!r}."
        )
    return out


def _variable_bounds(v: Any, x: Any) -> list[Any]:
    """Constraints implied by a variable's attributes; refuse the ones we cannot keep."""
    attrs = dict(getattr(v, "attributes", {}))
    rows = []
    if attrs.pop("nonneg", False) or attrs.pop("pos", False):
        rows.append(ca.vec(x) >= 0)
    if attrs.pop("nonpos", False) or attrs.pop("neg", False):
        rows.append(ca.vec(x) <= 0)
    bounds = attrs.pop("bounds", None)
    if bounds is not None:
        for k, b in enumerate(bounds):
            if b is None:
                continue
            val = np.broadcast_to(np.asarray(getattr(b, "value", b), dtype=float), v.shape)
            finite = np.isfinite(val).reshape(-1, order="F")
            if not finite.any():
                continue
            flat = ca.vec(x)[np.flatnonzero(finite).tolist()]
            bnd = ca.DM(val.reshape(-1, order="F")[finite])
            rows.append(flat >= bnd if k == 0 else flat <= bnd)
    refused = [k for k, val in attrs.items() if val]
    if refused:
        raise DeclarationError(
            f"the cvxpy variable {v.name()!r} has the attribute(s) {refused}, which from_cvxpy "
            f"cannot keep (it translates continuous LPs, QPs and NLPs); declare the variable "
            f"without them (nonneg, nonpos and bounds are kept as constraints)."
        )
    return rows


def _is_abs_bound(lhs: Any) -> bool:
    from cvxpy.atoms.elementwise.abs import abs as cp_abs
    from cvxpy.atoms.norm_inf import norm_inf

    return isinstance(lhs, cp_abs) or (isinstance(lhs, norm_inf) and lhs.axis is None)


def _is_norm2(e: Any) -> bool:
    """A Euclidean (or Frobenius) norm of decision variables."""
    from cvxpy.atoms.pnorm import Pnorm

    return isinstance(e, Pnorm) and _exponent(e) == 2 and bool(e.variables())


def _norm2_bound(tr: _Translator, c: Any) -> list[Any]:
    """``norm(e, 2) <= b`` (``b`` free of decisions) as ``sum_squares(e) <= b**2`` and
    ``b >= 0``: the same set, with derivatives everywhere (the norm has none where
    ``e = 0``, and CasADi's solvers return NaN there)."""
    lhs, rhs = c.args
    if rhs.variables():
        raise DeclarationError(
            f"the constraint {str(c)[:80]!r} bounds a Euclidean norm by an expression of "
            f"the decision variables (a second-order cone), which from_cvxpy does not "
            f"translate: the norm has no derivative where its argument vanishes, and "
            f"squaring both sides is not convex in that form. Bound the norm by a constant "
            f"or a Parameter (norm(e, 2) <= b is translated as sum_squares(e) <= b**2), or "
            f"penalise sum_squares(e) in the objective."
        )
    inner = ca.vec(tr(lhs.args[0], 0))
    owners = _owners(lhs)
    k = _size(lhs.shape)
    sq = ca.vertcat(*[ca.sumsqr(inner[np.flatnonzero(owners == j).tolist()])
                      for j in range(k)])
    b = ca.vec(_broadcast(tr(rhs, 0), tuple(rhs.shape), tuple(lhs.shape)))
    rows = [sq - b * b <= 0]
    value = getattr(rhs, "value", None) if not rhs.parameters() else None
    if value is None or np.any(np.asarray(value, dtype=float) < 0):
        rows.append(b >= 0)  # a negative bound leaves nothing feasible, as for the norm
    return rows


def _refuse_nested_norm2(c: Any) -> None:
    """Refuse a Euclidean norm of decisions anywhere in a constraint but as the whole
    left side of ``<=``, naming the rewrite."""
    import cvxpy as cp

    top = c.args[0] if isinstance(c, cp.constraints.Inequality) else None
    stack = list(c.args)
    while stack:
        e = stack.pop()
        if _is_norm2(e) and e is not top:
            raise DeclarationError(
                f"the constraint {str(c)[:80]!r} uses the Euclidean norm {str(e)[:40]!r} of "
                f"decision variables inside a larger expression; from_cvxpy translates it "
                f"only as the whole left side of norm(e, 2) <= b (as sum_squares(e) <= b**2, "
                f"whose derivatives exist where e = 0). Write the constraint in that form, "
                f"or with sum_squares."
            )
        stack.extend(getattr(e, "args", []))


def _check_dcp(problem: Any) -> None:
    """Refuse a problem that breaks cvxpy's DCP rules, with cvxpy's own explanation.

    A non-DCP problem is not known to be convex: the translated controller's Newton-type
    solvers would return a stationary point (the maximiser of a maximised convex
    function, say), not the optimum cvxpy's semantics ask for.
    """
    if problem.is_dcp():
        return
    try:
        from cvxpy.utilities.debug_tools import build_non_disciplined_error_msg

        reason = " ".join(str(build_non_disciplined_error_msg(problem, "DCP")).split())
    except Exception:  # an older cvxpy without the helper: its rule, not its detail
        reason = "the problem does not follow the DCP rules."
    raise DeclarationError(
        "from_cvxpy: the problem is not DCP (problem.is_dcp() is False), so it is not "
        "known to be convex and a solver would return a stationary point, not the "
        f"controller's optimum. cvxpy says: {reason} Rewrite it in DCP form: minimise a "
        "convex objective (or maximise a concave one), constrain convex <= concave, and "
        "keep equalities affine in the decision variables."
    )


def translate_cvxpy(problem: Any, state: Any, goal: Any, action: Any) -> dict[str, Any]:
    """The ``ImplicitPolicy`` keyword arguments of a cvxpy ``Problem``.

    See ``ImplicitPolicy.from_cvxpy``; returns ``state``, ``goal``, ``action``,
    ``objective``, ``constraints``, ``params`` and ``auxiliaries`` (None where empty).
    """
    import cvxpy as cp

    if not isinstance(problem, cp.Problem):
        raise DeclarationError(f"from_cvxpy needs a cvxpy.Problem, got {type(problem).__name__}.")
    s_sym, leaves = _stack(state, "state")
    u_sym, goal_leaves = _stack(goal, "goal")
    overlap = set(leaves) & set(goal_leaves)
    if overlap:
        raise DeclarationError("a cvxpy Parameter is part of both state= and goal=; give it once.")
    leaves.update(goal_leaves)
    variables = {v.id: v for v in problem.variables()}
    # Split every variable's elements into the applied action and the auxiliaries.
    owner: dict[int, list[Any]] = {vid: [None] * _size(v.shape) for vid, v in variables.items()}
    items = _action_items(action)
    n_act = sum(len(pos) for _, pos in items)
    a_sym = ca.SX.sym("action", n_act)
    k = 0
    for var, pos in items:
        if var.id not in variables:
            raise DeclarationError(
                f"the action variable {var.name()!r} does not appear in the problem; name a "
                f"decision variable of the problem."
            )
        for j in pos:
            if owner[var.id][j] is not None:
                raise DeclarationError(
                    f"element {int(j)} of the cvxpy variable {var.name()!r} is named twice in "
                    f"action=; name each element once."
                )
            owner[var.id][j] = a_sym[k]
            k += 1
    auxiliaries = []
    for vid, v in variables.items():
        rest = [j for j, o in enumerate(owner[vid]) if o is None]
        if rest:
            aux = ca.SX.sym(v.name(), len(rest))
            auxiliaries.append(aux)
            for i, j in enumerate(rest):
                owner[vid][j] = aux[i]
        leaves[vid] = _as_shape(ca.vertcat(*owner[vid]), v.shape)
    params = []
    for p in problem.parameters():
        if p.id not in leaves:
            sym = ca.SX.sym(p.name(), *_shape2(p.shape))
            leaves[p.id] = sym
            params.append(sym)
    # Piecewise-linear atoms become epigraph auxiliaries; ``direction`` is how each side
    # moves the minimised objective or the ``<= 0`` constraint (see _Translator).
    tr = _Translator(leaves, epigraph=True, problem=problem)
    minimize = isinstance(problem.objective, cp.Minimize)
    expr = problem.objective.args[0]
    objective = tr(expr, 1) if minimize else -tr(expr, -1)
    constraints = []
    for v in variables.values():
        constraints.extend(_variable_bounds(v, leaves[v.id]))

    def difference(lhs: Any, rhs: Any, sign: int) -> Any:
        target = tuple(np.broadcast_shapes(lhs.shape, rhs.shape))
        return ca.vec(_broadcast(tr(lhs, sign), lhs.shape, target)
                      - _broadcast(tr(rhs, -sign), rhs.shape, target))

    for c in problem.constraints:
        _refuse_nested_norm2(c)
        if isinstance(c, cp.constraints.Inequality) and _is_norm2(c.args[0]):
            constraints.extend(_norm2_bound(tr, c))
        elif isinstance(c, cp.constraints.Inequality) and _is_abs_bound(c.args[0]):
            # |e| <= b (elementwise or as a max-norm) is the pair of rows e <= b, -e <= b:
            # kept linear, so an LP or QP stays one.
            inner = c.args[0].args[0]
            constraints.append(difference(inner, c.args[1], 0) <= 0)
            constraints.append(difference(-inner, c.args[1], 0) <= 0)
        elif isinstance(c, cp.constraints.Inequality):
            constraints.append(difference(c.args[0], c.args[1], 1) <= 0)
        elif isinstance(c, cp.constraints.Equality):
            constraints.append(difference(c.args[0], c.args[1], 0) == 0)
        elif isinstance(c, cp.constraints.NonPos):
            constraints.append(ca.vec(tr(c.args[0], 1)) <= 0)
        elif isinstance(c, cp.constraints.NonNeg):
            constraints.append(ca.vec(tr(c.args[0], -1)) >= 0)
        elif isinstance(c, cp.constraints.Zero):
            constraints.append(ca.vec(tr(c.args[0], 0)) == 0)
        else:
            raise DeclarationError(
                f"cvxpy constraint {type(c).__name__} is not supported by from_cvxpy; use "
                f"<=, >= or ==."
            )
    constraints.extend(tr.rows)
    auxiliaries.extend(tr.auxiliaries)
    _check_dcp(problem)
    return {
        "state": s_sym,
        "goal": u_sym,
        "action": a_sym,
        "objective": objective,
        "constraints": constraints,
        "params": params or None,
        "auxiliaries": auxiliaries or None,
    }
