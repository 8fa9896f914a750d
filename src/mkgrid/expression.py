"""Safe evaluation of density expressions such as ``"exp(-((x-.5)**2)/0.05) + 0.1"``.

The expression is parsed with :mod:`ast` and only a whitelist is accepted:
numbers, the variables ``x, y`` (and ``z`` in 3-D), the constants ``pi`` and
``e``, arithmetic and comparison operators, conditional expressions, and calls
of the NumPy functions in :data:`FUNCTIONS`.  Attributes, subscripts, imports,
lambdas, comprehensions and calls of any other name are refused with an
:class:`~mkgrid.errors.InputError` naming the offending piece.
"""

from __future__ import annotations

import ast
import operator

import numpy as np

from .errors import InputError

__all__ = ["FUNCTIONS", "CONSTANTS", "compile_expression"]

FUNCTIONS = {
    name: getattr(np, name)
    for name in (
        "exp", "log", "sqrt", "sin", "cos", "tan", "arctan", "arctan2", "tanh",
        "cosh", "sinh", "abs", "minimum", "maximum", "where", "arcsin", "arccos", "log10",
    )
}
CONSTANTS = {"pi": np.pi, "e": np.e}
_VARIABLES = ("x", "y", "z")

_BINOPS = {
    ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul,
    ast.Div: operator.truediv, ast.Pow: operator.pow, ast.Mod: operator.mod,
}
_UNARY = {ast.UAdd: operator.pos, ast.USub: operator.neg}
_COMPARE = {
    ast.Lt: np.less, ast.LtE: np.less_equal, ast.Gt: np.greater,
    ast.GtE: np.greater_equal, ast.Eq: np.equal, ast.NotEq: np.not_equal,
}


def _describe(node) -> str:
    try:
        return repr(ast.unparse(node))
    except Exception:  # pragma: no cover - unparse handles every parsed node
        return type(node).__name__


class _Checker(ast.NodeVisitor):
    def __init__(self, variables, text):
        self.variables = variables
        self.text = text

    def refuse(self, node, why):
        raise InputError(f"density expression {self.text!r}: {why} {_describe(node)} is not allowed")

    def generic_visit(self, node):
        allowed = (
            ast.Expression, ast.BinOp, ast.UnaryOp, ast.Compare, ast.IfExp, ast.Call,
            ast.Name, ast.Constant, ast.Load, ast.BoolOp, ast.And, ast.Or,
            *_BINOPS, *_UNARY, *_COMPARE,
        )
        if not isinstance(node, allowed):
            self.refuse(node, f"{type(node).__name__.lower()}")
        super().generic_visit(node)

    def visit_Constant(self, node):
        if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
            self.refuse(node, "the constant")

    def visit_Name(self, node):
        if node.id in self.variables or node.id in CONSTANTS:
            return
        if node.id in FUNCTIONS:
            self.refuse(node, "the bare function name")
        allowed = ", ".join(self.variables)
        raise InputError(
            f"density expression {self.text!r}: unknown name {node.id!r} "
            f"(variables are {allowed}; constants pi, e; functions {', '.join(sorted(FUNCTIONS))})"
        )

    def visit_Call(self, node):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            self.refuse(node, "the call")
        if node.keywords:
            self.refuse(node, "keyword arguments in")
        for arg in node.args:
            self.visit(arg)


def _evaluate(node, env):
    if isinstance(node, ast.Expression):
        return _evaluate(node.body, env)
    if isinstance(node, ast.Constant):
        return float(node.value)
    if isinstance(node, ast.Name):
        return env[node.id]
    if isinstance(node, ast.BinOp):
        return _BINOPS[type(node.op)](_evaluate(node.left, env), _evaluate(node.right, env))
    if isinstance(node, ast.UnaryOp):
        return _UNARY[type(node.op)](_evaluate(node.operand, env))
    if isinstance(node, ast.Compare):
        left = _evaluate(node.left, env)
        result = None
        for op, comp in zip(node.ops, node.comparators):
            right = _evaluate(comp, env)
            r = _COMPARE[type(op)](left, right)
            result = r if result is None else np.logical_and(result, r)
            left = right
        # comparisons count as 0/1, as in Python arithmetic: (x > .5) + (y > .5) can be 2
        return np.asarray(result, dtype=float)
    if isinstance(node, ast.BoolOp):
        vals = [_evaluate(v, env) for v in node.values]
        fn = np.logical_and if isinstance(node.op, ast.And) else np.logical_or
        out = vals[0]
        for v in vals[1:]:
            out = fn(out, v)
        return np.asarray(out, dtype=float)
    if isinstance(node, ast.IfExp):
        return np.where(_evaluate(node.test, env), _evaluate(node.body, env), _evaluate(node.orelse, env))
    if isinstance(node, ast.Call):
        return FUNCTIONS[node.func.id](*(_evaluate(a, env) for a in node.args))
    raise AssertionError(type(node))  # pragma: no cover - refused by the checker


def compile_expression(text: str, dim: int):
    """Compile ``text`` into a vectorised function of the ``dim`` coordinates.

    Parameters
    ----------
    text : str
        Python-syntax expression in ``x, y`` (and ``z`` when ``dim == 3``).
    dim : int
        2 or 3.

    Returns
    -------
    callable
        ``fn(*coords) -> ndarray`` broadcasting over its arguments.

    Raises
    ------
    InputError
        If the text does not parse or uses anything outside the whitelist.
    """
    if not isinstance(text, str) or not text.strip():
        raise InputError(f"density expression must be a non-empty string, got {text!r}")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as exc:
        where = f"at column {exc.offset}" if exc.offset and exc.offset <= len(text.strip()) else "at the end"
        raise InputError(f"density expression {text!r} does not parse: {exc.msg} {where}") from None
    variables = _VARIABLES[:dim]
    _Checker(variables, text).visit(tree)

    def fn(*coords):
        env = dict(CONSTANTS)
        env.update(zip(variables, coords))
        with np.errstate(all="ignore"):
            return np.asarray(_evaluate(tree, env), dtype=float)

    fn.__doc__ = f"rho'({', '.join(variables)}) = {text}"
    return fn
