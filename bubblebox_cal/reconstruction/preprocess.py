"""The pipeline's preprocessing stage (paper §3.1, §3.2): per camera a region of interest from motion and an
optional hybrid deblurring (PSF estimated blind once, then non-blind deconvolution of every frame).

    pre = Preprocessor.fit({cam: first_frames[cam] for cam in cams}, roi="auto", deblur="auto")
    img, roi = pre.apply(cam, img)       # same size as img: outside the ROI = back-light; roi = (x, y, w, h)

`apply` keeps full-image pixel coordinates (the camera models need them): pixels outside the ROI are set to the
frame's back-light level so the detector ignores them. A detection whose bounding box reaches the ROI border may
have been cut: `Preprocessor.touches_roi_border(cam, bbox)` says so, so the pipeline can flag it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from bubblebox_cal.reconstruction import deblur as _deblur
from bubblebox_cal.reconstruction import roi as _roi
from bubblebox_core.atomic import atomic_write_bytes
from bubblebox_core.errors import InputError


class Preprocessor:
    """Per-camera ROI and deblurring, fitted once on the first frames of a sequence."""

    def __init__(self, rois: dict, deblurrers: dict, *, heat: dict | None = None, previews: dict | None = None,
                 sizes: dict | None = None, notes: dict | None = None, settings: dict | None = None):
        self.rois = dict(rois)                 # cam -> (x, y, w, h) or None (whole image)
        self.deblurrers = dict(deblurrers)     # cam -> Deblurrer (only cameras that get deblurred)
        self.heat = dict(heat or {})
        self.previews = dict(previews or {})     # cam -> first fit frame (for the heat-map picture)
        self.sizes = dict(sizes or {})         # cam -> (W, H)
        self.notes = {c: list(v) for c, v in (notes or {}).items()}
        self.settings = dict(settings or {})

    @classmethod
    def fit(cls, frames_by_camera: dict, *, roi="auto", deblur=False, roi_method: str = "background",
            margin_px: int = 16, min_fraction: float = 0.02, psf_size: int = 15, psf_kind: str = "auto",
            deconvolution: str = "wiener", nsr: float = 1e-2, psf_frames: int = 3) -> "Preprocessor":
        """Fit on `frames_by_camera` {cam: [2D uint8 frames]} (the first ~20-40 frames, or every k-th).

        roi: "auto" (motion heat map -> rectangle; whole image, noted, when nothing moves), None (whole
        image) or {cam: (x, y, w, h)} (given). deblur: False, True (always deconvolve with the blind PSF) or
        "auto" (only where the blind PSF shows significant blur). The PSF is estimated on the bubbles inside
        the ROI of the first `psf_frames` frames (static structure is not motion blurred), or of all frames
        when those hold no bubble. No bubble at all: DeblurError for deblur=True, a note for "auto"."""
        if deblur not in (False, True, "auto"):
            raise InputError(f"deblur={deblur!r}: use False, True or 'auto'")
        if not (roi in ("auto", None) or isinstance(roi, dict)):
            raise InputError(f"roi={roi!r}: use 'auto', None or {{camera: (x, y, w, h)}}")
        rois, debl, heat, bgs, sizes, notes = {}, {}, {}, {}, {}, {}
        for cam, frames in frames_by_camera.items():
            frames = [np.asarray(f) for f in frames]
            if not frames:
                raise InputError(f"Preprocessor.fit: no frames for camera {cam}")
            H, W = frames[0].shape[:2]
            sizes[cam] = (W, H)
            notes[cam] = []
            bgs[cam] = frames[0]
            r = None
            if roi == "auto":
                if len(frames) < 3:
                    raise InputError(f"Preprocessor.fit: camera {cam} has {len(frames)} frames; an automatic "
                                     "ROI needs at least 3 (give more frames or roi=None)")
                heat[cam] = _roi.motion_heat_map(frames, method=roi_method)
                r = _roi.roi_from_heat_map(heat[cam], margin_px=margin_px, min_fraction=min_fraction)
                if r is None:
                    notes[cam].append("no motion found in the fit frames: ROI = whole image")
            elif isinstance(roi, dict):
                if cam not in roi:
                    raise InputError(f"Preprocessor.fit: roi dict has no entry for camera {cam} (has {list(roi)})")
                r = tuple(int(v) for v in roi[cam])
                x, y, w, h = r
                if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > W or y + h > H:
                    raise InputError(f"ROI {r} of camera {cam} is not inside its {W}x{H} image")
            rois[cam] = r
            if deblur:
                mask = None if r is None else _roi.roi_mask((H, W), r)
                kw = dict(size=psf_size, kind=psf_kind, method=deconvolution, nsr=nsr, mask=mask)
                try:
                    try:
                        d = _deblur.Deblurrer.fit(frames[:psf_frames], **kw)
                    except _deblur.DeblurError:   # the plume may start later: the first frames with bubbles
                        d = _deblur.Deblurrer.fit(frames, **kw)
                except _deblur.DeblurError as e:
                    if deblur is True:
                        raise _deblur.DeblurError(f"camera {cam}: deblur=True but {e}") from None
                    notes[cam].append(f"no deblurring: {e}")
                    continue
                if deblur == "auto" and not d.active:
                    notes[cam].append("no significant blur found: frames not deconvolved")
                    debl[cam] = d   # kept for the summary, not applied
                    continue
                debl[cam] = d
        settings = {"roi": roi if isinstance(roi, (str, type(None))) else "given", "roi_method": roi_method,
                    "margin_px": margin_px, "deblur": deblur, "deconvolution": deconvolution, "nsr": nsr,
                    "psf_size": psf_size}
        return cls(rois, debl, heat=heat, previews=bgs, sizes=sizes, notes=notes, settings=settings)

    def roi(self, cam) -> tuple:
        """The camera's ROI (x, y, w, h); the whole image when it has none."""
        r = self.rois.get(cam)
        if r is None:
            W, H = self.sizes[cam]
            return (0, 0, W, H)
        return r

    def deblurs(self, cam) -> bool:
        d = self.deblurrers.get(cam)
        return d is not None and (d.active or self.settings.get("deblur") is True)

    def apply(self, cam, img: np.ndarray):
        """(preprocessed image, roi): deconvolved (where enabled) and back-light outside the ROI; same size and
        dtype as `img`, full-image pixel coordinates."""
        if cam not in self.sizes:
            raise KeyError(f"Preprocessor was not fitted for camera {cam} (has {list(self.sizes)})")
        img = np.asarray(img)
        W, H = self.sizes[cam]
        if img.shape[:2] != (H, W):
            raise InputError(f"camera {cam}: frame is {img.shape[1]}x{img.shape[0]}, fitted on {W}x{H}")
        x, y, w, h = r = self.roi(cam)
        full = (w, h) == (W, H)
        out = img if full else np.empty_like(img)
        if self.deblurs(cam):
            p = self.deblurrers[cam].psf.shape[0]
            x0, y0, x1, y1 = max(x - p, 0), max(y - p, 0), min(x + w + p, W), min(y + h + p, H)
            sub = self.deblurrers[cam].apply(img[y0:y1, x0:x1])
            if full:
                out = sub
            else:
                out[y:y + h, x:x + w] = sub[y - y0:y - y0 + h, x - x0:x - x0 + w]
        elif not full:
            out[y:y + h, x:x + w] = img[y:y + h, x:x + w]
        if not full:
            bg = float(np.median(img[::4, ::4]))
            fill = np.asarray(np.rint(bg) if img.dtype.kind in "ui" else bg).astype(img.dtype)
            out[:y], out[y + h:] = fill, fill
            out[y:y + h, :x], out[y:y + h, x + w:] = fill, fill
        return out, r

    def touches_roi_border(self, cam, bbox, *, tol_px: int = 1) -> bool:
        """True when `bbox` (x, y, w, h) of a detection reaches the camera's ROI border (possibly cut)."""
        return _roi.touches_roi_border(bbox, self.roi(cam), tol_px=tol_px)

    def to_json(self) -> dict:
        """ROIs, PSF summaries and notes per camera, for summary.json (and `from_json`)."""
        cams = {}
        for cam in self.sizes:
            d = self.deblurrers.get(cam)
            cams[cam] = {"roi_xywh": list(self.roi(cam)), "roi_auto": self.rois.get(cam) is not None
                         and self.settings.get("roi") == "auto",
                         "image_wh": list(self.sizes[cam]), "deblurred": self.deblurs(cam),
                         "psf": None if d is None else d.psf_fit.summary(),
                         "deconvolution": None if d is None else {"method": d.method, "nsr": d.nsr,
                                                                  "iterations": d.iterations},
                         "notes": self.notes.get(cam, [])}
        return {"format": "bubblebox-preprocessing", "version": 1, "settings": self.settings, "cameras": cams}

    @classmethod
    def from_json(cls, doc: dict) -> "Preprocessor":
        """A Preprocessor from `to_json()`: the same ROIs and PSFs (fit on deck, apply on the box)."""
        if doc.get("format") != "bubblebox-preprocessing":
            raise InputError(f"not a preprocessing document (format {doc.get('format')!r}, expected "
                             "'bubblebox-preprocessing')")
        rois, debl, sizes, notes = {}, {}, {}, {}
        for cam, c in doc["cameras"].items():
            sizes[cam] = tuple(int(v) for v in c["image_wh"])
            r = tuple(int(v) for v in c["roi_xywh"])
            rois[cam] = None if r == (0, 0, *sizes[cam]) else r
            if c.get("psf") is not None:
                debl[cam] = _deblur.Deblurrer.from_json({"psf": c["psf"], **(c.get("deconvolution") or {})})
            notes[cam] = list(c.get("notes", []))
        return cls(rois, debl, sizes=sizes, notes=notes, settings=doc.get("settings", {}))

    def save_pngs(self, out_dir) -> list[Path]:
        """out_dir/roi_heat_<cam>.png (heat map + ROI), roi_heat.png (all cameras side by side, half size) and,
        for cameras with a PSF, psf_<cam>.png (the kernel, scaled to its maximum, 8x); atomic writes."""
        import cv2

        out_dir = Path(out_dir)
        paths, pics = [], []
        for cam in self.sizes:
            h = self.heat.get(cam)
            if h is not None:
                paths.append(_roi.save_heat_map_png(h, self.rois.get(cam), out_dir / f"roi_heat_{cam}.png",
                                                    background=self.previews.get(cam), label=cam))
                pics.append(cv2.imread(str(paths[-1])))
        if len(pics) >= 2 and len({p.shape for p in pics}) == 1:   # the paper's Fig. 7: all views side by side
            ok, buf = cv2.imencode(".png", cv2.resize(cv2.hconcat(pics), None, fx=0.5, fy=0.5,
                                                      interpolation=cv2.INTER_AREA))
            paths.append(atomic_write_bytes(out_dir / "roi_heat.png", buf.tobytes()))
        for cam in self.sizes:
            d = self.deblurrers.get(cam)
            if d is not None:
                k = d.psf / max(float(d.psf.max()), 1e-12)
                img = cv2.resize(np.rint(255 * k).astype(np.uint8), None, fx=8, fy=8,
                                 interpolation=cv2.INTER_NEAREST)
                ok, buf = cv2.imencode(".png", img)
                paths.append(atomic_write_bytes(out_dir / f"psf_{cam}.png", buf.tobytes()))
        return paths
