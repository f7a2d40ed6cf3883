"""Write README's Performance section from the last full run (benchmarks/results.json).

    python benchmarks/readme_table.py

The section between ``## Performance`` and the next ``## `` heading is replaced: the run's date,
machine and commit, then every row that has a target and every xhat reference row, then the
memory of the long record. Nothing in it is typed by hand.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _time(seconds: float | None, unit: str) -> str:
    if seconds is None:
        return ""
    for scale, name in ((1.0, "s"), (1e-3, "ms"), (1e-6, "us"), (1e-9, "ns")):
        if seconds >= scale:
            return f"{seconds / scale:.3g} {name} /{unit}"
    return f"{seconds / 1e-9:.3g} ns /{unit}"


def _ratio(r: float | None) -> str:
    return "" if r is None else f"{r:,.3g}x" if r < 1000 else f"{r:,.0f}x"


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|")


def section(results: dict) -> str:
    m = results["machine"]
    git = results["git"]
    dirty = ", clean src/" if not git.get("src_dirty") else ", src/ modified"
    head = (f"Measured by `make bench` (date: {results['date']}; {m['cpu']}, {m['cores']} cores "
            f"({m['usable_cores']} usable), {m['platform']}; xhat commit {git['commit']}{dirty}), "
            "medians of repeated runs, every tool in the same process run unless the row says "
            "otherwise; `x xhat` is the tool's time over xhat's for the same case (higher is "
            "slower than xhat). Rows against serial peers run xhat on one thread; dynamax and the "
            "all-cores case use every core. The full table, with the numerical agreement of "
            "every peer, is in `benchmarks/RESULTS.md`. This machine is shared and its speed "
            "varies by about 1.5x between runs.")
    lines = ["## Performance", "", head, "", "| case | tool | time | x xhat | target | |",
             "|---|---|---|---|---|---|"]
    for r in results["rows"]:
        reference = r.get("ratio") == 1.0 and r["tool"].startswith("xhat")
        if not (r.get("target") or reference):
            continue
        verdict = {True: "PASS", False: "FAIL", None: ""}[r.get("passed")]
        if r.get("status") not in (None, "ok"):
            verdict = r["status"]
        lines.append("| " + " | ".join(_cell(c) for c in (
            r["case"], r["tool"], _time(r.get("per_unit"), r.get("unit", "call")),
            _ratio(r.get("ratio")), r.get("target", ""), verdict)) + " |")
    summary = results.get("summary", {})
    lines += ["", f"{len(summary.get('pass', []))} targets pass and "
              f"{len(summary.get('fail', []))} fail in this run (listed at the end of "
              "`benchmarks/RESULTS.md`; a ratio against a peer moves with both tools' times "
              "between runs). Issue 10's open rows are analysed in `issues show 10`."]
    for r in results["rows"]:
        extra = r.get("extra") or {}
        if r["case"].startswith("long record") and extra.get("store") == "means":
            gb = 1e9
            lines += ["", (f"Memory of the long record (N = {extra['N']:.0e} scalar samples, "
                           f"`store=\"means\"`): peak resident size {extra['peak'] / gb:.2f} GB "
                           f"for {extra['output_bytes'] / gb:.2f} GB of outputs and "
                           f"{extra['input_bytes'] / gb:.2f} GB of inputs ({r['note']}).")]
    return "\n".join(lines) + "\n"


def main() -> int:
    results = json.loads((ROOT / "benchmarks" / "results.json").read_text())
    if results.get("quick"):
        print("readme_table: results.json is from a --quick run; run `make bench` first",
              file=sys.stderr)
        return 1
    readme = ROOT / "README.md"
    text = readme.read_text()
    start = text.index("## Performance")
    end = text.index("\n## ", start + 1) + 1
    readme.write_text(text[:start] + section(results) + "\n" + text[end:])
    return 0


if __name__ == "__main__":
    sys.exit(main())
