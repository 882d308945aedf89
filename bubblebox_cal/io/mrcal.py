"""mrcal interop: LensModel <-> mrcal.cameramodel, `.cameramodel` files, and `MrcalLens` for mrcal-only models.

Exact mappings (mrcal's OpenCV models use OpenCV's equations and parameter order):

| ours (COLMAP name)           | mrcal                    |
|------------------------------|--------------------------|
| SIMPLE_PINHOLE, PINHOLE      | LENSMODEL_PINHOLE        |
| SIMPLE_RADIAL, RADIAL, OPENCV| LENSMODEL_OPENCV4        |
| FULL_OPENCV (k4=k5=k6=0)     | LENSMODEL_OPENCV5        |
| FULL_OPENCV                  | LENSMODEL_OPENCV8        |
| OPENCV_FISHEYE               | none (mrcal has no Kannala-Brandt model) |

Reading maps LENSMODEL_PINHOLE -> PINHOLE, OPENCV4 -> OPENCV, OPENCV5/OPENCV8 -> FULL_OPENCV, OPENCV12 with zero
thin-prism terms -> FULL_OPENCV; every other mrcal model (splined stereographic, CAHVOR, stereographic,
LATLON, ...) becomes a `MrcalLens`, which projects and unprojects through mrcal itself.

Poses: a `.cameramodel` holds `rt_cam_ref`; we pass it as a 4x4 `camera_from_ref` (bubblebox_cal.geometry.poses
convention). mrcal is imported lazily (it is heavy).
"""
from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from bubblebox_cal.geometry.lenses.models import LensModel, LensModelError
from bubblebox_cal.geometry.lenses.mrcal_lens import MrcalLens, _mrcal
from bubblebox_core.atomic import atomic_write_text
from bubblebox_core.errors import InputError


class MrcalIOError(InputError):
    """A .cameramodel file or mrcal model that cannot be used; the message names the file and the fix."""


# ------------------------------------------------------------------------------------------ conversion
def mrcal_lensmodel(lens) -> tuple[str, np.ndarray]:
    """(mrcal lens-model name, intrinsics) holding `lens` exactly. MrcalLens passes through."""
    if isinstance(lens, MrcalLens):
        return lens.name, lens.params.copy()
    if not isinstance(lens, LensModel):
        raise MrcalIOError(f"expected a LensModel or MrcalLens, got {type(lens).__name__}")
    if lens.is_fisheye:
        raise MrcalIOError("OPENCV_FISHEYE has no exact mrcal lens model (mrcal has no Kannala-Brandt "
                           "fisheye); store it as OpenCV FileStorage YAML (opencv_io) or calibmar YAML instead")
    fxycxy = lens.intrinsics()
    if not lens.has_distortion:
        return "LENSMODEL_PINHOLE", fxycxy
    d = lens.distortion()
    if lens.name in ("SIMPLE_RADIAL", "RADIAL", "OPENCV"):
        return "LENSMODEL_OPENCV4", np.r_[fxycxy, d[:4]]
    if np.all(d[5:] == 0):
        return "LENSMODEL_OPENCV5", np.r_[fxycxy, d[:5]]
    return "LENSMODEL_OPENCV8", np.r_[fxycxy, d]


def to_cameramodel(lens, camera_from_ref=None):
    """A mrcal.cameramodel for `lens` (LensModel or MrcalLens); `camera_from_ref` 4x4 (default identity)."""
    mrcal = _mrcal()
    name, intr = mrcal_lensmodel(lens)
    T = np.eye(4) if camera_from_ref is None else np.asarray(camera_from_ref, float)
    if T.shape != (4, 4):
        raise MrcalIOError(f"camera_from_ref must be a 4x4 matrix, got shape {T.shape}")
    Rt = np.ascontiguousarray(np.vstack([T[:3, :3], T[:3, 3]]))
    kw = {}
    if isinstance(lens, MrcalLens) and lens.valid_intrinsics_region is not None:
        kw["valid_intrinsics_region"] = np.array(lens.valid_intrinsics_region)
    return mrcal.cameramodel(intrinsics=(name, intr), imagersize=np.array([lens.width, lens.height]),
                             Rt_cam_ref=Rt, **kw)


def from_cameramodel(model, source: str = "mrcal model"):
    """(lens, camera_from_ref 4x4) from a mrcal.cameramodel: LensModel where exact, else MrcalLens."""
    name, intr = model.intrinsics()
    intr = np.asarray(intr, float)
    w, h = (int(v) for v in model.imagersize())
    Rt = np.asarray(model.Rt_cam_ref(), float)
    T = np.eye(4)
    T[:3, :3] = Rt[:3]
    T[:3, 3] = Rt[3]
    try:
        if name == "LENSMODEL_PINHOLE":
            lens = LensModel("PINHOLE", intr, w, h)
        elif name == "LENSMODEL_OPENCV4":
            lens = LensModel("OPENCV", intr, w, h)
        elif name in ("LENSMODEL_OPENCV5", "LENSMODEL_OPENCV8") or (
                name == "LENSMODEL_OPENCV12" and np.all(intr[12:] == 0)):
            d = np.zeros(8)
            d[:min(8, intr.size - 4)] = intr[4:12]
            lens = LensModel("FULL_OPENCV", np.r_[intr[:4], d], w, h)
        else:
            vir = model.valid_intrinsics_region()
            lens = MrcalLens(name, intr, w, h, vir)
    except LensModelError as e:
        raise MrcalIOError(f"{source}: {e}") from None
    return lens, T


def read_cameramodel(path) -> tuple:
    """Read a mrcal `.cameramodel` file -> (lens, camera_from_ref 4x4)."""
    path = Path(path)
    if not path.is_file():
        raise MrcalIOError(f"{path}: no such .cameramodel file")
    mrcal = _mrcal("reading a mrcal .cameramodel")
    try:
        model = mrcal.cameramodel(os.fspath(path))
    except Exception as e:  # noqa: BLE001 - mrcal raises several types with a parse message
        raise MrcalIOError(f"{path}: not a readable mrcal .cameramodel file ({type(e).__name__}: {e})") from None
    return from_cameramodel(model, source=str(path))


def cameramodel_extras(path) -> dict:
    """What a `.cameramodel` holds besides lens and pose: `valid_intrinsics_region` ((M,2) px or None),
    `optimization_inputs` (mrcal's encoded solve, or None: needed by mrcal-show-projection-uncertainty) and
    `icam_intrinsics` (this camera's index in that solve)."""
    mrcal = _mrcal()
    try:
        m = mrcal.cameramodel(os.fspath(path))
    except Exception as e:  # noqa: BLE001 - mrcal raises several types with a parse message
        raise MrcalIOError(f"{path}: not a readable mrcal .cameramodel file ({type(e).__name__}: {e})") from None
    vir = m.valid_intrinsics_region()
    return {"valid_intrinsics_region": None if vir is None else np.asarray(vir, float),
            "optimization_inputs": getattr(m, "_optimization_inputs_string", None),
            "icam_intrinsics": m.icam_intrinsics()}


def write_cameramodel(path, lens, camera_from_ref=None, note: str | None = None, **extras) -> Path:
    """Write `lens` (and its pose) as a mrcal `.cameramodel` file, atomically (`extras`: see
    `format_cameramodel`).

    Numbers are written with full float64 precision (mrcal's own writer rounds to 10 digits); the text is
    parsed back by mrcal before it replaces `path`.
    """

    text = format_cameramodel(lens, camera_from_ref, note, **extras)
    return atomic_write_text(path, text)


def format_cameramodel(lens, camera_from_ref=None, note: str | None = None, *, valid_intrinsics_region=None,
                       optimization_inputs: str | None = None, icam_intrinsics: int | None = None) -> str:
    """The `.cameramodel` text for `lens` (mrcal's layout, lossless numbers), checked by mrcal's parser.

    `valid_intrinsics_region` ((M,2) px) overrides a MrcalLens's own; `optimization_inputs` /
    `icam_intrinsics` (from `cameramodel_extras`) carry mrcal's solve over unchanged: valid only while the
    intrinsics are the ones that solve produced.
    """
    mrcal = _mrcal("writing a mrcal .cameramodel")
    model = to_cameramodel(lens, camera_from_ref)  # validates the model and the pose with mrcal
    name, intr = model.intrinsics()
    if camera_from_ref is None:
        rt = np.zeros(6)
    else:
        T = np.asarray(camera_from_ref, float)
        rt = mrcal.rt_from_Rt(np.ascontiguousarray(np.vstack([T[:3, :3], T[:3, 3]])))

    def nums(a):
        return " ".join(f"{float(v)!r}," for v in np.asarray(a).reshape(-1))

    lines = [f"# {ln}" for ln in (note or "written by bubblebox_cal.io.mrcal").splitlines()]
    lines += ["{", f"    'lensmodel':  '{name}',", ""]
    if mrcal.lensmodel_metadata_and_config(name)["has_core"]:
        lines.append("    # intrinsics are fx,fy,cx,cy,distortion0,distortion1,....")
    lines += [f"    'intrinsics': [ {nums(intr)} ],", ""]
    vir = model.valid_intrinsics_region() if valid_intrinsics_region is None else valid_intrinsics_region
    if vir is not None:
        lines.append("    'valid_intrinsics_region': [")
        lines += [f"    [ {nums(row)} ]," for row in np.asarray(vir)]
        lines += ["    ],", ""]
    lines += [f"    'rt_cam_ref': [ {nums(rt)} ],",
              f"    'extrinsics': [ {nums(rt)} ], # for compatibility with mrcal < 2.5", "",
              f"    'imagersize': [ {int(lens.width)}, {int(lens.height)}, ],", ""]
    if icam_intrinsics is not None:
        lines += [f"    'icam_intrinsics': {int(icam_intrinsics)},", ""]
    if optimization_inputs is not None:
        lines += ["    # mrcal's optimization inputs (all observations of the solve), carried over unchanged",
                  f"    'optimization_inputs': {optimization_inputs},", ""]
    lines += ["}", ""]
    text = "\n".join(lines)
    try:
        mrcal.cameramodel(io.StringIO(text))
    except Exception as e:  # noqa: BLE001 - would be a bug in this writer
        raise MrcalIOError(f"internal error: mrcal cannot parse the model we wrote ({e})") from None
    return text
