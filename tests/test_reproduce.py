"""Tests of mkgrid.reproduce: the transcribed Tables 4.1-4.6 and the comparison rows."""

import json
from types import SimpleNamespace

import pytest

import mkgrid
from mkgrid import reproduce as rp


def test_tables_transcribed():
    t = rp.THESIS_TABLES
    assert sorted(t) == [1, 2, 3, 4, 5, 6]
    assert all(sorted(rows) == [10, 20, 40, 80] for rows in t.values())
    assert t[1][80] == (6.60e-3, 0.0594, 123.9, 28, 33)
    assert t[2][10] == (9.22e-2, 0.0020, 3.6, 14, 18)
    assert t[3][20] == (3.24e-2, 0.0559, 10.11, 20, 26)
    assert t[4][80] == (3.80e-2, 0.1117, 2.7821e5, 42, 46)
    assert t[5][20] == (2.476e-1, 0.0123, 9.5838e2, 34, 37)
    assert t[6][40] == (9.550e-2, 0.1312, 5.0173e3, 24, 29)
    for rows in t.values():  # error falls with N; function evaluations >= iterations
        errs = [rows[n][0] for n in (10, 20, 40, 80)]
        assert errs == sorted(errs, reverse=True)
        assert all(r[4] >= r[3] for r in rows.values())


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
    assert calls[0] == dict(example=5, n=10, method="thesis", tol=1e-7, **mkgrid.example(5).thesis_options)
    calls.clear()
    rp.reproduce(6, n_values=(80,), method="thesis", lam_min=100.0)
    assert calls[0]["n"] == 80 and calls[0]["lam_min"] == 100.0
    assert rows[1]["n"] == 20 and rows[1]["thesis_function_evaluations"] == 19
    assert rows[1]["error"] == 1 / 20 and rows[1]["table"] == "4.2"


def test_markdown_and_json(monkeypatch):
    monkeypatch.setattr(rp, "solve", _fake_solve([]))
    rows = rp.reproduce(5, n_values=(8, 40))
    md = rp.to_markdown(rows)
    lines = md.splitlines()
    assert lines[0].startswith("Example 5 (thesis Table 4.5)")
    assert "∛d (thesis)" in lines[2]
    assert lines[4] == "| 8 x 8 x 8 | – | 1.250e-01 | – | 0.0500 | – | 0.5 | – | 7 | – | 9 | yes |"
    assert lines[5] == "| 40 x 40 x 40 | 1.372e-01 | 2.500e-02 | 0.0126 | 0.0500 | 6552 | 0.5 | 32 | 7 | 36 | 9 | yes |"
    back = json.loads(rp.to_json(rows))
    assert back == rows
    assert rp.to_markdown([]) == ""


def test_real_row_example_1():
    (row,) = rp.reproduce(1, n_values=(10,))
    ref = mkgrid.solve(1, n=10)
    assert row["converged"] and row["iterations"] == ref.iterations
    assert row["error"] == pytest.approx(ref.diagnostics.error, rel=1e-9)
    assert row["thesis_error"] == 1.15e-1 and row["thesis_displacement_root"] == 0.0530


def test_unknown_example():
    with pytest.raises(mkgrid.InputError, match="unknown example 7"):
        rp.reproduce(7)
