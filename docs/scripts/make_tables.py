"""Write the measured Tables 4.1-4.6 into docs/tables.md from benchmarks/results.json.

Run ``make benchmark`` first (it writes the JSON), then ``python docs/scripts/make_tables.py``.
Only the part between the markers of docs/tables.md is replaced.
"""

import json
from pathlib import Path

from mkgrid.reproduce import TABLE_NUMBERS, THESIS_TABLES, to_markdown

ROOT = Path(__file__).resolve().parents[2]
START, END = "<!-- tables:start -->", "<!-- tables:end -->"
FIELDS = ("error", "displacement_root", "cpu_time_s", "iterations", "function_evaluations")


def rows_for(results, example, method):
    out = []
    for row in results["rows"]:
        if row["example"] != example or row["method"] != method or row["n"] not in THESIS_TABLES[example]:
            continue
        r = row["report"]
        item = {"example": example, "table": TABLE_NUMBERS[example], "dim": r["dim"], "n": r["n"],
                "method": method, "converged": r["converged"], "status": r["status"], "error": r["error"],
                "displacement_root": r["displacement"], "cpu_time_s": r["wall_time_s"],
                "iterations": r["iterations"], "function_evaluations": r["function_evaluations"]}
        for name, value in zip(FIELDS, THESIS_TABLES[example][r["n"]]):
            item["thesis_" + name] = value
        out.append(item)
    return sorted(out, key=lambda x: x["n"])


def main():
    results = json.loads((ROOT / "benchmarks" / "results.json").read_text())
    parts = [f"Measured by `{results['command']}` on {results['header']['machine']}, "
             f"{results['header']['date']}.\n"]
    for k in range(1, 7):
        for method in ("newton", "thesis"):
            rows = rows_for(results, k, method)
            if rows:
                parts.append(to_markdown(rows))
    doc = ROOT / "docs" / "tables.md"
    text = doc.read_text()
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    doc.write_text(head + START + "\n\n" + "\n".join(parts) + "\n" + END + tail)


if __name__ == "__main__":
    main()
