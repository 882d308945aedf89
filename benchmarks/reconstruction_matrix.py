"""The reconstruction test matrix (issue 20): bubble appearance x plume density x frame rate, each cell rendered
by the simulator (tests/recon_matrix_scene.py) and reconstructed with the true two-camera flat-port rig, against
the targets count +-3 %, mean and total volume +-3 %, rise speed +-1 %, single-view bubbles <= 5 %. Prints the
matrix (markdown, for docs/reconstruction.md) and writes it as JSON.

    .venv/bin/python benchmarks/reconstruction_matrix.py [--appearances ring,dark,...] [--densities ...]
        [--fps 20,120] [--duration-20 4] [--duration-120 1.5] [--keep DIR] [--json out.json] [--cell-workers 1]
"""
import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import recon_matrix_scene as M  # noqa: E402
from bubblebox_cal.reconstruction import pipeline  # noqa: E402
from bubblebox_core.session import open_session  # noqa: E402


def run_cell(cell, root: Path) -> dict:
    seq = root / cell.name.replace("/", "_")
    t0 = time.process_time()
    rig, truth = M.render(cell, seq)
    t1 = time.process_time()
    res = pipeline.reconstruct(rig, open_session(seq), cams=M.CAMS,
                               backlight_half_angle_deg=M.backlight_deg(cell))
    t2 = time.process_time()
    ev = M.evaluate(truth, res["summary"], res["rows"])
    ev.update(cell=cell.name, frames=cell.frames, render_cpu_s=t1 - t0, reconstruct_cpu_s=t2 - t1,
              pairs_per_cpu_s=cell.frames / max(t2 - t1, 1e-9), validity=res["summary"]["validity"]["figures"])
    return ev


def markdown(results) -> str:
    lines = ["| cell | bubbles (truth) | count | mean volume | total volume | rise speed | single-view | "
             "targets missed | validity flags |", "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        e = r["errors"]
        miss = [k for k, ok in r["met"].items() if not ok]
        lines.append(f"| {r['cell']} | {r['truth_count']} | {r['count']} ({e['count']:+.1%}) | "
                     f"{e['mean_volume']:+.1%} | {e['total_volume']:+.1%} | {e['rise_speed']:+.2%} | "
                     f"{r['count_monocular']} ({e['single_view']:.1%}) | {', '.join(miss) or '—'} | "
                     f"{len(r['validity_flags'])} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--appearances", default=",".join(M.APPEARANCES))
    ap.add_argument("--densities", default=",".join(M.DENSITIES))
    ap.add_argument("--fps", default="20,120")
    ap.add_argument("--duration-20", type=float, default=4.0, help="seconds of sequence at 20 Hz")
    ap.add_argument("--duration-120", type=float, default=1.5, help="seconds of sequence at 120 Hz")
    ap.add_argument("--keep", type=Path, help="keep the rendered cells here")
    ap.add_argument("--json", type=Path, help="write the results here")
    a = ap.parse_args()
    cells = [M.Cell(ap_, d, float(f), a.duration_20 if float(f) <= 20 else a.duration_120)
             for f in a.fps.split(",") for d in a.densities.split(",") for ap_ in a.appearances.split(",")]
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        root = a.keep or Path(tmp)
        for cell in cells:
            r = run_cell(cell, root)
            results.append(r)
            print(f"{cell.name}: {json.dumps({k: round(v, 4) for k, v in r['errors'].items()})} "
                  f"count {r['count']}/{r['truth_count']} missed "
                  f"{[k for k, ok in r['met'].items() if not ok]} ({r['reconstruct_cpu_s']:.0f} s CPU)",
                  flush=True)
            if a.json:
                a.json.write_text(json.dumps(results, indent=1))
    print(markdown(results))


if __name__ == "__main__":
    main()
