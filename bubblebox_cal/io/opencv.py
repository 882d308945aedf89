"""OpenCV FileStorage files (YAML; XML/JSON by suffix) for single cameras and stereo pairs.

Written and read through cv2.FileStorage, so OpenCV tools (and the calibration samples' readers) read them.

Single camera (the keys OpenCV's calibration sample writes, plus our model name):
    image_width, image_height, model (COLMAP name), fisheye_model (0/1),
    camera_matrix (3x3), distortion_coefficients (Nx1: 4, 5 or 8 for OpenCV, 4 for fisheye)
Stereo pair (the names of cv2.stereoCalibrate's outputs):
    image_width, image_height, model1, model2, K1, D1, K2, D2, R, T, E, F
    with x2 = R x1 + T, i.e. (R, T) is `camera2_from_camera1` (metres), E = [T]x R, F = K2^-T E K1^-1.
Readers also accept the common aliases (K/cameraMatrix/M, D/dist_coeffs/distCoeffs, M1/M2, image_size).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from bubblebox_cal.geometry.lenses.models import PARAM_NAMES, LensModel, LensModelError
from bubblebox_core.atomic import atomic_write_text
from bubblebox_core.errors import InputError


class OpenCVIOError(InputError):
    """An OpenCV FileStorage file that cannot be used; the message names the file, the field and the fix."""


def _cv2():
    import cv2

    return cv2


def _format_flag(path: Path):
    cv2 = _cv2()
    suffix = path.suffix.lower()
    if suffix == ".xml":
        return cv2.FILE_STORAGE_FORMAT_XML
    if suffix == ".json":
        return cv2.FILE_STORAGE_FORMAT_JSON
    return cv2.FILE_STORAGE_FORMAT_YAML


def _write(path, items: list[tuple[str, object]], comments=()) -> Path:

    cv2 = _cv2()
    path = Path(path)
    fs = cv2.FileStorage(path.name, cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY | _format_flag(path))
    if _format_flag(path) != cv2.FILE_STORAGE_FORMAT_JSON:  # JSON has no comments
        for line in comments:
            fs.writeComment(str(line))
    for key, value in items:
        if isinstance(value, np.ndarray):
            fs.write(key, np.ascontiguousarray(value, dtype=np.float64))
        else:
            fs.write(key, value)
    return atomic_write_text(path, fs.releaseAndGetString())


class _Reader:
    def __init__(self, path):
        cv2 = _cv2()
        self.path = Path(path)
        if not self.path.is_file():
            raise OpenCVIOError(f"{self.path}: no such file")
        try:
            self.fs = cv2.FileStorage(os.fspath(self.path), cv2.FILE_STORAGE_READ)
        except (cv2.error, SystemError) as e:  # a parse error surfaces as SystemError in some builds
            cause = e.__cause__ or e
            raise OpenCVIOError(f"{self.path}: not an OpenCV FileStorage file "
                                f"({str(cause).strip().splitlines()[-1]})") from None
        if not self.fs.isOpened():
            raise OpenCVIOError(f"{self.path}: not an OpenCV FileStorage file")

    def node(self, *names):
        for n in names:
            nd = self.fs.getNode(n)
            if not nd.empty() and not nd.isNone():
                return n, nd
        return None, None

    def mat(self, *names, shape=None, required=True):
        key, nd = self.node(*names)
        if nd is None:
            if not required:
                return None
            raise OpenCVIOError(f"{self.path}: missing field {names[0]!r} (also accepted: "
                                f"{', '.join(names[1:]) or 'none'})")
        m = nd.mat()
        if m is None:
            if nd.isSeq():
                m = np.array([nd.at(i).real() for i in range(nd.size())], float)
            else:
                raise OpenCVIOError(f"{self.path}: field {key!r} must be an opencv-matrix")
        m = np.asarray(m, float)
        if shape is not None and m.size != int(np.prod(shape)):
            raise OpenCVIOError(f"{self.path}: field {key!r} must be {shape[0]}x{shape[1]}, got shape {m.shape}")
        if not np.all(np.isfinite(m)):
            raise OpenCVIOError(f"{self.path}: field {key!r} must be finite")
        return m.reshape(shape) if shape is not None else m

    def string(self, *names):
        _, nd = self.node(*names)
        if nd is None:
            return None
        if not nd.isString():
            raise OpenCVIOError(f"{self.path}: field {names[0]!r} must be a string")
        return nd.string()

    def number(self, *names):
        key, nd = self.node(*names)
        if nd is None:
            return None
        if not (nd.isInt() or nd.isReal()):
            raise OpenCVIOError(f"{self.path}: field {key!r} must be a number")
        return nd.real()

    def image_size(self, suffix=""):
        w = self.number(f"image_width{suffix}", f"imageWidth{suffix}")
        h = self.number(f"image_height{suffix}", f"imageHeight{suffix}")
        if w is None or h is None:
            size = self.mat(f"image_size{suffix}", f"imageSize{suffix}", required=False)
            if size is None or size.size != 2:
                if suffix:
                    return None
                raise OpenCVIOError(f"{self.path}: missing image_width/image_height (or image_size [w, h])")
            w, h = size.reshape(-1)
        return w, h


# ------------------------------------------------------------------------------------------ single camera
def _lens_items(lens: LensModel, suffix: str = "") -> list:
    if not isinstance(lens, LensModel):
        raise OpenCVIOError(f"OpenCV files hold OpenCV lens models; {type(lens).__name__} "
                            f"{getattr(lens, 'name', '')} cannot be written (use mrcal_io)")
    return [(f"model{suffix}", lens.name), (f"fisheye_model{suffix}", int(lens.is_fisheye))]


def write_opencv_camera(path, lens: LensModel, camera_from_ref=None, comments=(), extra=()) -> Path:
    """Write one camera as OpenCV FileStorage (YAML unless the suffix is .xml/.json), atomically.

    With `camera_from_ref` (4x4, metres) the file also holds its pose as `R` (3x3) and `T` (3x1) with
    x_camera = R x_ref + T (solvePnP's convention), and `rvec` (Rodrigues) for convenience. `extra`: further
    (key, value) nodes written after these.
    """
    items = [("image_width", lens.width), ("image_height", lens.height)] + _lens_items(lens)
    items += [("camera_matrix", lens.camera_matrix()),
              ("distortion_coefficients", lens.opencv_distortion().reshape(-1, 1))]
    if camera_from_ref is not None:
        T = np.asarray(camera_from_ref, float)
        items += [("R", T[:3, :3]), ("T", T[:3, 3].reshape(3, 1)),
                  ("rvec", _cv2().Rodrigues(np.ascontiguousarray(T[:3, :3]))[0].reshape(3, 1))]
    return _write(path, items + list(extra), comments)


def _lens_from(r: _Reader, K, D, size, model, fisheye_flag, field: str) -> LensModel:
    w, h = size
    fisheye = model == "OPENCV_FISHEYE" or bool(fisheye_flag)
    try:
        generic = LensModel.from_opencv(K, D, w, h, fisheye=fisheye)
    except LensModelError as e:
        raise OpenCVIOError(f"{r.path}: {field}: {e}") from None
    if model is None:
        return generic
    if model not in PARAM_NAMES:
        raise OpenCVIOError(f"{r.path}: field {field!r} = {model!r} is not a lens model name; use one of "
                            f"{', '.join(PARAM_NAMES)}")
    # rebuild the named model and check that it holds K and D exactly
    fx, fy, cx, cy = generic.intrinsics()
    d = generic.distortion()
    candidates = {
        "SIMPLE_PINHOLE": [fx, cx, cy], "PINHOLE": [fx, fy, cx, cy], "SIMPLE_RADIAL": [fx, cx, cy, d[0]],
        "RADIAL": [fx, cx, cy, d[0], d[1]], "OPENCV": [fx, fy, cx, cy, *d[:4]],
        "FULL_OPENCV": [fx, fy, cx, cy, *d], "OPENCV_FISHEYE": [fx, fy, cx, cy, *d[:4]],
    }
    try:
        lens = LensModel(model, candidates[model], w, h)
    except LensModelError as e:
        raise OpenCVIOError(f"{r.path}: {e}") from None
    if lens.is_fisheye != generic.is_fisheye or not (
            np.array_equal(lens.intrinsics(), generic.intrinsics())
            and np.array_equal(lens.distortion(), generic.distortion())):
        raise OpenCVIOError(f"{r.path}: field {field!r} says {model} but the camera matrix / distortion "
                            f"coefficients do not fit it (e.g. fx != fy or extra coefficients); fix the "
                            "model name or remove it")
    return lens


def read_opencv_camera(path) -> LensModel:
    """Read one camera from an OpenCV FileStorage file -> LensModel (the named model if `model` is set)."""
    return read_opencv_camera_with_pose(path)[0]


def _opencv_errors(path, fn, *args):
    """fn(*args), with OpenCV's own exceptions (a node of the wrong kind, a malformed matrix) reported as
    OpenCVIOError naming the file."""
    cv2 = _cv2()
    try:
        return fn(*args)
    except (cv2.error, SystemError, UnicodeDecodeError) as e:
        cause = e.__cause__ or e
        lines = str(cause).strip().splitlines() or [type(cause).__name__]
        raise OpenCVIOError(f"{path}: not a readable OpenCV camera file ({lines[-1]})") from None


def read_opencv_camera_with_pose(path) -> tuple[LensModel, np.ndarray | None]:
    """-> (LensModel, camera_from_ref 4x4 from `R`/`T` if the file has them, else None)."""
    return _opencv_errors(path, _read_opencv_camera_with_pose, path)


def _read_opencv_camera_with_pose(path) -> tuple[LensModel, np.ndarray | None]:
    r = _Reader(path)
    pose = None
    if r.node("R")[1] is not None or r.node("T")[1] is not None:
        pose = _pose(r, r.mat("R", shape=(3, 3)), r.mat("T", shape=(3, 1)).reshape(3))
    return _read_lens(r), pose


def _pose(r: _Reader, R, t) -> np.ndarray:
    if abs(np.linalg.det(R) - 1) > 1e-6 or np.abs(R.T @ R - np.eye(3)).max() > 1e-6:
        raise OpenCVIOError(f"{r.path}: field 'R' is not a rotation matrix (R^T R != I or det != 1)")
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _read_lens(r: _Reader) -> LensModel:
    K = r.mat("camera_matrix", "K", "cameraMatrix", "M", shape=(3, 3))
    D = r.mat("distortion_coefficients", "D", "dist_coeffs", "distCoeffs", "distortion")
    model = r.string("model")
    flag = r.number("fisheye_model")
    dm = r.string("distortion_model")
    if dm in ("equidistant", "fisheye"):
        flag = 1
    return _lens_from(r, K, D, r.image_size(), model, flag, "model")


# ------------------------------------------------------------------------------------------ stereo
def _skew(t):
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def essential_fundamental(lens1: LensModel, lens2: LensModel, camera2_from_camera1) -> tuple:
    """(E, F) of the pair as cv2.stereoCalibrate defines them: E = [T]x R, F = K2^-T E K1^-1."""
    T = np.asarray(camera2_from_camera1, float)
    E = _skew(T[:3, 3]) @ T[:3, :3]
    F = np.linalg.inv(lens2.camera_matrix()).T @ E @ np.linalg.inv(lens1.camera_matrix())
    return E, F


def stereo_rectification(lens1: LensModel, lens2: LensModel, camera2_from_camera1):
    """cv2.stereoRectify's (R1, R2, P1, P2, Q) for the pair (alpha 0), or (None, why) where rectification means
    nothing: different image sizes, fisheye lenses, a baseline along the viewing direction, or no common
    rectified view (the cameras look apart)."""
    cv2 = _cv2()
    T = np.asarray(camera2_from_camera1, float)
    if (lens1.width, lens1.height) != (lens2.width, lens2.height):
        return None, "the cameras' image sizes differ"
    if lens1.is_fisheye or lens2.is_fisheye:
        return None, "fisheye lenses (use cv2.fisheye.stereoRectify)"
    t = T[:3, 3]
    if np.linalg.norm(t) == 0:
        return None, "zero baseline"
    # the rectified image planes contain the baseline; both cameras must face the same side of it
    z1, z2 = np.array([0.0, 0.0, 1.0]), T[:3, :3].T @ np.array([0.0, 0.0, 1.0])  # optical axes in camera 1
    if float(z1 @ z2) <= 0:
        return None, "the optical axes are more than 90° apart"
    size = (lens1.width, lens1.height)
    R1, R2, P1, P2, Q, roi1, roi2 = cv2.stereoRectify(
        lens1.camera_matrix(), lens1.opencv_distortion(), lens2.camera_matrix(), lens2.opencv_distortion(), size,
        np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(t.reshape(3, 1)), alpha=0)
    if not all(np.all(np.isfinite(m)) for m in (R1, R2, P1, P2, Q)) or roi1[2] * roi1[3] == 0 or roi2[2] * roi2[3] == 0:
        return None, "the rectified views do not overlap"
    return (R1, R2, P1, P2, Q), None


def write_opencv_stereo(path, lens1: LensModel, lens2: LensModel, camera2_from_camera1, comments=(),
                        rectify: bool = True, extra=()) -> Path:
    """Write a stereo pair (K1, D1, K2, D2, R, T, E, F as cv2.stereoCalibrate returns them, and R1, R2, P1, P2,
    Q as cv2.stereoRectify returns them (alpha 0) where rectification means something), atomically."""
    T = np.asarray(camera2_from_camera1, float)
    if T.shape != (4, 4):
        raise OpenCVIOError(f"camera2_from_camera1 must be a 4x4 matrix, got shape {T.shape}")
    E, F = essential_fundamental(lens1, lens2, T)
    comments = list(comments)
    rect = None
    if rectify:
        rect, why = stereo_rectification(lens1, lens2, T)
        if rect is None:
            comments.append(f"no R1, R2, P1, P2, Q: stereo rectification means nothing here ({why})")
    items = [("image_width", lens1.width), ("image_height", lens1.height)]
    if (lens2.width, lens2.height) != (lens1.width, lens1.height):
        items += [("image_width2", lens2.width), ("image_height2", lens2.height)]
    items += _lens_items(lens1, "1") + _lens_items(lens2, "2")
    items += [("K1", lens1.camera_matrix()), ("D1", lens1.opencv_distortion().reshape(-1, 1)),
              ("K2", lens2.camera_matrix()), ("D2", lens2.opencv_distortion().reshape(-1, 1)),
              ("R", T[:3, :3]), ("T", T[:3, 3].reshape(3, 1)), ("E", E), ("F", F)]
    if rect is not None:
        items += list(zip(("R1", "R2", "P1", "P2", "Q"), rect))
    return _write(path, items + list(extra), comments)


def read_opencv_stereo(path) -> tuple[LensModel, LensModel, np.ndarray]:
    """Read a stereo pair -> (lens1, lens2, camera2_from_camera1 4x4, metres)."""
    return _opencv_errors(path, _read_opencv_stereo, path)


def _read_opencv_stereo(path) -> tuple[LensModel, LensModel, np.ndarray]:
    r = _Reader(path)
    K1 = r.mat("K1", "M1", "cameraMatrix1", shape=(3, 3))
    D1 = r.mat("D1", "dist_coeffs1", "distCoeffs1")
    K2 = r.mat("K2", "M2", "cameraMatrix2", shape=(3, 3))
    D2 = r.mat("D2", "dist_coeffs2", "distCoeffs2")
    T = _pose(r, r.mat("R", shape=(3, 3)), r.mat("T", shape=(3, 1)).reshape(3))
    size1 = r.image_size()
    size2 = r.image_size("2") or size1
    lens1 = _lens_from(r, K1, D1, size1, r.string("model1"), r.number("fisheye_model1"), "model1")
    lens2 = _lens_from(r, K2, D2, size2, r.string("model2"), r.number("fisheye_model2"), "model2")
    return lens1, lens2, T


def is_opencv_stereo(path) -> bool:
    """True if `path` is an OpenCV FileStorage file with a stereo pair (K1, K2, R, T)."""
    try:
        r = _Reader(path)
    except OpenCVIOError:
        return False
    return all(r.node(*names)[1] is not None for names in (("K1", "M1", "cameraMatrix1"),
                                                          ("K2", "M2", "cameraMatrix2"), ("R",), ("T",)))
