"""Run every benchmark script in this folder once, with its default arguments, one after the other.

    .venv/bin/python benchmarks/run_all.py [--only NAME ...] [--list]

Each script prints its own figures (CPU clock beside wall clock); this runner adds each script's total
CPU and wall time and exits 1 if any script failed, naming it. Figures worth keeping go to docs/benchmarks.md.
"""
from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def scripts() -> list[Path]:
    return sorted(p for p in HERE.glob("*.py") if p.name != Path(__file__).name and not p.name.startswith("_"))


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run only these scripts (file name with or without .py)")
    ap.add_argument("--list", action="store_true", help="list the scripts and exit")
    a = ap.parse_args(argv)
    todo = scripts()
    if a.list:
        print("\n".join(p.name for p in todo))
        return 0
    if a.only:
        want = {n if n.endswith(".py") else n + ".py" for n in a.only}
        unknown = want - {p.name for p in todo}
        if unknown:
            print(f"run_all: unknown benchmark(s) {', '.join(sorted(unknown))}; --list shows them", file=sys.stderr)
            return 2
        todo = [p for p in todo if p.name in want]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(HERE.parent), os.environ.get("PYTHONPATH")])))
    failed, rows = [], []
    for p in todo:
        print(f"\n=== {p.name}", flush=True)
        c0, t0 = _children_cpu(), time.perf_counter()
        rc = subprocess.call([sys.executable, str(p)], env=env, cwd=HERE.parent)
        rows.append((p.name, rc, _children_cpu() - c0, time.perf_counter() - t0))
        if rc != 0:
            failed.append(p.name)
    print("\nbenchmark                          rc   CPU s   wall s")
    for n, rc, cpu, wall in rows:
        print(f"{n:34s} {rc:3d} {cpu:7.1f} {wall:8.1f}")
    if failed:
        print(f"run_all: failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except BrokenPipeError:  # `run_all.py --list | head`
        sys.exit(141)
