"""`make bench`: run every bench/bench_*.py, print their figures, and keep them in docs/benchmarks.md.

Each benchmark module has a `main() -> int` that prints its figures (and ratios against a baseline
measured in the same run). They run one after the other in their own process, so one that fails or
hangs does not take the others with it.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "benchmarks.md"
MARK_BEGIN = "<!-- bench:{name}:begin -->"
MARK_END = "<!-- bench:{name}:end -->"


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gib = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 1024**3
    return f"{cpu}, {os.cpu_count()} cores, {mem_gib:.0f} GiB, Python {platform.python_version()}"


def update_doc(name: str, text: str) -> None:
    """Replace this benchmark's block in docs/benchmarks.md (or append it)."""
    begin, end = MARK_BEGIN.format(name=name), MARK_END.format(name=name)
    block = f"{begin}\n### {name}\n\n{_dt.date.today().isoformat()} on {machine()}\n\n```\n{text.rstrip()}\n```\n{end}"
    doc = DOC.read_text() if DOC.exists() else "# Benchmarks\n\nFigures from `make bench` and `make bench-accuracy`.\n"
    if begin in doc and end in doc:
        head, rest = doc.split(begin, 1)
        _, tail = rest.split(end, 1)
        doc = head + block + tail
    else:
        doc = doc.rstrip() + "\n\n" + block + "\n"
    DOC.write_text(doc)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("only", nargs="*", help="run only these benchmarks (e.g. recorder trigger)")
    ap.add_argument("--no-doc", action="store_true", help="do not update docs/benchmarks.md")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per benchmark")
    args = ap.parse_args(argv)
    names = sorted(p.stem.removeprefix("bench_") for p in (ROOT / "bench").glob("bench_*.py"))
    if args.only:
        names = [n for n in names if n in args.only]
    failed = 0
    for name in names:
        print(f"=== bench {name}", flush=True)
        t0 = time.monotonic()
        try:
            res = subprocess.run(
                [sys.executable, "-m", f"bench.bench_{name}"], cwd=ROOT, capture_output=True, text=True, timeout=args.timeout
            )
            out, rc = res.stdout, res.returncode
            if rc != 0:
                out += f"\n(exit {rc})\n" + res.stderr[-2000:]
        except subprocess.TimeoutExpired as exc:
            out, rc = (exc.stdout or b"").decode() if isinstance(exc.stdout, bytes) else (exc.stdout or ""), -1
            out += f"\n(timed out after {args.timeout:.0f} s)\n"
        print(out, flush=True)
        print(f"--- {name}: {time.monotonic() - t0:.1f} s, exit {rc}", flush=True)
        failed += rc != 0
        if not args.no_doc:
            update_doc(name, out)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
