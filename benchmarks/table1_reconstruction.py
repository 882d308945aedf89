"""The paper's Table 1 (Jordt et al. 2015) on our simulator: 300 bubbles, 100 frames, three plumes, one
three-camera rig; wide baseline (cam0+cam1, 90 deg), small baseline (cam0+cam2, 20 deg) and mono (cam0, fixed
pixel-to-mm ratio at the corridor centre), each with and without the prior. Prints the table (markdown) and the
CPU time of each stage.

    .venv/bin/python benchmarks/table1_reconstruction.py [--supersample 2] [--keep DIR] [--shape cone|moments]
"""
import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import recon_table1_scene as T  # noqa: E402
from bubblebox_cal.reconstruction import pipeline  # noqa: E402
from bubblebox_core.session import open_session  # noqa: E402

PAPER = {"Truth": (12785.72, 42.62, 35.94, 300), "WB": (11391.93, 39.83, 36.00, 286),
         "SB": (18823.21, 66.04, 36.16, 285), "Mono": (15028.2, 52.18, None, 288)}
RUNS = {"WB": ("cam0", "cam1"), "SB": ("cam0", "cam2"), "Mono": ("cam0",)}


def run_all(seq: Path, rig, shape_method="cone"):
    s = open_session(seq)
    out, cpu = {}, {}
    for name, cams in RUNS.items():
        t = time.process_time()
        out[name] = pipeline.reconstruct(rig, s, cams=cams, shape_method=shape_method)
        cpu[name] = time.process_time() - t
    return out, cpu


def table(truth, results) -> str:
    duration = T.N_FRAMES / T.FPS
    tc = T.truth_column(truth, duration)
    cols = {"Truth": tc}
    for name, res in results.items():
        cols[name] = T.table_column(truth, res["summary"], res["rows"], rig=res["rig"])
    mm3 = 1e9

    def pct(v, ref):
        return f"{v:,.2f} ({100 * (v / ref - 1):+.1f} %)"

    lines = ["| | Truth | WB | SB | Mono |", "|---|---|---|---|---|"]
    lines.append("| total volume, mm^3 (with prior) | " + " | ".join(
        [f"{tc['total_volume_m3'] * mm3:,.2f}"] + [pct(cols[n]["total_volume_m3"] * mm3, tc["total_volume_m3"] * mm3)
                                                   for n in RUNS]) + " |")
    lines.append("| total volume, mm^3 (without prior) | - | " + " | ".join(
        pct(cols[n]["total_volume_noprior_m3"] * mm3, tc["total_volume_m3"] * mm3) for n in RUNS) + " |")
    lines.append("| average volume, mm^3 (with prior) | " + " | ".join(
        [f"{tc['mean_volume_m3'] * mm3:.2f}"] + [pct(cols[n]["mean_volume_m3"] * mm3, tc["mean_volume_m3"] * mm3)
                                                 for n in RUNS]) + " |")
    lines.append("| average volume, mm^3 (without prior) | - | " + " | ".join(
        pct(cols[n]["mean_volume_noprior_m3"] * mm3, tc["mean_volume_m3"] * mm3) for n in RUNS) + " |")
    sp = []
    for n in RUNS:
        v = cols[n]["mean_rise_speed_m_s"]
        s = f"{v * 100:.3f} ({100 * (v / tc['mean_rise_speed_m_s'] - 1):+.2f} %)" if v else "-"
        sp.append(f"({s}, on the assumed plane)" if n == "Mono" else s)
    lines.append(f"| average rise speed, cm/s | {tc['mean_rise_speed_m_s'] * 100:.3f} | " + " | ".join(sp) + " |")
    lines.append(f"| # bubbles (tracks) | {tc['count']} | " + " | ".join(str(cols[n]["count"]) for n in RUNS) + " |")
    lines.append("| recall (true bubbles found) | - | " + " | ".join(
        f"{cols[n]['recall']:.1%}" for n in RUNS) + " |")
    lines.append("| duplicated / unassociated tracks | - | " + " | ".join(
        f"{cols[n]['duplicated']} / {cols[n]['unassociated_rows']}" for n in RUNS) + " |")
    lines.append(f"| flux through z = 0, mL/min | {tc['flux_m3_s'] * 6e7:.3f} | " + " | ".join(
        pct(cols[n]["flux_m3_s"] * 6e7, tc["flux_m3_s"] * 6e7) for n in RUNS) + " |")
    p = ["", "Paper (Table 1):", "", "| | Truth | WB | SB | Mono |", "|---|---|---|---|---|"]
    for k, lab in enumerate(("total volume, mm^3", "average volume, mm^3", "average velocity, cm/s", "# bubbles")):
        p.append(f"| {lab} | " + " | ".join("-" if PAPER[c][k] is None else f"{PAPER[c][k]:,}" for c in PAPER) + " |")
    return "\n".join(lines + p)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--supersample", type=int, default=2)
    ap.add_argument("--keep", default=None, help="render into / reuse this folder")
    ap.add_argument("--shape", choices=pipeline.SHAPE_METHODS, default="cone",
                    help="3D size method of the stereo runs (pipeline.reconstruct shape_method)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        seq = Path(a.keep or tmp) / "seq"
        t = time.process_time()
        if a.keep and (seq / "ground_truth" / "bubbles.json").exists():
            import json
            truth = json.loads((seq / "ground_truth" / "bubbles.json").read_text())
            rig = T.load_rig(T.RIG).rig("water")
        else:
            rig, truth = T.render_table1(seq, supersample=a.supersample)
        t_render = time.process_time() - t
        results, cpu = run_all(seq, rig, a.shape)
        for r in results.values():
            r["rig"] = rig
        print(table(truth, results))
        print("\nCPU s: render %.1f, " % t_render + ", ".join(f"{k} {v:.1f}" for k, v in cpu.items()))
        for n, r in results.items():
            print(f"{n} flags: {r['summary']['flags']}")


if __name__ == "__main__":
    main()
