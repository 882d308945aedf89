"""CLI `solve` time on the issue-15 stand-ins (tank, 90° perspex rig, parallel cameras under one shared surface)
against a plain scipy least_squares of the same model (the test's independent model: 2-point finite
differences, linear loss, started at the CLI's nominal housing and the true poses — it has no initialization of
its own). One run; wall and CPU (children's user+sys for the CLI, the process's for least_squares).

    PYTHONPATH=. .venv/bin/python benchmarks/bench_refractive_solve.py
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "tests" / "cal" / "calibration"), str(ROOT / "tests")]

import test_refractive_standins as T  # noqa: E402

from bubblebox_cal.calibration.adjustment import View  # noqa: E402
from bubblebox_cal.calibration.correspondences import correspondences_document  # noqa: E402
from bubblebox_cal.geometry import poses  # noqa: E402
from bubblebox_cal.geometry.camera import Camera  # noqa: E402
from bubblebox_cal.geometry.housings.flat import FlatPort  # noqa: E402


def _cli(cams, views, args):
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "c.json").write_text(json.dumps(correspondences_document(cams, views)))
        t0, c0 = time.perf_counter(), os.times()
        r = subprocess.run([sys.executable, "-m", "bubblebox_cal", "solve", f"{d}/c.json", "--out", f"{d}/o",
                            "--no-plots", "--json", "--loss", "linear", *args], capture_output=True, text=True)
        c1 = os.times()
        assert r.returncode == 0, r.stderr
        return time.perf_counter() - t0, (c1.children_user + c1.children_system) - (c0.children_user + c0.children_system)


def _plain(fn, *a):
    t0, c0 = time.perf_counter(), time.process_time()
    fn(*a)
    return time.perf_counter() - t0, time.process_time() - c0


def main():
    rows = []
    X, px, Tt = T.tank_scene.__wrapped__()
    views = [View("cam0", 0, X, px)]
    rt = poses.rt_from_matrix(Tt)
    cli = _cli({"cam0": Camera(T.TANK_LENS, T._tank(T.WATER))}, views,
               ["--estimate", "housing,housing[cam0].thickness_1", "--fix", "housing[cam0].distance"])
    plain = _plain(T._tank_independent, X, px, np.r_[T.WATER, 0, 0, rt[0], rt[1]])
    rows.append(("tank (1 image, 144 points, 9 parameters)", cli, plain))
    rig, Tt, plate, views = T.rig90_scene.__wrapped__()
    cli = _cli({k: Camera(T.RIG_LENS, T._wall(T.WALL_D)) for k in rig}, views, ["--estimate", "housing,pose"])
    x0 = np.r_[0, 0, T.WALL_D, 0, 0, T.WALL_D, poses.rt_from_matrix(rig["cam1"])[0], rig["cam1"][:3, 3],
               poses.rt_from_matrix(Tt)[0], Tt[:3, 3]]
    plain = _plain(T._rig90_independent, plate, views, x0)
    rows.append(("90° perspex rig (2 views, 242 points, 18 parameters)", cli, plain))
    rig, targets, board, views = T.parallel_scene.__wrapped__()
    start = {k: Camera(T.PAR_LENS, FlatPort([0, 0, 1], 0.25, [], 1.333)) for k in T.PAR}
    cli = _cli(start, views, ["--estimate", "housing,pose", "--tie", ",".join(T.PAR)])
    x0 = np.r_[0.0, 0.0, 0.25, poses.rt_from_matrix(rig["cam1"])[0], rig["cam1"][:3, 3],
               poses.rt_from_matrix(rig["cam2"])[0], rig["cam2"][:3, 3],
               *[np.r_[poses.rt_from_matrix(targets[f])[0], targets[f][:3, 3]] for f in sorted(targets)]]
    plain = _plain(T._parallel_independent, board, views, x0)
    rows.append((f"3 parallel cameras, shared surface ({len(views)} views, 39 parameters)", cli, plain))
    print("| scene | CLI solve wall / CPU s | plain least_squares wall / CPU s | ratio CLI / plain (wall, CPU) |")
    print("|---|---|---|---|")
    for name, (cw, cc), (pw, pc) in rows:
        print(f"| {name} | {cw:.2f} / {cc:.2f} | {pw:.2f} / {pc:.2f} | {cw / pw:.2f}, {cc / pc:.2f} |")


if __name__ == "__main__":
    main()
