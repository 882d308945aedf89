"""The paper's Table 1 setup (Jordt et al. 2015, section 4.2): 300 bubbles, 100 frames, three plumes, seen by a
three-camera flat-port rig (cam0 and cam1 at 90 deg: wide baseline; cam0 and cam2 at 20 deg: small baseline).

Used by tests/test_reconstruction_table1.py and benchmarks/table1_reconstruction.py. Bubbles are born below the
view and leave above it: every one of the 300 crosses the plane z = 0 (the corridor centre) during the sequence,
so the true flux through that plane is the total volume over the sequence duration.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from bubblebox_cal.reconstruction import simulator as S
from bubblebox_cal.virtual_tank.rig_file import load_rig, preset_names

N_BUBBLES, N_FRAMES, FPS = 300, 100, 25.0
PLUMES_XY_M = np.array([[-0.030, -0.025], [0.000, 0.030], [0.030, 0.012]])  # distinct in all three views


def three_camera_rig(tmp: Path):
    """sim2's `bubblebox-flatport-3cam` preset when present, else the flat-port rig plus cam2 at 20 deg from
    cam0 (same camera and port), written to `tmp`."""
    if "bubblebox-flatport-3cam" in preset_names():
        return load_rig("bubblebox-flatport-3cam")
    src = (Path(S.__file__).parents[1] / "virtual_tank" / "presets" / "bubblebox-flatport.toml").read_text()
    a = math.radians(20.0)
    src = src.replace('name = "bubblebox-flatport"', 'name = "bubblebox-flatport-3cam-test"')
    src += ("\n[[cameras]]\nname = \"cam2\"\ndefault = \"flatport\"\n[cameras.pose]\n"
            f"position_m = [{-0.206 * math.cos(a):.6f}, {-0.206 * math.sin(a):.6f}, 0.0]\n"
            "look_at_m = [0.0, 0.0, 0.0]\nup = [0.0, 0.0, 1.0]\n")
    p = Path(tmp) / "bubblebox-flatport-3cam.toml"
    p.write_text(src)
    return load_rig(p)


def table1_bubbles(seed: int = 7, n: int = N_BUBBLES, frames: int = N_FRAMES, fps: float = FPS):
    """300 bubbles in 3 plumes; equivalent diameters 3.0-5.4 mm (mean volume ~ the paper's 42.6 mm^3), rise
    0.34-0.38 m/s; the times at which they cross z = 0 are stratified over [0.15 s, T - 0.15 s] per plume
    (jittered, so neighbours in a plume are never closer than ~half the mean spacing)."""
    rng = np.random.default_rng(seed)
    T = frames / fps
    out = []
    per = int(math.ceil(n / len(PLUMES_XY_M)))
    slots = np.linspace(0.15, T - 0.15, per)
    dt = slots[1] - slots[0]
    for i in range(n):
        p = i % len(PLUMES_XY_M)
        k = i // len(PLUMES_XY_M)
        t_c = slots[k] + rng.uniform(-0.25, 0.25) * dt
        d = rng.uniform(0.0030, 0.0054)
        v = rng.uniform(0.34, 0.38)
        xy = PLUMES_XY_M[p] + rng.normal(scale=0.003, size=2)
        out.append(S.BubbleSpec(i, p, float(d), np.array([xy[0], xy[1], -v * t_c]), float(v),
                                float(rng.uniform(0.3, 0.8) * d), float(rng.uniform(3.0, 6.0)),
                                float(rng.uniform(0, 2 * np.pi)), float(rng.uniform(0, np.pi)),
                                float(1.0 + 60.0 * d * rng.uniform(0.5, 1.0)), float(np.radians(rng.uniform(0, 6)))))
    return out


def render_table1(out: Path, *, supersample: int = 2, seed: int = 7, noise: float = 1.0):
    """Render the scene into session `out` (cam0, cam1, cam2). Returns (rig in water, truth document)."""
    vr = three_camera_rig(Path(out).parent)
    rig = vr.rig("water")
    truth = S.simulate_sequence(rig, out, table1_bubbles(seed), frames=N_FRAMES, fps=FPS,
                                cameras=("cam0", "cam1", "cam2"), supersample=supersample, noise=noise,
                                seed=seed, rig_name=vr.name)
    return rig, truth


def true_paths(truth) -> np.ndarray:
    """(frames, bubbles, 3) true centres (rig, m)."""
    return np.array([[b["centre_m"] for b in f["bubbles"]] for f in truth["per_frame"]])


def associate(truth, rows, *, tol_m=0.0015, rig=None, cam=None, tol_px=3.0):
    """{true id: [rows whose path stays within tol_m (mean over its frames) of that bubble's true path]}; with
    `rig` and `cam` (monocular rows, whose depth is assumed) the comparison is in `cam`'s pixels (tol_px)."""
    T = true_paths(truth)
    found = {}
    for r in rows:
        fr = np.asarray(r["frames"])
        P = np.asarray(r["path_m"])
        Tf = T[fr]                                            # (n, B, 3)
        if rig is not None:
            p = rig.project(cam, P)
            q = rig.project(cam, Tf.reshape(-1, 3)).reshape(len(fr), -1, 2)
            d = np.nanmean(np.linalg.norm(q - p[:, None, :], axis=2), axis=0)
            tol = tol_px
        else:
            d = np.linalg.norm(Tf - P[:, None, :], axis=2).mean(0)
            tol = tol_m
        if not np.isfinite(d).any():
            continue
        k = int(np.nanargmin(d))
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
