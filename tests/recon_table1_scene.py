"""The paper's Table 1 setup (Jordt et al. 2015, section 4.2) as the simulator's `paper_table1_bubbles` scene
(300 bubbles born below the view, 100 frames, three plumes; docs/bubble-simulator.md) seen by the three-camera
flat-port rig (cam0 and cam1 at 90 deg: wide baseline; cam0 and cam2 at 20 deg: small baseline), and the
evaluation against its ground truth. Used by tests/test_reconstruction_table1.py and
benchmarks/table1_reconstruction.py.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from bubblebox_cal.simulation import bubbles as S
from bubblebox_cal.simulation.rig_file import load_rig

N_BUBBLES, N_FRAMES, FPS = 300, 100, S.PAPER_TABLE1_FPS
RIG = "bubblebox-flatport-3cam"          # sim2's preset: cam0, cam1 at 90 deg, cam2 at 20 deg from cam0


def render_table1(out: Path, *, supersample: int = 2, seed: int = 0, noise: float = 1.0):
    """Render the simulator's paper-table1 scene into session `out` (cam0, cam1, cam2). Returns (rig in water,
    truth document)."""
    vr = load_rig(RIG)
    rig = vr.rig("water")
    truth = S.simulate_sequence(rig, out, S.paper_table1_bubbles(seed, n=N_BUBBLES, frames=N_FRAMES, fps=FPS),
                                frames=N_FRAMES, fps=FPS, cameras=("cam0", "cam1", "cam2"),
                                supersample=supersample, noise=noise, seed=seed, rig_name=vr.name,
                                scene="paper-table1")
    return rig, truth


def true_paths(truth) -> np.ndarray:
    """(frames, bubbles, 3) true centres (rig, m)."""
    return np.array([[b["centre_m"] for b in f["bubbles"]] for f in truth["per_frame"]])


def associate(truth, rows, *, tol_m=0.0015, rig=None, tol_px=3.0):
    """{true id: [rows whose path stays within tol_m (mean over its frames) of that bubble's true path]};
    monocular rows (their depth is assumed) are compared in their camera's pixels (tol_px; needs `rig`)."""
    T = true_paths(truth)
    found = {}
    for r in rows:
        fr = np.asarray(r["frames"])
        P = np.asarray(r["path_m"])
        Tf = T[fr]                                            # (n, B, 3)
        cam = r.get("camera")
        if r["monocular"] and rig is not None and cam:
            p = rig.project(cam, P)
            q = rig.project(cam, Tf.reshape(-1, 3)).reshape(len(fr), -1, 2)
            e = np.linalg.norm(q - p[:, None, :], axis=2)
            ok = np.isfinite(e)
            d = np.where(ok.any(0), np.where(ok, e, 0).sum(0) / np.maximum(ok.sum(0), 1), np.inf)
            tol = tol_px
        else:
            d = np.linalg.norm(Tf - P[:, None, :], axis=2).mean(0)
            tol = tol_m
        if not np.isfinite(d).any():
            continue
        k = int(np.argmin(d))
        if d[k] < tol:
            found.setdefault(k, []).append(r)
    return found


def table_column(truth, summary, rows, **assoc) -> dict:
    """The paper's Table 1 figures for one run plus recall and duplicates against the truth."""
    found = associate(truth, rows, **assoc)
    n_true = len(truth["bubbles"])
    sp = [r["rise_speed_m_s"] for r in rows if np.isfinite(r["rise_speed_m_s"])]
    return {"count": len(rows), "recall": len(found) / n_true,
            "duplicated": sum(len(v) - 1 for v in found.values()),
            "unassociated_rows": len(rows) - sum(len(v) for v in found.values()),
            "total_volume_m3": summary["total_volume_m3"], "mean_volume_m3": summary["mean_volume_m3"],
            "total_volume_noprior_m3": summary["total_volume_noprior_m3"],
            "mean_volume_noprior_m3": summary["mean_volume_noprior_m3"],
            "mean_rise_speed_m_s": float(np.mean(sp)) if sp else None,
            "flux_m3_s": summary["flux_m3_s"], "found": found}


def truth_column(truth, duration_s: float) -> dict:
    V = np.array([b["volume_m3"] for b in truth["bubbles"]])
    z = true_paths(truth)[..., 2]
    crossing = [b for b in truth["bubbles"] if z[0, b["id"]] < 0 <= z[-1, b["id"]]]
    return {"count": len(V), "total_volume_m3": float(V.sum()), "mean_volume_m3": float(V.mean()),
            "mean_rise_speed_m_s": float(np.mean([b["rise_speed_m_s"] for b in truth["bubbles"]])),
            "flux_m3_s": sum(b["volume_m3"] for b in crossing) / duration_s, "crossing": len(crossing)}
