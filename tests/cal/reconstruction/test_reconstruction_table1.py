"""The paper's Table 1 setup (300 bubbles, 100 frames, three plumes) on a three-camera flat-port rig, rendered
once: wide baseline (cam0+cam1), small baseline (cam0+cam2, 20 deg) and mono (cam0) against the ground truth.
Scene: tests/recon_table1_scene.py; the table itself: benchmarks/table1_reconstruction.py."""
import numpy as np
import pytest

import recon_table1_scene as T
from bubblebox_cal.reconstruction import pipeline
from bubblebox_core.session import open_session

pytestmark = pytest.mark.xdist_group("reconstruction-table1")
SUPERSAMPLE = 2


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    d = tmp_path_factory.mktemp("table1")
    rig, truth = T.render_table1(d / "seq", supersample=SUPERSAMPLE)
    s = open_session(d / "seq")
    res = {name: pipeline.reconstruct(rig, s, cams=cams) for name, cams in
           (("WB", ("cam0", "cam1")), ("SB", ("cam0", "cam2")), ("Mono", ("cam0",)))}
    tc = T.truth_column(truth, T.N_FRAMES / T.FPS)
    cols = {n: T.table_column(truth, r["summary"], r["rows"], rig=rig) for n, r in res.items()}
    return {"rig": rig, "truth": truth, "res": res, "truth_col": tc, "cols": cols}


def test_scene_matches_the_paper_setup(scene):
    truth, tc = scene["truth"], scene["truth_col"]
    assert len(truth["bubbles"]) == 300 and len(truth["per_frame"]) == 100
    assert len({b["plume"] for b in truth["bubbles"]}) == 3
    assert tc["mean_volume_m3"] == pytest.approx(42.62e-9, rel=1e-6)   # the paper's truth
    assert tc["mean_rise_speed_m_s"] == pytest.approx(0.3594, rel=1e-6)
    z = T.true_paths(truth)[..., 2]
    assert (z[0] < -0.12).sum() > 150 and (z[-1] > 0.12).sum() > 150   # born below the view, leaving above it
    assert tc["crossing"] > 250                          # most cross the flux plane z = 0 within the sequence


def test_wide_baseline_meets_the_targets(scene):
    tc, wb = scene["truth_col"], scene["cols"]["WB"]
    assert wb["recall"] >= 0.99, wb["recall"]
    assert wb["duplicated"] <= 4 and wb["unassociated_rows"] <= 4, (wb["duplicated"], wb["unassociated_rows"])
    assert wb["total_volume_m3"] == pytest.approx(tc["total_volume_m3"], rel=0.02)
    assert wb["mean_volume_m3"] == pytest.approx(tc["mean_volume_m3"], rel=0.02)
    assert wb["mean_rise_speed_m_s"] == pytest.approx(tc["mean_rise_speed_m_s"], rel=0.002)
    assert wb["flux_m3_s"] == pytest.approx(tc["flux_m3_s"], rel=0.02)
    s = scene["res"]["WB"]["summary"]
    assert s["count_monocular"] <= 0.02 * s["count"] and not s["flags"]
    # bubbles entering and leaving the images: their cut silhouettes were seen and not measured
    assert s["edge_rejected_detections"] > 100
    # per bubble: the volume and the rise speed of each found bubble, not only the sums
    truth = scene["truth"]
    V = np.array([truth["bubbles"][k]["volume_m3"] for k in wb["found"]])
    Ve = np.array([v[0]["volume_m3"] for v in wb["found"].values()])
    assert np.median(np.abs(Ve / V - 1)) < 0.015
    S = np.array([truth["bubbles"][k]["rise_speed_m_s"] for k in wb["found"]])
    Se = np.array([v[0]["rise_speed_m_s"] for v in wb["found"].values()])
    assert np.nanmedian(np.abs(Se / S - 1)) < 0.002


def test_small_baseline_needs_the_prior(scene):
    tc, wb, sb = scene["truth_col"], scene["cols"]["WB"], scene["cols"]["SB"]
    assert sb["recall"] >= 0.95
    err = lambda c, k="mean_volume_m3": c[k] / tc["mean_volume_m3"] - 1  # noqa: E731
    # without the prior (the largest vertical-axis ellipsoid inside the two viewing cones) the small baseline
    # over-estimates, as in the paper (its +55 %; here the 1/sin(20 deg) ~ 2.9 of the cone intersection);
    # at the wide baseline the same estimate stays close
    assert err(sb, "mean_volume_noprior_m3") > 1.0
    assert abs(err(wb, "mean_volume_noprior_m3")) < 0.03
    # with the prior (vertical symmetry axis, which the simulated bubbles nearly obey) both are close: the
    # prior, not the depth accuracy, is what the small baseline lacks
    assert abs(err(sb)) < 0.03 and abs(err(wb)) < 0.02
    assert err(sb, "mean_volume_noprior_m3") - err(sb) > 20 * abs(err(wb, "mean_volume_noprior_m3") - err(wb))


def test_mono_is_noted_and_depends_on_the_assumed_distance(scene):
    s = scene["res"]["Mono"]["summary"]
    mono = scene["cols"]["Mono"]
    assert s["mode"] == "mono" and s["count"] == s["count_monocular"] > 250
    assert any("monocular mode" in f and "fixed pixel-to-mm" in f for f in s["notes"])
    assert mono["recall"] >= 0.9
    # the assumed distance (corridor centre) is wrong for the plumes off the centre plane: per-plume volume
    # errors of tens of percent, of both signs
    truth = scene["truth"]
    by_plume = {}
    for k, rows in mono["found"].items():
        by_plume.setdefault(truth["bubbles"][k]["plume"], []).append(rows[0]["volume_m3"] /
                                                                    truth["bubbles"][k]["volume_m3"] - 1)
    med = sorted(np.median(v) for v in by_plume.values())
    assert med[0] < -0.2 and med[-1] > 0.5, med


def test_overlapping_bubbles_keep_identity_and_volume(scene):
    """Bubbles whose silhouettes overlap another bubble's (simulator truth) in cam0 or cam1 in >= 3 frames: the
    one-to-many assignment and the tracks must still find each once, with its own volume."""
    truth, wb = scene["truth"], scene["cols"]["WB"]
    n_ov = {}
    for f in truth["per_frame"]:
        for cam in ("cam0", "cam1"):
            for a, b in f.get("overlaps", {}).get(cam, []):
                n_ov[a] = n_ov.get(a, 0) + 1
                n_ov[b] = n_ov.get(b, 0) + 1
    hard = [k for k, n in n_ov.items() if n >= 3]
    assert len(hard) > 50                      # the scene does exercise overlaps
    found = [k for k in hard if k in wb["found"]]
    assert len(found) >= 0.97 * len(hard)    # measured 152 of 154
    assert sum(len(wb["found"][k]) > 1 for k in found) <= 3
    err = [wb["found"][k][0]["volume_m3"] / truth["bubbles"][k]["volume_m3"] - 1 for k in found]
    assert np.median(np.abs(err)) < 0.02
    assert scene["res"]["WB"]["summary"]["overlap_observations"] > 100
