"""The sequence's summary: counts, volumes, rise speed, flux by crossing, and the data flags and notes."""
from __future__ import annotations

import dataclasses

import numpy as np

from bubblebox_cal.reconstruction import halo, validity
from bubblebox_cal.reconstruction.frame import corridor_distance_m


@dataclasses.dataclass
class FrameStats:
    """What the frame stage counted over the sequence."""
    cams: tuple
    frames: list                      # frame indices, in time order
    times_s: list
    detections: dict = None           # {camera: detections kept}
    edge_rejected: int = 0
    overlap: int = 0
    stereo_pairs: int = 0
    detections_per_frame: list = dataclasses.field(default_factory=list)   # [[n per camera]] per frame
    shape_failed: int = 0
    contrasts: list = dataclasses.field(default_factory=list)       # per kept detection (validity check)
    edge_widths_px: list = dataclasses.field(default_factory=list)
    split_detections: int = 0
    light_spread: dict | None = None                                  # {camera: back-light (p98-p2)/median}
    bubble_sized: dict = None         # {camera: kept detections larger than a speck (frame.SPECK_DIAMETER_M)}

    def __post_init__(self):
        if self.detections is None:
            self.detections = {c: 0 for c in self.cams}
        if self.bubble_sized is None:
            self.bubble_sized = {c: 0 for c in self.cams}

    def add(self, result: dict) -> None:
        """Count one frame's `frame.reconstruct_frame` result."""
        self.detections_per_frame.append([result["detections"][c] for c in self.cams])
        for c in self.cams:
            self.detections[c] += result["detections"][c]
            self.bubble_sized[c] += result.get("bubble_sized", result["detections"])[c]
        self.edge_rejected += result["edge"]
        self.overlap += result["overlap"]
        self.stereo_pairs += sum(not o.monocular and not o.overlap for o in result["bubbles"])
        self.shape_failed += sum(o.shape_failed for o in result["bubbles"])
        q = result.get("quality")
        if q:
            self.contrasts += q["contrast"]
            self.edge_widths_px += q["edge_width_px"]
            self.split_detections += q["split"]

    @property
    def duration_s(self) -> float:
        """Frames x frame interval (s)."""
        t = self.times_s
        return (t[-1] - t[0]) + (t[1] - t[0] if len(t) > 1 else 0.0)


def summarize(rows, linked, stats: FrameStats, options, *, rig, preprocessor=None) -> dict:
    """The summary document (SI units; heights in the world frame) with its flags (data problems) and notes."""
    mono_mode, cams = options.mono, options.cams
    blank = [c for c in cams if stats.detections[c] == 0]
    # the match rate over the detections larger than a speck: particles in turbid water pair with nothing
    fewest = min(stats.bubble_sized.values())
    match_rate = min(stats.stereo_pairs / fewest, 1.0) if fewest and not mono_mode else None
    duration = stats.duration_s
    vols = np.array([r["volume_m3"] for r in rows])
    vols_np = np.array([r["volume_noprior_m3"] for r in rows])
    speeds = np.array([r["rise_speed_m_s"] for r in rows])
    crossing = [r for r in rows if r["crossing_time_s"] is not None]
    flux = float(sum(r["volume_m3"] for r in crossing) / duration) if duration > 0 else 0.0
    n_mono = sum(r["monocular"] for r in rows)
    flags = []
    if match_rate is not None and fewest >= 10 and match_rate < 0.5:
        flags.append(f"only {match_rate:.0%} of the detections of the less busy view found a partner on its "
                     "refractive epipolar curve: wrong bundle for these images, cameras swapped, or the rig moved "
                     "since calibration")
    if not mono_mode and rows and n_mono > 0.2 * len(rows) and not blank:
        flags.append(f"{n_mono} of {len(rows)} bubbles are single-view only (overlaps or one view missing them):"
                     " their depth and size are guesses")
    flags += [f"no bubble detected in {c} in any frame (camera black, covered or wrong exposure?): "
              + ("nothing to reconstruct" if mono_mode else "every result is monocular") for c in blank]
    notes = []
    if preprocessor is not None:
        notes += [f"{c}: {m}" for c, doc in preprocessor.to_json()["cameras"].items() for m in doc["notes"]]
    if mono_mode and rows:
        notes.append(f"monocular mode ({cams[0]}): sizes from a fixed pixel-to-mm ratio at "
                     f"{(options.mono_distance_m or corridor_distance_m(rig, cams[0])):.3f} m, rotationally "
                     "symmetric bubbles; rise speeds are vertical speeds on that plane, not 3D")
    if rows and not crossing:
        flags.append(f"no tracked bubble crossed the flux reference plane z = {options.flux_plane_z_m:.3f} m: "
                     "flux_m3_s is 0")
    if stats.edge_rejected and rows and stats.edge_rejected > 0.5 * sum(r["n_frames"] for r in rows):
        flags.append(f"{stats.edge_rejected} detections touch the image border (cut silhouettes, not "
                     "measured): more than half as many as the tracked observations; check the field of view")
    n_det = [sum(n) for n in stats.detections_per_frame]
    busy = [k for k, n in enumerate(n_det) if n >= 3]
    if busy:
        holes = [k for k in range(busy[0], busy[-1] + 1) if n_det[k] == 0]
        if holes:
            flags.append(f"{len(holes)} frame(s) inside the stream without any detection (frames "
                         f"{', '.join(str(stats.frames[k]) for k in holes[:10])}"
                         f"{' ...' if len(holes) > 10 else ''}): "
                         "light or camera dropout? tracks were joined across them where consistent")
    n_failed = stats.shape_failed
    if n_failed and n_failed > 0.1 * max(stats.stereo_pairs, 1):
        flags.append(f"the cone-intersection ellipsoid fit failed on {n_failed} of {stats.stereo_pairs} stereo "
                     "pairs (their sizes are not used): tilted or merged bubbles, or a wrong bundle")
    if not rows:
        flags.append("empty: no bubble was tracked")
    valid = validity.check(stats, rows, options)
    flags += valid["flags"]
    return {
        "validity": valid,
        "count": len(rows), "count_stereo": int(len(rows) - n_mono), "count_monocular": int(n_mono),
        "cameras": list(cams), "mode": "mono" if mono_mode else "stereo",
        "total_volume_m3": float(vols.sum()) if len(rows) else 0.0,
        "mean_volume_m3": float(vols.mean()) if len(rows) else None,
        "total_volume_noprior_m3": float(vols_np.sum()) if len(rows) else 0.0,
        "mean_volume_noprior_m3": float(vols_np.mean()) if len(rows) else None,
        "mean_rise_speed_m_s": float(np.nanmean(speeds)) if np.isfinite(speeds).any() else None,
        "flux_m3_s": flux, "flux_ml_s": flux * 1e6, "flux_ml_min": flux * 6e7,
        "flux_reference_plane_z_m": options.flux_plane_z_m, "flux_crossing_count": len(crossing),
        "flux_definition": "volume of the tracked bubbles crossing the horizontal plane z = "
                           "flux_reference_plane_z_m (world frame, +z up) upwards, per second of sequence",
        "flux_tracked_m3_s": float(vols.sum() / duration) if len(rows) and duration > 0 else 0.0,
        "flux_tracked_definition": "total volume of the distinct bubbles tracked / sequence duration",
        "duration_s": duration, "frames": len(stats.frames), "detections": stats.detections,
        "edge_rejected_detections": stats.edge_rejected,
        "overlap_observations": stats.overlap,
        "single_view_observations_absorbed": linked.single_view_absorbed,
        "merged_single_view_silhouettes": linked.merged_single_view,
        "ghost_tracks_dropped": getattr(linked, "ghost_tracks_dropped", 0),
        "duplicate_tracks_dropped": getattr(linked, "duplicate_tracks_dropped", 0),
        "single_view_specks_dropped": getattr(linked, "single_view_specks", 0),
        "track_fragments_joined": linked.fragments_joined, "merged_tracks_dropped": linked.merged_tracks_dropped,
        "track_end_observations_trimmed": linked.ends_trimmed, "rise_speed_prior_m_s": linked.rise_speed_prior_m_s,
        "rise_speed_spread_m_s": linked.rise_speed_spread_m_s,
        "stereo_match_rate": match_rate,
        "flags": flags, "notes": notes, "shape_method": options.shape_method,
        "halo_size_scale": halo.halo_scale(getattr(options, "backlight_half_angle_deg", None)),
        "shape_fits_failed": int(stats.shape_failed),
        "preprocessing": preprocessor.to_json() if preprocessor is not None else None,
        "prior": ("rotationally symmetric about the vertical, fixed pixel-to-mm ratio" if mono_mode else
                  "ellipsoid with a vertical axis and horizontal axes across the two viewing directions"),
    }
