"""The safe expression compiler."""

import inspect
import re
import warnings

import numpy as np
import pytest

from mkgrid.density import as_density
from mkgrid.errors import InputError
from mkgrid.expression import FUNCTIONS, MAX_LENGTH, compile_expression
from mkgrid.grid import Grid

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


# -- hostile input: only InputError, one line, naming the piece --------------------------------------------------


def _message(text, dim=2):
    with pytest.raises(InputError) as info:
        compile_expression(text, dim)
    msg = str(info.value)
    assert "\n" not in msg and len(msg) < 400, msg
    return msg


@pytest.mark.parametrize(
    "text,message",
    [
        ("exp()", r"^density expression 'exp\(\)': function exp takes 1 argument, got 0$"),
        ("1 + 0*sin(x, x)", r"function sin takes 1 argument, got 2 in 'sin\(x, x\)'$"),
        ("sin(x, x, x, x)", r"function sin takes 1 argument, got 4"),
        ("arctan2(x)", r"function arctan2 takes 2 arguments, got 1"),
        ("minimum(x, y, x)", r"function minimum takes 2 arguments, got 3"),
        ("maximum()", r"function maximum takes 2 arguments, got 0"),
        ("where(x > y, x)", r"function where takes 3 arguments, got 2"),
        ("where(x > y, x, y, x)", r"function where takes 3 arguments, got 4"),
        ("exp(x, out=x)", r"keyword arguments in 'exp\(x, out=x\)'"),
        ("minimum(x, y, out=x)", r"keyword arguments in"),
        ("exp(*x)", r"the starred argument in 'exp\(\*x\)'"),
        ("1" + "0" * 400, r"the constant '10000000000000000000…' \(401 characters\) is too large for a float"),
        ("x + 1" + "0" * 5000, r"the constant '10000000000000000000…' \(5001 characters\) is too large for a float"),
        ("0x" + "f" * 9000, r"the constant '0xffffffffffffffffff…' \(9002 characters\) is too large for a float"),
        ("1e400 * x", r"the constant '1e400' is too large for a float"),
        ("x // y", r"the operator '//' in 'x // y' is not allowed"),
        ("not x", r"the operator 'not' in 'not x' is not allowed"),
        ("x is y", r"the operator 'is' in 'x is y' is not allowed"),
        ("~x", r"the operator '~' in '~x' is not allowed"),
        ("x @ y", r"the operator '@'"),
        ("(" * 300 + "x" + ")" * 300, r"does not parse: too many nested parentheses"),
        ("x+" * 4999 + "x", r"^density expression 'x\+x\+.{56}…' is nested too deeply for Python's parser"),
        ("-" * 9000 + "x", r"is nested too deeply for Python's parser"),
        ("(" * 5000 + "x" + ")" * 5000,
         r"^density expression '\({60}…' is 10,001 characters long; the limit is 10,000$"),
        ("x+" * 100000 + "x", r"is 200,001 characters long; the limit is 10,000"),
        ("q" * 500, r"unknown name 'q{60}…' \(variables"),
        ("x\n+\n1", r"^density expression 'x\\n\+\\n1' does not parse"),
        ("x + \x00", r"does not parse: source code string cannot contain null bytes"),
        ("x + '\ud800'", r"does not parse: 'utf-8' codec can't encode"),
    ],
)
def test_hostile_expressions_are_refused_by_message(text, message):
    assert re.search(message, _message(text)), _message(text)


def test_arity_is_checked_before_evaluation():
    # the refused call sits in a branch that evaluation would never reach
    _message("1 if x > -1 else exp()")
    _message("x + 0 * where(x, y)")


def test_wrong_arity_cannot_overwrite_the_coordinates():
    x, y = X.copy(), Y.copy()
    with pytest.raises(InputError, match="function sin takes 1 argument, got 2"):
        compile_expression("1 + 0*sin(x, x)", 2)(x, y)
    assert np.array_equal(x, X) and np.array_equal(y, Y)


def test_dim_is_checked():
    for dim in (1, 4, "2", 2.0, True, None):
        with pytest.raises(InputError, match="dim must be 2 or 3"):
            compile_expression("x", dim)
    assert compile_expression("x + z", np.int64(3))(X, Y, Z) == pytest.approx(X + Z)


def test_the_compiled_function_raises_only_input_error():
    fn = compile_expression("x + y", 2)
    with pytest.raises(InputError, match=r"'x \+ y': expected 2 coordinate arrays \(x, y\), got 3"):
        fn(X, Y, Z)
    with pytest.raises(InputError, match=r"'x \+ y': evaluation failed \(ValueError: operands could not be broadcast"):
        fn(np.zeros(3), np.zeros(4))
    with pytest.raises(InputError, match=r"evaluation failed \(ValueError"):
        fn(np.array(["a"]), Y)


# -- NumPy semantics ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text,expected",
    [
        ("9**9**9", np.inf), ("0/0", np.nan), ("1/0 + x", np.inf), ("-1/0", -np.inf), ("0 % 0", np.nan),
        ("x % 0", np.nan), ("log(0*x)", -np.inf), ("sqrt(-1 - x)", np.nan), ("exp(1000)", np.inf),
        ("10.0**400 + y", np.inf), ("(-8)**(1/3)", np.nan), ("1e308 * 10", np.inf), ("2**-2000", 0.0),
        ("0/0 > 0", 0.0),
    ],
)
def test_numpy_semantics_quietly(text, expected):
    fn = compile_expression(text, 2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = np.broadcast_to(fn(X, Y), X.shape)
    assert got.dtype == np.float64
    assert np.array_equal(got, np.full(X.shape, expected), equal_nan=True)


def test_tiny_constants_are_kept():
    assert float(compile_expression("1e-320", 2)(X, Y)) == 1e-320
    assert float(compile_expression("1e-400", 2)(X, Y)) == 0.0


def test_non_finite_values_are_reported_by_density_validation():
    with pytest.raises(InputError, match="not finite"):
        as_density("0/0 + x", 2).validate_on(Grid(4, 2).points)
    with pytest.raises(InputError, match="not finite"):
        as_density("9**9**9", 2).validate_on(Grid(4, 2).points)


# -- the wrapped functions ---------------------------------------------------------------------------------------


def _sample_arguments(arity):
    a = np.linspace(-0.9, 0.9, 7)
    b = np.linspace(0.1, 2.0, 7)[::-1]
    return [a > 0, a, b] if arity == 3 else [a, b][:arity]


@pytest.mark.parametrize("name", sorted(FUNCTIONS))
def test_wrapped_functions_match_numpy(name):
    function = FUNCTIONS[name]
    args = _sample_arguments(function.arity)
    assert len(inspect.signature(function).parameters) == function.arity
    with np.errstate(all="ignore"):
        assert np.array_equal(function(*args), getattr(np, name)(*args), equal_nan=True)
        text = f"{name}({', '.join(['x > 0', 'x', 'y'] if function.arity == 3 else ['x', 'y'][:function.arity])})"
        got = compile_expression(text, 2)(*_sample_arguments(2))
        assert np.array_equal(got, getattr(np, name)(*args), equal_nan=True)
    with pytest.raises(TypeError):
        function(*args, out=np.empty(7))
    with pytest.raises(TypeError):
        function(*args, np.empty(7))


def test_documented_arities():
    assert {name: f.arity for name, f in FUNCTIONS.items() if f.arity != 1} == {
        "arctan2": 2, "minimum": 2, "maximum": 2, "where": 3}


# -- inputs are never modified -----------------------------------------------------------------------------------


def _read_only(*arrays):
    out = [a.copy() for a in arrays]
    for a in out:
        a.setflags(write=False)
    return out


@pytest.mark.parametrize("text,reference", CASES + [("x", lambda x, y: x), ("+y", lambda x, y: y)])
def test_read_only_inputs_are_left_unchanged(text, reference):
    x, y = _read_only(X, Y)
    got = compile_expression(text, 2)(x, y)
    assert np.array_equal(x, X) and np.array_equal(y, Y)
    assert np.allclose(got, np.broadcast_to(reference(X, Y), X.shape), rtol=1e-14, atol=1e-14)
    assert not np.shares_memory(got, x) and not np.shares_memory(got, y)
    got[...] = -1.0  # the result is the caller's to change
    assert np.array_equal(x, X) and np.array_equal(y, Y)


def test_read_only_inputs_in_three_dimensions():
    x, y, z = _read_only(X[:, None, None], Y[None, :5, None], Z[None, None, :3])
    got = compile_expression("where(x > y, x, z) + minimum(y, z) - arctan2(x, z)", 3)(x, y, z)
    assert got.shape == (50, 5, 3)
    assert np.array_equal(x, X[:, None, None]) and np.array_equal(z, Z[None, None, :3])


# -- deep and long expressions -----------------------------------------------------------------------------------


@pytest.mark.parametrize("terms", [400, 2000])
def test_long_sums_work(terms):
    fn = compile_expression("+".join(f"{k % 7}*x" for k in range(terms)), 2)  # 8,000 characters
    assert np.allclose(fn(X, Y), sum(k % 7 for k in range(terms)) * X)


def test_deep_nesting_within_the_parser_limits_works():
    fn = compile_expression("(" * 150 + "x" + ")" * 150 + " + " + "-" * 1000 + "y", 2)
    assert np.allclose(fn(X, Y), X + Y)
    fn = compile_expression("minimum(" * 100 + "x" + ", y)" * 100, 2)
    assert np.allclose(fn(X, Y), np.minimum(X, Y))
    fn = compile_expression(" <= ".join(["x"] * 500), 2)
    assert np.array_equal(fn(X, Y), np.ones_like(X))


def test_expression_of_the_maximum_length_is_accepted():
    text = "+".join(["x"] * 2500) + "+" + "1" * (MAX_LENGTH - 5000)
    assert len(text) == MAX_LENGTH
    with pytest.raises(InputError, match="is too large for a float"):  # 5000 ones: too big, but not too long
        compile_expression(text, 2)
    text = "+".join(["x"] * 2500) + "+" + " " * (MAX_LENGTH - 5001) + "1"
    assert np.allclose(compile_expression(text, 2)(X, Y), 2500 * X + 1)
