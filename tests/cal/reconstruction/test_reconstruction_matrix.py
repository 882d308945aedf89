"""The cheap subset of the reconstruction test matrix (issue 20; the whole matrix: benchmarks/reconstruction_matrix.py,
docs/reconstruction.md): short sequences with every bubble in view, against the simulator's ground truth and the
matrix targets (count within 3 %, mean and total volume within 3 %, rise speed within 1 %, single-view <= 5 %):
dark discs in two plumes at 120 Hz (the independent renderer's look and rate) and pale bubbles under an uneven
back-light at 20 Hz (with particles too: the benchmark's low-contrast cells, docs/reconstruction.md). The failure these reproduce: before, the first gave fragments and
single-view duplicates, the second was not detected (the fixed threshold lies below a pale rim)."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
import recon_matrix_scene as M  # noqa: E402
from bubblebox_cal.reconstruction import pipeline  # noqa: E402
from bubblebox_cal.simulation import bubbles as S  # noqa: E402
from bubblebox_cal.simulation.rig_file import load_rig  # noqa: E402
from bubblebox_core.session import open_session  # noqa: E402

pytestmark = pytest.mark.xdist_group("reconstruction-matrix")


def _run(tmp, *, n, frames, fps, seed, shading, illumination=None, noise=1.0, z_range=(-0.06, -0.01)):
    rig = load_rig(M.RIG).rig("water")
    bub = S.random_bubbles(n, plumes=2, seed=seed, fps=fps, frames=frames, z_range_m=z_range)
    truth = S.simulate_sequence(rig, tmp / "seq", bub, frames=frames, fps=fps, cameras=M.CAMS, noise=noise,
                                seed=seed, shading=shading, illumination=illumination)
    res = pipeline.reconstruct(rig, open_session(tmp / "seq"), cams=M.CAMS)
    return truth, res


def _assert_targets(truth, res):
    # every bubble is fully visible in both views in most frames (the targets' condition)
    assert all(len(b["frames_visible_all"]) >= 0.8 * len(truth["per_frame"]) for b in truth["bubbles"])
    ev = M.evaluate(truth, res["summary"], res["rows"])
    assert ev["all_met"], ev
    return ev


def test_dark_discs_in_two_plumes_at_120_hz(tmp_path):
    truth, res = _run(tmp_path, n=10, frames=36, fps=120.0, seed=3, shading="dark")
    ov = truth["summary"]["overlaps"]
    assert sum(o["overlapping"] for o in ov.values()) > 0        # the plumes do make bubbles touch
    _assert_targets(truth, res)
    s = res["summary"]
    assert s["validity"]["inside"] and s["validity"]["figures"]["frame_rate_hz"] == pytest.approx(120.0)
    assert s["validity"]["figures"]["contrast_median"] == pytest.approx(1 - 0.12, abs=0.05)


def test_pale_bubbles_under_uneven_light_at_20_hz(tmp_path):
    il = S.Illumination(gradient=0.12, vignetting=0.10, seed=1)
    truth, res = _run(tmp_path, n=8, frames=10, fps=20.0, seed=5, shading="low-contrast", illumination=il,
                      noise=2.0, z_range=(-0.05, -0.03))
    _assert_targets(truth, res)
    fig = res["summary"]["validity"]["figures"]
    assert fig["contrast_median"] == pytest.approx(1 - 0.62 / 0.9, abs=0.06)
    assert fig["light_spread"] > 0.04                            # the back-light model was used


def test_validity_flags_name_the_figure_that_tripped():
    from types import SimpleNamespace

    from bubblebox_cal.reconstruction import validity

    st = SimpleNamespace(contrasts=[0.15] * 20, edge_widths_px=[3.0] * 20, detections_per_frame=[[60, 55]] * 4,
                         times_s=list(np.arange(4) / 200.0), split_detections=150,
                         detections={"cam0": 240, "cam1": 220}, light_spread={"cam0": 0.4})
    v = validity.check(st, [], None)
    assert not v["inside"] and len(v["flags"]) == 6
    text = " ".join(v["flags"])
    for figure in ("contrast 0.15", "3.00 px", "57.5 bubbles per frame", "33% of the silhouettes",
                   "varies by 40%", "200.0 frames/s"):
        assert figure in text, figure
