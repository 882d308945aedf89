"""Do the per-bubble error bars predict the actual errors? (issue 19, docs/reconstruction-outputs.md)

A simulated sequence (the bubble simulator, ground truth) is reconstructed with the true rig's bundle (errors:
silhouette noise + the method) and with bundles whose camera parameters are drawn from the bundle's covariance
(calibration errors as a calibration would make them). For every tracked stereo bubble and quantity:
  silhouette:   (nominal - truth) / sigma_silhouette
  calibration:  (drawn - nominal) / sigma_calibration
  combined:     (drawn - truth) / sigma
and the spread (std) of each ratio over all bubbles and draws, which should be 1 (0.8-1.25 accepted).

    PYTHONPATH=. .venv/bin/python benchmarks/error_bars_validation.py --bubbles 30 --frames 24 --draws 12 \
        --figure docs/figures/error-bars-validation.png
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from bubblebox_cal.bundle import covariance, world
from bubblebox_cal.bundle.format import make_bundle, with_validation, write_bundle
from bubblebox_cal.bundle.loader import load_bundle
from bubblebox_cal.cli import main
from bubblebox_cal.reconstruction.pipeline import reconstruct_bundle
from bubblebox_cal.reconstruction.uncertainty import QUANTITIES
from bubblebox_cal.simulation.rig_file import load_rig
from bubblebox_core.session import open_session

PASS = {"validated_utc": "2026-01-01T00:00:00Z", "verdict": "PASS", "reason": "validation benchmark",
        "checks": [], "profile": {"name": "benchmark"}}


def example_covariance(rig, seed: int = 0, scale: float = 1.0) -> dict:
    """A calibration covariance of the size a tank calibration gives (cam1 pose 0.2 mrad / 0.1 mm, focal
    lengths 0.5 px, port normals 0.5 mrad, port distances 50 um), with random correlations."""
    params, sig = [], []
    params += [{"camera": "cam1", "block": "pose", "name": n} for n in ("rx", "ry", "rz", "tx", "ty", "tz")]
    sig += [2e-4] * 3 + [1e-4] * 3
    for c in ("cam0", "cam1"):
        params += [{"camera": c, "block": "lens", "name": n} for n in ("fx", "fy")]
        sig += [0.5, 0.5]
        params += [{"camera": c, "block": "housing", "name": n} for n in ("normal_a", "normal_b", "distance")]
        sig += [5e-4, 5e-4, 5e-5]
    n = len(params)
    A = np.random.default_rng(seed).normal(size=(n, n))
    R = A @ A.T
    d = np.sqrt(np.diag(R))
    R = 0.5 * R / np.outer(d, d) + 0.5 * np.eye(n)
    s = scale * np.asarray(sig)
    return {"parameters": params, "covariance": (R * np.outer(s, s)).tolist(), "source": "example"}


def bundle_of(rig, water_index, cov, path) -> Path:
    doc = make_bundle(rig, water=water_index, method="benchmark", world=world.section(np.eye(4), "nominal-rig-file"),
                      calibration_covariance=cov)
    return write_bundle(with_validation(doc, PASS), path)


def associate(truth, rows, tol_m=0.001) -> dict:
    """{row index: true bubble id} for stereo rows following one true bubble (mean distance < tol_m)."""
    out = {}
    for i, r in enumerate(rows):
        if r["monocular"]:
            continue
        P = np.array(r["path_m"])
        T = np.array([[b["centre_m"] for b in truth["per_frame"][f]["bubbles"]] for f in r["frames"]])
        d = np.linalg.norm(T - P[:, None, :], axis=2).mean(0)
        if d.min() < tol_m:
            out[i] = int(d.argmin())
    return out


def true_values(truth, row, k) -> dict:
    b = truth["bubbles"][k]
    C = np.array([truth["per_frame"][f]["bubbles"][k]["centre_m"] for f in row["frames"]]).mean(0)
    return {"volume_m3": b["volume_m3"], "equivalent_diameter_m": b["equivalent_diameter_m"],
            "rise_speed_m_s": b["rise_speed_m_s"], "mean_x_m": C[0], "mean_y_m": C[1], "mean_z_m": C[2]}


def value(row, q):
    return row["mean_centre_m"]["xyz".index(q[5])] if q.startswith("mean_") else row[q]


def ratios(truth, nominal, drawn) -> dict:
    """{source: {quantity: [ratio]}} over the bubbles found in the nominal and each drawn reconstruction."""
    out = {s: {q: [] for q in QUANTITIES} for s in ("silhouette", "calibration", "combined")}
    nom = {k: nominal[i] for i, k in associate(truth, nominal).items()}
    for i, k in associate(truth, nominal).items():
        r, tv = nominal[i], true_values(truth, nominal[i], k)
        for q in QUANTITIES:
            out["silhouette"][q].append((value(r, q) - tv[q]) / r[f"{q}_std_silhouette"])
    for rows in drawn:
        for i, k in associate(truth, rows).items():
            r = rows[i]
            tv = true_values(truth, r, k)
            for q in QUANTITIES:
                out["combined"][q].append((value(r, q) - tv[q]) / r[f"{q}_std"])
                if k in nom and nom[k]["frames"] == r["frames"]:
                    out["calibration"][q].append((value(r, q) - value(nom[k], q)) / r[f"{q}_std_calibration"])
    return out


def spread(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.std(x)) if len(x) > 2 else float("nan")


def run(bubbles=30, frames=24, draws=12, seed=3, workdir=None, cov_scale=1.0, log=print, repeat=3, render=(),
        design="random"):
    work = Path(workdir or tempfile.mkdtemp(prefix="errbars-"))
    seq = work / "seq"
    if not (seq / "ground_truth" / "bubbles.json").exists():
        assert main(["simulate-bubbles", "--rig", "bubblebox-flatport", "--bubbles", str(bubbles), "--frames",
                     str(frames), "--seed", str(seed), "--out", str(seq), "--no-progress", *render]) == 0
    truth = json.loads((seq / "ground_truth" / "bubbles.json").read_text())
    vr = load_rig("bubblebox-flatport")
    rig = vr.rig("water")
    cov = example_covariance(rig, seed, cov_scale)
    params, C = covariance.parse(cov, rig)
    session = open_session(seq)
    from bubblebox_cal.reconstruction.options import ReconstructionOptions
    nb = load_bundle(bundle_of(rig, vr.water_index, cov, work / "nominal.json"))
    reconstruct_bundle(nb, session, ReconstructionOptions(error_bars=False))     # warm-up (not timed)
    # CPU time with and without error bars, interleaved, best of `repeat` each (the machine is shared)
    t_nom, t_off = [], []
    for _ in range(repeat):
        t0 = time.process_time()
        nominal = reconstruct_bundle(nb, session)
        t_nom.append(time.process_time() - t0)
        t0 = time.process_time()
        reconstruct_bundle(nb, session, ReconstructionOptions(error_bars=False))
        t_off.append(time.process_time() - t0)
    t_nom, t_off = min(t_nom), min(t_off)
    w, V = np.linalg.eigh(C)
    L = V * np.sqrt(np.maximum(w, 0))
    rng = np.random.default_rng(seed + 100)
    if design == "hadamard":    # balanced: delta_j = sum_k H_jk s_k has exactly the covariance C over the draws
        from scipy.linalg import hadamard
        _, S = covariance.principal_directions(params, C)
        H = hadamard(1 << max(len(S) - 1, 0).bit_length())[:, :len(S)]
        deltas = list(H @ S)
    else:
        deltas = [L @ rng.standard_normal(len(params)) for _ in range(draws)]
    draws = len(deltas)
    drawn = []
    for j, delta in enumerate(deltas):
        r2 = covariance.perturbed_rig(rig, params, delta)
        b = bundle_of(r2, vr.water_index, cov, work / f"draw{j}.json")
        drawn.append(reconstruct_bundle(load_bundle(b), session)["rows"])
        log(f"draw {j + 1}/{draws}")
    R = ratios(truth, nominal["rows"], drawn)
    table = {s: {q: {"spread": spread(v), "n": int(np.isfinite(np.asarray(v, float)).sum())}
                 for q, v in d.items()} for s, d in R.items()}
    E = [(r["volume_m3"] / truth["bubbles"][k]["volume_m3"] - 1.0, truth["bubbles"][k]["equivalent_diameter_m"] * 1e3)
         for i, k in associate(truth, nominal["rows"]).items() for r in [nominal["rows"][i]]]
    e, f = np.array([x[0] for x in E]), 1.0 / np.square([x[1] for x in E])
    return {"size_rel_error": e.tolist(), "size_bias_k": float(np.median(e / f)), "table": table, "ratios": R, "cpu_s_with_error_bars": t_nom, "cpu_s_without": t_off,
            "bubbles": bubbles, "frames": frames, "draws": draws, "summary": nominal["summary"]}


def figure(res, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, len(QUANTITIES), figsize=(3 * len(QUANTITIES), 7.5), squeeze=False)
    x = np.linspace(-4, 4, 200)
    for i, s in enumerate(("silhouette", "calibration", "combined")):
        for j, q in enumerate(QUANTITIES):
            ax = axes[i, j]
            v = np.asarray(res["ratios"][s][q], float)
            v = v[np.isfinite(v)]
            ax.hist(np.clip(v, -4, 4), bins=24, range=(-4, 4), density=True, color="C0", alpha=0.7)
            ax.plot(x, np.exp(-x * x / 2) / np.sqrt(2 * np.pi), "k-", lw=1)
            ax.set_title(f"{s}: {q}\nstd {spread(v):.2f} (n={len(v)})", fontsize=8)
            ax.tick_params(labelsize=7)
    fig.suptitle("error / reported sigma over the tracked bubbles (black: N(0,1))", fontsize=10)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bubbles", type=int, default=30)
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--draws", type=int, default=12)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--workdir")
    ap.add_argument("--figure")
    ap.add_argument("--repeat", type=int, default=3, help="timed reconstructions with/without error bars (best of)")
    ap.add_argument("--design", choices=("random", "hadamard"), default="random",
                    help="calibration draws: random from the covariance (--draws), or a balanced Hadamard design "
                         "over its principal directions (16 draws here; the spread does not hang on luck)")
    ap.add_argument("--diameter-mm", help="simulate-bubbles --diameter-mm (another scene)")
    ap.add_argument("--noise", help="simulate-bubbles --noise")
    ap.add_argument("--exposure-s", help="simulate-bubbles --exposure-s (motion blur)")
    a = ap.parse_args()
    render = [x for k in ("diameter_mm", "noise", "exposure_s") if getattr(a, k) is not None
              for x in (f"--{k.replace('_', '-')}", getattr(a, k))]
    res = run(a.bubbles, a.frames, a.draws, a.seed, a.workdir, repeat=a.repeat, render=render, design=a.design)
    print(f"CPU s per reconstruction: {res['cpu_s_with_error_bars']:.2f} with error bars, "
          f"{res['cpu_s_without']:.2f} without")
    print(f"{'source':12s} " + " ".join(f"{q:>22s}" for q in QUANTITIES))
    for s, d in res["table"].items():
        print(f"{s:12s} " + " ".join(f"{d[q]['spread']:>14.2f} (n={d[q]['n']:4d})" for q in QUANTITIES))
    e = np.asarray(res["size_rel_error"])
    print(f"size bias (silhouette, vs truth): relative volume error mean {e.mean():+.4f}, median {np.median(e):+.4f}; "
          f"e ~ k/d_mm^2 with k = median(e d^2) = {res['size_bias_k']:+.4f}")
    if a.figure:
        figure(res, a.figure)
        print(f"figure: {a.figure}")
