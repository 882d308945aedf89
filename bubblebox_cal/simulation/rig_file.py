"""Rig description files (TOML, docs/rig-format.md) and the presets shipped with the package.

A rig description holds the cameras (lens model, resolution), their housings (flat-port stack or dome), their
poses `rig_from_camera`, the water the housings look into, and the Bubble Box corridor (walls and back-lit
plates). Index fields of a housing may be the string "water": they take the water's index, so the same
description renders a water session and, with the water replaced by air, an in-air session of the housed
cameras (`VirtualRig.rig(medium="air")`).

Rig frame (metres): origin at the centre of the corridor, +z up (bubbles rise along +z), x and y horizontal
along the corridor walls.
"""
from __future__ import annotations

import dataclasses
import importlib.resources
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from bubblebox_cal.geometry import poses
from bubblebox_cal.geometry.camera import Camera
from bubblebox_cal.geometry.lenses import LensModel, lens_from_dict
from bubblebox_cal.geometry.rig import Rig
from bubblebox_cal.geometry.water import WaterConditions, WaterError
from bubblebox_core.errors import InputError

FORMAT = "bubblebox-rig"
VERSION = 1
MEDIA = ("water", "air")
HOUSING_MODES = ("housing", "none")


class RigFileError(InputError):
    """A rig description that cannot be used; the message names the file, the field and the fix."""


def preset_names() -> list[str]:
    """Names of the shipped presets (bubblebox-deepsea, bubblebox-flatport, gopro-tank, small-baseline, ...)."""
    d = importlib.resources.files(__package__) / "presets"
    return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".toml"))


def preset_path(name: str):
    return importlib.resources.files(__package__) / "presets" / f"{name}.toml"


@dataclasses.dataclass(frozen=True)
class Plate:
    """A back-lit white plate: a rectangle in the rig frame. `centre` (m), unit `normal` towards the corridor,
    `u_axis` (unit, in the plate), half sizes (m); radiance `level` (full scale) at its centre falling by
    `unevenness` (relative) at its corners, and changing by `gradient` (relative) along `u_axis`."""
    name: str
    centre: np.ndarray
    normal: np.ndarray
    u_axis: np.ndarray
    half_u: float
    half_v: float
    level: float = 0.92
    unevenness: float = 0.25
    gradient: float = 0.08

    @property
    def v_axis(self) -> np.ndarray:
        return np.cross(self.normal, self.u_axis)


@dataclasses.dataclass(frozen=True)
class Corridor:
    """The Bubble Box corridor: a vertical square channel of inner `width` (m), `height` (m), centred on the
    rig origin, acrylic walls `wall_thickness` (m) of index `wall_index`. The walls a camera looks through are
    part of its flat-port stack; the back-lit walls are `Plate`s."""
    width: float = 0.20
    height: float = 0.60
    wall_thickness: float = 0.006
    wall_index: float = 1.4936

    def to_dict(self) -> dict:
        return {"width_m": self.width, "height_m": self.height, "wall_thickness_m": self.wall_thickness,
                "wall_index": self.wall_index}

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """True for rig-frame points (N,3) inside the corridor, `margin` (m) away from its walls."""
        p = np.asarray(points, float).reshape(-1, 3)
        h = self.width / 2 - margin
        return (np.abs(p[:, 0]) <= h) & (np.abs(p[:, 1]) <= h) & (np.abs(p[:, 2]) <= self.height / 2 - margin)


def plate_to_dict(p: Plate) -> dict:
    return {"name": p.name, "centre_m": p.centre.tolist(), "normal": p.normal.tolist(), "u_axis": p.u_axis.tolist(),
            "size_m": [2 * p.half_u, 2 * p.half_v], "level": p.level, "unevenness": p.unevenness,
            "gradient": p.gradient}


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """One camera of a description: its in-air lens, a housing dict (indices may be "water"), its pose."""
    name: str
    lens: LensModel
    housing: dict | None
    rig_from_camera: np.ndarray

    def camera(self, outer_index: float) -> Camera:
        """This camera with every "water" index replaced by `outer_index` (1.0 for the housing in air)."""
        if self.housing is None:
            return Camera(self.lens)
        h = _substitute_water(self.housing, outer_index)
        return Camera.from_dict({"lens": self.lens.to_dict(), "housing": h}, source=self.name)


@dataclasses.dataclass(frozen=True)
class VirtualRig:
    """A parsed rig description: `name`, `cameras`, `water` (index and conditions), `corridor`, `source`."""
    name: str
    description: str
    cameras: tuple[CameraSpec, ...]
    water_index: float
    water: dict
    corridor: Corridor | None
    plates: tuple[Plate, ...]
    surround_level: float  # radiance of whatever a ray sees that misses the board and every plate (water)
    source: str
    meta: dict = dataclasses.field(default_factory=dict)

    def rig(self, medium: str = "water", housing: str = "housing") -> Rig:
        """The true `Rig` for a session: in water, or in air with the housings (`housing="housing"`, their
        water indices become 1.0) or without them (`housing="none"`: the bare in-air lenses)."""
        if medium not in MEDIA:
            raise RigFileError(f"medium {medium!r}: use one of {MEDIA}")
        if housing not in HOUSING_MODES:
            raise RigFileError(f"housing {housing!r}: use one of {HOUSING_MODES}")
        n = self.water_index if medium == "water" else 1.0
        cams = {}
        for c in self.cameras:
            cams[c.name] = Camera(c.lens) if housing == "none" else c.camera(n)
        return Rig(cams, {c.name: c.rig_from_camera for c in self.cameras})

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def to_dict(self) -> dict:
        """JSON-able description (the parsed values, water indices resolved), for ground truth files."""
        return {"format": FORMAT, "version": VERSION, "name": self.name, "description": self.description,
                "water": dict(self.water, index=self.water_index),
                "corridor": None if self.corridor is None else self.corridor.to_dict(),
                "plates": [plate_to_dict(p) for p in self.plates], "surround_level": self.surround_level,
                "cameras": [{"name": c.name, "lens": c.lens.to_dict(), "housing": c.housing,
                             "rig_from_camera": c.rig_from_camera.tolist()} for c in self.cameras]}


def load_rig(spec: str | Path) -> VirtualRig:
    """A preset name (see `preset_names`) or the path of a rig description file (TOML)."""
    s = str(spec)
    if not s.endswith(".toml") and "/" not in s and s in preset_names():
        ref = preset_path(s)
        return parse_rig(tomllib.loads(ref.read_text(encoding="utf-8")), source=f"preset {s}")
    p = Path(s)
    if not p.exists():
        raise RigFileError(f"{s}: no such rig file and not a preset; presets are {', '.join(preset_names())}")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise RigFileError(f"{p}: not valid TOML ({e})") from None
    except UnicodeDecodeError:
        raise RigFileError(f"{p}: not a UTF-8 text file; a rig description is TOML") from None
    except RecursionError:
        raise RigFileError(f"{p}: nested too deeply to be a rig description") from None
    return parse_rig(data, source=str(p))


# ------------------------------------------------------------------------------------------------ parsing
def _num(d: dict, key: str, where: str, default: Any = None, positive: bool = False) -> float:
    if key not in d:
        if default is None:
            raise RigFileError(f"{where}: missing field {key!r}")
        return float(default)
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise RigFileError(f"{where}: field {key!r} must be a number, got {v!r}")
    if positive and v <= 0:
        raise RigFileError(f"{where}: field {key!r} must be > 0, got {v!r}")
    return float(v)


def _vec(d: dict, key: str, where: str, n: int = 3, default=None) -> np.ndarray:
    if key not in d:
        if default is None:
            raise RigFileError(f"{where}: missing field {key!r} ({n} numbers)")
        return np.asarray(default, float)
    v = d[key]
    try:
        a = np.asarray(v, float).reshape(-1)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.size != n or not np.all(np.isfinite(a)):
        raise RigFileError(f"{where}: field {key!r} must be {n} finite numbers, got {v!r}")
    return a


def _water_index(d: dict, source: str) -> tuple[float, dict]:

    w = d.get("water", {})
    if not isinstance(w, dict):
        raise RigFileError(f"{source}: [water] must be a table")
    if "index" in w:
        n = _num(w, "index", f"{source}: [water]")
        if not 1.0 <= n < 2.0:
            raise RigFileError(f"{source}: [water] index = {n}: a water index is ~1.33")
        return n, dict(w)
    cond = {k: v for k, v in w.items()}
    cond.setdefault("temperature_c", 20.0)
    cond.setdefault("salinity_psu", 0.0)
    try:
        wc = WaterConditions.from_dict(cond, source=f"{source}: [water]")
        return float(wc.refractive_index()), wc.to_dict()
    except WaterError as e:
        msg = str(e)
        raise RigFileError(msg if msg.startswith(source) else f"{source}: [water] {msg}") from None


def _substitute_water(obj, n: float):
    if isinstance(obj, dict):
        return {k: _substitute_water(v, n) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_substitute_water(v, n) for v in obj]
    if obj == "water":
        return n
    return obj


def _pose(c: dict, where: str) -> np.ndarray:
    if "rig_from_camera" in c:
        try:
            T = np.asarray(c["rig_from_camera"], float)
            return poses.check_pose(T, f"{where}: rig_from_camera")
        except ValueError as e:
            raise RigFileError(f"{where}: rig_from_camera must be a 4x4 rigid transform ({e})") from None
    p = c.get("pose")
    if not isinstance(p, dict):
        raise RigFileError(f"{where}: give [cameras.pose] (position_m, look_at_m, up) or rig_from_camera (4x4)")
    pos = _vec(p, "position_m", f"{where}.pose")
    look = _vec(p, "look_at_m", f"{where}.pose")
    up = _vec(p, "up", f"{where}.pose", default=[0.0, 0.0, 1.0])
    roll = math.radians(_num(p, "roll_deg", f"{where}.pose", default=0.0))
    try:
        return look_at(pos, look, up, roll)
    except ValueError as e:
        raise RigFileError(f"{where}.pose: {e}") from None


def look_at(position, target, up=(0.0, 0.0, 1.0), roll_rad: float = 0.0) -> np.ndarray:
    """`rig_from_camera` of a camera at `position` whose optical axis (+z) points at `target` and whose image
    "up" (-y) is as close as possible to `up`; then rolled by `roll_rad` about the optical axis."""
    position = np.asarray(position, float)
    z = np.asarray(target, float) - position
    if np.linalg.norm(z) < 1e-9:
        raise InputError("look_at_m equals position_m")
    z /= np.linalg.norm(z)
    down = -np.asarray(up, float)
    y = down - (down @ z) * z
    if np.linalg.norm(y) < 1e-6:
        raise InputError("'up' is parallel to the viewing direction; give another up vector")
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    R = np.stack([x, y, z], axis=1)
    if roll_rad:
        c, s = math.cos(roll_rad), math.sin(roll_rad)
        R = R @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = position
    return T


def _camera(c: dict, i: int, source: str, water_index: float) -> CameraSpec:
    where = f"{source}: cameras[{i}]"
    if not isinstance(c, dict):
        raise RigFileError(f"{where}: must be a table ([[cameras]])")
    name = str(c.get("name", f"cam{i}"))
    lens = housing = None
    if "default" in c:
        from bubblebox_cal.simulation import default_cameras

        try:
            cam = default_cameras.default_camera(str(c["default"]), outer_index=water_index)
        except KeyError as e:
            raise RigFileError(f"{where}: field 'default': {e.args[0]}") from None
        lens = cam.lens
        if cam.housing is not None:
            housing = _mark_water(cam.housing.to_dict(), water_index)
    if "lens" in c:
        try:
            lens = lens_from_dict(c["lens"], source=f"{where}.lens")
        except (ValueError, TypeError) as e:
            raise RigFileError(f"{where}.lens: {e}") from None
    if lens is None:
        raise RigFileError(f"{where}: give a [cameras.lens] table or default = \"flatport\" | \"dome\" | \"gopro\"")
    if "housing" in c:
        housing = c["housing"]
        if housing in ("none", False):
            housing = None
        elif not isinstance(housing, dict):
            raise RigFileError(f"{where}: [cameras.housing] must be a table or \"none\"")
    spec = CameraSpec(name, lens, housing, _pose(c, where))
    try:
        spec.camera(water_index)
        spec.camera(1.0)
    except (ValueError, TypeError, KeyError) as e:
        raise RigFileError(f"{where}.housing: {e}") from None
    return spec


def _mark_water(h: dict, n: float) -> dict:
    """Replace indices equal to the water's by "water" (a default camera built for this water)."""
    def mark(v):
        return "water" if isinstance(v, float) and abs(v - n) < 1e-12 else v
    out = dict(h)
    out["outer_index"] = mark(out.get("outer_index"))
    if "layers" in out:
        out["layers"] = [dict(layer, index=mark(layer["index"])) for layer in out["layers"]]
    return out


def _corridor(d: dict, source: str) -> Corridor | None:
    c = d.get("corridor")
    if c is None:
        return None
    where = f"{source}: [corridor]"
    if not isinstance(c, dict):
        raise RigFileError(f"{where} must be a table")
    return Corridor(_num(c, "width_m", where, 0.20, positive=True), _num(c, "height_m", where, 0.60, positive=True),
                    _num(c, "wall_thickness_m", where, 0.006), _num(c, "wall_index", where, 1.4936))


def _plates(d: dict, corridor: Corridor | None, source: str) -> tuple[Plate, ...]:
    plates = []
    entries = d.get("plates", [])
    if not isinstance(entries, list):
        raise RigFileError(f"{source}: plates must be a list of [[plates]] tables")
    for j, p in enumerate(entries):
        pw = f"{source}: plates[{j}]"
        if not isinstance(p, dict):
            raise RigFileError(f"{pw}: must be a table ([[plates]])")
        side = p.get("side")
        if side is not None:
            if corridor is None:
                raise RigFileError(f"{pw}: side = {side!r} needs a [corridor] table; or give centre_m, normal, "
                                   "u_axis and size_m")
            centre, normal, u_axis = _side_geometry(str(side), corridor.width, pw)
            size = (corridor.width + 2 * corridor.wall_thickness, corridor.height)
        else:
            centre = _vec(p, "centre_m", pw)
            normal = _vec(p, "normal", pw)
            u_axis = _vec(p, "u_axis", pw)
            size = _vec(p, "size_m", pw, 2)
        if np.linalg.norm(normal) < 1e-9:
            raise RigFileError(f"{pw}: normal must not be zero")
        normal = normal / np.linalg.norm(normal)
        u_axis = u_axis - (u_axis @ normal) * normal
        if np.linalg.norm(u_axis) < 1e-9:
            raise RigFileError(f"{pw}: u_axis must not be parallel to the normal")
        u_axis /= np.linalg.norm(u_axis)
        plates.append(Plate(str(p.get("name", side or f"plate{j}")), centre, normal, u_axis, size[0] / 2,
                            size[1] / 2, _num(p, "level", pw, 0.92), _num(p, "unevenness", pw, 0.25),
                            _num(p, "gradient", pw, 0.08)))
    return tuple(plates)


_SIDES = {"+x": (0, 1.0), "-x": (0, -1.0), "+y": (1, 1.0), "-y": (1, -1.0)}


def _side_geometry(side: str, width: float, where: str):
    """A plate on a corridor wall: its inner face, normal towards the corridor centre, u along the wall."""
    if side not in _SIDES:
        raise RigFileError(f"{where}: side {side!r}: use one of {', '.join(_SIDES)}")
    axis, sign = _SIDES[side]
    centre = np.zeros(3)
    centre[axis] = sign * width / 2
    normal = np.zeros(3)
    normal[axis] = -sign
    u = np.zeros(3)
    u[1 - axis] = 1.0
    return centre, normal, u


def parse_rig(d: dict, source: str = "rig") -> VirtualRig:
    """A rig description from its parsed TOML table (see docs/rig-format.md)."""
    if not isinstance(d, dict):
        raise RigFileError(f"{source}: a rig description is a TOML table, got {type(d).__name__}")
    if d.get("format", FORMAT) != FORMAT:
        raise RigFileError(f"{source}: field 'format' is {d.get('format')!r}, expected {FORMAT!r}")
    if d.get("version", VERSION) != VERSION:
        raise RigFileError(f"{source}: field 'version' is {d.get('version')!r}; this bubblebox reads version "
                           f"{VERSION}")
    n, water = _water_index(d, source)
    cams = d.get("cameras")
    if not isinstance(cams, list) or not cams:
        raise RigFileError(f"{source}: no cameras; add at least one [[cameras]] table")
    specs = tuple(_camera(c, i, source, n) for i, c in enumerate(cams))
    names = [c.name for c in specs]
    if len(set(names)) != len(names):
        raise RigFileError(f"{source}: camera names {names} must be unique")
    corridor = _corridor(d, source)
    return VirtualRig(str(d.get("name", Path(source).stem)), str(d.get("description", "")), specs, n, water,
                      corridor, _plates(d, corridor, source), _num(d, "surround_level", source, 0.12), source,
                      dict(d.get("meta", {})))
