"""What an adjustment estimates, by the names result.json uses: `--estimate` / `--fix` specs -> `Estimate`.

Names (exactly as result.json's `parameters` keys):
  lens[CAM].P              a lens parameter (`fx`, `fy`, `cx`, `cy`, `k1`, ... of the camera's model)
  housing[CAM].P           a housing parameter (flat: `normal_a`, `normal_b`, `distance`, `thickness_<i>`;
                           dome: `centre_x`, `centre_y`, `centre_z`)
  interface[CAMS].P        a flat interface shared by the cameras CAMS (`cam0+cam1`), in the rig frame
  camera_pose[CAM].rx..tz  `rig_from_camera` of a camera other than the rig frame's (estimated whole)
`CAM` may be `*` (every camera), `P` may be `*` (every parameter); `lens[cam0]` means `lens[cam0].*`.
Groups: `intrinsics` (every lens parameter), `focal` (f / fx, fy), `principal_point` (cx, cy), `distortion`
(the rest), `housing` (each housing's `default_free_params`, each shared interface's normal and distance),
`pose` (every camera pose but the rig frame's). Target poses are always estimated.

`--fix` removes parameters from what `--estimate` selected (`--estimate housing --fix housing[*].distance`).
Naming one parameter explicitly in both, or a name or wildcard that matches nothing, is an input error (a group
may be empty: `pose` with one camera).
"""
from __future__ import annotations

import re
from typing import Mapping, Sequence

from bubblebox_cal.calibration.adjustment import Estimate
from bubblebox_cal.geometry.camera import Camera
from bubblebox_core.errors import InputError

POSE_NAMES = ("rx", "ry", "rz", "tx", "ty", "tz")
GROUPS = ("intrinsics", "focal", "principal_point", "distortion", "housing", "pose")
_FOCAL = ("f", "fx", "fy")
_PP = ("cx", "cy")
_NAME = re.compile(r"^(lens|housing|interface|camera_pose)\[([^\]]+)\](?:\.(.+))?$")


class ParameterSpecError(InputError):
    """An `--estimate` / `--fix` entry that names nothing, or names one parameter both ways."""


def split_spec(text: str | Sequence[str] | None) -> list[str]:
    """'a,b, c' -> ['a', 'b', 'c']; a list is taken as it is."""
    if text is None:
        return []
    if isinstance(text, str):
        return [t.strip() for t in text.split(",") if t.strip()]
    return [t.strip() for t in text if t and t.strip()]


def interface_key(cameras: Sequence[str]) -> str:
    return "+".join(cameras)


def catalogue(cameras: Mapping[str, Camera], reference: str | None,
              ties: Sequence[Sequence[str]] = ()) -> dict[str, list[str]]:
    """Every estimable parameter name, grouped by block (`lens[cam0]` -> [names])."""
    tied = {c for t in ties for c in t}
    out: dict[str, list[str]] = {}
    for c, cam in cameras.items():
        out[f"lens[{c}]"] = [f"lens[{c}].{n}" for n in cam.lens.param_names]
        if cam.housing is not None and c not in tied:
            out[f"housing[{c}]"] = [f"housing[{c}].{n}" for n in cam.housing.param_names]
        if c != reference:
            out[f"camera_pose[{c}]"] = [f"camera_pose[{c}].{n}" for n in POSE_NAMES]
    for t in ties:
        key = interface_key(t)
        h = cameras[t[0]].housing
        names = h.param_names if h is not None else ("normal_a", "normal_b", "distance")
        out[f"interface[{key}]"] = [f"interface[{key}].{n}" for n in names]
    return out


def _group(name: str, cameras, reference, ties) -> list[str]:
    tied = {c for t in ties for c in t}
    out = []
    for c, cam in cameras.items():
        pn = cam.lens.param_names
        if name == "intrinsics":
            out += [f"lens[{c}].{n}" for n in pn]
        elif name == "focal":
            out += [f"lens[{c}].{n}" for n in pn if n in _FOCAL]
        elif name == "principal_point":
            out += [f"lens[{c}].{n}" for n in pn if n in _PP]
        elif name == "distortion":
            out += [f"lens[{c}].{n}" for n in pn if n not in _FOCAL + _PP]
        elif name == "housing" and cam.housing is not None and c not in tied:
            out += [f"housing[{c}].{n}" for n in cam.housing.default_free_params]
        elif name == "pose" and c != reference:
            out += [f"camera_pose[{c}].{n}" for n in POSE_NAMES]
    if name == "housing":
        for t in ties:
            out += [f"interface[{interface_key(t)}].{n}" for n in ("normal_a", "normal_b", "distance")]
    return out


def _match(pattern: str, cat: dict[str, list[str]], cameras, reference, ties) -> list[str]:
    if pattern in GROUPS:
        return _group(pattern, cameras, reference, ties)
    m = _NAME.match(pattern)
    if not m:
        return []
    kind, key, param = m.group(1), m.group(2), m.group(3) or "*"
    rx = re.compile("^" + re.escape(kind) + r"\[" + (r"[^\]]+" if key == "*" else re.escape(key)) + r"\]\."
                    + (".+" if param == "*" else re.escape(param)) + "$")
    return [n for names in cat.values() for n in names if rx.match(n)]


def _valid_list(cat) -> str:
    blocks = [f"{b}.{{{','.join(n.split('.', 1)[1] for n in names)}}}" for b, names in cat.items()]
    return "groups " + ", ".join(GROUPS) + "; parameters " + "; ".join(blocks)


def select(cameras: Mapping[str, Camera], estimate, fix=(), *, reference: str | None = None,
           ties: Sequence[Sequence[str]] = (), option: str = "--estimate") -> tuple[Estimate, list[str]]:
    """(`Estimate`, the selected names in catalogue order) from `estimate` minus `fix` (names, wildcards,
    groups; see the module docstring). Raises ParameterSpecError naming the entry and the valid names."""
    est_spec, fix_spec = split_spec(estimate), split_spec(fix)
    names = list(cameras)
    reference = reference if reference is not None else (names[0] if names else None)
    ties = [list(t) for t in ties]
    for t in ties:
        bad = [c for c in t if c not in cameras]
        if bad:
            raise ParameterSpecError(f"--tie: no cameras {bad}; the cameras are {names}")
    cat = catalogue(cameras, reference, ties)
    chosen: list[str] = []
    explicit: set[str] = set()
    for e in est_spec:
        got = _match(e, cat, cameras, reference, ties)
        if not got and e not in GROUPS:  # a group may be empty (`pose` with one camera)
            raise ParameterSpecError(f"{option} {e!r} names no estimable parameter; valid: {_valid_list(cat)}")
        if "*" not in e and e not in GROUPS and _NAME.match(e) and _NAME.match(e).group(3):
            explicit.add(e)
        chosen += [g for g in got if g not in chosen]
    fixed: set[str] = set()
    for f in fix_spec:
        got = _match(f, cat, cameras, reference, ties)
        if not got and f not in GROUPS:
            raise ParameterSpecError(f"--fix {f!r} names no parameter; valid: {_valid_list(cat)}")
        both = sorted(explicit & set(got)) or ([f] if f in est_spec else [])
        if both:
            raise ParameterSpecError(f"{', '.join(both)} is both estimated ({option}) and fixed (--fix); "
                                     "name it in one of them")
        fixed |= set(got)
    chosen = [c for c in chosen if c not in fixed]
    lens: dict[str, list[str]] = {}
    housing: dict[str, list[str]] = {}
    iface: dict[str, list[str]] = {}
    pose: dict[str, set[str]] = {}
    for n in chosen:
        kind, key, p = _NAME.match(n).groups()
        if kind == "camera_pose":
            pose.setdefault(key, set()).add(p)
        else:
            {"lens": lens, "housing": housing, "interface": iface}[kind].setdefault(key, []).append(p)
    partial = [k for k, s in pose.items() if len(s) != 6]
    if partial:
        raise ParameterSpecError(f"camera_pose[{partial[0]}]: a camera pose is estimated or fixed whole "
                                 f"(camera_pose[{partial[0]}].*), not by component")
    # keep each block in its model's parameter order
    for c, ps in lens.items():
        lens[c] = [n for n in cameras[c].lens.param_names if n in ps]
    for c, ps in housing.items():
        housing[c] = [n for n in cameras[c].housing.param_names if n in ps]
    shared = {}
    for t in ties:
        key = interface_key(t)
        order = [n.split(".", 1)[1] for n in cat[f"interface[{key}]"]]
        shared[key] = (t, [n for n in order if n in iface.get(key, [])])
    est = Estimate(lens=lens, housing=housing, camera_poses=[c for c in names if c in pose],
                   shared_interfaces=shared)
    return est, chosen


def fix_advice(names: Sequence[str]) -> str:
    """The `--fix` option that holds `names` fixed."""
    return "--fix " + ",".join(names)
