"""A small grammar of hostile density expressions and the contract every one of them must meet.

Shared by ``tests/test_expression_fuzz.py`` (a few hundred expressions) and
``benchmarks/fuzz_expressions.py`` (10^4 or more).  The contract of
:func:`mkgrid.expression.compile_expression`: for each expression, either
compiling raises :class:`~mkgrid.errors.InputError` with a one-line message, or
the compiled function, evaluated on finite sample grids (2-D and 3-D, full and
broadcasting, writable and read-only), returns a float array broadcastable to
the grid's shape, raises nothing but ``InputError`` and leaves its inputs
unchanged.
"""

from __future__ import annotations

import random

import numpy as np

from mkgrid.errors import InputError
from mkgrid.expression import FUNCTIONS, compile_expression

__all__ = ["hostile_expression", "hostile_expressions", "check_expression", "OUTCOMES"]

#: What :func:`check_expression` reports for one dimension; anything else starts with ``"FAIL"``.
OUTCOMES = ("accepted", "refused", "refused when evaluated")

_FUNCTIONS = sorted(FUNCTIONS)
_UNKNOWN_FUNCTIONS = ["foo", "eval", "exec", "open", "__import__", "print", "getattr", "len", "np.exp", "math.exp",
                      "x.sum", "exp.__call__", "(lambda t: t)", "globals", "vars", "exp(x)"]
_VARIABLES = ["x", "y", "z", "pi", "e"]
_UNKNOWN_NAMES = ["w", "t", "X", "inf", "nan", "np", "os", "self", "_", "__builtins__", "None", "True", "False",
                  "xy", "exp_", "ℯ", "π"]
_CONSTANTS = [
    "0", "1", "2", "3", "0.5", ".5", "3.", "0.05", "10", "1e-3", "1e-320", "1e-400", "5e-324",
    "2.2250738585072014e-308", "1e308", "1.7976931348623157e308", "1e400", "1E+999", "-1", "-0.0", "1_000_000",
    "0b101", "0o17", "0xff",
    "1" + "0" * 400, "123456789" * 40, "0x" + "f" * 300, "9**9**9", "10**400", "2**1024", "2**-1074", "(-8)**(1/3)",
    "0/0", "1/0", "0%0", "1j", "0e0", "00", "007", "1e", "1__0", "0x",
]
_BINOPS = ["+", "-", "*", "/", "**", "%"]
_BAD_BINOPS = ["//", "@", "<<", ">>", "&", "|", "^"]
_COMPARE = ["<", "<=", ">", ">=", "==", "!="]
_BAD_COMPARE = ["is", "is not", "in", "not in", "<>", "=", "==="]
_GARBAGE = list("$#`?!\\;:{}[]@'\",.=()\x00\n\t\r\x0c€λ∑é") + ["\ud800", "\u202e", "\ufeff", "...", "\\n", "**", "0x"]
_HOSTILE = [
    "x.real", "x.__class__", "x[0]", "x[1:2]", "x[...]", "(lambda: x)()", "lambda x: x", "'abc'", "b'x'", "f'{x}'",
    "[x]", "(x, y)", "{x: 1}", "{x}", "[t for t in x]", "(y := 2)", "__import__('os').system('true')",
    "().__class__.__bases__[0].__subclasses__()", "exp(x, out=x)", "sin(x, x)", "minimum(x, y, x)", "exp(*x)",
    "where(x > y, x, y, out=x)", "exp", "maximum", "await x", "x if y", "exp(x)(y)", "sin(x=x)", "exp(**x)",
    "arctan2(y, out=x)", "x.setflags(write=True)", "x.__setitem__(0, 1)", "np.add(x, 1, out=x)",
]


def _atom(rng: random.Random) -> str:
    r = rng.random()
    if r < 0.55:
        return rng.choice(_VARIABLES)
    if r < 0.93:
        return rng.choice(_CONSTANTS)
    return rng.choice(_UNKNOWN_NAMES)


def _expression(rng: random.Random, depth: int) -> str:
    if depth <= 0 or rng.random() < 0.25:
        return _atom(rng)
    sub = depth - 1
    kind = rng.choices(["binop", "unary", "compare", "bool", "ifexp", "call", "paren", "hostile"],
                       weights=[6, 2, 2, 1, 1, 6, 2, 1])[0]
    if kind == "binop":
        op = rng.choice(_BINOPS) if rng.random() < 0.93 else rng.choice(_BAD_BINOPS)
        return f"{_expression(rng, sub)} {op} {_expression(rng, sub)}"
    if kind == "unary":
        op = rng.choice(["-", "+"]) if rng.random() < 0.85 else rng.choice(["~", "not "])
        return f"{op}{_expression(rng, sub)}"
    if kind == "compare":
        terms = [_expression(rng, sub) for _ in range(rng.randint(2, 4))]
        out = terms[0]
        for t in terms[1:]:
            op = rng.choice(_COMPARE) if rng.random() < 0.93 else rng.choice(_BAD_COMPARE)
            out += f" {op} {t}"
        return f"({out})"
    if kind == "bool":
        op = rng.choice([" and ", " or "])
        return "(" + op.join(_expression(rng, sub) for _ in range(rng.randint(2, 3))) + ")"
    if kind == "ifexp":
        return f"({_expression(rng, sub)} if {_expression(rng, sub)} else {_expression(rng, sub)})"
    if kind == "call":
        name = rng.choice(_FUNCTIONS) if rng.random() < 0.92 else rng.choice(_UNKNOWN_FUNCTIONS)
        arity = FUNCTIONS[name].arity if name in FUNCTIONS and rng.random() < 0.65 else rng.randint(0, 4)
        args = [_expression(rng, sub) for _ in range(arity)]
        if rng.random() < 0.04:
            args.append(rng.choice(["out=x", "out=y", "where=x > 0", "dtype=int", "*x", "**x", "x=1"]))
        return f"{name}({', '.join(args)})"
    if kind == "paren":
        return f"({_expression(rng, sub)})"
    piece = rng.choice(_HOSTILE)
    return piece if rng.random() < 0.5 else f"{_expression(rng, sub)} + {piece}"


def _deep(rng: random.Random) -> str:
    """Deep nesting or many terms, around the parser's limits and the length limit."""
    k = rng.choice([50, 150, 199, 200, 201, 400, 1000, 2000, 2900, 3500, 5000])
    atom = rng.choice(["x", "1", "y", "0.5"])
    shapes = [
        lambda: "(" * k + atom + ")" * k,
        lambda: "-" * k + atom,
        lambda: "+".join([atom] * k),
        lambda: "*".join([atom] * k),
        lambda: "**".join([atom] * k),
        lambda: " <= ".join([atom] * k),
        lambda: " and ".join([atom] * k),
        lambda: f"{atom} if x > 0.5 else " * (k // 10) + atom,
        lambda: "exp(" * (k // 10) + atom + ")" * (k // 10),
        lambda: "minimum(" * (k // 10) + atom + ", y)" * (k // 10),
        lambda: "(" * k + atom,  # unbalanced
        lambda: "x+" * k,  # truncated
    ]
    return rng.choice(shapes)()


def _mutate(rng: random.Random, text: str) -> str:
    mode = rng.choice(["truncate", "insert", "replace", "delete"])
    if len(text) < 2:
        return text + rng.choice(_GARBAGE)
    i = rng.randrange(len(text))
    if mode == "truncate":
        return text[:i]
    if mode == "insert":
        return text[:i] + rng.choice(_GARBAGE) + text[i:]
    if mode == "replace":
        return text[:i] + rng.choice(_GARBAGE + list("xyz0123456789+-*/()")) + text[i + 1:]
    return text[:i] + text[i + 1:]


def hostile_expression(rng: random.Random) -> str:
    """One random expression: mostly grammatical, often hostile, sometimes mutated, deep or huge."""
    r = rng.random()
    if r < 0.55:
        return _expression(rng, rng.randint(1, 5))
    if r < 0.85:
        text = _expression(rng, rng.randint(1, 5))
        for _ in range(rng.randint(1, 3)):
            text = _mutate(rng, text)
        return text
    if r < 0.97:
        return _deep(rng)
    return rng.choice(["x + ", "  ", " + x"]) * rng.randint(3000, 6000)


def hostile_expressions(count: int, seed: int = 0) -> list[str]:
    """``count`` expressions from :func:`hostile_expression`, reproducible from ``seed``."""
    rng = random.Random(seed)
    return [hostile_expression(rng) for _ in range(count)]


def _sample_grids(dim: int) -> list[tuple[np.ndarray, ...]]:
    """Finite coordinate arrays on ``[0, 1]**dim``: full, read-only, broadcasting and a single point."""
    n = 5 if dim == 2 else 4
    axes = [np.linspace(0.0, 1.0, n + k) for k in range(dim)]  # different lengths catch axis mix-ups
    full = np.meshgrid(*axes, indexing="ij")
    read_only = [a.copy() for a in full]
    open_grid = list(np.ix_(*axes))
    for a in read_only + open_grid:
        a.setflags(write=False)
    point = [np.array([0.3 + 0.2 * k]) for k in range(dim)]
    return [tuple(full), tuple(read_only), tuple(open_grid), tuple(point)]


_GRIDS = {dim: _sample_grids(dim) for dim in (2, 3)}


def _message_problem(exc: InputError) -> str | None:
    msg = str(exc)
    if "\n" in msg or "\r" in msg:
        return f"multi-line message {msg[:200]!r}"
    if len(msg) > 400:
        return f"message of {len(msg)} characters {msg[:200]!r}"
    return None


def _evaluate_problem(fn, coords) -> str | None:
    """Why evaluating ``fn`` on ``coords`` breaks the contract, or None (InputError is allowed: returns "")."""
    before = [(c.copy(), c.flags.writeable) for c in coords]
    shape = np.broadcast_shapes(*(c.shape for c in coords))
    try:
        out = fn(*coords)
    except InputError as exc:
        return _message_problem(exc) or ""
    except Exception as exc:  # the point of the fuzz: nothing else may escape
        return f"{type(exc).__name__} escaped evaluation: {str(exc)[:200]}"
    for c, (copy, writeable) in zip(coords, before):
        if not np.array_equal(c, copy) or c.flags.writeable != writeable:
            return "a coordinate array was modified"
    if not isinstance(out, np.ndarray) or out.dtype != np.float64:
        return f"result is {type(out).__name__} {getattr(out, 'dtype', '')}, not a float64 array"
    try:
        if np.broadcast_shapes(out.shape, shape) != shape:
            return f"result shape {out.shape} does not broadcast to the grid shape {shape}"
    except ValueError:
        return f"result shape {out.shape} does not broadcast to the grid shape {shape}"
    if any(np.shares_memory(out, c) for c in coords):
        return "result shares memory with a coordinate array"
    return None


def check_expression(text: str) -> dict[int, str]:
    """The outcome of ``text`` in 2-D and 3-D: one of :data:`OUTCOMES`, or ``"FAIL: ..."``."""
    outcomes = {}
    for dim in (2, 3):
        try:
            fn = compile_expression(text, dim)
        except InputError as exc:
            problem = _message_problem(exc)
            outcomes[dim] = f"FAIL: compile: {problem}" if problem else "refused"
            continue
        except Exception as exc:
            outcomes[dim] = f"FAIL: compile: {type(exc).__name__} escaped: {str(exc)[:200]}"
            continue
        outcome = "accepted"
        for coords in _GRIDS[dim]:
            problem = _evaluate_problem(fn, coords)
            if problem:
                outcome = f"FAIL: evaluate: {problem}"
                break
            if problem == "":
                outcome = "refused when evaluated"
        outcomes[dim] = outcome
    return outcomes
