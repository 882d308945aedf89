"""Board detection over a capture session: checkerboard (findChessboardCornersSB) and ChArUco (partial views).

`detect_session(session, board, out=...) -> Detections` runs over every image of every camera in parallel,
writes the detections file atomically (docs/detections-format.md) as it goes and resumes without redoing
finished images. Per image: status `found` / `not_found` / `rejected` (with a reason) / `unreadable`, corner ids
(the board's row-major inner-corner ids, `targets.py`), pixels (OpenCV convention) and image quality
(sharpness, contrast, blur width, board area).
"""
from __future__ import annotations

import dataclasses
import itertools
import os
import time
from pathlib import Path

import numpy as np

from bubblebox_cal.calibration.targets import Board, board_from_dict, load_target
from bubblebox_core.atomic import atomic_write_json
from bubblebox_core.errors import InputError
from bubblebox_core.jsonio import read_versioned_json
from bubblebox_core.progress import progress_bar
from bubblebox_core.session import Session, SessionError, open_session

FORMAT = "bubblebox-detections"
VERSION = 1
STATUSES = ("found", "not_found", "rejected", "unreadable")
FINISHED = ("found", "not_found", "rejected")  # unreadable images are retried on resume


class DetectionError(InputError):
    """Detections cannot be made or read; the message names the session/file and the fix."""


DETECTORS = ("auto", "classic", "sb", "charuco")


# the per-corner ChArUco marker check's limit grows to this fraction of a square's side in the image (px)
MARKER_OFFSET_SQUARE_FRACTION = 0.01


@dataclasses.dataclass(frozen=True)
class DetectorSettings:
    """Acceptance thresholds. `max_blur_px`: largest edge blur (Gaussian sigma, px) accepted.

    `detector`: one of DETECTORS. Checkerboard checks (docs/detections-format.md): `max_residual_sq`: largest
    distance (squares) of a corner from the homography of its neighbours; `min_square_contrast`: smallest
    contrast of every square against its neighbours, as a fraction of the board's black-to-white range (also
    the alternation needed in the squares just outside the grid); `max_turn_deg`: largest in-image turn of a
    view's board axes from the other views' consensus (180 = off).
    """
    min_corners: int = 8
    max_blur_px: float = 3.0
    max_marker_error: float = 0.05  # ChArUco: marker corners vs the board's layout, in squares
    min_gap_px: float = 2.0  # ChArUco: smallest white gap (px) between a corner and the marker edges
    # ChArUco: a corner farther (px) than this, and than 1.5 x the fit's rms residual, from the position its
    # touching markers' corner quads predict (relative to its neighbours' offsets) is dropped
    max_marker_offset_px: float = 0.8
    detector: str = "auto"
    max_residual_sq: float = 0.1
    min_square_contrast: float = 0.25
    max_turn_deg: float = 45.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def check_detector(board: Board, detector: str) -> str:
    """The detector name for `board`, or a DetectionError naming the option and the fix."""
    if detector not in DETECTORS:
        raise DetectionError(f"--detector {detector!r}: unknown; use one of {', '.join(DETECTORS)}")
    if board.kind == "charuco" and detector in ("classic", "sb"):
        raise DetectionError(f"--detector {detector}: is for checkerboards, the target {board.spec} is a ChArUco "
                             "board; use --detector charuco (or auto)")
    if board.kind == "checkerboard" and detector == "charuco":
        raise DetectionError(f"--detector charuco: the target {board.spec} is a checkerboard; use --detector "
                             "auto, classic or sb")
    return detector


# --------------------------------------------------------------------------------------------- one image
def _file_is_truncated(path: Path) -> str | None:
    """A reason string if a PNG/JPEG file is cut short (OpenCV may decode those partially), else None."""
    suffix = path.suffix.lower()
    try:
        size = path.stat().st_size
        if size == 0:
            return "empty file"
        with open(path, "rb") as f:
            f.seek(max(0, size - 12))
            tail = f.read()
    except OSError as e:
        return f"cannot read ({e.strerror})"
    if suffix == ".png" and b"IEND" not in tail:
        return "truncated PNG (no IEND chunk at the end)"
    if suffix in (".jpg", ".jpeg") and not tail.rstrip(b"\x00").endswith(b"\xff\xd9"):
        return "truncated JPEG (no end-of-image marker)"
    return None


def _to_gray8(img: np.ndarray) -> np.ndarray:
    import cv2

    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        img = img.astype(np.float64)
        top = np.percentile(img, 99.9)
        img = np.clip(img * (255.0 / max(top, 1e-9)), 0, 255).astype(np.uint8)
    return img


def image_quality(gray: np.ndarray, pixels: np.ndarray | None = None) -> dict:
    """Quality of a uint8 image over the board region (convex hull of `pixels`) or the whole image.

    sharpness: variance of the Laplacian (grey levels^2); contrast: (p95 - p5) / 255; blur_px: edge blur as
    the Gaussian sigma (px) of a step edge with that contrast and the observed peak gradient; board_area:
    fraction of the image covered by the corners' convex hull.
    """
    import cv2

    h, w = gray.shape
    mask = None
    area = 0.0
    if pixels is not None and len(pixels) >= 3:
        hull = cv2.convexHull(pixels.astype(np.float32))
        area = float(cv2.contourArea(hull)) / (w * h)
        # the board's bounding box (+ 2 px for the filters' support): the filters run there only
        x0, y0 = np.clip(np.floor(hull.reshape(-1, 2).min(axis=0)).astype(int) - 2, 0, None)
        x1, y1 = np.ceil(hull.reshape(-1, 2).max(axis=0)).astype(int) + 3
        x1, y1 = min(int(x1), w), min(int(y1), h)
        if x1 - x0 >= 3 and y1 - y0 >= 3:
            gray = gray[y0:y1, x0:x1]
            mask = np.zeros_like(gray)
            cv2.fillConvexPoly(mask, np.round(hull.reshape(-1, 2) - [x0, y0]).astype(np.int32), 255)
            if mask.sum() == 0:
                mask = None
    g = gray.astype(np.float32)
    lap = cv2.Laplacian(g, cv2.CV_32F)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    grad = np.hypot(gx, gy)
    sel = (mask > 0) if mask is not None else np.ones_like(gray, bool)
    vals = g[sel]
    p5, p95 = np.percentile(vals, (5, 95))
    contrast = float(p95 - p5)
    peak = float(np.percentile(grad[sel], 99.5))
    blur = contrast / (np.sqrt(2 * np.pi) * peak) if peak > 0 else float("inf")
    return {"sharpness": float(lap[sel].var()), "contrast": contrast / 255.0, "blur_px": float(blur),
            "board_area": area, "mean": float(vals.mean()) / 255.0}


class _Detector:
    """Per-process detector (built once per worker)."""

    def __init__(self, board: Board, settings: DetectorSettings):
        import cv2

        self.board = board
        self.settings = settings
        if board.kind == "charuco":
            cb = board.cv2_board()
            cp = cv2.aruco.CharucoParameters()
            cp.tryRefineMarkers = True
            dp = cv2.aruco.DetectorParameters()
            dp.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
            self.cv_board = cb
            self.detector = cv2.aruco.CharucoDetector(cb, cp, dp)
            self.marker_obj = {int(i): np.asarray(c, float).reshape(4, 3)
                               for i, c in zip(np.asarray(cb.getIds()).reshape(-1), cb.getObjPoints())}
            from bubblebox_cal.calibration.board_checks import charuco_solid_squares

            self.solid = charuco_solid_squares(board, np.array([m[:, :2].mean(axis=0)
                                                                for m in self.marker_obj.values()]))

    def detect(self, path: Path) -> dict:
        import cv2

        reason = _file_is_truncated(path)
        if reason:
            return {"status": "unreadable", "reason": reason}
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None or img.size == 0:
            return {"status": "unreadable", "reason": "OpenCV cannot decode the image"}
        gray = _to_gray8(img)
        h, w = gray.shape
        base = {"width": int(w), "height": int(h)}
        extra = {}
        if self.board.kind == "checkerboard":
            ids, px, reason, extra = self._checkerboard(gray)
        else:
            ids, px, reason, extra = self._charuco(gray)
        if px is None:
            q = image_quality(gray)
            hint = reason or "no board found"
            if q["contrast"] < 0.1:
                hint += f"; low contrast ({q['contrast']:.2f}): check exposure and lighting"
            if q["blur_px"] > self.settings.max_blur_px:
                hint += f"; image blurred (edge width {q['blur_px']:.1f} px): check focus and motion"
            return base | extra | {"status": "not_found", "reason": hint, "quality": q}
        q = image_quality(gray, px)
        out = base | extra | {"ids": ids.tolist(), "pixels": px.tolist(), "quality": q}
        s = self.settings
        if reason:
            return out | {"status": "rejected", "reason": reason}
        if len(ids) < s.min_corners:
            return out | {"status": "rejected", "reason_code": "too_few",
                          "reason": f"too few corners ({len(ids)} < {s.min_corners})"}
        if _collinear(self.board, ids):
            return out | {"status": "rejected", "reason_code": "collinear",
                          "reason": "corners on a single board row or column"}
        if q["blur_px"] > s.max_blur_px:
            return out | {"status": "rejected", "reason_code": "blur",
                          "reason": f"blur: edge width {q['blur_px']:.1f} px > {s.max_blur_px:g} px"}
        return out | {"status": "found"}

    # -- checkerboards: candidates from several detectors, each checked (board_checks) before it is used
    def _candidates(self, gray, board: Board):
        """(detector name, corners (N, 2) in OpenCV's order or None) lazily, fastest first."""
        import cv2

        size = (board.inner_x, board.inner_y)
        mode = self.settings.detector
        flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
        h, w = gray.shape
        half = max(h, w) >= 1000  # the detectors' cost grows with the image: a half-size image is 4x cheaper
        if mode in ("auto", "classic"):
            # on the image flattened to its local black-to-white range: glare and uneven light make the classic
            # detector fail (slowly) on the raw image; at half size when the image is large (refined at full)
            flat = flatten_illumination(gray)
            if half:
                small = cv2.resize(flat, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
                ok, c = cv2.findChessboardCorners(small, size, flags=flags)
                yield "classic", (c.reshape(-1, 2).astype(np.float64) * 2 + 0.5 if ok and c is not None else None)
            else:
                ok, c = cv2.findChessboardCorners(flat, size, flags=flags)
                yield "classic", (c.reshape(-1, 2).astype(np.float64) if ok and c is not None else None)
        if mode == "auto":
            if half:
                small = cv2.resize(gray, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
                ok, c = cv2.findChessboardCornersSB(small, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
                # pixel centres: full = 2 * half + 0.5
                yield "sb-half", (c.reshape(-1, 2).astype(np.float64) * 2 + 0.5 if ok and c is not None else None)
        if mode in ("auto", "classic"):  # the raw image last: a failing classic search there can take seconds
            ok, c = cv2.findChessboardCorners(gray, size, flags=flags)
            yield "classic-raw", (c.reshape(-1, 2).astype(np.float64) if ok and c is not None else None)
        if mode in ("auto", "sb"):
            ok, c = cv2.findChessboardCornersSB(gray, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
            yield "sb", (c.reshape(-1, 2).astype(np.float64) if ok and c is not None else None)
        if mode == "sb":  # the exhaustive search is slow: only on request
            ok, c = cv2.findChessboardCornersSB(gray, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE |
                                                cv2.CALIB_CB_EXHAUSTIVE)
            yield "sb-exhaustive", (c.reshape(-1, 2).astype(np.float64) if ok and c is not None else None)

    def _checked_grid(self, gray, board: Board, *, first_only: bool = False, on_first_failure=None):
        """The first candidate that passes every check: (detector, px in id order, None, metrics), or (None,
        the last rejected candidate's px or None, [(detector, code, reason)...], {}). `on_first_failure()`:
        called when the first (fast) candidate failed; True stops the search (the slow detectors are skipped)."""
        from bubblebox_cal.calibration.board_checks import check_checkerboard

        rejected = []
        last = None
        it = self._candidates(gray, board)  # lazy: a candidate's detector runs only when it is drawn
        for i in itertools.count():
            if i == 1 and on_first_failure is not None and on_first_failure():
                break
            name, corners = next(it, (None, None))
            if name is None:
                break
            if corners is None:
                continue
            px = _canonical_checkerboard_order(gray, board, corners)
            px = _refine(gray, board, np.arange(board.n_corners), px, 0.35)
            code, reason, metrics = check_checkerboard(gray, board, px, self.settings)
            if code == "geometry":  # a few corners the detector placed wrongly (glare): re-seed and re-check
                fixed = _repair_corners(gray, board, px, self.settings.max_residual_sq)
                if fixed is not None:
                    code2, reason2, metrics2 = check_checkerboard(gray, board, fixed, self.settings)
                    if code2 is None:
                        return name, fixed, None, metrics2 | {"repaired_corners": int(
                            np.sum(np.linalg.norm(fixed - px, axis=1) > 0.5))}
            if code is None:
                return name, px, None, metrics
            rejected.append((name, code, reason, metrics))
            last = px
            if first_only:
                break
        return None, last, rejected, {}

    def _checkerboard(self, gray):
        b = self.board
        ids = np.arange(b.n_corners)
        probe = {}

        def spec_probe() -> bool:  # the smaller board found and checked: the spec's grid cannot be there
            probe["hint"] = self._spec_hint(gray)
            return probe["hint"] is not None

        name, px, rejected, metrics = self._checked_grid(gray, b, on_first_failure=spec_probe)
        if name is not None:
            return ids, px, None, {"detector": name, "checks": metrics}
        hint = probe["hint"] if "hint" in probe else self._spec_hint(gray)
        if rejected:
            d, code, reason, metrics = rejected[0]
            extra = {"detector": d, "reason_code": code, "checks": metrics,
                     "tried": [f"{n}: {c}" for n, c, _, _ in rejected]}
            if hint:
                return ids, px, f"{reason}; {hint}", extra | {"reason_code": "spec_counts_squares"}
            return ids, px, f"{d}: {reason}", extra
        mode = {"detector": self.settings.detector}
        if hint:
            return None, None, f"no {b.inner_x} x {b.inner_y} checkerboard found; {hint}", \
                mode | {"reason_code": "spec_counts_squares"}
        return None, None, f"no {b.inner_x} x {b.inner_y} checkerboard found", mode

    def _spec_hint(self, gray) -> str | None:
        """When the spec's grid is not there: is the board one corner smaller each way (the spec counts
        squares, not inner corners)? The classic detector only, one try."""
        b = self.board
        if b.inner_x < 3 or b.inner_y < 3:
            return None
        import dataclasses as dc

        smaller = dc.replace(b, squares_x=b.squares_x - 1, squares_y=b.squares_y - 1)
        name, px, _, _ = self._checked_grid(gray, smaller, first_only=True)
        if name is None:
            return None
        fixed = smaller.spec
        return (f"a board with {smaller.inner_x} x {smaller.inner_y} inner corners is in the image: the spec "
                f"{b.spec} gives {b.inner_x} x {b.inner_y} inner corners, which is the count of squares of that "
                f"board; checkerboard specs count inner corners: use --target {fixed}")

    def _charuco(self, gray):
        """(ids, px, reason or None, extra fields: detector, reason_code, checks)."""
        from bubblebox_cal.calibration.board_checks import charuco_marker_prediction_errors, check_charuco

        mode = {"detector": "charuco"}
        corners, ids, mcorners, mids = self.detector.detectBoard(gray)
        nm = 0 if mids is None else len(mids)
        if ids is None or len(ids) == 0:
            if nm >= 4:
                if self._markers_fit_layout(mcorners, mids):
                    return None, None, (f"{nm} markers seen and they fit the board, but no ChArUco corner could "
                                        "be interpolated: the view is too oblique or the squares too small"), mode
                return None, None, (f"{nm} markers seen but no ChArUco corners interpolated: the markers do not "
                                    "fit the spec's layout (rows/columns swapped, wrong dictionary or "
                                    "wrong marker size?)"), mode
            return None, None, "no ChArUco markers found" if nm == 0 else f"only {nm} markers found", mode
        ids = np.asarray(ids).reshape(-1).astype(int)
        px = np.asarray(corners, float).reshape(-1, 2)
        order = np.argsort(ids)
        ids, px = ids[order], px[order]
        # window inside the white margin around the markers, so marker edges do not pull the corners
        margin = (self.board.square_size - self.board.marker_size) / (2 * self.board.square_size)
        px, local = _refine(gray, self.board, ids, px, 0.7 * margin, return_local=True)
        # foreshortened corners whose white gap to the markers is under min_gap_px are biased by the marker
        # edges (no detector separates them): drop them, and mis-detected corners
        keep = (local * margin >= self.settings.min_gap_px) & _consistent_with_neighbours(self.board, ids, px)
        ids, px = ids[keep], px[keep]
        # a corner that slid along the thin white gap between two markers (very oblique views) stays consistent
        # with its neighbours; the quads of its touching markers, found independently of cornerSubPix, predict
        # where it really is: drop (not move) the corners too far from that prediction
        # (the limit grows with the residual of the markers' own fit: on large, blurred squares or through a
        # wide-angle lens the marker corners predict less precisely)
        off, fit_rms = charuco_marker_prediction_errors(self.board, ids, px, self.marker_obj, mcorners, mids)
        # and with the squares' size in the image: the marker detector's quad corners (contour polygons, not
        # sub-pixel refined) are located to a fraction of the marker's size, so on large squares (a board printed
        # at 200 dpi: 236 px squares) they predict to ~1 px even on a perfect image
        side_px = (np.median([np.mean(np.linalg.norm(np.roll(q.reshape(4, 2), -1, 0) - q.reshape(4, 2), axis=1))
                              for q in mcorners]) * self.board.square_size / self.board.marker_size
                   if mids is not None and len(mids) else 0.0)
        limit = max(self.settings.max_marker_offset_px, MARKER_OFFSET_SQUARE_FRACTION * side_px)
        slid = off > np.maximum(limit, 1.5 * fit_rms)  # NaN (no marker) is kept
        ids, px = ids[~slid], px[~slid]
        reason = self._check_layout(ids, px, mcorners, mids)
        if reason:
            return ids, px, reason, mode | {"reason_code": "layout"}
        code, reason, metrics = check_charuco(gray, self.board, ids, px, self.solid, self.settings)
        metrics["marker_dropped"] = int(slid.sum())
        return ids, px, reason, mode | {"checks": metrics} | ({"reason_code": code} if code else {})

    def _markers_fit_layout(self, mcorners, mids) -> bool:
        """True if one homography maps the spec's marker corners onto the detected ones (within 3 % of the
        markers' extent in the image): the layout is right even though no corner was interpolated."""
        import cv2

        mids = np.asarray(mids).reshape(-1)
        known = [(self.marker_obj[int(i)][:, :2], np.asarray(c, float).reshape(4, 2))
                 for i, c in zip(mids, mcorners) if int(i) in self.marker_obj]
        if len(known) < 4:
            return False
        obj = np.concatenate([k[0] for k in known])
        img = np.concatenate([k[1] for k in known])
        H, _ = cv2.findHomography(obj, img, 0)
        if H is None:
            return False
        pred = cv2.perspectiveTransform(obj.reshape(-1, 1, 2), H).reshape(-1, 2)
        extent = np.linalg.norm(img.max(axis=0) - img.min(axis=0))
        return bool(np.median(np.linalg.norm(pred - img, axis=1)) < 0.03 * extent)

    def _check_layout(self, ids, px, mcorners, mids) -> str | None:
        """Predict each marker's corners from the nearest ChArUco corners (local homography, robust to lens
        distortion) and compare with the detected marker corners: a wrong spec shows as a misfit."""
        import cv2

        if mids is None or len(ids) < 6:
            return None
        obj = self.board.corner_points()[ids, :2]
        mids = np.asarray(mids).reshape(-1)
        errs = []
        unknown = 0
        for i, c in zip(mids, mcorners):
            om = self.marker_obj.get(int(i))
            if om is None:
                unknown += 1
                continue
            centre = om[:, :2].mean(axis=0)
            near = np.argsort(np.linalg.norm(obj - centre, axis=1))[:8]
            if np.linalg.norm(obj[near[3]] - centre) > 1.6 * self.board.square_size:
                continue  # too few corners around this marker for a local fit
            H, _ = cv2.findHomography(obj[near], px[near], 0)
            if H is None:
                continue
            pred = cv2.perspectiveTransform(om[:, :2].reshape(-1, 1, 2), H).reshape(-1, 2)
            step = cv2.perspectiveTransform((om[:, :2] + [self.board.square_size, 0]).reshape(-1, 1, 2),
                                            H).reshape(-1, 2)
            sq_px = np.linalg.norm(step - pred, axis=1)
            errs.append(np.linalg.norm(pred - np.asarray(c, float).reshape(4, 2), axis=1) / sq_px)
        if unknown and not errs:
            return "markers seen whose ids are not on this board (wrong dictionary or board?)"
        if not errs:
            return None
        err = float(np.median(np.concatenate(errs)))
        if err > self.settings.max_marker_error:
            return (f"marker corners are {err:.2f} squares off the spec's layout: wrong marker size "
                    f"(spec {self.board.marker_size * 1000:g} mm on {self.board.square_size * 1000:g} mm "
                    "squares), rows/columns swapped or a different board")
        return None


def _repair_corners(gray, board: Board, px: np.ndarray, max_residual_sq: float, max_share: float = 0.1):
    """Corners off the homography of their neighbours, when they are at most `max_share` of the grid: each
    moved to its neighbours' prediction and refined there (cornerSubPix), one at a time from the worst.
    None when there are more (the grid itself is wrong)."""
    from bubblebox_cal.calibration.board_checks import geometry_residuals

    res, pred = geometry_residuals(board, px, predictions=True)
    bad = np.flatnonzero(res > max_residual_sq)
    if bad.size == 0 or bad.size > max_share * len(px):
        return None
    out = px.copy()
    for _ in range(2):
        res, pred = geometry_residuals(board, out, predictions=True)
        bad = np.flatnonzero(res > max_residual_sq)
        if bad.size == 0:
            break
        out[bad] = pred[bad]
        out = _refine(gray, board, np.arange(board.n_corners), out, 0.35)
    return out


def flatten_illumination(gray: np.ndarray) -> np.ndarray:
    """uint8 image stretched to its local black-to-white range (local min and max over windows of 1/10 of the
    image's shorter side, at quarter size, smoothed): removes glare, uneven light and vignetting for the
    detectors; corners are refined on the original image."""
    import cv2

    h, w = gray.shape
    f = 4 if min(h, w) >= 200 else 1
    small = cv2.resize(gray, (max(1, w // f), max(1, h // f)), interpolation=cv2.INTER_AREA) if f > 1 else gray
    k = max(5, min(h, w) // (10 * f))
    ker = cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))
    lo = cv2.blur(cv2.erode(small, ker), (k, k))
    span = cv2.max(cv2.subtract(cv2.blur(cv2.dilate(small, ker), (k, k)), lo), 16)
    if f > 1:
        lo = cv2.resize(lo, (w, h), interpolation=cv2.INTER_LINEAR)
        span = cv2.resize(span, (w, h), interpolation=cv2.INTER_LINEAR)
    return cv2.divide(cv2.subtract(gray, lo), span, scale=255.0)  # uint8 arithmetic, saturating


def _refine(gray, board: Board, ids, px, frac: float, return_local: bool = False):
    """cornerSubPix with a per-corner half-window of `frac` of the local square size in pixels (shorter of
    the two foreshortened square sides, from the board-to-image homography), 2..12 px. Corners whose
    window would be under 2 px use 2 px."""
    import cv2

    if len(ids) < 4:
        return (px, np.full(len(ids), np.inf)) if return_local else px
    obj = board.corner_points()[ids, :2]
    H, _ = cv2.findHomography(obj, px, 0)
    if H is None:
        return (px, np.full(len(ids), np.inf)) if return_local else px
    s = board.square_size
    sx = cv2.perspectiveTransform((obj + [s, 0]).reshape(-1, 1, 2), H).reshape(-1, 2)
    sy = cv2.perspectiveTransform((obj + [0, s]).reshape(-1, 1, 2), H).reshape(-1, 2)
    here = cv2.perspectiveTransform(obj.reshape(-1, 1, 2), H).reshape(-1, 2)
    local = np.minimum(np.linalg.norm(sx - here, axis=1), np.linalg.norm(sy - here, axis=1))
    win = np.clip(np.floor(frac * local), 2, 12).astype(int)
    out = px.copy()
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
    for w in np.unique(win[win >= 2]):  # a handful of distinct window sizes
        sel = np.flatnonzero(win == w)
        r = cv2.cornerSubPix(gray, px[sel].astype(np.float32).reshape(-1, 1, 2), (int(w), int(w)), (-1, -1), crit)
        r = r.reshape(-1, 2).astype(np.float64)
        ok = np.linalg.norm(r - px[sel], axis=1) < w  # a corner that ran out of its window keeps its first estimate
        out[sel[ok]] = r[ok]
    return (out, local) if return_local else out


def _consistent_with_neighbours(board: Board, ids, px, tol_px: float = 0.5):
    """Keep-mask: a corner is dropped when a robust (RANSAC) homography of its neighbours within 2.5 squares
    (board frame) puts it more than max(tol_px, 5 % of a square) away. Lens distortion is smooth over such a
    patch; a mis-interpolated or mis-refined corner is not. Corners with fewer than 5 neighbours are kept."""
    import cv2

    keep = np.ones(len(ids), bool)
    if len(ids) < 6:
        return keep
    obj = board.corner_points()[ids, :2]
    s = board.square_size
    d2 = ((obj[:, None, :] - obj[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    for i in range(len(ids)):
        nb = np.flatnonzero(d2[i] <= (2.5 * s) ** 2)
        if nb.size < 5:
            continue
        # local pixels per metre from the neighbours, for the RANSAC threshold
        ppm = np.median(np.linalg.norm(px[nb] - px[i], axis=1) / np.sqrt(d2[i, nb]))
        tol = max(tol_px, 0.05 * s * ppm)
        H, _ = cv2.findHomography(obj[nb], px[nb], cv2.RANSAC, tol)
        if H is None:
            continue
        q = cv2.perspectiveTransform(obj[i].reshape(1, 1, 2), H).reshape(2)
        if np.linalg.norm(q - px[i]) > tol:
            keep[i] = False
    return keep


def _collinear(board: Board, ids: np.ndarray) -> bool:
    r, c = np.divmod(np.asarray(ids), board.inner_x)
    return len(np.unique(r)) < 2 or len(np.unique(c)) < 2


def _canonical_checkerboard_order(gray, board: Board, px: np.ndarray) -> np.ndarray:
    """Reverse the corner order if OpenCV started at the wrong end (square (0,0) must be black).

    Boards with an odd number of squares both ways look the same after a half turn; their order is kept.
    """
    if board.squares_x % 2 == 1 and board.squares_y % 2 == 1:
        return px
    g = px.reshape(board.inner_y, board.inner_x, 2)
    # outer square diagonal beyond corner 0: corner0 - half a step along both grid directions
    p = g[0, 0] - 0.5 * (g[0, 1] - g[0, 0]) - 0.5 * (g[1, 0] - g[0, 0])
    q = g[0, 0] + 0.5 * (g[0, 1] - g[0, 0]) + 0.5 * (g[1, 0] - g[0, 0])  # square (1,1): also black
    h, w = gray.shape

    def sample(pt):
        x, y = int(round(pt[0])), int(round(pt[1]))
        if 0 <= x < w and 0 <= y < h:
            return float(gray[y, x])
        return None

    a, c = sample(p), sample(q)
    ref = c if a is None else a
    if ref is None:
        return px
    other = sample(g[0, 0] + 0.5 * (g[0, 1] - g[0, 0]) - 0.5 * (g[1, 0] - g[0, 0]))  # square (1,0): white
    if other is None:
        other = 255.0 - ref
    if ref > other:  # corner 0's diagonal square is the white one: OpenCV started at the far end
        return px[::-1].copy()
    return px


# ------------------------------------------------------------------------------------------- worker pool
_WORKER: _Detector | None = None


def _init_worker(board_dict: dict, settings: dict):
    import cv2

    global _WORKER
    cv2.setNumThreads(1)

    _WORKER = _Detector(board_from_dict(board_dict), DetectorSettings(**settings))


def _work(task):
    camera, frame, path = task
    try:
        res = _WORKER.detect(Path(path))
    except Exception as e:  # noqa: BLE001 - one bad image must never stop a session
        res = {"status": "unreadable", "reason": f"{type(e).__name__}: {e}"}
    return camera, frame, res


def _run_pool(tasks, n_workers, board, settings, record):
    """Detect in worker processes (forkserver: safe with the threads of tqdm/pytest). If the workers cannot
    start (e.g. the main script cannot be re-imported), the remaining images run in this process, said on
    stderr."""
    import multiprocessing as mp
    import sys
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    done = set()
    main_file = getattr(sys.modules.get("__main__"), "__file__", None)
    # forkserver re-imports the main script in the workers; a script from stdin or `-c` has no file: fork
    method = "forkserver" if main_file is None or os.path.exists(main_file) else "fork"
    try:
        with ProcessPoolExecutor(n_workers, mp_context=mp.get_context(method), initializer=_init_worker,
                                 initargs=(board.to_dict(), settings.to_dict())) as ex:
            futures = [ex.submit(_work_batch, tasks[i:i + 4]) for i in range(0, len(tasks), 4)]
            try:
                for fut in as_completed(futures):
                    for c, f, res in fut.result():
                        record(c, f, res)
                        done.add((c, f))
            except DetectionError:  # a refusal (wrong spec): do not wait for the remaining images
                for fut in futures:
                    fut.cancel()
                raise
    except (BrokenProcessPool, OSError) as e:
        print(f"detection: worker processes failed ({type(e).__name__}: {e}); continuing in this process",
              file=sys.stderr)
        _init_worker(board.to_dict(), settings.to_dict())
        for t in tasks:
            if (t[0], t[1]) not in done:
                record(*_work(t))


def _work_batch(batch):
    return [_work(t) for t in batch]


# ------------------------------------------------------------------------------------------- Detections
class Detections:
    """The detections of one board over one session: per camera, per frame, one result dict."""

    def __init__(self, board: Board, session_root: str, cameras: dict, settings: DetectorSettings,
                 path: Path | None = None, meta: dict | None = None):
        self.board = board
        self.session_root = session_root
        self.cameras = cameras  # name -> {"width", "height", "images": {frame(int): result}}
        self.settings = settings
        self.path = path
        self.meta = meta or {}
        self.missing: list[str] = []  # the session's files that were written but are not on disk

    # -- access
    @property
    def camera_names(self) -> list[str]:
        return list(self.cameras)

    def image_size(self, camera: str) -> tuple[int, int]:
        c = self._cam(camera)
        return int(c["width"]), int(c["height"])

    def results(self, camera: str) -> dict[int, dict]:
        return dict(self._cam(camera)["images"])

    def observations(self, camera: str) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """{frame: (corner ids (N,) int, pixels (N,2) float64)} for the images with status `found`."""
        out = {}
        for k, r in sorted(self._cam(camera)["images"].items()):
            if r.get("status") == "found":
                out[int(k)] = (np.asarray(r["ids"], int), np.asarray(r["pixels"], float).reshape(-1, 2))
        return out

    def counts(self, camera: str | None = None) -> dict:
        cams = [camera] if camera else self.camera_names
        out = {}
        for c in cams:
            n = {s: 0 for s in STATUSES}
            for r in self._cam(c)["images"].values():
                n[r.get("status", "unreadable")] += 1
            out[c] = n
        return out if camera is None else out[camera]

    def problems(self, camera: str) -> list[tuple[int, str, str]]:
        """(frame, status, reason) of every image that is not `found`."""
        return [(k, r["status"], r.get("reason", "")) for k, r in sorted(self._cam(camera)["images"].items())
                if r.get("status") != "found"]

    def unusable_images(self, camera: str | None = None) -> list[dict]:
        """Images that could not be used at all (unreadable, truncated, or another size than the session's
        camera), each {camera, frame, file, status, reason}; a not-found board is not listed here."""
        out = []
        for c in ([camera] if camera else self.camera_names):
            for k, r in sorted(self._cam(c)["images"].items()):
                if r.get("status") == "unreadable" or r.get("wrong_size"):
                    out.append({"camera": c, "frame": int(k), "file": r.get("file"), "status": r.get("status"),
                                "reason": r.get("reason", "")})
        return out

    def _cam(self, camera: str) -> dict:
        if camera not in self.cameras:
            raise DetectionError(f"{self.path or self.session_root}: no camera {camera!r}; "
                                 f"cameras are {self.camera_names}")
        return self.cameras[camera]

    # -- files
    def to_dict(self) -> dict:
        cams = {}
        for name, c in self.cameras.items():
            cams[name] = {"width": c["width"], "height": c["height"],
                          "images": {str(k): v for k, v in sorted(c["images"].items())}}
        return {"format": FORMAT, "version": VERSION, "session": self.session_root, "target": self.board.spec,
                "board": self.board.to_dict(), "settings": self.settings.to_dict(),
                "updated_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "meta": self.meta,
                "cameras": cams}

    def save(self, path: str | os.PathLike | None = None) -> Path:
        path = Path(path or self.path)
        atomic_write_json(path, self.to_dict(), indent=1)
        self.path = path
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Detections":
        path = Path(path)
        if not path.exists():
            raise DetectionError(f"{path}: detections file not found; run `bubblebox-cal detect` first")
        d = read_versioned_json(path, FORMAT, VERSION, error=DetectionError, what="detections file")
        try:
            board = board_from_dict(d.get("board"), source=f"{path}: board")
        except ValueError as e:
            raise DetectionError(str(e)) from None
        if not isinstance(d.get("cameras"), dict):
            raise DetectionError(f"{path}: field 'cameras' must be an object {{camera: {{width, height, images}}}}")
        cams = {name: _camera_detections(c, f"{path}: cameras.{name}", board) for name, c in d["cameras"].items()}
        raw = d.get("settings", {})
        if not isinstance(raw, dict):
            raise DetectionError(f"{path}: field 'settings' must be an object")
        settings = {}
        for k, default in DetectorSettings().to_dict().items():
            v = raw.get(k, default)
            if isinstance(default, str):
                if v not in DETECTORS:
                    raise DetectionError(f"{path}: settings.{k} must be one of {DETECTORS}, got {v!r}")
                settings[k] = v
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or \
                    (isinstance(default, int) and v != int(v)):
                raise DetectionError(f"{path}: settings.{k} must be a number like {default!r}, got {v!r}")
            settings[k] = type(default)(v)
        meta = d.get("meta", {})
        return cls(board, str(d.get("session", "")), cams, DetectorSettings(**settings), path=path,
                   meta=meta if isinstance(meta, dict) else {})


def _positive_int(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, int) and v > 0


def _camera_detections(c, where: str, board) -> dict:
    """One camera's entry of a detections file, checked: sizes, and for each found image its corners."""
    if not isinstance(c, dict) or not _positive_int(c.get("width")) or not _positive_int(c.get("height")):
        raise DetectionError(f"{where}: must have positive integer 'width' and 'height' (pixels) and 'images'")
    images = c.get("images")
    if not isinstance(images, dict):
        raise DetectionError(f"{where}.images must be an object {{frame: result}}")
    n_corners = len(board.corner_points())
    out = {}
    for k, r in images.items():
        at = f"{where}.images.{k}"
        try:
            frame = int(k)
        except ValueError:
            raise DetectionError(f"{at}: the frame key must be an integer") from None
        if not isinstance(r, dict) or r.get("status") not in STATUSES:
            raise DetectionError(f"{at}: must be an object with 'status' one of {STATUSES}")
        if r["status"] in ("found", "rejected") and ("ids" in r or r["status"] == "found"):
            try:
                ids = np.asarray(r.get("ids"), dtype=float).reshape(-1)
                px = np.asarray(r.get("pixels"), dtype=float)
            except (TypeError, ValueError, OverflowError):
                raise DetectionError(f"{at}: 'ids' must be corner ids and 'pixels' [[u, v], ...]") from None
            if px.size == 0:
                px = px.reshape(0, 2)
            if (px.ndim != 2 or px.shape[1] != 2 or len(px) != ids.size or not np.all(np.isfinite(px))
                    or not np.all(np.isfinite(ids)) or np.any(ids != np.round(ids)) or
                    (ids.size and (ids.min() < 0 or ids.max() >= n_corners)) or len(np.unique(ids)) != ids.size):
                raise DetectionError(f"{at}: 'ids' and 'pixels' must be one finite [u, v] per distinct corner id "
                                     f"0..{n_corners - 1}; the file is damaged: run `bubblebox-cal detect "
                                     "--no-resume`")
        out[frame] = r
    return {"width": c["width"], "height": c["height"], "images": out}


def _as_session(session) -> Session:
    if isinstance(session, Session):
        return session
    try:
        return open_session(session)
    except SessionError as e:
        raise DetectionError(str(e)) from None


def default_detections_path(session: Session) -> Path:
    return Path(session.root) / "detections.json"


def detect_session(session, board, *, out: str | os.PathLike | None = None, workers: int | None = None,
                   resume: bool = True, progress: bool = True, cameras: list[str] | None = None,
                   settings: DetectorSettings | None = None, save_interval_s: float = 2.0,
                   detector: str | None = None, report=None, allow_turned: bool = False) -> Detections:
    """Detect `board` in every image of `session` (a Session, a session folder, one or two image folders).

    Writes the detections file `out` (default SESSION/detections.json) atomically every `save_interval_s`
    and at the end. With `resume`, images already finished in an existing file (same board, same settings)
    are not redone; unreadable images are retried (and checkerboard results of the earlier, unchecked
    detector, which carry no `detector` field). `workers`: processes (default: the available cores).
    `detector`: one of DETECTORS (overrides `settings.detector`). `report`: a callable given one line per
    image that is not used (rejected, not found, unreadable) with its reason, at the end (e.g. print to stderr).
    `allow_turned`: keep views turned from the others' orientation (`settings.max_turn_deg` = 180, the check
    off; `--allow-turned-boards`). That check is a session-level pass: changing it re-runs only that pass on
    a resumed file, no image is detected again.

    A checkerboard spec that counts squares instead of inner corners is refused (DetectionError) as soon as
    the first images show the smaller board and none shows the spec's.
    """
    board = load_target(board)
    settings = settings or DetectorSettings()
    if detector:
        settings = dataclasses.replace(settings, detector=detector)
    if allow_turned:
        settings = dataclasses.replace(settings, max_turn_deg=180.0)
    check_detector(board, settings.detector)
    sess = _as_session(session)
    cams = list(cameras) if cameras else sess.cameras
    for c in cams:
        if c not in sess.cameras:
            raise DetectionError(f"{sess.root}: no camera {c!r}; cameras are {sess.cameras}")
    total = sum(len(sess.frames(c)) for c in cams)
    if total == 0:
        raise DetectionError(f"{sess.root}: the session has no frames (cameras {cams}); nothing to detect")
    recorded = (sess.manifest.get("meta") or {}).get("target")
    if isinstance(recorded, str):
        try:
            rec_board = load_target(recorded)
        except Exception:  # noqa: BLE001 - a free-form meta string that is not a spec is not an error
            rec_board = None
        if rec_board is not None and rec_board != board:
            raise DetectionError(f"{sess.root}/session.json: the session was recorded with target "
                                 f"{rec_board.spec} but detection was asked for {board.spec}; "
                                 f"use --target {rec_board.spec} (or fix the session's meta.target)")
    out = Path(out) if out else default_detections_path(sess)
    det = None
    if resume and out.exists():
        try:
            det = Detections.load(out)
        except DetectionError:
            det = None
        # max_turn_deg is the session-level orientation pass, not a per-image setting: it is redone below
        if det is not None and (det.board != board or
                                dataclasses.replace(det.settings, max_turn_deg=settings.max_turn_deg) != settings):
            raise DetectionError(f"{out}: made with target {det.board.spec} and settings "
                                 f"{det.settings.to_dict()}, not {board.spec} / {settings.to_dict()}; "
                                 "give another --out, or --no-resume to start over")
    if det is None:
        det = Detections(board, str(sess.root), {}, settings, path=out)
    det.settings = settings
    tasks = []
    for c in cams:
        info = sess.camera_info(c)
        cam = det.cameras.setdefault(c, {"width": info.width, "height": info.height, "images": {}})
        cam["width"], cam["height"] = info.width, info.height
        for rec in sess.frames(c):
            done = cam["images"].get(rec.frame)
            # ChArUco results without `checks` (before check_charuco, or made by another tool and given with
            # --detections) are kept: corners a user feeds in are not thrown away (--no-resume checks them).
            # Ours with `checks` but no `checks.marker_dropped` predate the per-corner marker check: redone.
            if done is not None and done.get("status") in FINISHED and done.get("file") == rec.path.name and \
                    (board.kind != "checkerboard" or "detector" in done or done.get("wrong_size")) and \
                    (board.kind == "checkerboard" or not isinstance(done.get("checks"), dict)
                     or "marker_dropped" in done["checks"]):
                continue
            tasks.append((c, rec.frame, str(rec.path)))
    n_workers = workers or len(os.sched_getaffinity(0))
    n_workers = max(1, min(n_workers, len(tasks) or 1))
    bar = None
    if progress:
        bar = progress_bar(len(tasks), f"detect {board.spec}", "img", leave=False)
    last = time.monotonic()
    file_of = {(c, f): Path(p).name for c, f, p in tasks}
    tally = {"found": 0, "spec": 0, "hint": ""}

    def record(c, f, res):
        nonlocal last
        res = {"file": file_of[(c, f)], **res}
        want = (det.cameras[c]["width"], det.cameras[c]["height"])
        if res.get("width") and (res["width"], res["height"]) != want:
            # a stray image from another camera or a resized copy: its corners would calibrate the wrong lens
            res = {k: v for k, v in res.items() if k not in ("ids", "pixels")}
            res.update(status="rejected", wrong_size=True, reason=f"image is {res['width']}x{res['height']} but the session's "
                                                 f"{c} is {want[0]}x{want[1]}; remove or replace the image")
        det.cameras[c]["images"][int(f)] = res
        if bar is not None:
            bar.update(1)
        tally["found"] += res.get("status") == "found"
        if res.get("reason_code") == "spec_counts_squares":
            tally["spec"] += 1
            tally["hint"] = res.get("reason", "")
        if tally["spec"] >= 3 and tally["found"] == 0:
            det.save(out)
            hint = tally["hint"].split("; ", 1)[-1]
            raise DetectionError(f"{sess.root}: --target {board.spec}: the first {tally['spec']} images show a "
                                 f"{board.inner_x - 1} x {board.inner_y - 1} inner-corner board and none a "
                                 f"{board.inner_x} x {board.inner_y} one: {hint}")
        if time.monotonic() - last > save_interval_s:
            det.save(out)
            last = time.monotonic()

    try:
        if n_workers == 1 or len(tasks) < 4:
            _init_worker(board.to_dict(), settings.to_dict())
            for t in tasks:
                record(*_work(t))
        elif tasks:
            _run_pool(tasks, n_workers, board, settings, record)
    finally:
        if bar is not None:
            bar.close()
        det.save(out)
    if board.kind == "checkerboard":
        _orientation_pass(det, settings)
        det.save(out)
    det.missing = list(sess.missing)
    if report is not None:
        for line in problem_lines(det, cams):
            report(line)
    return det


def _orientation_pass(det: "Detections", settings: DetectorSettings) -> None:
    """Reject the views whose board axes are turned from the consensus of the camera's other views
    (board_checks.turned_views; a 90° turn is the signature of a grid made of border rows), and give back
    views an earlier pass rejected when the consensus no longer says so."""
    from bubblebox_cal.calibration.board_checks import board_axis_angles, turned_views

    b = det.board
    if b.inner_x == b.inner_y:
        return  # a square grid turned 90° is the same grid
    for c in det.camera_names:
        imgs = det.cameras[c]["images"]
        cand = {k: r for k, r in imgs.items() if r.get("status") == "found" or r.get("reason_code") == "turned"}
        angles = {k: board_axis_angles(b, np.asarray(r["pixels"], float)) for k, r in cand.items()
                  if len(r.get("pixels", ())) == b.n_corners}
        turned = turned_views(angles, settings.max_turn_deg)
        for k, r in cand.items():
            if k in turned:
                r.update(status="rejected", reason_code="turned",
                         reason=f"the board's axes are turned {turned[k]:.0f}° from the other {len(angles) - 1} views' "
                                f"(> {settings.max_turn_deg:g}°): a grid built from the border rows of a board held "
                                "like the others; if the board really was turned, give --allow-turned-boards")
            elif r.get("reason_code") == "turned":
                r.update(status="found")
                r.pop("reason_code", None)
                r.pop("reason", None)


def problem_lines(det: "Detections", cameras=None, skip_unusable: bool = False) -> list[str]:
    """One line per image that is not used: `CAMERA frame N (FILE): STATUS: REASON`; `skip_unusable` leaves
    out the images `Detections.unusable_images` lists (unreadable, wrong size)."""
    out = []
    for c in cameras or det.camera_names:
        for k, status, reason in det.problems(c):
            r = det.cameras[c]["images"][k]
            if skip_unusable and (status == "unreadable" or r.get("wrong_size")):
                continue
            f = r.get("file", "")
            out.append(f"{c} frame {k} ({f}): {status.replace('_', ' ')}: {reason}")
    return out


def corners_vnl_text(det: "Detections", cameras=None) -> str:
    """mrcal's corners.vnl (`mrcal-calibrate-cameras --corners-cache`): `filename x y level`, every image's
    inner corners in mrcal's order (row-major over the board, x fastest: our corner ids), `- - -` for a corner
    not seen, one `filename - - -` row for an image without a usable board. Level 0 (full resolution, weight
    1). File names are `CAMERA/FILE`, relative to the session folder, so that mrcal's per-camera globs
    ('cam0/*.png' 'cam1/*.png') match them."""
    n = det.board.inner_x * det.board.inner_y
    lines = ["## corners of the board " + det.board.spec + f" ({det.board.inner_x} x {det.board.inner_y} inner "
             "corners), written by bubblebox-cal detect", "# filename x y level"]
    for cam in cameras or det.camera_names:
        for frame, r in sorted(det.results(cam).items(), key=lambda kv: int(kv[0])):
            name = f"{cam}/{r.get('file', f'{int(frame):06d}.png')}"
            if r.get("status") != "found":
                lines.append(f"{name} - - -")
                continue
            xy = np.full((n, 2), np.nan)
            xy[np.asarray(r["ids"], int)] = np.asarray(r["pixels"], float).reshape(-1, 2)
            lines += [f"{name} - - -" if np.isnan(x) else f"{name} {x!r} {y!r} 0" for x, y in xy.tolist()]
    return "\n".join(lines) + "\n"
