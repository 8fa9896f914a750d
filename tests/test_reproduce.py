"""Tests of mkgrid.reproduce: the transcribed Tables 4.1-4.6 and the comparison rows.

The published numbers are checked against ``tests/data/thesis_tables.txt``, the
tables' lines copied verbatim from the thesis text and parsed here, not against
a second transcription.
"""

import json
import re
from pathlib import Path
from types import SimpleNamespace

import pytest

import mkgrid
from mkgrid import reproduce as rp

TABLES_FILE = Path(__file__).parent / "data" / "thesis_tables.txt"
_CAPTION = re.compile(r"^Table 4\.(\d): Example (\d) \((.*)\)\.$")
_LAMBDA = re.compile(r"\\lambda(?:_\{(\w+)\})?\s*=\s*([0-9.]+)(?:\^\{?(-?\d+)\}?)?")
_CELLS = re.compile(r"^\$(\d+)((?: \\times \d+)+)\$$")
_SCI = re.compile(r"^\$([0-9.]+) \\times 10\^\{?(-?\d+)\}?\$$")


def _number(text):
    """A table cell: a plain decimal or LaTeX ``$m \\times 10^{e}$``; returns (value, mantissa, exponent)."""
    m = _SCI.match(text)
    if m:
        return float(f"{m.group(1)}e{m.group(2)}"), m.group(1), int(m.group(2))
    return float(text), text, 0


def parse_thesis_tables(path=TABLES_FILE):
    """{table: {"example", "lambda": {...}, "rows": {N: {"dim", "cells": [raw strings], "values": (...)}}}}."""
    tables, current = {}, None
    for line in path.read_text(encoding="utf-8").splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        cap = _CAPTION.match(line)
        if cap:
            lam = {}
            for name, base, power in _LAMBDA.findall(cap.group(3)):  # "10^3", "0.1", "100"
                lam["lam" + (f"_{name}" if name else "")] = float(base) ** int(power) if power else float(base)
            current = tables[int(cap.group(1))] = {"example": int(cap.group(2)), "lambda": lam, "rows": {}}
            continue
        cells = line.split("\t")
        assert len(cells) == 6, line
        if cells[0] == "Number of cells":
            current["header"] = cells
            continue
        size = _CELLS.match(cells[0])
        assert size, line
        n = int(size.group(1))
        dims = [int(x) for x in re.findall(r"\d+", size.group(2))]
        assert dims == [n] * len(dims), line
        err, cpu = _number(cells[1]), _number(cells[3])
        current["rows"][n] = {
            "dim": 1 + len(dims), "cells": cells, "error": err, "cpu": cpu,
            "values": (err[0], float(cells[2]), cpu[0], int(cells[4]), int(cells[5])),
        }
    return tables


PUBLISHED = parse_thesis_tables()


def test_parser_reads_all_six_tables():
    # the parser itself: six tables of four rows, as in the thesis
    assert sorted(PUBLISHED) == [1, 2, 3, 4, 5, 6]
    for k, t in PUBLISHED.items():
        assert t["example"] == k
        assert sorted(t["rows"]) == [10, 20, 40, 80]
        assert {r["dim"] for r in t["rows"].values()} == {2 if k <= 3 else 3}
        assert t["header"][0] == "Number of cells" and t["header"][-1] == "Function evaluations"
        assert set(t["lambda"]) == {"lam", "lam_amp", "lam_damp", "lam_max", "lam_min"}


@pytest.mark.parametrize("table", [1, 2, 3, 4, 5, 6])
def test_tables_transcribed(table):
    """src/mkgrid/reproduce.py's transcription equals the thesis's lines, row by row and column by column."""
    pub = PUBLISHED[table]["rows"]
    ours = rp.THESIS_TABLES[table]
    assert sorted(ours) == sorted(pub)
    for n, row in pub.items():
        assert ours[n] == row["values"], (table, n)
        assert [type(x) for x in ours[n]][3:] == [int, int]
    assert rp.TABLE_NUMBERS[table] == f"4.{table}"
    # the published data's own properties: the error falls with N, function evaluations >= iterations
    errs = [pub[n]["values"][0] for n in (10, 20, 40, 80)]
    assert errs == sorted(errs, reverse=True)
    assert all(r["values"][4] >= r["values"][3] for r in pub.values())


@pytest.mark.parametrize("table", [1, 2, 3, 4, 5, 6])
def test_thesis_options_follow_the_captions(table):
    """The lambda parameters that ``method="thesis"`` uses are those of the table's caption."""
    t = PUBLISHED[table]
    assert mkgrid.example(t["example"]).thesis_options == t["lambda"]
    assert mkgrid.example(t["example"]).dim == t["rows"][10]["dim"]


def test_error_digits_follow_the_thesis():
    """The Markdown prints the thesis's Error with as many digits as the thesis does."""
    for table, t in PUBLISHED.items():
        digits = {len(r["error"][1].split(".")[1]) for r in t["rows"].values()}
        assert digits == {rp._ERROR_DIGITS[table]}


def _fake_solve(calls):
    def fake(example, *, n, method, **options):
        calls.append(dict(example=example, n=n, method=method, **options))
        diag = SimpleNamespace(error=1.0 / n, displacement_root=0.05)
        return SimpleNamespace(n=n, converged=True, status="converged", diagnostics=diag,
                               timings={"wall_time": 0.5}, iterations=7, function_evaluations=9)
    return fake


def test_default_n_values_and_thesis_options(monkeypatch):
    calls = []
    monkeypatch.setattr(rp, "solve", _fake_solve(calls))
    rows = rp.reproduce(2)
    assert [c["n"] for c in calls] == [10, 20, 40, 80]
    assert calls[0] == {"example": 2, "n": 10, "method": "newton"}
    calls.clear()
    rp.reproduce(5, method="thesis", tol=1e-7)
    assert [c["n"] for c in calls] == [10, 20, 40]  # 3-D: no 80 unless asked
    assert calls[0] == dict(example=5, n=10, method="thesis", tol=1e-7, **PUBLISHED[5]["lambda"])
    calls.clear()
    rp.reproduce(6, n_values=(80,), method="thesis", lam_min=100.0)
    assert calls[0]["n"] == 80 and calls[0]["lam_min"] == 100.0
    published = PUBLISHED[2]["rows"][20]["values"]
    assert rows[1]["n"] == 20
    assert [rows[1]["thesis_" + k] for k in rp._FIELDS] == list(published)
    assert rows[1]["error"] == 1 / 20 and rows[1]["table"] == "4.2"
    # fake results: ours are the fake's numbers, for every row
    assert all(r["iterations"] == 7 and r["function_evaluations"] == 9 and r["cpu_time_s"] == 0.5 for r in rows)


def _sci(mantissa, exponent):
    """``m x 10^e`` printed as Python's ``e`` format does (``1.372e-01``)."""
    return f"{mantissa}e{exponent:+03d}"


def test_markdown_and_json(monkeypatch):
    monkeypatch.setattr(rp, "solve", _fake_solve([]))
    rows = rp.reproduce(5, n_values=(8, 40))
    md = rp.to_markdown(rows)
    lines = md.splitlines()
    assert lines[0].startswith("Example 5 (thesis Table 4.5)")
    assert lines[1] == ""
    assert "∛d (thesis)" in lines[2]
    assert len(lines) == 6 and md.endswith("\n")
    # N = 8 is not in the thesis: dashes in every thesis column
    assert lines[4] == "| 8 x 8 x 8 | – | 1.250e-01 | – | 0.0500 | – | 0.5 | – | 7 | – | 9 | yes |"
    # N = 40: the thesis's cells as printed there (Error to its digits, sqrt[3]{d}, integer counts;
    # the CPU time 6.5522 x 10^3 s to four significant digits)
    pub = PUBLISHED[5]["rows"][40]
    _, mant, exp = pub["error"]
    cpu = f"{pub['cpu'][0]:.4g}"
    assert cpu == "6552"
    expected = (f"| 40 x 40 x 40 | {_sci(mant, exp)} | 2.500e-02 | {pub['cells'][2]} | 0.0500 | {cpu} | 0.5 | "
                f"{pub['cells'][4]} | 7 | {pub['cells'][5]} | 9 | yes |")
    assert lines[5] == expected
    back = json.loads(rp.to_json(rows))
    assert back == rows
    assert rp.to_markdown([]) == ""


def test_real_row_example_1():
    (row,) = rp.reproduce(1, n_values=(10,))
    ref = mkgrid.solve(1, n=10)
    assert row["converged"] and row["iterations"] == ref.iterations
    assert row["error"] == pytest.approx(ref.diagnostics.error, rel=1e-9)
    published = PUBLISHED[1]["rows"][10]["values"]
    assert row["thesis_error"] == published[0] and row["thesis_displacement_root"] == published[1]
    assert row["thesis_iterations"] == published[3]


def test_unknown_example():
    with pytest.raises(mkgrid.InputError, match="unknown example 7"):
        rp.reproduce(7)
