"""Degenerate lens models refused in favour of smaller ones (issue 21): 8 near-fronto views of an 8x6, 30 mm board
at 1-1.3 m through a known OPENCV lens (1440x1080, f 2416 px), 0.3 px noise; FULL_OPENCV kept vs refused, both
backends, seeds 0-2. Figures in docs/targets-and-intrinsics.md.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_intrinsics_degenerate.py
"""
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "tests" / "cal" / "calibration")]

from test_diagnostics import BOARD, SIZE, _grid_error, _obs  # noqa: E402

from bubblebox_cal.calibration.intrinsics import calibrate_intrinsics  # noqa: E402

for seed in range(3):
    obs = _obs(8, np.random.default_rng(seed), distance=(1.0, 1.3), tilt_deg=(5, 20), spread=0.03)
    for be in ("opencv", "mrcal"):
        k = calibrate_intrinsics(obs, BOARD, SIZE, backend=be, model="FULL_OPENCV", keep_model=True,
                                 uncertainty_distance_m=1.0)
        r = calibrate_intrinsics(obs, BOARD, SIZE, backend=be, model="FULL_OPENCV", uncertainty_distance_m=1.0)
        print(f"seed {seed} {be}: FULL_OPENCV max|k| {np.max(np.abs(k.lens.distortion())):.3g}, uncertainty "
              f"{k.uncertainty['max_px']:.2f} px, true-ray error over the image {_grid_error(k.lens):.3g} px, RMS "
              f"{k.rms_px:.3f} -> {r.model}: uncertainty {r.uncertainty['max_px']:.2f} px, error "
              f"{_grid_error(r.lens):.3g} px, RMS {r.rms_px:.3f}")
