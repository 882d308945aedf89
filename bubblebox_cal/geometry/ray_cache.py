"""Back-projected rays of whole-pixel positions, computed once per image tile and reused: the silhouettes and
contours the pipeline back-projects are whole pixels, and through lens + flat port every call costs ~2 ms of
fixed overhead plus ~2 us per pixel, for the same pixels frame after frame.

`CachedRig(rig)` behaves as the rig (same `backproject`, `project`, `cameras`, ... ; every attribute is the
rig's) but answers `backproject` for whole-pixel positions inside the image from per-camera tables filled
tile by tile on first use (the rays of a tile come from one `rig.backproject` call, so cached and direct
rays agree to rounding, ~1e-16 relative). Other pixels (sub-pixel centres, outside the image) go to the rig
itself — a few at a time (<= MEMO_MAX_BATCH) through a memo of exact positions, so the same sub-pixel centre
asked twice in a frame (epipolar curve, then triangulation) is back-projected once. Memory: up to 48 bytes per pixel per camera, only for the tiles touched (the bubbles'
region of interest).
"""
from __future__ import annotations

import numpy as np


SUBPIXEL_MODES = ("exact", "bilinear")
MEMO_MAX_BATCH = 256      # sub-pixel batches up to this size go through the memo
MEMO_MAX_ENTRIES = 65536  # the memo is cleared when it grows past this


class _CameraRays:
    def __init__(self, width: int, height: int, tile: int):
        self.w, self.h, self.tile = int(width), int(height), int(tile)
        self.nty, self.ntx = -(-self.h // self.tile), -(-self.w // self.tile)
        self.filled = np.zeros((self.nty, self.ntx), bool)
        # np.empty: pages are only committed where tiles are written
        self.o = np.empty((self.h, self.w, 3))
        self.d = np.empty((self.h, self.w, 3))
        self.memo: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}


class CachedRig:
    """A rig whose `backproject` serves whole-pixel positions from per-tile caches (see module doc)."""

    def __init__(self, rig, *, tile: int = 32, subpixel: str = "exact"):
        if tile < 1:
            raise ValueError(f"CachedRig: tile must be a positive number of pixels, got {tile}")
        if subpixel not in SUBPIXEL_MODES:
            raise ValueError(f"CachedRig: subpixel={subpixel!r}: use one of {SUBPIXEL_MODES}")
        self.rig = rig
        self.tile = int(tile)
        self.subpixel = subpixel
        self._cams: dict[str, _CameraRays] = {}
        self.tiles_computed = 0
        self.memo_misses = 0
        self.bilinear_served = 0

    def __getattr__(self, name):  # everything else is the rig's
        return getattr(self.__dict__["rig"], name)

    def _table(self, name: str) -> _CameraRays:
        t = self._cams.get(name)
        if t is None:
            cam = self.rig.cameras[name]
            t = self._cams[name] = _CameraRays(cam.width, cam.height, self.tile)
        return t

    def _fill(self, name: str, t: _CameraRays, tiles: np.ndarray) -> None:
        """Back-project every pixel of the given (ty, tx) tiles in one call."""
        s = t.tile
        blocks = []
        for ty, tx in tiles:
            v0, u0 = ty * s, tx * s
            vv, uu = np.mgrid[v0:min(v0 + s, t.h), u0:min(u0 + s, t.w)]
            blocks.append(np.c_[uu.ravel(), vv.ravel()])
        px = np.concatenate(blocks).astype(float)
        o, d = self.rig.backproject(name, px)
        iu, iv = px[:, 0].astype(int), px[:, 1].astype(int)
        t.o[iv, iu] = o
        t.d[iv, iu] = d
        t.filled[tiles[:, 0], tiles[:, 1]] = True
        self.tiles_computed += len(tiles)

    def warm(self, name: str, u0: int = 0, v0: int = 0, u1: int | None = None, v1: int | None = None) -> None:
        """Fill the tiles covering pixels [u0, u1) x [v0, v1) of camera `name` now (e.g. a known region of
        interest at start-up), instead of on first use."""
        t = self._table(name)
        u1 = t.w if u1 is None else min(int(u1), t.w)
        v1 = t.h if v1 is None else min(int(v1), t.h)
        ty, tx = np.mgrid[max(v0, 0) // t.tile:-(-v1 // t.tile), max(u0, 0) // t.tile:-(-u1 // t.tile)]
        tiles = np.c_[ty.ravel(), tx.ravel()]
        tiles = tiles[~t.filled[tiles[:, 0], tiles[:, 1]]]
        if len(tiles):
            self._fill(name, t, tiles)

    def backproject(self, name: str, pixels: np.ndarray):
        """(N,2) pixels of camera `name` -> (origins (N,3), unit directions (N,3)) in the rig frame, as
        `Rig.backproject` (NaN where invalid)."""
        px = np.asarray(pixels, float).reshape(-1, 2)
        t = self._table(name)
        with np.errstate(invalid="ignore"):
            r = np.rint(px)
            whole = (np.all(r == px, axis=1) & (r[:, 0] >= 0) & (r[:, 0] < t.w) & (r[:, 1] >= 0)
                     & (r[:, 1] < t.h))
        o = np.empty((len(px), 3))
        d = np.empty((len(px), 3))
        if whole.any():
            iu, iv = r[whole, 0].astype(int), r[whole, 1].astype(int)
            ty, tx = iv // t.tile, iu // t.tile
            need = ~t.filled[ty, tx]
            if need.any():
                self._fill(name, t, np.unique(np.c_[ty[need], tx[need]], axis=0))
            o[whole] = t.o[iv, iu]
            d[whole] = t.d[iv, iu]
        if self.subpixel == "bilinear" and not whole.all():
            done = self._bilinear(name, t, px, ~whole, o, d)
            whole = whole | done
        if not whole.all():
            rest = np.flatnonzero(~whole)
            if len(rest) > MEMO_MAX_BATCH:
                o[rest], d[rest] = self.rig.backproject(name, px[rest])
            else:
                self._memo_rays(name, t, px, rest, o, d)
        return o, d

    def _bilinear(self, name, t, px, want, o, d) -> np.ndarray:
        """Rays of the sub-pixel positions `want` (mask) from the four surrounding whole-pixel rays (origins and
        directions interpolated bilinearly, directions renormalized), written into o, d; returns the mask of the
        positions served (all four neighbours cached and valid; the rest go to the exact path)."""
        with np.errstate(invalid="ignore"):
            inside = want & (px[:, 0] >= 0) & (px[:, 0] <= t.w - 1) & (px[:, 1] >= 0) & (px[:, 1] <= t.h - 1)
        k = np.flatnonzero(inside)
        if not len(k):
            return np.zeros(len(px), bool)
        u0 = np.minimum(np.floor(px[k, 0]).astype(int), t.w - 2)
        v0 = np.minimum(np.floor(px[k, 1]).astype(int), t.h - 2)
        fu, fv = px[k, 0] - u0, px[k, 1] - v0
        cu = np.concatenate([u0, u0 + 1, u0, u0 + 1])
        cv = np.concatenate([v0, v0, v0 + 1, v0 + 1])
        ty, tx = cv // t.tile, cu // t.tile
        need = ~t.filled[ty, tx]
        if need.any():
            self._fill(name, t, np.unique(np.c_[ty[need], tx[need]], axis=0))
        n = len(k)
        w = np.concatenate([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv])[:, None]
        O = (w * t.o[cv, cu]).reshape(4, n, 3).sum(0)
        D = (w * t.d[cv, cu]).reshape(4, n, 3).sum(0)
        D /= np.linalg.norm(D, axis=1, keepdims=True)
        ok = np.all(np.isfinite(O), 1) & np.all(np.isfinite(D), 1)
        o[k[ok]], d[k[ok]] = O[ok], D[ok]
        served = np.zeros(len(px), bool)
        served[k[ok]] = True
        self.bilinear_served += int(ok.sum())
        return served

    def _memo_rays(self, name, t, px, rest, o, d):
        keys = [px[k].tobytes() for k in rest]
        miss = [i for i, key in enumerate(keys) if key not in t.memo]
        if miss:
            uniq = list(dict.fromkeys(keys[i] for i in miss))
            mo, md = self.rig.backproject(name, np.frombuffer(b"".join(uniq), float).reshape(-1, 2))
            if len(t.memo) + len(uniq) > MEMO_MAX_ENTRIES:
                t.memo.clear()
            for key, a, b in zip(uniq, mo, md):
                t.memo[key] = (a, b)
            self.memo_misses += len(uniq)
        for k, key in zip(rest, keys):
            o[k], d[k] = t.memo[key]
