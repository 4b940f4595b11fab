"""Run every benchmark in benchmarks/ and write benchmarks/RESULTS.md (machine, date, tables).

Usage: ``python -m benchmarks.run_all [--quick] [--only NAME]`` (``make bench``). Each
benchmark is a module ``benchmarks/bench_*.py`` run as its own process (so one benchmark's
threads and caches don't colour the next) and printing its own table; ``--quick`` is passed
through to benchmarks that accept it for smaller sizes.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SEPARATE = {"bench_learning", "bench_scale", "bench_label_audit"}  # run with --only NAME, or make bench-learning / bench-scale


def machine() -> str:
    """One line describing the machine the numbers come from."""
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, "
            f"torch {torch.__version__} ({torch.get_num_threads()} threads)")


def previous_sections(path: Path) -> dict[str, str]:
    """The ``## bench_*`` sections of an existing results file, by benchmark name (kept for those not run)."""
    try:
        text = path.read_text()
    except OSError:
        return {}
    found: dict[str, str] = {}
    # Split at the sections' own headings only: a benchmark's output may print "## " lines too.
    parts = re.split(r"\n## (?=bench_\w+\n)", text)
    for part in parts[1:]:
        name = part.split("\n", 1)[0].strip()
        if name.startswith("bench_"):
            found[name] = "## " + part.rstrip("\n") + "\n"
    return found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="smaller sizes (passed to each benchmark)")
    parser.add_argument("--only", help="run only benchmarks whose name contains this")
    parser.add_argument("--out", default=str(HERE / "RESULTS.md"))
    args = parser.parse_args()
    names = sorted(p.stem for p in HERE.glob("bench_*.py"))
    if args.only:
        names = [n for n in names if args.only in n]
    else:  # hours at full size: its own target (make bench-learning)
        names = [n for n in names if n not in SEPARATE]
    sections = []
    failed = []
    for name in names:
        cmd = [sys.executable, "-m", f"benchmarks.{name}"] + (["--quick"] if args.quick else [])
        print(f"== {' '.join(cmd[1:])}", flush=True)
        start = time.perf_counter()
        env = {**os.environ, "COLUMNS": "120", "NO_COLOR": "1", "TERM": "dumb"}
        proc = subprocess.run(cmd, cwd=HERE.parent, capture_output=True, text=True, env=env)
        seconds = time.perf_counter() - start
        print(proc.stdout, end="")
        if proc.returncode != 0:
            failed.append(name)
            print(proc.stderr[-3000:], file=sys.stderr)
        body = proc.stdout.strip() or "(no output)"
        status = "ok" if proc.returncode == 0 else f"FAILED (exit {proc.returncode})"
        command = f"python -m benchmarks.{name}{' --quick' if args.quick else ''}"
        sections.append(f"## {name}\n\n`{command}` — {status}, {seconds:.0f} s\n\n```\n{body}\n```\n")
    header = (
        "# Benchmark results\n\n"
        f"- date: {dt.datetime.now(dt.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}\n"
        f"- machine: {machine()}\n"
        f"- command: `python -m benchmarks.run_all{' --quick' if args.quick else ''}` (`make bench`)\n\n"
        "Ratios are measured against a reference in the same run; absolute numbers drift run to run.\n\n"
    )
    ran = set(names)
    kept = [body for name, body in previous_sections(Path(args.out)).items() if name not in ran]
    Path(args.out).write_text(header + "\n".join(sections + kept))
    print(f"wrote {args.out}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
