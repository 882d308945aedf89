"""Render a whole virtual capture session: images in the layout real capture writes, ground truth beside them.

Layout: docs/session-format.md (written through `bubblebox_core.session.SessionWriter`), plus::

    SESSION/ground_truth/
      rig.json        the true rig (Rig.to_dict: lens, housing, rig_from_camera per camera; cam0_from_camera),
                      the medium, the water index and the parsed rig description
      board.json      the board (spec, sizes) and its corner points in the board frame (m)
      frames.jsonl    one line per frame, appended after its images: rig_from_board and, per camera,
                      camera_from_board, the exact corner pixels (null where no projection exists), visible,
                      whether the camera captured the frame, blur of the frame
      summary.json    written at the end: counts, coverage per camera, timings

`load_ground_truth(session_dir)` reads it back.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np

from bubblebox_cal.calibration.targets import Board, parse_target
from bubblebox_cal.geometry.rig import Rig
from bubblebox_cal.simulation import pose_generators
from bubblebox_cal.simulation.render import (
    Defocus,
    Lighting,
    PlateBackdrop,
    apply_sensor,
    camera_rays,
    corner_ground_truth,
    render_radiance,
)
from bubblebox_cal.simulation.rig_file import VirtualRig
from bubblebox_cal.simulation.sessions import GROUND_TRUTH, SimulatedSession, with_options
from bubblebox_core.session import CameraInfo

TRIGGER_PERIOD_S = 0.5          # 2 Hz calibration trigger
EXPOSURE_S = {"water": 0.002, "air": 0.010}
FULL_WELL_ELECTRONS = 10000.0


def _null_nan(a: np.ndarray) -> list:
    return [[None if not math.isfinite(v) else float(v) for v in row] for row in np.asarray(a, float)]


@dataclasses.dataclass(frozen=True)
class BoardSessionOptions:
    """How a board session is simulated and written.

    seed: the random seed (same seed, same session). medium: "water" (the rig's water, back-lit plates) or
    "air" (the housings in air, or `housing="none"`: the bare lenses; a grey lab behind the board).
    kind: "good" or one of `pose_generators.BAD_KINDS`. supersample: s x s rays per pixel.
    noise_sigma: read noise (8-bit DN); realistic adds shot noise, vignetting and uneven light.
    blur_sigma_px: the lens' own blur (Gaussian, px) in every frame. jpeg_quality: pass every image through
    JPEG at that quality (then stored losslessly as PNG). video_codec: pass each camera's frame sequence
    through that video codec (FourCC, e.g. "mp4v"); the images are then written after all frames are
    rendered (a video is compressed as a whole). defocus: `render.Defocus` (depth of field) for every frame.
    overwrite: replace a session in `out`; progress: a progress bar; durable: fsync every file.
    reference: "plumb" or "level": one more, last frame with the board hung plumb (rows horizontal, top up) or
    laid level (face up) at the corridor centre, seen by every camera: the reference view a world frame is set
    from (its frame index is the summary's `reference_frame`).
    """
    seed: int = 0
    medium: str = "water"
    housing: str = "housing"
    kind: str = "good"
    supersample: int = 3
    noise_sigma: float = 1.0
    blur_sigma_px: float = 0.6
    realistic: bool = True
    jpeg_quality: int | None = None
    video_codec: str | None = None
    defocus: Defocus | None = None
    overwrite: bool = False
    progress: bool = True
    durable: bool = True
    reference: str | None = None


def simulate_session(out: str | Path, vrig: VirtualRig, board: Board, n_poses: int,
                     options: BoardSessionOptions | None = None, **fields) -> dict:
    """Plan `n_poses` board poses, render every camera, write the session to `out`; returns a summary.

    `options` (default `BoardSessionOptions()`); keyword `fields` replace single options
    (`simulate_session(out, vrig, board, 8, seed=2, medium="air")`).
    """
    from bubblebox_core.progress import progress_bar

    op = with_options(options, BoardSessionOptions, fields)
    medium, supersample, video_codec = op.medium, op.supersample, op.video_codec
    rng = np.random.default_rng(op.seed)
    rig = vrig.rig(medium, op.housing)
    names = rig.names
    plans = pose_generators.plan_session(rig, board, n_poses, kind=op.kind, medium=medium,
                                         corridor=vrig.corridor, rng=rng)
    if op.reference is not None:
        plans.append(pose_generators.FramePlan(pose_generators.reference_board_pose(rig, board, op.reference),
                                               list(names), mode=f"reference:{op.reference}"))
    lighting = Lighting.water(op.realistic) if medium == "water" else Lighting.air(op.realistic)
    if medium == "water":
        lighting = Lighting(background=lighting.background, vignetting=lighting.vignetting)
    backdrops = {n: PlateBackdrop(vrig.plates, rig.camera_from_rig(n), vrig.surround_level)
                 for n in names} if medium == "water" else {n: None for n in names}
    cams = [CameraInfo(n, rig.cameras[n].width, rig.cameras[n].height, "Mono8", serial=f"virtual-{n}",
                       model=f"virtual {rig.cameras[n].lens.name}"
                       + (f" + {rig.cameras[n].housing.kind} port" if rig.cameras[n].housing else ""))
            for n in names]
    meta = {"rig": vrig.name, "rig_source": vrig.source, "target": board.spec, "seed": int(op.seed),
            "kind": op.kind, "housing": op.housing, "supersample": int(supersample),
            "noise_sigma_dn": float(op.noise_sigma), "jpeg_quality": op.jpeg_quality, "video_codec": video_codec,
            "poses": int(n_poses), "defocus": None if op.defocus is None else
            {"aperture_m": op.defocus.aperture_m, "focus_m": op.defocus.focus_m}}
    t0 = time.monotonic()
    summary = {"frames": len(plans), "images": 0, "visible_corners": {n: 0 for n in names}}
    with SimulatedSession(out, cams, source="virtual-tank", medium=medium, meta=meta, overwrite=op.overwrite,
                          durable=op.durable) as w:
        w.write_truth("rig.json", _rig_truth(rig, vrig, medium, op.housing))
        w.write_truth("board.json", {**board.to_dict(), "corner_points_m": board.corner_points().tolist()})
        rays_cache: dict[str, object] = {}
        coverage_px = {n: [] for n in names}
        pending: list[tuple[str, int, np.ndarray]] = []  # video mode: images wait for the whole sequence
        pending_gt: list[dict] = []
        with w.truth_lines("frames.jsonl") as append_truth:
            bar = progress_bar(sum(len(p.cameras) for p in plans), f"simulate {vrig.name}", "image",
                               disable=not op.progress)
            for i, plan in enumerate(plans):
                blur_px = plan.blur_sigma_px or op.blur_sigma_px
                record = {"frame": i, "rig_from_board": plan.rig_from_board.tolist(), "mode": plan.mode,
                          "blur_sigma_px": blur_px, "motion_blur_px": plan.motion_blur_px, "cameras": {}}
                for n in names:
                    cam = rig.cameras[n]
                    cfb = rig.camera_from_rig(n) @ plan.rig_from_board
                    px, vis = corner_ground_truth(cam, cfb, board, backdrops[n])
                    captured = n in plan.cameras
                    record["cameras"][n] = {"camera_from_board": cfb.tolist(), "corners_px": _null_nan(px),
                                            "visible": vis.tolist(), "captured": captured}
                    if not captured:
                        continue
                    key = json.dumps(cam.to_dict(), sort_keys=True)
                    if key not in rays_cache:
                        bar.set_postfix_str(f"back-projecting {n}'s rays")
                        rays_cache[key] = camera_rays(cam, supersample)
                        bar.set_postfix_str("")
                    radiance, _ = render_radiance(cam, cfb, board, supersample=supersample, rays=rays_cache[key],
                                                  lighting=lighting, backdrop=backdrops[n], defocus=op.defocus)
                    image = apply_sensor(radiance, blur_sigma_px=blur_px, motion_blur_px=plan.motion_blur_px,
                                         motion_blur_angle_rad=plan.motion_blur_angle_rad,
                                         noise_sigma=op.noise_sigma,
                                         full_well_electrons=FULL_WELL_ELECTRONS if op.realistic else None,
                                         jpeg_quality=op.jpeg_quality, rng=rng)
                    if video_codec:
                        pending.append((n, i, image))
                    else:
                        _write(w, n, i, image, medium)
                    summary["images"] += 1
                    summary["visible_corners"][n] += int(vis.sum())
                    coverage_px[n].append(px[vis])
                    bar.update(1)
                if video_codec:
                    pending_gt.append(record)
                else:
                    append_truth(record)
            bar.close()
            if video_codec:
                from bubblebox_cal.simulation.compression import video_roundtrip

                for n in names:
                    mine = [p for p in pending if p[0] == n]
                    decoded = video_roundtrip([p[2] for p in mine], video_codec, fps=1.0 / TRIGGER_PERIOD_S)
                    for (_, i, _), image in zip(mine, decoded):
                        _write(w, n, i, image, medium)
                for record in pending_gt:
                    append_truth(record)
        summary["coverage"] = {n: pose_generators.coverage_fraction(
            rig, n, np.concatenate(coverage_px[n]) if coverage_px[n] else np.zeros((0, 2)),
            np.ones(sum(len(c) for c in coverage_px[n]), bool)) for n in names}
        summary["stereo_frames"] = sum(
            1 for p in plans if len(p.cameras) > 1 and p.mode == "stereo")
        if op.reference is not None:
            summary["reference_frame"] = len(plans) - 1
        summary["seconds"] = round(time.monotonic() - t0, 2)
        w.write_truth("summary.json", summary)
    return summary


def _write(w: SimulatedSession, name: str, i: int, image: np.ndarray, medium: str) -> None:
    w.write_frame(name, i, image, timestamp_s=i * TRIGGER_PERIOD_S, host_time_s=time.time(),
                  exposure_s=EXPOSURE_S[medium], gain_db=0.0, trigger_count=i)


def _rig_truth(rig, vrig: VirtualRig, medium: str, housing: str) -> dict:
    d = rig.to_dict()
    first = rig.names[0]
    for c in d["cameras"]:
        c[f"{first}_from_camera"] = (rig.camera_from_rig(first) @ rig.rig_from_camera[c["name"]]).tolist()
        c["world_from_camera"] = rig.rig_from_camera[c["name"]].tolist()
    # the virtual tank's rig frame is the world (+z up, origin at the corridor centre): a calibrated rig in
    # camera 0's frame has the true world_from_rig = world_from_camera of camera 0
    d.update(medium=medium, housing=housing, water_index=vrig.water_index if medium == "water" else 1.0,
             rig_frame="corridor centre, +z up (docs/rig-format.md)", description=vrig.to_dict(),
             world_from_rig=np.eye(4).tolist())
    return d


def load_ground_truth(session_dir: str | Path) -> dict:
    """The ground truth of a virtual session: {"rig": Rig, "rig_json": dict, "board": Board, "frames": [...]},
    frames with numpy arrays (corners_px (n, 2) NaN where no projection, visible (n,), poses 4x4)."""

    gt = Path(session_dir) / GROUND_TRUTH
    if not gt.is_dir():
        raise FileNotFoundError(f"{gt}: no ground truth (not a virtual-tank session)")
    rig_json = json.loads((gt / "rig.json").read_text(encoding="utf-8"))
    board_json = json.loads((gt / "board.json").read_text(encoding="utf-8"))
    frames = []
    lines = (gt / "frames.jsonl").read_text(encoding="utf-8").split("\n")
    for k, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            if k >= len(lines) - 2:
                continue  # torn last line of an interrupted simulation
            raise
        r["rig_from_board"] = np.asarray(r["rig_from_board"], float)
        for c in r["cameras"].values():
            c["camera_from_board"] = np.asarray(c["camera_from_board"], float)
            c["corners_px"] = np.array([[np.nan if v is None else v for v in row] for row in c["corners_px"]], float)
            c["visible"] = np.asarray(c["visible"], bool)
        frames.append(r)
    return {"rig": Rig.from_dict(rig_json, source=str(gt / "rig.json")), "rig_json": rig_json,
            "board": parse_target(board_json["spec"]), "frames": frames}
