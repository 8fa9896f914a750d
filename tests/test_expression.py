"""The safe expression compiler."""

import numpy as np
import pytest

from mkgrid.errors import InputError
from mkgrid.expression import FUNCTIONS, compile_expression

rng = np.random.default_rng(0)
X = rng.uniform(0.05, 0.95, 50)
Y = rng.uniform(0.05, 0.95, 50)
Z = rng.uniform(0.05, 0.95, 50)

CASES = [
    ("exp(-((x-0.5)**2 + (y-0.5)**2)/0.05) + 0.1",
     lambda x, y: np.exp(-((x - 0.5) ** 2 + (y - 0.5) ** 2) / 0.05) + 0.1),
    ("log(x) + sqrt(y) + log10(x + y)", lambda x, y: np.log(x) + np.sqrt(y) + np.log10(x + y)),
    ("sin(x) * cos(y) - tan(x / 2)", lambda x, y: np.sin(x) * np.cos(y) - np.tan(x / 2)),
    ("arctan(x) + arctan2(y - 0.5, x - 0.7) + tanh(y)", lambda x, y: np.arctan(x) + np.arctan2(y - 0.5, x - 0.7)
     + np.tanh(y)),
    ("cosh(x) - sinh(y) + abs(x - y)", lambda x, y: np.cosh(x) - np.sinh(y) + np.abs(x - y)),
    ("minimum(x, y) + maximum(x, y) ** 2", lambda x, y: np.minimum(x, y) + np.maximum(x, y) ** 2),
    ("where(x > y, x, y) + arcsin(x) + arccos(y)", lambda x, y: np.where(x > y, x, y) + np.arcsin(x) + np.arccos(y)),
    ("pi * x + e ** y - 2 % 3 + (-x) + (+y)", lambda x, y: np.pi * x + np.e**y - 2 + (-x) + y),
    ("1 if x > 0.5 else 2", lambda x, y: np.where(x > 0.5, 1.0, 2.0)),
    ("(0.2 < x < 0.6) * 1.0 + 1", lambda x, y: ((0.2 < x) & (x < 0.6)) * 1.0 + 1),
    ("1.0 * ((x > 0.5) and (y > 0.5)) + 2.0 * ((x < 0.3) or (y < 0.3)) + 1",
     lambda x, y: 1.0 * ((x > 0.5) & (y > 0.5)) + 2.0 * ((x < 0.3) | (y < 0.3)) + 1.0),
    ("1.0 * (x >= y) + 1.0 * (x <= y) + 1.0 * (x == x) + 1.0 * (x != y)", lambda x, y: 3.0 + 0 * x),
    ("x % 0.3", lambda x, y: np.mod(x, 0.3)),
]


@pytest.mark.parametrize("text,reference", CASES)
def test_allowed_expressions_match_numpy(text, reference):
    fn = compile_expression(text, 2)
    got = fn(X, Y)
    assert np.allclose(got, np.broadcast_to(reference(X, Y), X.shape), rtol=1e-14, atol=1e-14)


def test_every_whitelisted_function_is_reachable():
    used = set()
    for text, _ in CASES:
        used |= {name for name in FUNCTIONS if name + "(" in text}
    assert used == set(FUNCTIONS)


def test_three_dimensional_and_broadcasting():
    fn = compile_expression("x + 2*y + 3*z", 3)
    assert np.allclose(fn(X, Y, Z), X + 2 * Y + 3 * Z)
    out = fn(np.array([0.0, 1.0])[:, None, None], np.array([0.0, 1.0])[None, :, None], np.array([0.5])[None, None])
    assert out.shape == (2, 2, 1)
    assert out[1, 1, 0] == pytest.approx(4.5)
    const = compile_expression("2.5", 2)
    assert float(const(X, Y)) == 2.5


@pytest.mark.parametrize(
    "text,piece",
    [
        ("x.real", r"attribute 'x\.real'"),
        ("x.__class__", r"'x\.__class__'"),
        ("__import__('os').system('ls')", r"__import__"),
        ("(lambda: 1)()", r"the call"),
        ("lambda x: x", r"lambda 'lambda x: x'"),
        ("[x for x in y]", r"listcomp|comprehension"),
        ("x[0]", r"subscript 'x\[0\]'"),
        ("foo + x", r"unknown name 'foo'"),
        ("open('f')", r"the call \"open\('f'\)\""),
        ("np.exp(x)", r"the call 'np\.exp\(x\)'"),
        ("exp", r"the bare function name 'exp'"),
        ("exp(x, out=y)", r"keyword arguments in 'exp\(x, out=y\)'"),
        ("'abc'", r"the constant \"'abc'\""),
        ("True + x", r"the constant 'True'"),
        ("(x, y)", r"tuple '\(x, y\)'"),
        ("{x: 1}", r"dict"),
        ("x if (y := 2) else 1", r"namedexpr"),
        ("f'{x}'", r"joinedstr"),
    ],
)
def test_refused_pieces_are_named(text, piece):
    with pytest.raises(InputError, match=piece) as info:
        compile_expression(text, 2)
    assert "is not allowed" in str(info.value) or "unknown name" in str(info.value)


def test_unknown_variable_lists_the_allowed_ones():
    with pytest.raises(InputError, match=r"unknown name 'z' \(variables are x, y;"):
        compile_expression("x + z", 2)
    compile_expression("x + z", 3)  # z is a variable in 3-D


@pytest.mark.parametrize("text", ["x +", "import os", "x = 1", "exp(x", "1 +* 2"])
def test_syntax_errors(text):
    with pytest.raises(InputError, match="does not parse"):
        compile_expression(text, 2)


@pytest.mark.parametrize("text", ["", "   ", None, 3])
def test_empty_or_non_string(text):
    with pytest.raises(InputError, match="non-empty string"):
        compile_expression(text, 2)
