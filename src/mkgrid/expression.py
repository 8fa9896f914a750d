"""Safe evaluation of density expressions such as ``"exp(-((x-.5)**2)/0.05) + 0.1"``.

The expression is parsed with :mod:`ast`, checked against a whitelist and
compiled into a flat program that is evaluated without recursion, entirely in
NumPy float64.  Accepted are

* numbers: integer and float literals (``2``, ``.5``, ``1e-3``, ``1_000``),
  each turned into a NumPy float64;
* the variables ``x, y`` (and ``z`` in 3-D) and the constants ``pi`` and ``e``;
* the binary operators ``+ - * / ** %`` and the unary ``+ -``;
* comparisons ``< <= > >= == !=``, chained as in Python (``0.2 < x < 0.6``),
  and ``and`` / ``or``; all are elementwise and count as 1.0 / 0.0, so
  ``(x > .5) + (y > .5)`` can be 2;
* ``a if condition else b``, elementwise (:func:`numpy.where`);
* calls of the functions in :data:`FUNCTIONS` with exactly their number of
  positional arguments: ``exp, log, log10, sqrt, abs, sin, cos, tan, arcsin,
  arccos, arctan, sinh, cosh, tanh`` take 1, ``arctan2, minimum, maximum``
  take 2 and ``where(condition, a, b)`` takes 3.  The arity is checked before
  anything is evaluated; there are no keyword arguments and no ``out=``, so an
  expression can never write into the coordinate arrays it is given.

Everything else is refused with an :class:`~mkgrid.errors.InputError` naming
the offending piece: attributes, subscripts, imports, lambdas, comprehensions,
strings, booleans, ``None``, complex numbers, calls of any other name, bare
function names, keyword and starred arguments, a wrong number of arguments,
other operators (``// @ << >> & | ^ ~ not is in``), unknown names, literals
too large for a float (``1e400``, or an integer written out with 400 digits),
text longer than :data:`MAX_LENGTH` characters and nesting deeper than
Python's parser accepts (200 levels of parentheses, or a few thousand chained
operators; a sum of 2000 terms is fine).  Any other failure during evaluation
(e.g. coordinate arrays that do not broadcast) becomes an ``InputError`` too.
Messages are one line and quote at most 60 characters of the expression.

Notes
-----
All arithmetic runs through NumPy ufuncs under ``np.errstate(all="ignore")``:
overflow gives ``inf`` (``9**9**9``), ``0/0``, ``0 % 0`` and ``sqrt(-1)`` give
``nan``, ``1/0`` gives ``inf`` and ``log(0)`` gives ``-inf``, all quietly.
Such values are not errors here: :class:`mkgrid.density.Density` validation
reports them as non-finite, with their location.  The coordinate arrays are
never modified (read-only arrays are fine) and the result is always a new
float array.
"""

from __future__ import annotations

import ast
import numbers
import re
import warnings

import numpy as np

from .errors import InputError

__all__ = ["FUNCTIONS", "CONSTANTS", "MAX_LENGTH", "compile_expression"]

#: Longest accepted expression, in characters (after stripping surrounding blanks).
MAX_LENGTH = 10_000
_QUOTE = 60  # characters of the expression (or of a piece of it) quoted in messages

_ARITIES = {
    "exp": 1, "log": 1, "sqrt": 1, "sin": 1, "cos": 1, "tan": 1, "arctan": 1, "arctan2": 2, "tanh": 1,
    "cosh": 1, "sinh": 1, "abs": 1, "minimum": 2, "maximum": 2, "where": 3, "arcsin": 1, "arccos": 1,
    "log10": 1,
}


def _wrap(name: str, arity: int):
    """``numpy.<name>`` restricted to exactly ``arity`` positional arguments."""
    target = getattr(np, name)
    if arity == 1:
        def function(a):
            return target(a)
    elif arity == 2:
        def function(a, b):
            return target(a, b)
    else:
        def function(condition, a, b):
            return target(condition, a, b)
    function.__name__ = function.__qualname__ = name
    function.__doc__ = (f"``numpy.{name}`` of exactly {arity} positional argument{'s' if arity > 1 else ''} "
                        "(no ``out=``, no keywords).")
    function.arity = arity
    return function


#: The callable functions, by name; each takes exactly ``FUNCTIONS[name].arity`` positional arguments.
FUNCTIONS = {name: _wrap(name, arity) for name, arity in _ARITIES.items()}
CONSTANTS = {"pi": np.float64(np.pi), "e": np.float64(np.e)}
_VARIABLES = ("x", "y", "z")

_BINOPS = {
    ast.Add: np.add, ast.Sub: np.subtract, ast.Mult: np.multiply,
    ast.Div: np.true_divide, ast.Pow: np.power, ast.Mod: np.mod,
}
_UNARY = {ast.UAdd: np.positive, ast.USub: np.negative}
_COMPARE = {
    ast.Lt: np.less, ast.LtE: np.less_equal, ast.Gt: np.greater,
    ast.GtE: np.greater_equal, ast.Eq: np.equal, ast.NotEq: np.not_equal,
}
_SYMBOLS = {
    ast.FloorDiv: "//", ast.MatMult: "@", ast.LShift: "<<", ast.RShift: ">>", ast.BitOr: "|", ast.BitXor: "^",
    ast.BitAnd: "&", ast.Invert: "~", ast.Not: "not", ast.Is: "is", ast.IsNot: "is not", ast.In: "in",
    ast.NotIn: "not in",
}
_ALLOWED = (ast.Expression, ast.BinOp, ast.UnaryOp, ast.Compare, ast.IfExp, ast.Call, ast.Name, ast.Constant,
            ast.BoolOp)
_INTEGER_LITERAL = re.compile(r"0[xX][0-9a-fA-F_]+|0[oO][0-7_]+|0[bB][01_]+|\d[\d_]*")


def _shorten(text: str, limit: int = _QUOTE) -> str:
    """``text`` cut to ``limit`` characters, with ``…`` when cut."""
    return text if len(text) <= limit else text[:limit] + "…"


def _quote(text: str, limit: int = _QUOTE) -> str:
    """``repr`` of the shortened ``text``: one line, whatever the text holds."""
    return repr(_shorten(text, limit))


def _one_line(message: str, limit: int = 160) -> str:
    return _shorten(" ".join(str(message).split()), limit)


def _children(node) -> list:
    """The operands of an accepted node, in evaluation order."""
    if isinstance(node, ast.Expression):
        return [node.body]
    if isinstance(node, ast.BinOp):
        return [node.left, node.right]
    if isinstance(node, ast.UnaryOp):
        return [node.operand]
    if isinstance(node, ast.Compare):
        return [node.left, *node.comparators]
    if isinstance(node, ast.BoolOp):
        return list(node.values)
    if isinstance(node, ast.IfExp):
        return [node.test, node.body, node.orelse]
    if isinstance(node, ast.Call):
        return list(node.args)
    return []


def _compare(ops):
    """Elementwise chained comparison ``a < b <= c ...`` as 1.0 / 0.0."""
    ufuncs = [_COMPARE[type(op)] for op in ops]

    def compare(*operands):
        result = ufuncs[0](operands[0], operands[1])
        for k in range(1, len(ufuncs)):
            result = np.logical_and(result, ufuncs[k](operands[k], operands[k + 1]))
        return np.asarray(result, dtype=float)

    return compare


def _boolean(op):
    """Elementwise ``a and b and ...`` (or ``or``) as 1.0 / 0.0."""
    ufunc = np.logical_and if isinstance(op, ast.And) else np.logical_or

    def boolean(*values):
        out = values[0]
        for v in values[1:]:
            out = ufunc(out, v)
        return np.asarray(out, dtype=float)

    return boolean


def _if_else(test, body, orelse):
    return np.where(test, body, orelse)


_PUSH, _LOAD, _APPLY = 0, 1, 2


class _Compiler:
    """Check a parsed expression against the whitelist and flatten it into a postfix program.

    Both passes use an explicit stack, so that deep expressions (a sum of
    thousands of terms) need no Python recursion.
    """

    def __init__(self, text: str, source: str, variables):
        self.text = text
        self.source = source
        self.variables = variables
        self.prefix = f"density expression {_quote(text)}"

    def piece(self, node) -> str:
        try:
            code = ast.unparse(node)
        except Exception:  # RecursionError on very deep pieces
            code = ast.get_source_segment(self.source, node) or type(node).__name__
        return _quote(code)

    def refuse(self, node, why):
        raise InputError(f"{self.prefix}: {why} {self.piece(node)} is not allowed")

    def refuse_operator(self, node, op):
        symbol = _SYMBOLS.get(type(op), type(op).__name__.lower())
        raise InputError(f"{self.prefix}: the operator {symbol!r} in {self.piece(node)} is not allowed "
                         "(operators are + - * / ** %, comparisons, and, or, if-else)")

    # -- pass 1: the whitelist, in source order ---------------------------

    def check(self, tree):
        stack = [tree]
        while stack:
            node = stack.pop()
            self.check_node(node)
            stack.extend(reversed(_children(node)))

    def check_node(self, node):
        if not isinstance(node, _ALLOWED):
            self.refuse(node, type(node).__name__.lower())
        if isinstance(node, ast.BinOp) and type(node.op) not in _BINOPS:
            self.refuse_operator(node, node.op)
        elif isinstance(node, ast.UnaryOp) and type(node.op) not in _UNARY:
            self.refuse_operator(node, node.op)
        elif isinstance(node, ast.Compare):
            for op in node.ops:
                if type(op) not in _COMPARE:
                    self.refuse_operator(node, op)
        elif isinstance(node, ast.Constant):
            if isinstance(node.value, bool) or not isinstance(node.value, (int, float)):
                self.refuse(node, "the constant")
        elif isinstance(node, ast.Name):
            self.check_name(node)
        elif isinstance(node, ast.Call):
            self.check_call(node)

    def check_name(self, node):
        if node.id in self.variables or node.id in CONSTANTS:
            return
        if node.id in FUNCTIONS:
            self.refuse(node, "the bare function name")
        allowed = ", ".join(self.variables)
        raise InputError(
            f"{self.prefix}: unknown name {_quote(node.id)} "
            f"(variables are {allowed}; constants pi, e; functions {', '.join(sorted(FUNCTIONS))})"
        )

    def check_call(self, node):
        if not isinstance(node.func, ast.Name) or node.func.id not in FUNCTIONS:
            self.refuse(node, "the call")
        if node.keywords:
            self.refuse(node, "keyword arguments in")
        if any(isinstance(arg, ast.Starred) for arg in node.args):
            self.refuse(node, "the starred argument in")
        name = node.func.id
        arity, got = FUNCTIONS[name].arity, len(node.args)
        if got != arity:
            where = "" if ast.get_source_segment(self.source, node) == self.source else f" in {self.piece(node)}"
            raise InputError(f"{self.prefix}: function {name} takes {arity} argument{'s' if arity > 1 else ''}, "
                             f"got {got}{where}")

    # -- pass 2: the postfix program ---------------------------------------

    def constant(self, node) -> np.float64:
        try:
            value = np.float64(float(node.value))
        except OverflowError:
            value = None
        if value is None or not np.isfinite(value):
            written = ast.get_source_segment(self.source, node) or "?"
            size = f" ({len(written)} characters)" if len(written) > 20 else ""
            raise InputError(f"{self.prefix}: the constant {_quote(written, 20)}{size} is too large for a float")
        return value

    def instruction(self, node):
        if isinstance(node, ast.Constant):
            return (_PUSH, self.constant(node), 0)
        if isinstance(node, ast.Name):
            if node.id in CONSTANTS:
                return (_PUSH, CONSTANTS[node.id], 0)
            return (_LOAD, self.variables.index(node.id), 0)
        if isinstance(node, ast.BinOp):
            return (_APPLY, _BINOPS[type(node.op)], 2)
        if isinstance(node, ast.UnaryOp):
            return (_APPLY, _UNARY[type(node.op)], 1)
        if isinstance(node, ast.Compare):
            return (_APPLY, _compare(node.ops), len(node.ops) + 1)
        if isinstance(node, ast.BoolOp):
            return (_APPLY, _boolean(node.op), len(node.values))
        if isinstance(node, ast.IfExp):
            return (_APPLY, _if_else, 3)
        if isinstance(node, ast.Call):
            return (_APPLY, FUNCTIONS[node.func.id], len(node.args))
        return None  # ast.Expression: its body's value is the result

    def program(self, tree) -> list:
        program = []
        stack = [(tree, False)]
        while stack:
            node, operands_done = stack.pop()
            children = _children(node)
            if operands_done or not children:
                step = self.instruction(node)
                if step is not None:
                    program.append(step)
            else:
                stack.append((node, True))
                stack.extend((child, False) for child in reversed(children))
        return program


def _run(program, coords):
    """Evaluate a postfix program on the coordinate arrays."""
    stack = []
    for kind, arg, n in program:
        if kind == _PUSH:
            stack.append(arg)
        elif kind == _LOAD:
            stack.append(coords[arg])
        elif n == 1:
            stack[-1] = arg(stack[-1])
        else:
            operands = stack[-n:]
            del stack[-n:]
            stack.append(arg(*operands))
    return stack[-1]


def _parse(text: str, source: str):
    """``ast.parse`` with every failure (syntax, depth, huge literals) turned into :class:`InputError`."""
    prefix = f"density expression {_quote(text)}"
    try:
        with warnings.catch_warnings():  # e.g. "1if x else 2": a SyntaxWarning that a warnings filter could make fatal
            warnings.simplefilter("ignore")
            return ast.parse(source, mode="eval")
    except (RecursionError, MemoryError):
        raise InputError(f"{prefix} is nested too deeply for Python's parser; simplify it") from None
    except (SyntaxError, ValueError) as exc:
        msg = exc.msg if isinstance(exc, SyntaxError) else str(exc)
        if "integer string conversion" in msg:  # Python refuses int literals of more than 4300 digits
            longest = max(_INTEGER_LITERAL.findall(source), key=len, default="?")
            raise InputError(f"{prefix}: the constant {_quote(longest, 20)} ({len(longest)} characters) "
                             "is too large for a float") from None
        if isinstance(exc, SyntaxError):
            where = f"at column {exc.offset}" if exc.offset and exc.offset <= len(source) else "at the end"
            raise InputError(f"{prefix} does not parse: {_one_line(msg)} {where}") from None
        raise InputError(f"{prefix} does not parse: {_one_line(msg)}") from None


def compile_expression(text: str, dim: int):
    """Compile ``text`` into a vectorised function of the ``dim`` coordinates.

    Parameters
    ----------
    text : str
        Python-syntax expression in ``x, y`` (and ``z`` when ``dim == 3``);
        see the module documentation for what is accepted.
    dim : int
        2 or 3.

    Returns
    -------
    callable
        ``fn(*coords) -> ndarray``: exactly ``dim`` coordinate arrays in,
        broadcast together, and a new float array out (NumPy semantics:
        overflow gives inf, ``0/0`` gives nan, without warnings).  The
        coordinate arrays are never modified and may be read-only.

    Raises
    ------
    InputError
        If the text is empty, longer than :data:`MAX_LENGTH`, does not parse,
        is nested too deeply, uses anything outside the whitelist, calls a
        function with the wrong number of arguments or holds a literal too
        large for a float.  The compiled function raises ``InputError`` (and
        nothing else) when given the wrong number of coordinates or when
        evaluation fails, e.g. on arrays that do not broadcast.
    """
    if not isinstance(text, str) or not text.strip():
        raise InputError(f"density expression must be a non-empty string, got {_shorten(repr(text))}")
    if not isinstance(dim, numbers.Integral) or isinstance(dim, bool) or dim not in (2, 3):
        raise InputError(f"dim must be 2 or 3, got dim={_shorten(repr(dim))}")
    source = text.strip()
    if len(source) > MAX_LENGTH:
        raise InputError(f"density expression {_quote(text)} is {len(source):,} characters long; "
                         f"the limit is {MAX_LENGTH:,}")
    tree = _parse(text, source)
    variables = _VARIABLES[: int(dim)]
    compiler = _Compiler(text, source, variables)
    try:
        compiler.check(tree)
        program = compiler.program(tree)
    except InputError:
        raise
    except Exception as exc:  # pragma: no cover - a safety net: only InputError may escape
        raise InputError(f"{compiler.prefix} could not be checked ({type(exc).__name__}: {_one_line(exc)})") from exc

    def fn(*coords):
        if len(coords) != len(variables):
            raise InputError(f"{compiler.prefix}: expected {len(variables)} coordinate arrays "
                             f"({', '.join(variables)}), got {len(coords)}")
        try:
            arrays = [np.asarray(c, dtype=float) for c in coords]
            with np.errstate(all="ignore"):
                value = np.asarray(_run(program, arrays), dtype=float)
        except InputError:  # pragma: no cover - nothing in the program raises it
            raise
        except Exception as exc:
            raise InputError(f"{compiler.prefix}: evaluation failed ({type(exc).__name__}: {_one_line(exc)})") from exc
        if any(np.may_share_memory(value, a) for a in arrays):
            value = value.copy()  # e.g. the expression "x": never hand out the caller's array
        return value

    fn.__doc__ = f"rho'({', '.join(variables)}) = {text}"
    return fn
