"""Per-bubble error bars (issue 19) against the bubble simulator's ground truth: the calibration share against
reconstructions with bundles drawn from the covariance, the silhouette share against the truth, a bundle
without a covariance (NaN + a notice, never zero), and the bundle's covariance section itself.

The bigger check (30 bubbles, 24 frames, 10 draws) is benchmarks/error_bars_validation.py."""
import csv
import json
import math

import numpy as np
import pytest

from bubblebox_cal.bundle import covariance, world
from bubblebox_cal.bundle.errors import BundleError
from bubblebox_cal.bundle.format import make_bundle, with_validation, write_bundle
from bubblebox_cal.bundle.loader import load_bundle
from bubblebox_cal.cli import main
from bubblebox_cal.reconstruction.options import ReconstructionOptions
from bubblebox_cal.reconstruction.pipeline import reconstruct_bundle
from bubblebox_cal.reconstruction.uncertainty import QUANTITIES
from bubblebox_cal.simulation.rig_file import load_rig
from bubblebox_core.session import open_session

PASS = {"verdict": "PASS", "reason": "test verdict", "checks": [], "validated_utc": "2026-01-01T00:00:00Z",
        "profile": {"name": "test"}}


def _covariance(seed=0):
    """A tank calibration's size of covariance with random correlations, over 8 parameters (cam1's pose 0.2 mrad
    / 0.1 mm, both port distances 50 um): 8 principal directions, so an 8-row Hadamard design draws it."""
    params = [{"camera": "cam1", "block": "pose", "name": n} for n in ("rx", "ry", "rz", "tx", "ty", "tz")]
    params += [{"camera": c, "block": "housing", "name": "distance"} for c in ("cam0", "cam1")]
    sig = [2e-4] * 3 + [1e-4] * 3 + [5e-5] * 2
    n = len(params)
    A = np.random.default_rng(seed).normal(size=(n, n))
    R = A @ A.T
    R = 0.5 * R / np.sqrt(np.outer(np.diag(R), np.diag(R))) + 0.5 * np.eye(n)
    return {"parameters": params, "covariance": (R * np.outer(sig, sig)).tolist(), "source": "test"}


def _bundle(rig, index, path, cov):
    doc = make_bundle(rig, water=index, method="test", world=world.section(np.eye(4), "nominal-rig-file"),
                      calibration_covariance=cov)
    return write_bundle(with_validation(doc, PASS), path)


def _associate(truth, rows, tol_m=0.001):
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


def _value(row, q):
    return row["mean_centre_m"]["xyz".index(q[5])] if q.startswith("mean_") else row[q]


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("errbars")
    seq = d / "seq"
    assert main(["simulate-bubbles", "--rig", "bubblebox-flatport", "--bubbles", "15", "--frames", "12",
                 "--seed", "5", "--out", str(seq), "--no-progress"]) == 0
    vr = load_rig("bubblebox-flatport")
    rig = vr.rig("water")
    cov = _covariance()
    nominal = reconstruct_bundle(load_bundle(_bundle(rig, vr.water_index, d / "b.json", cov)), open_session(seq))
    truth = json.loads((seq / "ground_truth" / "bubbles.json").read_text())
    return {"dir": d, "seq": seq, "vr": vr, "rig": rig, "cov": cov, "nominal": nominal, "truth": truth}


def test_calibration_sigma_predicts_the_errors_of_drawn_calibrations(sim):
    """Reconstruct with 8 bundles drawn from the covariance in a balanced design (delta_j = sum_k H_jk s_k, H an
    8 x 8 Hadamard matrix of +-1, s_k the covariance's one-sigma principal directions: over the draws the
    deltas have exactly the covariance C, so the spread does not hang on the luck of 8 random draws):
    (drawn - nominal) / sigma_calibration over the bubbles and draws has a spread within 0.8-1.25 for every
    quantity. The drawn reconstructions re-run the whole pipeline on the images: nothing shared with the
    linearisation but the bundle."""
    from scipy.linalg import hadamard

    params, C = covariance.parse(sim["cov"], sim["rig"])
    _, S = covariance.principal_directions(params, C)
    assert len(S) == 8
    H = hadamard(8)
    nom = {k: sim["nominal"]["rows"][i] for i, k in _associate(sim["truth"], sim["nominal"]["rows"]).items()}
    assert len(nom) >= 12
    ratio = {q: [] for q in QUANTITIES}
    for j, h in enumerate(H):
        r2 = covariance.perturbed_rig(sim["rig"], params, h @ S)
        rows = reconstruct_bundle(load_bundle(_bundle(r2, sim["vr"].water_index, sim["dir"] / f"d{j}.json",
                                                      sim["cov"])), open_session(sim["seq"]),
                                  ReconstructionOptions(error_bars=False))["rows"]
        for i, k in _associate(sim["truth"], rows).items():
            if k in nom and nom[k]["frames"] == rows[i]["frames"]:
                for q in QUANTITIES:
                    ratio[q].append((_value(rows[i], q) - _value(nom[k], q)) / nom[k][f"{q}_std_calibration"])
    for q in QUANTITIES:
        x = np.asarray(ratio[q])
        assert len(x) >= 0.8 * len(H) * len(nom) and np.all(np.isfinite(x)), q
        # mean y includes tracks with overlap observations (centres on the chord of a merged silhouette, whose
        # midpoint slides along the moved epipolar curve: modelled since issue 19f, 1.42 before)
        assert 0.8 <= np.std(x) <= 1.25, (q, np.std(x))


def test_silhouette_sigma_against_the_truth(sim):
    """With the true calibration, against the simulator's truth: (estimate - truth) / sigma_silhouette has an rms
    within 0.5-1.6 for the rise speed and the height. The sizes' error is the cone fit's bias, not noise
    (docs/reconstruction-outputs.md, "Validation"): the relative volume errors are mostly negative and grow as
    1/d^2, far beyond the data-driven sigma -- reported as a bias, not folded into sigma. When the bias is
    fixed this test fails on purpose: then update the docs and assert the 0.8-1.25 spread for sizes too.
    The combined sigma is the quadrature sum of the two shares; where a share cannot be formed honestly it is
    NaN, so is the combined sigma, and the row's `error_bars_missing` says which share and why (here: a track
    with fewer than 4 clean stereo centres, the rest on merged silhouettes, has no position / rise-speed
    scatter of its own -- docs/reconstruction-outputs.md); every other stereo row has all its error bars."""
    rows, truth = sim["nominal"]["rows"], sim["truth"]
    found = _associate(truth, rows)
    ratio = {q: [] for q in ("rise_speed_m_s", "mean_z_m")}
    e, d, rel_sigma = [], [], []
    for i, k in found.items():
        r, b = rows[i], truth["bubbles"][k]
        z = np.mean([truth["per_frame"][f]["bubbles"][k]["centre_m"][2] for f in r["frames"]])
        tv = {"rise_speed_m_s": b["rise_speed_m_s"], "mean_z_m": z}
        clean = r["n_frames"] - r["overlap_frames"]
        for q in QUANTITIES:
            sil, cal = r[f"{q}_std_silhouette"], r[f"{q}_std_calibration"]
            assert math.isfinite(cal) and cal > 0, (q, r["id"])
            if math.isfinite(sil):
                assert r[f"{q}_std"] == pytest.approx(math.hypot(sil, cal))
            else:
                # the documented rule: NaN with the reason, only for position / rise speed of such a track
                assert math.isnan(r[f"{q}_std"]) and q in ("rise_speed_m_s", "mean_x_m", "mean_y_m", "mean_z_m")
                assert clean < 4 and f"{clean} clean stereo centres" in r["error_bars_missing"], r
        e.append(r["volume_m3"] / b["volume_m3"] - 1.0)
        d.append(b["equivalent_diameter_m"] * 1e3)
        rel_sigma.append(r["volume_m3_std_silhouette"] / r["volume_m3"])
        if not math.isfinite(r["mean_z_m_std_silhouette"]):
            continue
        assert r["error_bars_missing"] == "", r["error_bars_missing"]
        for q in ratio:
            ratio[q].append((_value(r, q) - tv[q]) / r[f"{q}_std_silhouette"])
    for q, x in ratio.items():
        rms = float(np.sqrt(np.mean(np.square(x))))
        assert len(x) >= 12 and 0.5 <= rms <= 1.6, (q, rms)
    e, f, rel_sigma = np.array(e), 1.0 / np.square(d), np.array(rel_sigma)
    k = float(f @ e / (f @ f))                      # e ~ k / d_mm^2
    assert np.all(rel_sigma > 0) and np.mean(e < 0) >= 0.8 and -0.15 <= k <= -0.03, (k, e)
    assert np.median(np.abs(e) / rel_sigma) > 2.0


def test_flux_sigma_is_correlated_over_the_bubbles(sim):
    """The flux's calibration sigma: each principal direction's volume changes summed over the crossing bubbles
    (correlated), so it is close to the sum of the bubbles' sigmas (not sqrt N smaller)."""
    s, rows = sim["nominal"]["summary"], sim["nominal"]["rows"]
    cross = [r for r in rows if r["crossing_time_s"] is not None]
    assert cross and s["flux_m3_s_std_calibration"] > 0
    total = sum(r["volume_m3_std_calibration"] for r in cross) / s["duration_s"]
    quad = math.sqrt(sum(r["volume_m3_std_calibration"] ** 2 for r in cross)) / s["duration_s"]
    assert quad < s["flux_m3_s_std_calibration"] <= total * (1 + 1e-9)
    assert s["flux_m3_s_std_calibration"] > 0.7 * total
    assert s["flux_m3_s_std"] == pytest.approx(math.hypot(s["flux_m3_s_std_calibration"],
                                                          s["flux_m3_s_std_silhouette"]))
    assert s["error_bars"]["calibration_available"] is True


def test_without_covariance_the_calibration_share_is_missing_not_zero(sim, tmp_path):
    """An old bundle (no calibration_covariance): the CLI still exits 0, bubbles.csv has the columns, the
    calibration share and the combined sigma are empty (NaN), the silhouette share is there, and the summary
    says why."""
    b = _bundle(sim["rig"], sim["vr"].water_index, tmp_path / "old.json", None)
    assert load_bundle(b).info.calibration_covariance is None
    out = tmp_path / "out"
    assert main(["reconstruct", str(b), str(sim["seq"]), "--out", str(out), "--no-progress", "--no-plots"]) == 0
    rows = list(csv.DictReader((out / "bubbles.csv").open()))
    stereo = [r for r in rows if r["monocular"] == "false"]
    assert stereo
    for r in stereo:
        for q in QUANTITIES:
            assert r[f"{q}_std_calibration"] in ("", "nan") and r[f"{q}_std"] in ("", "nan")
        assert float(r["volume_m3_std_silhouette"]) > 0
    s = json.loads((out / "summary.json").read_text())
    assert s["error_bars"]["calibration_available"] is False
    assert s["flux_m3_s_std"] is None and s["flux_m3_s_std_calibration"] is None
    assert any("calibration_covariance" in n for n in s["notes"])


def test_error_bars_do_not_change_the_results(sim):
    res = reconstruct_bundle(load_bundle(sim["dir"] / "b.json"), open_session(sim["seq"]),
                             ReconstructionOptions(error_bars=False))
    a, b = res["rows"], sim["nominal"]["rows"]
    assert len(a) == len(b)
    for r, s in zip(a, b):
        assert not any(k.endswith("_std") or "_std_" in k for k in r)
        assert r["volume_m3"] == s["volume_m3"] and r["path_m"] == s["path_m"]


def test_covariance_section_checks_and_pose_convention(sim):
    rig, cov = sim["rig"], sim["cov"]
    bad = dict(cov, covariance=(-np.asarray(cov["covariance"])).tolist())
    with pytest.raises(BundleError, match="positive semi-definite"):
        covariance.parse(bad, rig)
    with pytest.raises(BundleError, match="no parameter"):
        covariance.parse(dict(cov, parameters=[dict(cov["parameters"][0], name="qq")] + cov["parameters"][1:]), rig)
    # adjustment names -> section: target poses dropped, camera blocks kept with their covariance
    names = ["camera_pose[cam1].rx", "target_pose[0].tx", "lens[cam0].fx"]
    C = np.diag([1e-8, 1e-6, 0.25])
    sec = covariance.section(names, C)
    assert [p["block"] for p in sec["parameters"]] == ["pose", "lens"]
    assert np.allclose(sec["covariance"], np.diag([1e-8, 0.25]))
    # a pose step rx turns cam1 about the rig x axis through its centre (independent: the rotation matrix)
    params = [{"camera": "cam1", "block": "pose", "name": "rx"}]
    r2 = covariance.perturbed_rig(rig, params, [0.01])
    T0, T1 = rig.rig_from_camera["cam1"], r2.rig_from_camera["cam1"]
    c, s = math.cos(0.01), math.sin(0.01)
    Rx = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    assert np.allclose(T1[:3, 3], T0[:3, 3]) and np.allclose(T1[:3, :3], Rx @ T0[:3, :3])
