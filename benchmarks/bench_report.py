"""Machine information and the results table (Markdown and JSON)."""

from __future__ import annotations

import json
import os
import platform
import sys
from pathlib import Path
from typing import Any

from bench_common import Row, sci, version_of


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def git_state(root: Path) -> dict[str, Any]:
    """Commit of the working tree benchmarked and whether src/ had uncommitted changes."""
    import subprocess

    def git(*args: str) -> str:
        out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True,
                             check=False)
        return out.stdout

    dirty = [line[3:] for line in git("status", "--porcelain", "--", "src").splitlines()
             if len(line) > 3]
    commit = git("rev-parse", "--short", "HEAD").strip() or "unknown"
    return {"commit": commit, "src_dirty": dirty}


def cpu_times() -> list[int]:
    """The aggregate ``cpu`` line of /proc/stat (user nice system idle iowait irq softirq
    steal ...), or [] where there is none."""
    try:
        with open("/proc/stat") as fh:
            return [int(v) for v in fh.readline().split()[1:]]
    except (OSError, ValueError):
        return []


def busy_and_steal(before: list[int], after: list[int]) -> tuple[float, float]:
    """Share of all CPUs busy, and share stolen by the hypervisor, between two samples."""
    if not before or not after:
        return float("nan"), float("nan")
    d = [b - a for a, b in zip(before, after, strict=False)]
    total = sum(d[:8]) or 1
    idle = d[3] + d[4]
    return 1.0 - idle / total, (d[7] if len(d) > 7 else 0) / total


def speed_probe() -> float:
    """Seconds for a fixed pure-Python loop: run at the start and the end of the suite, it
    shows whether the machine's speed changed (another process on a sibling vCPU)."""
    import time

    t0 = time.perf_counter()
    acc = 0
    for i in range(2_000_000):
        acc += i & 7
    return time.perf_counter() - t0


def machine_info(compiler: str) -> dict[str, Any]:
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "usable_cores": usable,
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "numpy": version_of("numpy"),
        "numba": version_of("numba"),
        "scipy": version_of("scipy"),
        "xhat": version_of("xhat"),
        "cvxpy": version_of("cvxpy"),
        "osqp": version_of("osqp"),
        "clarabel": version_of("clarabel"),
        "daqp": version_of("daqp"),
        "filterpy": version_of("filterpy"),
        "pykalman": version_of("pykalman"),
        "control": version_of("control"),
        "c_compiler": compiler,
        "NUMBA_NUM_THREADS": os.environ.get("NUMBA_NUM_THREADS", ""),
    }


def fmt_time(seconds: float | None) -> str:
    if seconds is None:
        return ""
    s = abs(seconds)
    if s >= 1.0:
        return f"{seconds:.3g} s"
    if s >= 1e-3:
        return f"{seconds * 1e3:.3g} ms"
    if s >= 1e-6:
        return f"{seconds * 1e6:.3g} us"
    return f"{seconds * 1e9:.3g} ns"


def fmt_ratio(r: float | None) -> str:
    if r is None:
        return ""
    if r >= 100:
        return f"{r:,.0f}x"
    return f"{r:.3g}x"


def fmt_pass(row: Row) -> str:
    if row.status == "unavailable":
        return "unavailable"
    if row.status == "cannot":
        return "cannot do case"
    if row.status == "error":
        return "ERROR"
    if row.passed is None:
        return ""
    return "PASS" if row.passed else "FAIL"


def fmt_n(n: int | None) -> str:
    if n is None:
        return ""
    return sci(n)


COLUMNS = ("case", "tool", "N", "time/call", "time/unit", "x xhat", "target", "pass",
           "max diff", "note")


def table_rows(rows: list[Row]) -> list[list[str]]:
    out = []
    for r in rows:
        per = fmt_time(r.per_unit) + (f" /{r.unit}" if r.per_unit is not None else "")
        diff = "" if r.max_diff is None else f"{r.max_diff:.1e}"
        if diff and r.diff_what:
            diff += f" ({r.diff_what})"
        out.append([r.case, r.tool, fmt_n(r.n), fmt_time(r.seconds), per, fmt_ratio(r.ratio),
                     r.target, fmt_pass(r), diff, r.note])
    return out


def markdown_table(rows: list[Row]) -> str:
    def esc(s: str) -> str:
        return s.replace("|", "\\|")

    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(esc(c) for c in cells) + " |" for cells in table_rows(rows)]
    return "\n".join(lines)


def summary(rows: list[Row]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {"pass": [], "fail": [], "unavailable": [], "error": []}
    for r in rows:
        label = f"{r.case} / {r.tool}: {r.target}".rstrip(": ")
        if r.status == "unavailable":
            out["unavailable"].append(label)
        elif r.status == "error":
            out["error"].append(label + f" ({r.note})")
        elif r.passed is True:
            out["pass"].append(label)
        elif r.passed is False:
            out["fail"].append(label)
    return out


def render_markdown(meta: dict[str, Any], rows: list[Row]) -> str:
    m = meta["machine"]
    s = summary(rows)
    head = [
        "# xhat benchmarks",
        "",
        f"- date: {meta['date']}",
        f"- command: `{meta['command']}`" + (" (quick mode)" if meta["quick"] else ""),
        f"- machine: {m['cpu']}, {m['cores']} cores ({m['usable_cores']} usable), "
        f"{m['platform']}",
        f"- python {m['python']}, numpy {m['numpy']}, numba {m['numba']}, scipy {m['scipy']}, "
        f"cvxpy {m['cvxpy']}, osqp {m['osqp']}, clarabel {m['clarabel']}, daqp {m['daqp']}, "
        f"filterpy {m['filterpy']}, pykalman {m['pykalman']}, control {m['control']}; "
        f"C: {m['c_compiler']}",
        f"- xhat tree: commit {meta['git']['commit']}"
        + (f", with uncommitted changes in {', '.join(meta['git']['src_dirty'])}"
           if meta["git"]["src_dirty"] else ", clean src/"),
        f"- wall time of the whole run: {meta['wall_seconds']:.1f} s; load average (1 min) "
        f"{meta['load_start'][0]:.2f} at start, {meta['load_end'][0]:.2f} at end; all CPUs "
        f"{100 * meta['cpu_busy']:.0f} % busy over the run (this suite keeps one busy), "
        f"{100 * meta['cpu_steal']:.1f} % stolen; speed probe (fixed Python loop) "
        f"{meta['probe_start'] * 1e3:.0f} ms at start, {meta['probe_end'] * 1e3:.0f} ms at end",
        "",
        "Times are medians of repeated runs. `x xhat` is this tool's time per unit divided by "
        "the case's xhat reference (the first xhat row of the case), so a peer at 1000x is "
        "1000 times slower than xhat and a C loop at 0.5x is twice as fast. Peers marked "
        "with a smaller N ran on a prefix of the same record and are compared per step. "
        "Differences are relative (max |a - b| / max |b|) unless marked abs.",
        "",
        markdown_table(rows),
        "",
        f"Targets: {len(s['pass'])} pass, {len(s['fail'])} fail, "
        f"{len(s['unavailable'])} unavailable, {len(s['error'])} errors.",
        "",
    ]
    for key in ("fail", "unavailable", "error"):
        if s[key]:
            head.append(f"{key.capitalize()}:")
            head += [f"- {item}" for item in s[key]]
            head.append("")
    return "\n".join(head)


def write_outputs(meta: dict[str, Any], rows: list[Row], out_dir: Path,
                  committed_dir: Path | None) -> list[Path]:
    md = render_markdown(meta, rows)
    payload = dict(meta, rows=[r.as_dict() for r in rows], summary=summary(rows))
    text = json.dumps(payload, indent=1, default=str) + "\n"
    written = []
    out_dir.mkdir(parents=True, exist_ok=True)
    targets = [(out_dir / "results.md", md), (out_dir / "results.json", text)]
    if committed_dir is not None:
        targets += [(committed_dir / "RESULTS.md", md), (committed_dir / "results.json", text)]
    for path, content in targets:
        path.write_text(content)
        written.append(path)
    return written
