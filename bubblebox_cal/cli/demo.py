"""`bubblebox-cal demo`: the main job on the built-in Bubble Box, end to end on the virtual tank.

The demo is a list of steps (`STEPS`): each is (name, function(ctx) -> one-line summary), run in order with a
shared context (`ctx["out"]` the output folder, `ctx["json"]`, results stored under the step's name): render
the virtual tank sessions, caustic checks, calibrate, set the world frame, validate, write the bundle and
deploy it, simulate bubbles through the same rig, reconstruct them with the deployed bundle, check its health on
the same footage. Every step that has a report writes it in its folder; demo-output/report.html links them.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from bubblebox_cal.cli.options import add_detector_argument

HELP = "run the main job on the built-in virtual tank and print the verdict"

# The Bubble Box corridor seen by the default cameras: from just behind the acrylic wall (0.106 m along the
# port normal; 0.110 m keeps every pixel's nearest sample in the corridor despite the 1.5° tilt) to the back
# plate (0.306 m).
CORRIDOR_RANGE_M = (0.110, 0.306)


def add_arguments(p):
    p.add_argument("--out", default="demo-output", help="output folder (default: demo-output)")
    add_detector_argument(p)


def _caustic_step(default_name: str):
    def step(ctx) -> str:
        from bubblebox_cal.analysis.caustic_plot import plot_check
        from bubblebox_cal.cli.caustic_check import report_text, run_check
        from bubblebox_cal.simulation.default_cameras import DEEP_SEA_WATER, default_camera

        cam = default_camera(default_name)
        r = run_check(cam, CORRIDOR_RANGE_M, deploy=DEEP_SEA_WATER)
        out: Path = ctx["out"]
        png = out / f"caustic-{default_name}.png"
        plot_check(r, png, title=f"default:{default_name}")
        doc = {"camera": f"default:{default_name}", **r.to_dict(), "plot": str(png)}
        from bubblebox_core.atomic import atomic_write_json

        atomic_write_json(out / f"caustic-{default_name}.json", json.loads(json.dumps(doc, default=float)))
        ctx[f"caustic-{default_name}"] = doc
        if not ctx.get("json"):
            print(report_text(f"default:{default_name}", cam, r, DEEP_SEA_WATER))
            print(f"heat map: {png}\n")
        return (f"{r.verdict} (worst {r.max_reprojection_error_px:.3g} px, threshold {r.threshold_px:g} px; "
                f"caustic {r.caustic_axial_extent_m * 1e3:.3g} x {r.caustic_radial_extent_m * 1e3:.3g} mm)")
    return step


DEMO_RIG = "bubblebox-flatport"
DEMO_TARGET = "charuco:10x7:0.020:0.015:DICT_5X5_100"  # 20 x 14 cm: fits the 20 cm corridor


DEMO_BUBBLES = {"bubbles": 15, "frames": 40, "seed": 4}
# the demo's targets for the reconstruction against the truth (docs/reconstruction.md)
TARGETS = {"rise_speed_rel": 0.01, "volume_rel": 0.03, "recall": 0.97}


def _session_step(medium: str, n_poses: int):
    """Render a virtual-tank session of the flat-port Bubble Box: in air without housings (for the lenses), or
    in water through the ports and the acrylic corridor wall (for the housings and the rig)."""
    def step(ctx) -> str:
        from bubblebox_cal.calibration.targets import parse_target
        from bubblebox_cal.simulation.board_sessions import simulate_session
        from bubblebox_cal.simulation.rig_file import load_rig

        out: Path = ctx["out"] / f"{medium}-session"
        vrig = load_rig(DEMO_RIG)
        s = simulate_session(out, vrig, parse_target(DEMO_TARGET), n_poses, seed=1 if medium == "air" else 2,
                             medium=medium, housing="none" if medium == "air" else "housing", supersample=2,
                             overwrite=True, progress=not ctx.get("json"), durable=False,
                             reference="plumb" if medium == "water" else None)
        ctx[f"{medium}-session"] = {"session": str(out), **s}
        ctx["vrig"] = vrig
        cov = ", ".join(f"{k} {v:.0%}" for k, v in s["coverage"].items())
        return f"{s['images']} images in {out} (image coverage {cov}), ground truth in {out}/ground_truth"
    return step


def _intrinsics_step(ctx) -> str:
    """Detect the board in the in-air session and calibrate each lens (OpenCV backend, OPENCV model); each lens's
    camera file, plots and report in intrinsics/CAMERA/."""
    from bubblebox_cal.calibration.board_detection import detect_session
    from bubblebox_cal.calibration.intrinsics import calibrate_intrinsics
    from bubblebox_cal.calibration.intrinsics import write_outputs as write_intrinsics
    from bubblebox_cal.calibration.targets import parse_target
    from bubblebox_cal.simulation.board_sessions import load_ground_truth
    from bubblebox_core.session import open_session

    path = ctx["air-session"]["session"]
    sess = open_session(path)
    board = parse_target(DEMO_TARGET)
    det = detect_session(sess, board, progress=not ctx.get("json"), **ctx.get("detection", {}))
    truth = load_ground_truth(path)["rig"]
    ctx["lens"], parts = {}, []
    for c in sess.cameras:
        info = sess.camera_info(c)
        res = calibrate_intrinsics(det.observations(c), board, (info.width, info.height), backend="opencv",
                                   model="OPENCV", source=f"{path} {c}", uncertainty_distance_m=None)
        ctx["lens"][c] = res.lens
        w = write_intrinsics(res, ctx["out"] / "intrinsics" / c, name=c, source=f"{path} {c}")
        _add_report(ctx, f"intrinsics of {c}", w["html"], w["plots"])
        f_est, f_true = res.lens.intrinsics(), truth.cameras[c].lens.intrinsics()
        df = 100 * abs(f_est[0] / f_true[0] - 1)
        dc = float(np.hypot(*(f_est[2:] - f_true[2:])))
        parts.append(f"{c} RMS {res.rms_px:.3f} px, focal {df:.3f} % and centre {dc:.2f} px off the truth")
    return "; ".join(parts)


def _stereo_step(ctx) -> str:
    """Housings + rig from the water session, from nominal ports (design sizes, normal along the optical axis);
    cameras, residual plots and report in stereo/. The model to use is the caustic check's: the stereo step's
    perspective-only fit is reported as a figure beside it (`flatport_recommendation`)."""
    from bubblebox_cal.calibration.outputs import write_outputs
    from bubblebox_cal.calibration.session_views import views_from_session
    from bubblebox_cal.calibration.targets import parse_target
    from bubblebox_cal.calibration.workflows import calibrate_stereo
    from bubblebox_cal.geometry.camera import Camera
    from bubblebox_cal.geometry.housings.flat import FlatPort
    from bubblebox_cal.geometry.poses import invert, rt_from_matrix
    from bubblebox_cal.simulation.board_sessions import load_ground_truth

    path = ctx["water-session"]["session"]
    board = parse_target(DEMO_TARGET)
    truth = load_ground_truth(path)["rig"]
    nominal = {}
    for c in truth.names:
        h = truth.cameras[c].housing  # design sizes and indices; the tilt and the distance are calibrated
        nominal[c] = Camera(ctx["lens"][c], FlatPort([0, 0, 1], round(h.distance, 3), h.layers, h.outer_index,
                                                     h.inner_index))
    names, views = views_from_session(path, board, progress=not ctx.get("json"), **ctx.get("detection", {}))
    rep = calibrate_stereo(nominal, views, refine_housings=True, n_samples=50)
    ctx["stereo"], ctx["views"] = rep, views
    r = rep.result
    c0, c1 = truth.names[:2]
    err = invert(truth.camera_from_rig(c0) @ truth.rig_from_camera[c1]) @ r.rig_from_camera[c1]
    lines = [f"RMS {r.rms_px:.3f} px over {len(views)} views; rig error {np.linalg.norm(err[:3, 3]) * 1e3:.3f} mm, "
             f"{np.degrees(np.linalg.norm(rt_from_matrix(err)[0])):.4f}°"]
    for c in truth.names:
        h, ht = r.cameras[c].housing, truth.cameras[c].housing
        ang = np.degrees(np.arccos(np.clip(h.normal @ ht.normal, -1, 1)))
        lines.append(f"{c} port distance {h.distance * 1e3:.3f} mm (truth {ht.distance * 1e3:.3f}), "
                     f"normal {ang:.3f}° off the truth")
    rec = flatport_recommendation(ctx["caustic-flatport"], rep.perspective, r.rms_px)
    ctx["recommendation"] = rec
    rep.trust = rec["text"]
    if rec["perspective_rms_px"] is not None:
        lines.append(f"perspective-only fit over these views: RMS {rec['perspective_rms_px']:.3f} px vs "
                     f"{r.rms_px:.3f} px refractive (a figure; the caustic check decides the model)")
    doc = write_outputs(rep, ctx["out"] / "stereo")
    _add_report(ctx, "housings + stereo", doc["report"], [ctx["out"] / "stereo" / f for f in doc.get("plots", [])])
    if not ctx.get("json"):
        print("stereo calibration vs truth:\n  " + "\n  ".join(lines) + "\n")
    return "; ".join(lines)


def flatport_recommendation(caustic: dict, perspective: dict | None, refractive_rms_px: float) -> dict:
    """The one model recommendation for the flat port. The caustic check decides: it is the worst reprojection
    error of the best perspective model over every pixel and the whole corridor depth. The stereo step's
    perspective-only RMS averages over the pixels and depths where the board was, where a perspective model
    absorbs most of the refraction, so a close RMS there does not make perspective safe elsewhere."""
    p = (perspective or {}).get("rms_px")
    refr = caustic["verdict"] == "refractive-required"
    worst, thr = caustic["max_reprojection_error_px"], caustic["threshold_px"]
    text = (f"{'refractive' if refr else 'either (perspective is enough)'}: the caustic check's worst perspective "
            f"error over the corridor is {worst:.3g} px ({'above' if refr else 'within'} the {thr:g} px threshold)")
    if p is not None:
        text += (f"; over the calibration views a perspective-only fit has RMS {p:.3f} px vs {refractive_rms_px:.3f}"
                 " px refractive, an average over where the board was, not the worst pixel")
    return {"model": "refractive" if refr else "either", "text": text, "caustic_verdict": caustic["verdict"],
            "caustic_worst_px": worst, "caustic_threshold_px": thr, "perspective_rms_px": p,
            "refractive_rms_px": float(refractive_rms_px)}


def _add_report(ctx, label: str, report, plots=()):
    ctx.setdefault("reports", []).append((label, Path(report), [Path(p) for p in plots]))


def _bundle_step(ctx) -> str:
    """Validate the calibrated rig on the water session (validation/report.html), write the bundle, deploy it to
    a local 'box' folder."""
    from types import SimpleNamespace

    from bubblebox_cal.bundle import deploy as deploy_mod
    from bubblebox_cal.bundle.build import build_bundle
    from bubblebox_cal.calibration.targets import parse_target
    from bubblebox_cal.cli.validate import write_html_report
    from bubblebox_cal.geometry.rig import Rig

    r = ctx["stereo"].result
    rig = Rig(dict(r.cameras), dict(r.rig_from_camera))
    obs: dict = {}
    for v in ctx["views"]:
        obs.setdefault(v.camera, {})[v.frame] = (v.ids, v.pixels)
    out = ctx["out"]
    from bubblebox_cal.bundle.validation import load_profile
    from bubblebox_cal.bundle.world_board import world_from_views

    profile = load_profile(None)
    profile["kfold_folds"] = 3  # held-out frames: does the calibration generalize?
    ref = ctx["water-session"]["reference_frame"]   # the board hung plumb at the corridor centre
    world = world_from_views(rig, ctx["views"], ref, parse_target(DEMO_TARGET), "plumb",
                             source_name=ctx["water-session"]["session"])
    from bubblebox_cal.bundle.covariance import section as covariance_section

    cov = covariance_section(*(r.camera_covariance or (r.parameter_names, r.covariance)), rms_px=r.rms_px)
    doc, path = build_bundle(rig, out=out / "bundle", water=float(ctx["vrig"].water_index), method="calibration",
                             calibration_covariance=cov,
                             observations=obs, board=parse_target(DEMO_TARGET), profile=profile,
                             session=ctx["water-session"]["session"], world=world,
                             notes="bubblebox demo on the built-in virtual tank (bubblebox-flatport)")
    v = doc["validation"]
    (out / "validation").mkdir(exist_ok=True)
    _add_report(ctx, "validation of the bundle", write_html_report(
        out / "validation" / "report.html", v, doc, path, path,
        SimpleNamespace(session=ctx["water-session"]["session"], observations=None)))
    line = (f"bundle {path}: {v['verdict']} ({v.get('reason', '')}); world frame from the plumb board view "
            f"{ref} (up +- {world['up_sigma_deg']:.4f} deg)")
    if v["verdict"] == "PASS":
        st = deploy_mod.deploy(path, deploy_mod.parse_target(str(out / "box")), init=True)
        active = st.get('active') or {}
        line += f"; deployed to {out / 'box'} (active: bundles/{active.get('name', '?')})"
    ctx["verdict"] = v["verdict"]
    return line


def _bubbles_step(ctx) -> str:
    """A bubble sequence through the same virtual rig as the calibration sessions, with its ground truth."""
    from bubblebox_cal.simulation.bubbles import random_bubbles, simulate_sequence

    out = ctx["out"] / "bubbles"
    vrig = ctx["vrig"]
    b = random_bubbles(DEMO_BUBBLES["bubbles"], seed=DEMO_BUBBLES["seed"], frames=DEMO_BUBBLES["frames"])
    truth = simulate_sequence(vrig.rig("water"), out, b, frames=DEMO_BUBBLES["frames"], seed=DEMO_BUBBLES["seed"],
                              rig_name=DEMO_RIG, overwrite=True)
    ctx["bubbles"] = {"session": out, "truth": truth}
    t = truth["summary"]
    return (f"{t['bubbles']} bubbles, {DEMO_BUBBLES['frames']} frames in {out} (mean volume "
            f"{t['mean_volume_m3'] * 1e9:.2f} mm^3, mean rise {t['mean_rise_speed_m_s'] * 100:.2f} cm/s; ground "
            f"truth in {out}/ground_truth)")


def _reconstruct_step(ctx) -> str:
    """Reconstruct with the bundle as deployed on the demo box; compare with the truth; targets decide."""
    from bubblebox_cal.bundle.loader import load_bundle
    from bubblebox_cal.geometry.poses import invert
    from bubblebox_cal.reconstruction.outputs import write_outputs
    from bubblebox_cal.reconstruction.pipeline import reconstruct_bundle
    from bubblebox_core.session import open_session

    out = ctx["out"]
    if ctx.get("verdict") != "PASS":
        return "skipped: no deployed bundle"
    rig = load_bundle(out / "box" / "active")
    seq, truth = ctx["bubbles"]["session"], ctx["bubbles"]["truth"]
    result = reconstruct_bundle(rig, open_session(seq))
    s = result["summary"]
    s["bundle"] = {"path": str(rig.info.path), "bundle_id": rig.info.bundle_id, "verdict": rig.verdict,
                   "sha256": rig.info.sha256}
    w = write_outputs(result, out / "reconstruction", truth=seq / "ground_truth" / "bubbles.json")
    _add_report(ctx, "reconstruction", w["report.html"], [p for n, p in w.items() if n.endswith(".png")])
    # the truth in the bundle's world frame: tank -> camera 0 (the calibrated rig's frame) -> bundle world
    tank_to_world = rig.world_from_rig @ invert(ctx["vrig"].rig("water").rig_from_camera["cam0"])
    rows = [r for r in result["rows"] if not r["monocular"]]
    found = set()
    for r in rows:
        P = np.asarray(r["path_m"])
        T = np.array([[b["centre_m"] for b in truth["per_frame"][f]["bubbles"]] for f in r["frames"]])
        T = T @ tank_to_world[:3, :3].T + tank_to_world[:3, 3]
        d = np.linalg.norm(T - P[:, None, :], axis=2).mean(0)
        if d.min() < 0.0015:
            found.add(int(d.argmin()))
    z = np.array([[b["centre_m"][2] for b in f["bubbles"]] for f in truth["per_frame"]])
    true_flux = sum(b["volume_m3"] for b in truth["bubbles"] if z[0, b["id"]] < 0 <= z[-1, b["id"]]) / s["duration_s"]
    t = truth["summary"]
    got = {"count": len(rows), "mean_volume_m3": float(np.mean([r["volume_m3"] for r in rows])) if rows else None,
           "total_volume_m3": float(sum(r["volume_m3"] for r in rows)),
           "mean_rise_speed_m_s": s["mean_rise_speed_m_s"], "flux_m3_s": s["flux_m3_s"],
           "recall": len(found) / len(truth["bubbles"])}
    want = {"count": len(truth["bubbles"]), "mean_volume_m3": t["mean_volume_m3"],
            "total_volume_m3": t["total_volume_m3"], "mean_rise_speed_m_s": t["mean_rise_speed_m_s"],
            "flux_m3_s": true_flux}
    err = {k: (got[k] / want[k] - 1 if got[k] is not None and want[k] else None) for k in want}
    ok = (err["mean_rise_speed_m_s"] is not None and abs(err["mean_rise_speed_m_s"]) <= TARGETS["rise_speed_rel"]
          and err["mean_volume_m3"] is not None and abs(err["mean_volume_m3"]) <= TARGETS["volume_rel"]
          and abs(err["total_volume_m3"]) <= TARGETS["volume_rel"] and got["recall"] >= TARGETS["recall"])
    ctx["reconstruction"] = {"result": got, "truth": want, "error": err, "targets": TARGETS, "met": ok}
    if not ok:
        ctx["verdict"] = "FAIL"
    lines = [f"count {got['count']} stereo (truth {want['count']}), recall {got['recall']:.1%}"]
    for k, unit, scale in (("mean_volume_m3", "mm^3", 1e9), ("total_volume_m3", "mm^3", 1e9),
                           ("mean_rise_speed_m_s", "cm/s", 100), ("flux_m3_s", "mL/min", 6e7)):
        lines.append(f"{k} {got[k] * scale:.3f} {unit} (truth {want[k] * scale:.3f}, {err[k]:+.2%})")
    lines.append(f"vertical {s['up_source']}, rise direction {s['up_deviation_deg']:.2f} deg off it; targets "
                 f"(rise 1 %, volumes 3 %, recall 97 %) {'met' if ok else 'MISSED'}")
    if not ctx.get("json"):
        print(f"reconstruction vs truth ({out / 'reconstruction'}):\n  " + "\n  ".join(lines) + "\n")
    return "; ".join(lines)


def _health_step(ctx) -> str:
    """The field health check of the deployed bundle on the same bubble footage (health/report.html)."""
    from bubblebox_cal.bundle.loader import load_bundle
    from bubblebox_cal.cli.health import write_html_report
    from bubblebox_cal.reconstruction import health
    from bubblebox_cal.reconstruction.options import ReconstructionOptions
    from bubblebox_core.session import open_session

    out = ctx["out"]
    if ctx.get("verdict") != "PASS":
        return "skipped: no deployed bundle"
    rig = load_bundle(out / "box" / "active")
    session = open_session(ctx["bubbles"]["session"])
    rep = health.check(rig, session, ReconstructionOptions(cams=tuple(rig.names[:2])))
    _add_report(ctx, "field health check", write_html_report(rep, rig, session, out / "health"))
    ctx["health"] = rep.verdict
    return f"{rep.verdict} (" + ", ".join(f"{c['name']} {c['status']}" for c in rep.checks) + ")"


def _gopro_step(ctx) -> str:
    """The paper's GoPro remark (§2.2.2): perspective is fine in the central bubble area, not in the corners."""
    from bubblebox_cal.analysis.caustic_plot import plot_check
    from bubblebox_cal.cli.caustic_check import run_check
    from bubblebox_cal.simulation.default_cameras import gopro_flat_camera

    cam = gopro_flat_camera()
    rng = (0.15, 0.35)  # the gopro-tank scene, ~25 cm from the cameras
    whole = run_check(cam, rng)
    roi = (480.0, 260.0, 800.0, 460.0)
    centre = run_check(cam, rng, roi=roi)
    png = ctx["out"] / "caustic-gopro-centre.png"
    plot_check(centre, png, title=f"default:gopro, whole image {whole.verdict.upper()} (worst "
                                  f"{whole.max_reprojection_error_px:.3g} px); central region")
    line = (f"whole image {whole.verdict} (worst {whole.max_reprojection_error_px:.3g} px), central "
            f"{roi[2] - roi[0]:g} x {roi[3] - roi[1]:g} px region {centre.verdict} "
            f"(worst {centre.max_reprojection_error_px:.3g} px)")
    ctx["caustic-gopro"] = {"whole": whole.to_dict(), "centre": centre.to_dict(), "plot": str(png)}
    if not ctx.get("json"):
        print(f"GoPro-class flat housing, z = {rng[0]}...{rng[1]} m: {line}\nheat map: {png}\n")
    return line
STEPS = [
    ("caustic-check flat port (air | glass | water | acrylic wall | water)", _caustic_step("flatport")),
    ("caustic-check dome port (10 cm, decentred)", _caustic_step("dome")),
    ("caustic-check GoPro flat housing, whole image vs centre", _gopro_step),
]
STEPS[:0] = [("virtual tank: in-air session (bubblebox-flatport lenses, 16 poses)", _session_step("air", 16)),
             ("virtual tank: water session (through the ports and the acrylic wall, 24 poses)",
              _session_step("water", 24))]
STEPS += [("intrinsics from the in-air session", _intrinsics_step),
          ("housings + stereo from the water session (refractive)", _stereo_step),
          ("validate, write the bundle, deploy", _bundle_step),
          ("virtual tank: bubble sequence through the same rig", _bubbles_step),
          ("reconstruct with the deployed bundle, against the truth", _reconstruct_step),
          ("field health check of the deployed bundle on the bubble footage", _health_step)]


def run(args) -> int:
    from bubblebox_core.cli import emit
    from bubblebox_core.errors import InputError

    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"--out {out}: cannot create the output folder ({e.strerror})") from None
    from bubblebox_cal.cli.options import detection_kwargs

    # the demo's sessions are written inside --out, so their detections.json stay there too
    ctx = {"out": out, "json": getattr(args, "json", False), "detection": detection_kwargs(args)}
    summary = []
    for name, fn in STEPS:
        t0 = time.perf_counter()
        line = fn(ctx)
        summary.append({"step": name, "result": line, "seconds": round(time.perf_counter() - t0, 2)})
    text = "\n".join(["bubblebox demo summary:"] + [f"  {s['step']}: {s['result']}" for s in summary]
                     + [f"outputs in {out}/"])
    verdict = ctx.get("verdict", "NOT_VALIDATED")
    rec = ctx.get("recommendation")
    if rec:
        text += f"\nrecommendation for the flat port: {rec['text']}"
    report = write_html_report(ctx, summary, verdict)
    text += f"\nreport: {report}\nverdict: {verdict}"
    emit(args, {"out": str(out), "steps": summary, "verdict": verdict, "recommendation": rec,
                "reconstruction": ctx.get("reconstruction"), "report": str(report)}, text)
    return 0 if verdict == "PASS" else 1


def write_html_report(ctx, summary, verdict: str) -> Path:
    """demo-output/report.html: the verdict, the flat-port recommendation with its figures, every step's line
    and time, the caustic heat maps, links to every step's report and plots."""
    import os
    import sys

    from bubblebox_core.html_report import write_report

    out: Path = ctx["out"]
    figures = []
    rec = ctx.get("recommendation")
    if rec:
        figures += [{"name": "flat port: model to use", "value": rec["model"], "reason": rec["text"]},
                    {"name": "caustic check: worst perspective error over the corridor", "camera": "flatport",
                     "value": rec["caustic_worst_px"], "unit": "px", "threshold": rec["caustic_threshold_px"],
                     "status": "FAIL" if rec["model"] == "refractive" else "PASS",
                     "reason": "perspective-only model vs the refractive truth"},
                    {"name": "stereo: perspective-only fit RMS over the views", "value": rec["perspective_rms_px"],
                     "unit": "px", "reason": "a figure, not a verdict: an average over where the board was"},
                    {"name": "stereo: refractive fit RMS over the views", "value": rec["refractive_rms_px"],
                     "unit": "px"}]
    rc = ctx.get("reconstruction")
    if rc:
        for key, target in (("mean_rise_speed_m_s", TARGETS["rise_speed_rel"]), ("mean_volume_m3",
                                                                                 TARGETS["volume_rel"]),
                            ("total_volume_m3", TARGETS["volume_rel"]), ("flux_m3_s", None)):
            e = rc["error"].get(key)
            figures.append({"name": f"reconstruction: {key} against the truth", "unit": "relative", "value": e,
                            "threshold": target, "status": None if target is None or e is None else
                            ("PASS" if abs(e) <= target else "FAIL")})
        figures.append({"name": "reconstruction: recall", "value": rc["result"]["recall"],
                        "threshold": f"at least {TARGETS['recall']:g}",
                        "status": "PASS" if rc["result"]["recall"] >= TARGETS["recall"] else "FAIL"})
    links = []
    for label, rep, plots in ctx.get("reports", []):
        links.append((f"{label}: report", os.path.relpath(rep, out)))
        links += [(f"{label}: {p.name}", os.path.relpath(p, out)) for p in plots]
    images = [(ctx[k]["plot"], f"caustic check {k.split('-', 1)[1]}") for k in
              ("caustic-flatport", "caustic-dome", "caustic-gopro") if k in ctx]
    nxt = (["run it on the real box: the same steps with `bubblebox-cal intrinsics`, `stereo`, `validate`, "
            "`deploy`, `reconstruct`"] if verdict == "PASS" else
           ["read the step reports below: the first step that missed its target says what is wrong"])
    return write_report(out / "report.html", title="bubblebox demo", command=" ".join(sys.argv), verdict=verdict,
                        summary=rec["text"] if rec else "", figures=figures, images=images, links=links,
                        next_steps=nxt, tables=[("steps", ["step", "result", "seconds"],
                                                 [[s["step"], s["result"], s["seconds"]] for s in summary])])
