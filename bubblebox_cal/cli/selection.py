"""The options every calibrating command shares: `--estimate`, `--fix`, `--tie`, `--loss` (parsing only; the
names are resolved by `bubblebox_cal.calibration.parameters`)."""
from __future__ import annotations

LOSSES = ("soft_l1", "linear", "huber", "cauchy")


def add_selection_arguments(p, *, default: str | None, ties: bool = True):
    p.add_argument("--estimate", default=default, metavar="LIST",
                   help="comma list of groups (intrinsics, focal, principal_point, distortion, housing, pose) and "
                        "parameter names as result.json names them (lens[cam0].fx, housing[cam0].thickness_0, "
                        f"housing[*].distance, camera_pose[cam1]){f' (default {default})' if default else ''}")
    p.add_argument("--fix", default="", metavar="LIST",
                   help="comma list of the same names, held at their start values (removed from --estimate)")
    if ties:
        p.add_argument("--tie", action="append", default=[], metavar="CAMS",
                       help="cameras sharing one flat interface (cam0,cam1; repeatable): one plane in the rig "
                            "frame, estimated once as interface[cam0+cam1].*")
    p.add_argument("--loss", choices=LOSSES, default="soft_l1",
                   help="robust loss of the adjustment (default soft_l1, scale 1 px); rms_px is the plain RMS "
                        "either way")


def ties_of(args) -> list[list[str]]:
    return [[c.strip() for c in t.split(",") if c.strip()] for t in getattr(args, "tie", []) or []]


def parameter_lines(doc: dict) -> list[str]:
    """One line per estimated parameter: absolute value, its start, its standard deviation (SI, rad)."""
    return [f"  {n:40s} {p['value']: .6g} ± {p['std']:.2g}   (start {p['start']:.6g})"
            for n, p in doc["parameters"].items()]
