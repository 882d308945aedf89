"""Build a bundle from camera files (any `load_camera` format: calibmar, bubblebox, mrcal, OpenCV, ROS) and poses.

Poses, in this order: `--rig` RIG.json (`{"rig_from_camera": {"cam0": 4x4, "cam1": 4x4}}`, matched to the cameras
by name (unknown or missing names are refused), or a list of 4x4 in camera order; the `result.json` of
`bubblebox-cal stereo` has this field) or an OpenCV stereo file (R, T with x2 = R x1 + T, as cv2.stereoCalibrate
and `bundle export --format opencv` write it); else the camera files' own poses (calibmar `cam_to_world_*`, mrcal
`rt_cam_ref`, OpenCV `R`/`T`), re-expressed in the first camera's frame, which becomes the rig frame.
An imported bundle is NOT_VALIDATED until `bubblebox-cal validate` passes it against a session.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from bubblebox_cal.bundle import world
from bubblebox_cal.bundle.errors import BundleError
from bubblebox_cal.bundle.format import make_bundle
from bubblebox_cal.bundle.world import WorldFrameError, check_world_from_rig
from bubblebox_cal.geometry.poses import check_pose, invert
from bubblebox_cal.geometry.rig import Rig
from bubblebox_cal.io.calibmar import CameraFileError
from bubblebox_cal.io.camera_files import load_camera_with_pose
from bubblebox_cal.io.opencv import OpenCVIOError, is_opencv_stereo, read_opencv_stereo


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def read_rig_json(path, names: list[str]) -> dict:
    """{name: rig_from_camera 4x4} for `names` (camera order) from a RIG.json file."""

    p = Path(path)
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise BundleError(f"{p}: cannot read the rig file ({e.strerror})") from None
    except UnicodeDecodeError:
        raise BundleError(f"{p}: not a text file (expected RIG.json with 'rig_from_camera')") from None
    except json.JSONDecodeError as e:
        raise BundleError(f"{p}: not valid JSON (line {e.lineno}: {e.msg})") from None
    except RecursionError:
        raise BundleError(f"{p}: JSON nested too deeply to be a rig file") from None
    if not isinstance(d, dict) or "rig_from_camera" not in d:
        raise BundleError(f"{p}: missing field 'rig_from_camera' (expected {{\"rig_from_camera\": "
                          "{\"cam0\": 4x4, \"cam1\": 4x4}} or a list of 4x4 matrices in camera order)")
    T = d["rig_from_camera"]
    if isinstance(T, list):
        if len(T) != len(names):
            raise BundleError(f"{p}: rig_from_camera lists {len(T)} poses for {len(names)} --camera files")
        T = dict(zip(names, T))
    elif isinstance(T, dict):
        missing = [n for n in names if n not in T]
        unknown = [k for k in T if k not in names]
        if missing or unknown:
            raise BundleError(f"{p}: rig_from_camera names {list(T)} but the cameras are {names}"
                              f"{f'; no pose for {missing}' if missing else ''}"
                              f"{f'; unknown {unknown}' if unknown else ''}. Poses are matched by name: fix "
                              "the names in the file, or name the cameras with --camera NAME=FILE")
    else:
        raise BundleError(f"{p}: rig_from_camera must be a mapping or a list, got {type(T).__name__}")
    out = {}
    for n in names:
        try:
            out[n] = check_pose(T[n], f"{p}: rig_from_camera[{n}]")
        except ValueError as e:
            raise BundleError(str(e)) from None
    return out


def _is_opencv_stereo(path) -> bool:
    p = Path(path)
    if p.suffix.lower() not in (".yaml", ".yml", ".xml"):
        return False

    return is_opencv_stereo(p)


def read_opencv_stereo_rig(path, names: list[str]) -> dict:
    """{name: rig_from_camera} from an OpenCV stereo file (x2 = R x1 + T); rig frame = the first camera's."""

    if len(names) != 2:
        raise BundleError(f"{path}: an OpenCV stereo file holds the pose of two cameras; {len(names)} --camera "
                          "files were given")
    try:
        _, _, camera2_from_camera1 = read_opencv_stereo(path)
    except OpenCVIOError as e:
        raise BundleError(str(e)) from None
    return {names[0]: np.eye(4), names[1]: invert(camera2_from_camera1)}


def read_world_file(path) -> np.ndarray:
    """world_from_rig (4x4) from a JSON file: {"world_from_rig": 4x4} or a bare 4x4 list; checked rigid."""

    p = Path(path)
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise WorldFrameError(f"--world-from-rig {p}: cannot read it ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise WorldFrameError(f"--world-from-rig {p}: not valid JSON (line {e.lineno}: {e.msg})") from None
    T = d.get("world_from_rig") if isinstance(d, dict) else d
    if T is None:
        raise WorldFrameError(f"--world-from-rig {p}: missing field 'world_from_rig' (a 4x4 matrix, rig -> world)")
    return check_world_from_rig(T, f"{p}: world_from_rig")


def world_section(rig, *, up=None, world_from_rig_file=None, rig_json=None, board_view=None) -> dict | None:
    """The `world` section from at most one of: `up` ("X,Y,Z" in the rig frame; origin where the optical axes
    meet), a 4x4 file, a reference board view ((session, frame, board, mount)), or a RIG.json that carries
    one (`bubblebox-cal stereo --world-board`). None when none is given."""

    given = [k for k, v in (("--up", up), ("--world-from-rig", world_from_rig_file),
                            ("--world-board", board_view)) if v is not None]
    if len(given) > 1:
        raise world.WorldFrameError(f"{' and '.join(given)}: give one way to set the world frame")
    if up is not None:
        u = world.parse_up(up)
        return world.section(world.world_from_up(u, world.optical_axes_meeting_point(rig)), "given",
                             description=f"up = {up} (rig frame) given at import; origin where the cameras' "
                                         "optical axes meet")
    if world_from_rig_file is not None:
        return world.section(read_world_file(world_from_rig_file), "given",
                             description=f"world_from_rig from {world_from_rig_file}")
    if board_view is not None:
        from bubblebox_cal.bundle.world_board import world_from_session

        session, frame, board, mount, *detection = board_view
        return world_from_session(rig, session, frame, board, mount, detection=detection[0] if detection else None)
    if rig_json is not None:
        d = json.loads(Path(rig_json).read_text(encoding="utf-8"))
        if isinstance(d, dict) and isinstance(d.get("world"), dict) and d["world"].get("world_from_rig"):
            w = d["world"]
            return world.section(w["world_from_rig"], w["source"], up_sigma_deg=w.get("up_sigma_deg"),
                                 origin_sigma_m=w.get("origin_sigma_m"), description=w.get("description"),
                                 details=w.get("details"), where=f"{rig_json}: world.world_from_rig")
    return None


def import_bundle(cameras: list[tuple[str | None, str]], rig_json=None, *, water_index: float | None = None,
                  operator: str | None = None, notes: str | None = None, session=None, up=None,
                  world_from_rig_file=None, world_board: tuple | None = None) -> dict:
    """cameras: [(name or None, camera file)] in rig order -> a sealed, NOT_VALIDATED bundle document.

    The world frame (`world_section`): `up`, `world_from_rig_file`, `world_board` = (frame, board, mount[,
    detection options of `views_from_session`]) of a reference view in `session`, or the one `rig_json`
    carries; unknown otherwise."""

    if not cameras:
        raise BundleError("give at least one --camera file")
    names = [n or f"cam{i}" for i, (n, _) in enumerate(cameras)]
    if len(set(names)) != len(names):
        raise BundleError(f"camera names must be unique, got {names}")
    cams, poses, inputs = {}, {}, []
    for name, (_, f) in zip(names, cameras):
        f = Path(f)
        try:
            cams[name], poses[name] = load_camera_with_pose(f)
        except (CameraFileError, ValueError, OSError) as e:
            raise BundleError(str(e)) from None
        inputs.append({"kind": "camera-file", "path": str(f), "sha256": _sha(f)})
    if rig_json is not None:
        if _is_opencv_stereo(rig_json):
            T = read_opencv_stereo_rig(rig_json, names)
            source = f"R, T of the OpenCV stereo file {rig_json}; rig frame = {names[0]}'s camera frame"
        else:
            T = read_rig_json(rig_json, names)
            source = f"rig_from_camera from {rig_json}"
        inputs.append({"kind": "rig-json", "path": str(rig_json), "sha256": _sha(Path(rig_json))})
    elif len(names) == 1:
        T, source = {names[0]: np.eye(4)}, "single camera: rig frame = camera frame"
    else:
        if any(poses[n] is None for n in names[1:]):
            raise BundleError("no --rig given and the camera files carry no poses: give --rig RIG.json (or an "
                              "OpenCV stereo YAML with R, T) with a pose for every camera, or camera files with "
                              "poses (calibmar stereo reports, mrcal .cameramodel rt_cam_ref, OpenCV R/T)")
        ref = poses[names[0]] if poses[names[0]] is not None else np.eye(4)
        ref_inv = np.linalg.inv(ref)
        T = {n: ref_inv @ (np.eye(4) if poses[n] is None else poses[n]) for n in names}
        T[names[0]] = np.eye(4)
        source = f"the camera files' poses; rig frame = {names[0]}'s camera frame"
    idx = sorted({round(c.housing.outer_index, 9) for c in cams.values() if c.housing is not None})
    if water_index is None:
        if len(idx) > 1:
            raise BundleError(f"the housings disagree on the water's refractive index ({idx}); give --water-index")
        if not idx:
            raise BundleError("no camera has a housing, so the water is unknown: give --water-index "
                              "(1.0 for in-air cameras)")
        water_index = idx[0]
    acquisition = {}
    if session is not None:
        from bubblebox_cal.bundle.provenance import acquisition_from_session, session_fingerprint

        inputs.append(session_fingerprint(session))
        acquisition = acquisition_from_session(session)
    rig = Rig(cams, T)
    if world_board is not None and session is None:
        from bubblebox_cal.bundle.world import WorldFrameError

        raise WorldFrameError("--world-board needs --session (the calibration session holding the reference view)")
    rig_is_json = rig_json is not None and not _is_opencv_stereo(rig_json)
    world = world_section(rig, up=up, world_from_rig_file=world_from_rig_file,
                          rig_json=rig_json if rig_is_json else None,
                          board_view=None if world_board is None else (session, *world_board))
    if world_from_rig_file is not None:
        inputs.append({"kind": "world-from-rig", "path": str(world_from_rig_file),
                       "sha256": _sha(Path(world_from_rig_file))})
    return make_bundle(rig, water={"refractive_index": float(water_index), "source": "import"},
                       method="import", inputs=inputs, operator=operator, notes=notes,
                       rig_description=source, acquisition=acquisition, world=world,
                       calibration_covariance=_rig_json_covariance(rig_json, rig) if rig_is_json else None)


def _rig_json_covariance(rig_json, rig) -> dict | None:
    """The `calibration_covariance` a stereo result.json carries (checked against the rig), else None."""
    from bubblebox_cal.bundle import covariance

    try:
        d = json.loads(Path(rig_json).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    sec = d.get(covariance.FIELD) if isinstance(d, dict) else None
    if not isinstance(sec, dict):
        return None
    try:
        covariance.parse(sec, rig, f"{rig_json}")
    except (KeyError, TypeError, ValueError) as e:
        raise BundleError(f"{rig_json}: {covariance.FIELD}: {e}") from None
    return sec
