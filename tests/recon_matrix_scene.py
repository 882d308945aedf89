"""The appearance x density x frame-rate matrix of bubble scenes (issue 20): every cell is the simulator's
plume scene (`bubbles.paper_table1_bubbles`: bubbles born below the view, each fully visible in both cameras
for several frames) on the two-camera 90-degree flat-port rig, rendered with one appearance, and evaluated
against its ground truth with the targets of the matrix. Used by tests/cal/reconstruction/test_reconstruction_matrix.py
(a cheap subset) and benchmarks/reconstruction_matrix.py (the whole matrix, docs/reconstruction.md).
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from bubblebox_cal.simulation import bubbles as S
from bubblebox_cal.simulation.rig_file import load_rig

RIG = "bubblebox-flatport"
CAMS = ("cam0", "cam1")

# appearance -> (shading, illumination, blur, noise DN)
APPEARANCES = {
    "ring": ("ring", None, None, 1.0),
    "dark": ("dark", None, None, 1.0),
    "physical": ("physical", None, None, 1.0),
    "physical-narrow": ("physical-narrow", None, None, 1.0),
    "low-contrast": ("low-contrast", S.Illumination(gradient=0.12, vignetting=0.10, particles=40), None, 2.0),
}
# density -> (plume sources (x, y) m, birth rate per second over all plumes, plume sd m, diameter spec)
DENSITIES = {
    "isolated": (((-0.03, 0.03), (0.03, -0.03), (0.0, 0.0), (-0.03, -0.03), (0.03, 0.03), (0.0, 0.035)), 6.0,
                 0.002, (0.002, 0.006)),
    "table1": (S.PAPER_TABLE1_SOURCES, 65.0, 0.003, S.PAPER_TABLE1_DIAMETER),
    "dense": (((-0.006, 0.004), (0.008, -0.005)), 60.0, 0.0025, (0.002, 0.006)),
}
TARGETS = {"count": 0.03, "mean_volume": 0.03, "total_volume": 0.03, "rise_speed": 0.01, "single_view": 0.05}


@dataclasses.dataclass(frozen=True)
class Cell:
    appearance: str
    density: str
    fps: float
    duration_s: float = 2.0
    seed: int = 0

    @property
    def name(self) -> str:
        return f"{self.appearance}/{self.density}/{self.fps:g}Hz"

    @property
    def frames(self) -> int:
        return int(round(self.duration_s * self.fps))


def scene(cell: Cell):
    """(bubbles, frames) of a cell: births at the density's rate over the part of the sequence that lets every
    bubble be seen whole for >= 3 frames (at least 2 bubbles)."""
    sources, rate, sd, diam = DENSITIES[cell.density]
    frames = cell.frames
    v_min = 0.27 - 2.5 * 0.03
    min_frames = max(3, math.ceil(0.15 * cell.fps))      # seen whole for >= 0.15 s (3 frames at 20 Hz)
    t_last = (frames - min_frames) / cell.fps - (-0.075 + 0.14) / v_min
    n = max(int(round(rate * t_last)), 2)
    bub = S.paper_table1_bubbles(cell.seed, n=n, frames=frames, fps=cell.fps, diameter_m=diam, sources_m=sources,
                                 rise_m_s=(0.27, 0.03), plume_sd_m=sd, match_paper_means=False,
                                 min_frames=min_frames)
    return bub, frames


def backlight_deg(cell: Cell):
    """The back-light's angular radius (deg) a user of this rig would give (`--backlight-deg`): the physical
    shadings' light; None for the textures (no optics, no halo)."""
    sh = S.SHADINGS[APPEARANCES[cell.appearance][0]]
    return math.degrees(sh.backlight_half_angle_rad) if sh.kind == "physical" else None


def render(cell: Cell, out: Path, *, supersample: int = 2):
    """Render a cell into session `out`. Returns (rig in water, truth)."""
    vr = load_rig(RIG)
    rig = vr.rig("water")
    shading, illum, blur, noise = APPEARANCES[cell.appearance]
    bub, frames = scene(cell)
    truth = S.simulate_sequence(rig, out, bub, frames=frames, fps=cell.fps, cameras=CAMS, supersample=supersample,
                                noise=noise, seed=cell.seed, rig_name=vr.name, scene=f"matrix:{cell.name}",
                                shading=shading, illumination=illum, blur=blur)
    return rig, truth


def evaluate(truth, summary, rows) -> dict:
    """The cell's figures against the truth: relative errors and which targets are met."""
    V = np.array([b["volume_m3"] for b in truth["bubbles"]])
    n = len(V)
    sp = [r["rise_speed_m_s"] for r in rows if np.isfinite(r["rise_speed_m_s"])]
    true_rise = float(np.mean([b["rise_speed_m_s"] for b in truth["bubbles"]]))
    err = {"count": summary["count"] / n - 1,
           "mean_volume": (summary["mean_volume_m3"] or 0.0) / V.mean() - 1,
           "total_volume": summary["total_volume_m3"] / V.sum() - 1,
           "rise_speed": (float(np.mean(sp)) / true_rise - 1) if sp else math.nan,
           "single_view": summary["count_monocular"] / max(summary["count"], 1)}
    ok = {k: bool(abs(v) <= TARGETS[k]) if k != "single_view" else bool(v <= TARGETS[k]) for k, v in err.items()}
    return {"truth_count": n, "count": summary["count"], "count_monocular": summary["count_monocular"],
            "errors": err, "met": ok, "all_met": all(ok.values()),
            "validity_flags": summary.get("validity", {}).get("flags", [])}
