"""Reproduce the thesis's Tables 4.1-4.6: our results beside the published ones.

The published numbers are transcribed from Gu (2017), Chapter 4.  The
thesis's CPU times are its own machine's (MATLAB); ours are the wall time of
:func:`mkgrid.solve` (mass normalisation excluded).  With ``method="newton"``
(the default) the iteration counts are Newton steps, not the regularised
iterations of Algorithm 1; ``method="thesis"`` runs Algorithm 1 with the
table's :math:`\\lambda` parameters, and ``stopping="thesis"`` with the
reading of its norm and tolerance that comes closest to the tables
(``docs/method.md``, "Algorithm 1 as the thesis ran it").
"""

from __future__ import annotations

import json
import logging
import math

from .examples import example as get_example
from .io import json_safe
from .solvers import solve

__all__ = ["THESIS_TABLES", "TABLE_NUMBERS", "reproduce", "to_markdown", "to_json", "save_history_figure"]

log = logging.getLogger(__name__)

# Columns: N (cells per side), Error (4.5), d^{1/n} (sqrt(d) in 2-D, cbrt(d) in 3-D, (4.1)),
# CPU time (s), Iterations, Function evaluations.
THESIS_TABLES: dict[int, dict[int, tuple[float, float, float, int, int]]] = {
    # Table 4.1: Example 1 (lam = 1e3, lam_amp = 10, lam_damp = 0.1, lam_max = 1e6, lam_min = 100)
    1: {10: (1.15e-1, 0.0530, 5.89, 22, 26),
        20: (4.60e-2, 0.0567, 11.55, 23, 27),
        40: (1.75e-2, 0.0585, 31.97, 25, 29),
        80: (6.60e-3, 0.0594, 123.9, 28, 33)},
    # Table 4.2: Example 2 (lam = 1e3, lam_amp = 10, lam_damp = 0.1, lam_max = 1e6, lam_min = 100)
    2: {10: (9.22e-2, 0.0020, 3.6, 14, 18),
        20: (3.68e-2, 0.0023, 7.37, 15, 19),
        40: (1.38e-2, 0.0023, 20.39, 16, 20),
        80: (5.31e-3, 0.0023, 69.8, 16, 20)},
    # Table 4.3: Example 3 (lam = 1e3, lam_amp = 10, lam_damp = 0.1, lam_max = 1e6, lam_min = 10)
    3: {10: (6.51e-2, 0.0639, 10.07, 23, 28),
        20: (3.24e-2, 0.0559, 10.11, 20, 26),
        40: (1.33e-2, 0.0529, 25.09, 18, 23),
        80: (5.01e-3, 0.0523, 89.42, 18, 23)},
    # Table 4.4: Example 4 (lam = 1e3, lam_amp = 10, lam_damp = 0.1, lam_max = 1e6, lam_min = 100)
    4: {10: (1.99e-1, 0.0997, 1.1808e2, 30, 34),
        20: (1.13e-1, 0.1065, 1.0437e3, 36, 40),
        40: (6.29e-2, 0.1099, 7.5584e3, 38, 42),
        80: (3.80e-2, 0.1117, 2.7821e5, 42, 46)},
    # Table 4.5: Example 5 (lam = 1e3, lam_amp = 10, lam_damp = 0.1, lam_max = 1e6, lam_min = 100)
    5: {10: (3.776e-1, 0.0107, 1.3559e2, 34, 38),
        20: (2.476e-1, 0.0123, 9.5838e2, 34, 37),
        40: (1.372e-1, 0.0126, 6.5522e3, 32, 36),
        80: (7.560e-2, 0.0126, 2.6293e5, 35, 40)},
    # Table 4.6: Example 6 (lam = 1e3, lam_amp = 10, lam_damp = 0.1, lam_max = 1e6, lam_min = 10)
    6: {10: (2.292e-1, 0.1497, 1.0385e2, 24, 30),
        20: (1.672e-1, 0.1364, 6.6468e2, 22, 28),
        40: (9.550e-2, 0.1312, 5.0173e3, 24, 29),
        80: (5.091e-2, 0.1303, 1.7582e5, 23, 28)},
}
TABLE_NUMBERS = {k: f"4.{k}" for k in THESIS_TABLES}
# significant digits after the point in the thesis's Error column (Tables 4.5-4.6 print one more)
_ERROR_DIGITS = {1: 2, 2: 2, 3: 2, 4: 2, 5: 3, 6: 3}
_FIELDS = ("error", "displacement_root", "cpu_time_s", "iterations", "function_evaluations")


def reproduce(example, *, n_values=None, method="newton", histories=None, **options) -> list[dict]:
    """Solve thesis example ``example`` for several ``N`` and pair each result with the thesis's row.

    Parameters
    ----------
    example : int
        Example number 1-6.
    n_values : sequence of int, optional
        Cells per side; default ``(10, 20, 40, 80)`` in 2-D and
        ``(10, 20, 40)`` in 3-D (pass 80 explicitly for the last 3-D row).
    method : str
        Solver method; with ``"thesis"`` the example's :math:`\\lambda`
        parameters (``thesis_options``) are used, overridden by ``options``.
    histories : dict, optional
        If given, filled with ``N -> history`` (the runs' iteration records,
        for :func:`save_history_figure`).
    **options
        Further solver options (``stopping="thesis"`` for Algorithm 1 as the
        thesis ran it).

    Returns
    -------
    list of dict
        One row per ``N`` with keys ``example``, ``table``, ``dim``, ``n``,
        ``method``, ``converged``, ``status``, ``error``,
        ``displacement_root``, ``cpu_time_s``, ``iterations``,
        ``function_evaluations`` and the same five numbers prefixed
        ``thesis_`` (``None`` where the thesis has no row for that ``N``);
        with ``method="thesis"`` also ``stopping``.
    """
    ex = get_example(example)
    if n_values is None:
        n_values = (10, 20, 40, 80) if ex.dim == 2 else (10, 20, 40)
    opts = dict(ex.thesis_options, **options) if method == "thesis" else dict(options)
    table = THESIS_TABLES[ex.number]
    rows = []
    for n in n_values:
        log.info("reproduce: example %d, n=%s, method=%s", ex.number, n, method)
        r = solve(ex.number, n=n, method=method, **opts)
        if histories is not None:
            histories[r.n] = r.history
        row = {
            "example": ex.number, "table": TABLE_NUMBERS[ex.number], "dim": ex.dim, "n": r.n, "method": method,
            "converged": bool(r.converged), "status": r.status,
            "error": r.diagnostics.error, "displacement_root": r.diagnostics.displacement_root,
            "cpu_time_s": r.timings["wall_time"], "iterations": r.iterations,
            "function_evaluations": r.function_evaluations,
        }
        if method == "thesis":
            row["stopping"] = opts.get("stopping", "tight")
        published = table.get(r.n)
        for name, value in zip(_FIELDS, published or (None,) * len(_FIELDS)):
            row["thesis_" + name] = value
        log.info("reproduce: n=%d error=%.3e (thesis %s)", r.n, row["error"], row["thesis_error"])
        rows.append(row)
    return rows


def _fmt(value, spec):
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return format(value, spec)


def to_markdown(rows: list[dict]) -> str:
    """A Markdown table of :func:`reproduce` rows, thesis beside ours for each column.

    Parameters
    ----------
    rows : list of dict
        As returned by :func:`reproduce`.

    Returns
    -------
    str
        A heading line, a blank line and the table (ending in a newline).
    """
    if not rows:
        return ""
    ex, dim = rows[0]["example"], rows[0]["dim"]
    root = "√d" if dim == 2 else "∛d"
    edigits = _ERROR_DIGITS.get(ex, 3)
    stopping = f", stopping {rows[0]['stopping']}" if rows[0].get("stopping") else ""
    head = (f"Example {ex} (thesis Table {rows[0]['table']}), method {rows[0]['method']}{stopping}: "
            "thesis | ours\n\n")
    cols = ["Number of cells", "Error (thesis)", "Error (ours)", f"{root} (thesis)", f"{root} (ours)",
            "CPU time s (thesis)", "wall time s (ours)", "Iterations (thesis)", "Iterations (ours)",
            "Function evaluations (thesis)", "Function evaluations (ours)", "converged"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join("---" for _ in cols) + "|"]
    for r in rows:
        cells = [
            " x ".join([str(r["n"])] * r["dim"]),
            _fmt(r["thesis_error"], f".{edigits}e"), _fmt(r["error"], ".3e"),
            _fmt(r["thesis_displacement_root"], ".4f"), _fmt(r["displacement_root"], ".4f"),
            _fmt(r["thesis_cpu_time_s"], ".4g"), _fmt(r["cpu_time_s"], ".3g"),
            _fmt(r["thesis_iterations"], "d"), _fmt(r["iterations"], "d"),
            _fmt(r["thesis_function_evaluations"], "d"), _fmt(r["function_evaluations"], "d"),
            "yes" if r["converged"] else f"no ({r['status']})",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return head + "\n".join(lines) + "\n"


def to_json(rows: list[dict]) -> str:
    """The :func:`reproduce` rows as a JSON array (indent 2; NaN becomes ``null``).

    Parameters
    ----------
    rows : list of dict
        As returned by :func:`reproduce`.

    Returns
    -------
    str
    """
    return json.dumps(json_safe(rows), indent=2, allow_nan=False) + "\n"


def save_history_figure(example, histories: dict, path, *, method="thesis", stopping=None):
    """Write the convergence histories of a :func:`reproduce` run as one PNG (as Figs 4.4-4.5).

    Parameters
    ----------
    example : int
        The example number (for the title).
    histories : dict
        ``N -> history``, as filled by :func:`reproduce`.
    path : str or path-like
        The PNG file.
    method, stopping : str
        For the title.

    Returns
    -------
    Path
    """
    from .plot import save_convergence_figure

    ex = get_example(example)
    runs = {f"N = {n}": h for n, h in sorted(histories.items())}
    how = f"method {method}" + (f", stopping {stopping}" if stopping else "")
    return save_convergence_figure(runs, path, title=f"Example {ex.number} (thesis Table {TABLE_NUMBERS[ex.number]}), "
                                   f"{how}: convergence (RMS norms)")
