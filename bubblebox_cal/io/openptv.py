"""OpenPTV calibration files -> a bubblebox camera and its pose: `cam.ori` (exterior orientation, principal
point and distance, glass vector), `cam.addpar` (Brown + affine distortion) and the multimedia parameters of
`ptv.par` (image size, pixel size, n1 air / n2 glass / n3 water, glass thickness).

Conventions (liboptv `img_coord`, `flat_to_dist`, `distort_brown_affin`, `metric_to_pixel`): millimetres; the
OpenPTV camera frame has y up and looks along -z, so camera (OpenCV axes) = diag(1, -1, -1) · dm^T (X - X0);
metric image coordinates x = -cc p_x / p_z + xh, y likewise + yh, pixel u = scx x / pix_x + imx / 2,
v = -y / pix_y + imy / 2 (OpenPTV's pixel coordinates are taken to be OpenCV's). Distortion k1..k3 on the metric
radius -> OpenCV k * cc^(2i); p1, p2 -> OpenCV (-p2, p1) * cc (y flipped, OpenCV's p1 multiplies 2xy in x); scx
scales fx; a shear `she` has no OpenCV equivalent and is refused. OpenPTV distorts about the image centre,
OpenCV about the principal point: with both distortion and xh, yh the conversion is checked over the image and
refused past `MAX_CONVERSION_PX`.

Glass: the glass vector g (world, mm) puts the water-side glass surface on the plane g·X = |g|², the glass
(thickness d) on the camera's side of it; in the camera frame the port normal is -dm^T g/|g| (into the water)
and the first surface is at X0·ĝ - |g| - d from the projection centre: FlatPort(normal, distance,
[(d, n2)], outer_index n3, inner_index n1).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.housings.flat import FlatPort
from bubblebox_cal.geometry.lenses.models import LensModel
from bubblebox_cal.io.calibmar import CameraFileError

MAX_CONVERSION_PX = 0.01
_F = np.diag([1.0, -1.0, -1.0])


class OpenPTVError(CameraFileError):
    """An OpenPTV file that cannot be read; the message names the file and the line."""


def _numbers(path: Path, want: int) -> list[float]:
    try:
        text = Path(path).read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise OpenPTVError(f"{path}: cannot read ({e.strerror})") from None
    vals = []
    for tok in text.split():
        try:
            vals.append(float(tok))
        except ValueError:
            raise OpenPTVError(f"{path}: {tok!r} is not a number") from None
    if len(vals) < want or not np.all(np.isfinite(vals[:want])):
        raise OpenPTVError(f"{path}: expected {want} finite numbers, found {len(vals)}")
    return vals


def read_ptv_par(path, camera_index: int = 0) -> dict:
    """ptv.par: {imx, imy, pix_x, pix_y, n1, n2, n3, d} (pixel size and thickness in mm)."""
    path = Path(path)
    lines = [ln.strip() for ln in path.read_text(encoding="utf-8", errors="replace").splitlines()]
    try:
        n_img = int(lines[0])
        rest = lines[1 + 2 * n_img:]
        vals = [float(x) for x in rest[3:13]]  # hp_flag, allcam_flag, tiff_flag, then imx..d
    except (ValueError, IndexError):
        raise OpenPTVError(f"{path}: not a ptv.par (number of images, 2 file names per image, 3 flags, imx, imy, "
                           "pix_x, pix_y, chfield, n1, n2, n3, d)") from None
    imx, imy, pix_x, pix_y, _chfield, n1, n2, n3, d = vals[:9]
    if min(imx, imy, pix_x, pix_y) <= 0 or min(n1, n2, n3) < 1 or d < 0:
        raise OpenPTVError(f"{path}: image size, pixel size, indices (>= 1) or glass thickness out of range")
    if not 0 <= camera_index < n_img:
        raise OpenPTVError(f"{path}: camera index {camera_index} out of range (the file has {n_img} cameras)")
    return {"imx": int(imx), "imy": int(imy), "pix_x": pix_x, "pix_y": pix_y, "n1": n1, "n2": n2, "n3": n3, "d": d}


def find_ptv_par(ori: Path) -> Path | None:
    for p in (ori.parent / "ptv.par", ori.parent / "parameters" / "ptv.par", ori.parent.parent / "parameters" / "ptv.par"):
        if p.is_file():
            return p
    return None


def read_openptv(ori, addpar=None, ptv_par=None, camera_index: int = 0) -> tuple[Camera, np.ndarray]:
    """(Camera with its glass as a flat port (or none when the glass vector is zero / n1 = n2 = n3),
    world_from_camera 4x4 in metres)."""
    ori = Path(ori)
    addpar = Path(addpar) if addpar else ori.with_suffix(".addpar")
    ptv_par = Path(ptv_par) if ptv_par else find_ptv_par(ori)
    if ptv_par is None:
        raise OpenPTVError(f"{ori}: no ptv.par beside it or in parameters/ (image size, pixel size, media); give "
                           "it explicitly")
    v = _numbers(ori, 18)
    X0 = np.array(v[0:3])
    dm = np.array(v[6:15]).reshape(3, 3)
    xh, yh, cc = v[15], v[16], v[17]
    g = np.array(v[18:21]) if len(v) >= 21 else np.zeros(3)
    if abs(np.linalg.det(dm) - 1) > 1e-6 or np.abs(dm @ dm.T - np.eye(3)).max() > 1e-6:
        raise OpenPTVError(f"{ori}: lines 3-5 are not a rotation matrix")
    if cc == 0:
        raise OpenPTVError(f"{ori}: principal distance cc is 0")
    a = _numbers(addpar, 7) if addpar.is_file() else [0, 0, 0, 0, 0, 1, 0]
    k1, k2, k3, p1, p2, scx, she = a[:7]
    if abs(she) > 1e-12:
        raise OpenPTVError(f"{addpar}: shear she = {she} has no OpenCV-model equivalent; bubblebox cannot hold it")
    par = read_ptv_par(ptv_par, camera_index)
    cc_abs = abs(cc)
    fx, fy = scx * cc_abs / par["pix_x"], cc_abs / par["pix_y"]
    cx, cy = par["imx"] / 2 + scx * xh / par["pix_x"], par["imy"] / 2 - yh / par["pix_y"]
    dist = [k1 * cc_abs**2, k2 * cc_abs**4, -p2 * cc_abs, p1 * cc_abs, k3 * cc_abs**6]
    lens = LensModel("FULL_OPENCV", [fx, fy, cx, cy, dist[0], dist[1], dist[2], dist[3], dist[4], 0, 0, 0],
                     par["imx"], par["imy"])
    _check_conversion(lens, (k1, k2, k3, p1, p2, scx), (xh, yh, cc_abs), par, addpar)
    R_cw = _F @ dm.T                                   # camera (OpenCV) from world rotation
    world_from_camera = np.eye(4)
    world_from_camera[:3, :3] = R_cw.T
    world_from_camera[:3, 3] = X0 * 1e-3
    housing = None
    gn = float(np.linalg.norm(g))
    if gn > 0 and not (par["n1"] == par["n2"] == par["n3"]):
        gh = g / gn
        dist_cam = float(X0 @ gh) - gn - par["d"]
        if dist_cam <= 0:
            raise OpenPTVError(f"{ori}: the camera is not on the air side of the glass (X0·ĝ - |g| - d = "
                               f"{dist_cam:.3f} mm)")
        housing = FlatPort(R_cw @ -gh, dist_cam * 1e-3, [(par["d"] * 1e-3, par["n2"])], par["n3"], par["n1"])
    return Camera(lens, housing), world_from_camera


def _check_conversion(lens, k, principal, par, where):
    """Max pixel difference of OpenPTV's own distortion and the converted OpenCV model over the image."""
    k1, k2, k3, p1, p2, scx = k
    xh, yh, cc = principal
    gx, gy = np.meshgrid(np.linspace(-0.5, 0.5, 15) * par["imx"] * par["pix_x"],
                         np.linspace(-0.5, 0.5, 15) * par["imy"] * par["pix_y"])
    xf, yf = gx.ravel(), gy.ravel()                    # flat metric coordinates (OpenPTV, y up)
    x, y = xf + xh, yf + yh
    r2 = x * x + y * y
    rad = k1 * r2 + k2 * r2**2 + k3 * r2**3
    x1 = x + x * rad + p1 * (r2 + 2 * x * x) + 2 * p2 * x * y
    y1 = y + y * rad + p2 * (r2 + 2 * y * y) + 2 * p1 * x * y
    u = scx * x1 / par["pix_x"] + par["imx"] / 2
    v = -y1 / par["pix_y"] + par["imy"] / 2
    d = np.c_[xf / cc, -yf / cc, np.ones_like(xf)]
    px = lens.project(d, check_image=False)[0]
    err = float(np.nanmax(np.hypot(px[:, 0] - u, px[:, 1] - v)))
    if not err <= MAX_CONVERSION_PX:
        raise OpenPTVError(f"{where}: OpenPTV distorts about the image centre and OpenCV about the principal point; "
                           f"with this principal-point offset the converted model differs by {err:.3f} px "
                           f"(> {MAX_CONVERSION_PX} px); bubblebox cannot hold it exactly")


__all__ = ["OpenPTVError", "read_openptv", "read_ptv_par", "find_ptv_par"]
