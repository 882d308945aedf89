"""`solve` and `stereo` findings name the image files, not only camera/frame (issue 21): the correspondence
file's optional `image` field, the detections file's `file`."""
import json

import numpy as np

import calib_scenes as S
from bubblebox_cal.calibration.adjustment import View
from bubblebox_cal.calibration.correspondences import correspondence_labels, correspondences_document
from bubblebox_cal.cli import main
from bubblebox_cal.geometry.camera import Camera


def test_solve_findings_name_the_image_files(tmp_path, capsys):
    rng = np.random.default_rng(3)
    truth = {"cam0": Camera(S.LENS, S.flat([0.01, 0.0, 1], 0.021))}
    views, _ = S.observe(truth, {"cam0": np.eye(4)}, S.corridor_board_poses(12, rng), rng, noise_px=0.2)
    bad = {views[2].frame, views[7].frame}
    # two views whose detections are wrong: the last corner rows pushed 4 px (a row on the border)
    views = [View(v.camera, v.frame, v.object_points, v.pixels + (np.where(v.object_points[:, 1:2] > 0.1, 4.0, 0.0)
                                                                   if v.frame in bad else 0.0)) for v in views]
    doc = correspondences_document(truth, views)
    for im in doc["images"]:
        im["image"] = f"{im['camera']}/img{im['frame']:04d}.png"
    (tmp_path / "c.json").write_text(json.dumps(doc))
    labels = correspondence_labels(tmp_path / "c.json")
    assert labels[("cam0", views[0].frame)] == f"cam0/{views[0].frame} (cam0/img{views[0].frame:04d}.png)"
    rc = main(["solve", str(tmp_path / "c.json"), "--estimate", "housing", "--out", str(tmp_path / "o"),
               "--no-plots", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc in (0, 1)
    worst = [im["image"] for f in out["findings"] for im in f.get("images", [])]
    assert worst, out["findings"]
    named = {w for w in worst if "img" in w}
    assert named == set(worst)  # every image named by its file
    assert {f"cam0/img{f:04d}.png" for f in bad} <= {w.split("(")[1].rstrip(")") for w in named}
