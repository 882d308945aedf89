"""Where up is: the world frame the reconstruction reports in, and the bubbles' own vertical.

Buoyancy makes a bubble rise along the vertical, up to currents; its zig-zag averages out over a track. So the
mean rise direction of the long tracks is an estimate of up (`--up auto`), and, where the bundle knows its world
frame, a check of it (a tilted box, a bumped camera, the wrong bundle).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from bubblebox_cal.bundle.world import HOW_TO_SET, optical_axes_meeting_point, world_from_up
from bubblebox_cal.reconstruction.options import ReconstructionError

# tracks an estimate (or check) of the vertical needs; each track's mean rise direction is one sample
MIN_TRACKS = 8
MIN_TRACK_OBSERVATIONS = 5
# the measured mean rise direction may differ from the bundle's vertical by this much (deg) plus three of its
# standard errors before the result is flagged: tracks spanning a few zig-zag periods of 4 mm bubbles give
# ~0.3-1 deg standard error with 20-50 tracks (docs/reconstruction.md)
UP_DEVIATION_FLAG_DEG = 2.0


@dataclasses.dataclass(frozen=True)
class RiseDirection:
    """The robust mean rise direction of a set of tracks: unit 3-vector (frame of the tracks), its standard
    error (deg), the tracks used and those rejected as outliers."""
    direction: np.ndarray
    sigma_deg: float
    n_tracks: int
    n_rejected: int


def rise_direction(tracks, *, min_tracks: int = MIN_TRACKS,
                   min_observations: int = MIN_TRACK_OBSERVATIONS) -> RiseDirection | None:
    """Mean rise direction of the 3D tracks (frame of their centres) with at least `min_observations`
    positioned observations: each track's least-squares velocity made unit, outliers beyond 3 robust spreads
    (or 30 deg) of the median direction rejected, the rest averaged weighted by track duration. None when
    fewer than `min_tracks` tracks qualify."""
    dirs, w = [], []
    for tr in tracks:
        sel = [(t, o.centre_m) for t, o in zip(tr.times, tr.obs) if o.positioned and not o.monocular]
        if len(sel) < min_observations:
            continue
        t = np.array([s[0] for s in sel])
        X = np.array([s[1] for s in sel])
        v = np.polyfit(t - t.mean(), X, 1)[0]
        n = np.linalg.norm(v)
        if n > 0:
            dirs.append(v / n)
            w.append(t[-1] - t[0])
    if len(dirs) < min_tracks:
        return None
    D, w = np.array(dirs), np.array(w)
    m = _unit(np.median(D, axis=0))
    ang = np.degrees(np.arccos(np.clip(D @ m, -1, 1)))
    spread = 1.4826 * np.median(ang)
    keep = ang <= min(max(3.0 * spread, 5.0), 30.0)
    if keep.sum() < min_tracks:
        return None
    m = _unit((w[keep, None] * D[keep]).sum(0))
    ang = np.arccos(np.clip(D[keep] @ m, -1, 1))
    # standard error of the weighted mean direction: RMS angle of the tracks / sqrt(effective sample size)
    n_eff = w[keep].sum() ** 2 / (w[keep] ** 2).sum()
    sigma = math.degrees(math.sqrt(float(np.average(ang ** 2, weights=w[keep])) / n_eff))
    return RiseDirection(m, sigma, int(keep.sum()), int((~keep).sum()))


def _unit(v):
    return np.asarray(v, float) / np.linalg.norm(v)


def upright_guess(rig) -> np.ndarray:
    """A provisional up (rig frame) for cameras mounted upright: the mean of their image-up axes (-y)."""
    return _unit(sum(-T[:3, 1] for T in rig.rig_from_camera.values()))


def world_frame(bundle_rig, up: str = "bundle") -> dict:
    """The vertical the reconstruction uses: {"world_from_rig", "up_in_rig", "up_source", "up_sigma_deg"} from
    the bundle (`up="bundle"`), or a request to estimate it (`up="auto"`: world_from_rig None here, see
    `estimate_world`). Refuses (ReconstructionError) a bundle without a world frame unless `up="auto"`."""
    if up not in ("bundle", "auto"):
        raise ReconstructionError(f"--up {up!r}: use auto (estimate the vertical from the bubbles) or leave it "
                                  "out (the bundle's world frame)")
    if up == "auto":
        return {"world_from_rig": None, "up_in_rig": None, "up_source": "estimated-from-bubbles",
                "up_sigma_deg": None}
    W = bundle_rig.world_from_rig
    if W is None:
        raise ReconstructionError(
            f"{bundle_rig.info.path}: the bundle has no world frame, so the pipeline does not know where up is "
            f"(rise speeds, the flux plane and the size prior are vertical): {HOW_TO_SET}; or pass --up auto to "
            "estimate the vertical from the bubbles themselves (flagged)")
    world = bundle_rig.info.world
    return {"world_from_rig": W, "up_in_rig": W[2, :3].copy(), "up_source": world["source"],
            "up_sigma_deg": world.get("up_sigma_deg")}


def estimate_world(bundle_rig, session, options, reconstruct) -> tuple[dict, dict]:
    """`--up auto`: a first pass (second-moment sizes) in the frame of `upright_guess`, its tracks' robust mean
    rise direction as up (rig frame), the origin where the cameras' optical axes meet. Returns (world dict as
    `world_frame`, the first pass's result). ReconstructionError when too few tracks."""
    if options.mono:
        raise ReconstructionError(f"--up auto with one camera ({options.cams[0]}): the rise direction needs 3D "
                                  "tracks; give two cameras, or set the bundle's world frame")
    W0 = world_from_up(upright_guess(bundle_rig), optical_axes_meeting_point(bundle_rig))
    first = reconstruct(bundle_rig.in_world(W0), session,
                        dataclasses.replace(options, shape_method="moments"))
    rd = rise_direction(first["tracks"])
    if rd is None:
        n = sum(1 for tr in first["tracks"] if sum(o.positioned and not o.monocular for o in tr.obs)
                >= MIN_TRACK_OBSERVATIONS)
        raise ReconstructionError(
            f"{session.root}: --up auto needs at least {MIN_TRACKS} stereo tracks of >= "
            f"{MIN_TRACK_OBSERVATIONS} frames to estimate the vertical, the sequence gives {n}: record a longer "
            f"sequence or set the bundle's world frame ({HOW_TO_SET})")
    up_rig = W0[:3, :3].T @ rd.direction
    W = world_from_up(up_rig, optical_axes_meeting_point(bundle_rig))
    return ({"world_from_rig": W, "up_in_rig": up_rig, "up_source": "estimated-from-bubbles",
             "up_sigma_deg": rd.sigma_deg, "up_tracks": rd.n_tracks, "up_tracks_rejected": rd.n_rejected}, first)


def vertical_check(tracks, world: dict) -> tuple[dict, list]:
    """Summary fields comparing the tracks' mean rise direction (world frame) with world +z, and the flag
    when they differ by more than UP_DEVIATION_FLAG_DEG + 3 standard errors."""
    rd = rise_direction(tracks)
    up = world["up_in_rig"]
    fields = {"up_in_rig": None if up is None else [float(x) for x in up], "up_source": world["up_source"],
              "up_sigma_deg": world.get("up_sigma_deg"),
              "rise_direction_world": None if rd is None else rd.direction.tolist(),
              "up_deviation_deg": None, "up_deviation_sigma_deg": None,
              "up_deviation_threshold_deg": UP_DEVIATION_FLAG_DEG, "up_check_tracks": 0 if rd is None else rd.n_tracks}
    flags = []
    if rd is None:
        return fields, flags
    dev = math.degrees(math.acos(max(-1.0, min(1.0, float(rd.direction[2])))))
    fields.update(up_deviation_deg=dev, up_deviation_sigma_deg=rd.sigma_deg)
    if world["up_source"] != "estimated-from-bubbles" and dev > UP_DEVIATION_FLAG_DEG + 3 * rd.sigma_deg:
        flags.append(f"the bubbles rise {dev:.1f} deg (+- {rd.sigma_deg:.1f}) off the bundle's vertical "
                     f"(source: {world['up_source']}; flagged above {UP_DEVIATION_FLAG_DEG:g} deg + 3 sigma): a tilted "
                     "box, a bumped camera, the wrong bundle, or a current")
    return fields, flags
