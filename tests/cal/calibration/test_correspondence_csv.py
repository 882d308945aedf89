"""The documented example correspondence file (docs/calibration.md) and a plain CSV of 2D-3D correspondences."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from bubblebox_cal.calibration.correspondences import load_correspondences

DOC = Path(__file__).resolve().parents[3] / "docs" / "calibration.md"


def _example():
    """The JSON block after the 'complete example correspondence file' heading of docs/calibration.md."""
    text = DOC.read_text()
    part = text[text.index("### A complete example correspondence file"):]
    return json.loads(re.search(r"```json\n(.*?)\n```", part, re.S).group(1))


def test_documented_example_loads_and_solves(tmp_path):
    (tmp_path / "c.json").write_text(json.dumps(_example()))
    cams, views = load_correspondences(tmp_path / "c.json")
    assert cams["cam0"].housing is not None and len(views) == 1
    r = subprocess.run([sys.executable, "-m", "bubblebox_cal", "solve", str(tmp_path / "c.json"), "--estimate",
                        "housing[cam0].distance", "--out", str(tmp_path / "o"), "--no-plots", "--json"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "o" / "result.json").read_text())
    assert doc["rms_px"] < 0.05   # the example's pixels were made with the camera it names


def test_csv_rows_become_views(tmp_path):
    ex = _example()
    im = ex.pop("images")[0]
    rows = ["id,frame,camera,x,y,z,u,v"] + [f"{i},{im['frame']},{im['camera']},{x},{y},{z},{u},{v}"
                                           for i, ((u, v), (x, y, z)) in enumerate(zip(im["pixels"], im["points"]))]
    (tmp_path / "p.csv").write_text("\n".join(rows) + "\n")
    ex["csv"] = "p.csv"
    (tmp_path / "c.json").write_text(json.dumps(ex))
    _, views = load_correspondences(tmp_path / "c.json")
    assert len(views) == 1 and np.allclose(views[0].pixels, im["pixels"]) and np.allclose(views[0].object_points,
                                                                                           im["points"])
    (tmp_path / "p.csv").write_text("camera,frame,u,v,x\ncam0,0,1,2,3\n")
    r = subprocess.run([sys.executable, "-m", "bubblebox_cal", "solve", str(tmp_path / "c.json"), "--out",
                        str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 2 and "p.csv" in r.stderr and "'y'" in r.stderr and not (tmp_path / "o").exists()
