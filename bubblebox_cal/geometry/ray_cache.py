"""Per-pixel ray caches: back-projected rays of fixed sample positions, computed once per image tile and reused.

`RayTiles` is the one store: the rays of one camera's sample grid (s x s samples per pixel at the offsets of
`subpixel_offsets`; s = 1: the whole-pixel positions), computed tile by tile (`tile` x `tile` px) on first use,
every missing tile of a request in one back-projection call, optionally bounded in memory (least recently used
tiles dropped). It serves:

- `CachedRig(rig)` (the reconstruction pipeline): behaves as the rig (same `backproject`, `project`, `cameras`,
  ... ; every attribute is the rig's) but answers `backproject` for whole-pixel positions inside the image from
  the per-camera tiles. The silhouettes and contours the pipeline back-projects are whole pixels, and through
  lens + flat port every call costs ~2 ms of fixed overhead plus ~2 us per pixel, for the same pixels frame
  after frame. Cached and direct rays agree to rounding (~1e-16 relative). Other pixels (sub-pixel centres,
  outside the image) go to the rig itself — a few at a time (<= MEMO_MAX_BATCH) through a memo of exact
  positions, so the same sub-pixel centre asked twice in a frame (epipolar curve, then triangulation) is
  back-projected once.
- `RayCache(rig, cam, supersample)` (the bubble renderer): all s x s sample rays of whole pixels, bounded by
  `max_bytes`.

Memory: 48 bytes per sample per camera (origin and direction, float64), only for the tiles touched (the
bubbles' region of interest).
"""
from __future__ import annotations

import collections
from typing import Callable

import numpy as np

from bubblebox_core.errors import InputError

SUBPIXEL_MODES = ("exact", "bilinear")
MEMO_MAX_BATCH = 256      # sub-pixel batches up to this size go through the memo
MEMO_MAX_ENTRIES = 65536  # the memo is cleared when it grows past this


def subpixel_offsets(s: int) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel sample offsets (du, dv) (px) of an s x s supersampling, row-major, pixel centres at integers;
    s = 1: (0, 0)."""
    off = (np.arange(s) + 0.5) / s - 0.5
    du, dv = np.meshgrid(off, off)
    return du.ravel(), dv.ravel()


class RayTiles:
    """Rays of one camera's sample grid, stored per tile.

    `backproject`: (N, 2) sample positions (px) -> (origins (N, 3), unit directions (N, 3)), any frame, NaN where
    invalid; it must be element-wise (a ray does not depend on the others in the call). Samples of pixel (u, v):
    (u + du[k], v + dv[k]) for the `subpixel_offsets(supersample)`. `max_bytes` None: keep every tile.
    Counters: `misses` tiles computed, `hits` (bounded stores) tiles found already stored per request,
    `bytes` stored.
    """

    def __init__(self, backproject: Callable, width: int, height: int, *, supersample: int = 1, tile: int = 32,
                 max_bytes: int | None = None):
        if tile < 1 or supersample < 1:
            raise ValueError(f"RayTiles: tile ({tile}) and supersample ({supersample}) must be >= 1")
        self.backproject = backproject
        self.w, self.h, self.s, self.tile = int(width), int(height), int(supersample), int(tile)
        self.max_bytes = max_bytes
        self.nty, self.ntx = -(-self.h // self.tile), -(-self.w // self.tile)
        self.samples_per_tile = self.tile * self.tile * self.s * self.s
        self.tile_bytes = self.samples_per_tile * 6 * 8
        self._slot = np.full(self.nty * self.ntx, -1, np.int64)   # tile key (ty * ntx + tx) -> row of _pool
        self._pool = np.empty((0, self.samples_per_tile, 6))       # per stored tile: o (3), d (3) per sample
        self._free: list[int] = []
        self._lru: collections.OrderedDict[int, None] = collections.OrderedDict()
        self.misses = self.hits = 0

    @property
    def stored(self) -> int:
        """Number of tiles stored."""
        return int((self._slot >= 0).sum())

    @property
    def bytes(self) -> int:
        return self.stored * self.tile_bytes

    @property
    def filled(self) -> np.ndarray:
        """(nty, ntx) bool: which tiles are stored."""
        return (self._slot >= 0).reshape(self.nty, self.ntx)

    def keys(self, iu: np.ndarray, iv: np.ndarray) -> np.ndarray:
        """Tile keys of whole pixels (iu, iv) (int arrays inside the image)."""
        return (iv // self.tile) * self.ntx + iu // self.tile

    def _alloc(self, n: int) -> np.ndarray:
        take = [self._free.pop() for _ in range(min(n, len(self._free)))]
        more = n - len(take)
        if more:
            used = len(self._pool)
            cap = max(used + more, min(2 * used, self.nty * self.ntx))
            pool = np.empty((cap, self.samples_per_tile, 6))
            pool[:used] = self._pool
            self._pool = pool
            self._free.extend(range(cap - 1, used + more - 1, -1))
            take.extend(range(used, used + more))
        return np.array(take, np.int64)

    def fill(self, keys: np.ndarray) -> None:
        """Back-project the sample positions inside the image of the tiles `keys` (int array, ascending, none
        stored) in one call, tile by tile, pixels row-major, samples in offset order, and store them."""
        keys = np.asarray(keys, np.int64)
        if not len(keys):
            return
        T, ss = self.tile, self.s * self.s
        ty, tx = np.divmod(keys, self.ntx)
        lv, lu = np.divmod(np.arange(T * T), T)
        u = tx[:, None] * T + lu[None, :]
        v = ty[:, None] * T + lv[None, :]
        inside = np.repeat((u < self.w) & (v < self.h), ss, axis=1)      # (n, T*T*ss)
        du, dv = subpixel_offsets(self.s)
        pu = (u[:, :, None] + du[None, None, :]).reshape(len(keys), -1)
        pv = (v[:, :, None] + dv[None, None, :]).reshape(len(keys), -1)
        o, d = self.backproject(np.c_[pu[inside], pv[inside]])
        block = np.full((len(keys), self.samples_per_tile, 6), np.nan)
        block[inside] = np.concatenate([o, d], axis=1)
        slots = self._alloc(len(keys))
        self._pool[slots] = block
        self._slot[keys] = slots
        self.misses += len(keys)

    def ensure(self, keys: np.ndarray) -> None:
        """Make the tiles `keys` (int array, any order, repeats allowed) stored; the least recently used others
        are dropped while `max_bytes` is exceeded."""
        if self.max_bytes is None:
            need = keys[self._slot[keys] < 0]
            if len(need):
                self.fill(np.unique(need))
            return
        uniq = np.unique(keys)
        missing = uniq[self._slot[uniq] < 0]
        self.hits += len(uniq) - len(missing)
        self.fill(missing)
        for k in uniq.tolist():
            self._lru[k] = None
            self._lru.move_to_end(k)
        keep = set(uniq.tolist())
        while self.bytes > self.max_bytes and self._lru:
            k = next(iter(self._lru))
            if k in keep:
                break
            del self._lru[k]
            self._free.append(int(self._slot[k]))
            self._slot[k] = -1

    def rays(self, iu: np.ndarray, iv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """All s*s sample rays of whole pixels (iu, iv) (int arrays, N, inside the image), pixel-major:
        (origins (N*s*s, 3), directions (N*s*s, 3))."""
        iu, iv = np.asarray(iu, np.int64), np.asarray(iv, np.int64)
        key = self.keys(iu, iv)
        self.ensure(key)
        T, ss = self.tile, self.s * self.s
        local = ((iv % T) * T + iu % T) * ss
        rows = self._pool[self._slot[key][:, None], local[:, None] + np.arange(ss)[None, :]].reshape(-1, 6)
        return np.ascontiguousarray(rows[:, :3]), np.ascontiguousarray(rows[:, 3:])


class RayCache(RayTiles):
    """The s x s sample rays (rig frame) of camera `cam` of `rig` in `tile` x `tile` px tiles, at most
    `max_bytes` (least recently used tiles dropped). `Rig.backproject` is element-wise, so a cached ray is
    bit-identical to the same ray back-projected alone."""

    def __init__(self, rig, cam: str, supersample: int = 2, tile: int = 8, max_bytes: int = 512 << 20):
        cm = rig.cameras[cam]
        super().__init__(lambda px: rig.backproject(cam, px), cm.width, cm.height, supersample=supersample,
                         tile=tile, max_bytes=max_bytes)
        self.cam = cam


class CachedRig:
    """A rig whose `backproject` serves whole-pixel positions from per-camera `RayTiles` (see module doc)."""

    def __init__(self, rig, *, tile: int = 32, subpixel: str = "exact"):
        if tile < 1:
            raise InputError(f"CachedRig: tile must be a positive number of pixels, got {tile}")
        if subpixel not in SUBPIXEL_MODES:
            raise InputError(f"CachedRig: subpixel={subpixel!r}: use one of {SUBPIXEL_MODES}")
        self.rig = rig
        self.tile = int(tile)
        self.subpixel = subpixel
        self._cams: dict[str, RayTiles] = {}
        self._memo: dict[str, dict[bytes, tuple[np.ndarray, np.ndarray]]] = {}
        self.memo_misses = 0
        self.bilinear_served = 0

    def __getattr__(self, name):  # everything else is the rig's
        return getattr(self.__dict__["rig"], name)

    @property
    def tiles_computed(self) -> int:
        return sum(t.misses for t in self._cams.values())

    def _table(self, name: str) -> RayTiles:
        t = self._cams.get(name)
        if t is None:
            cam = self.rig.cameras[name]
            t = self._cams[name] = RayTiles(lambda px: self.rig.backproject(name, px), cam.width, cam.height,
                                            tile=self.tile)
            self._memo[name] = {}
        return t

    def warm(self, name: str, u0: int = 0, v0: int = 0, u1: int | None = None, v1: int | None = None) -> None:
        """Fill the tiles covering pixels [u0, u1) x [v0, v1) of camera `name` now (e.g. a known region of
        interest at start-up), instead of on first use."""
        t = self._table(name)
        u1 = t.w if u1 is None else min(int(u1), t.w)
        v1 = t.h if v1 is None else min(int(v1), t.h)
        ty, tx = np.mgrid[max(v0, 0) // t.tile:-(-v1 // t.tile), max(u0, 0) // t.tile:-(-u1 // t.tile)]
        t.ensure((ty * t.ntx + tx).ravel())

    def backproject(self, name: str, pixels: np.ndarray):
        """(N,2) pixels of camera `name` -> (origins (N,3), unit directions (N,3)) in the rig frame, as
        `Rig.backproject` (NaN where invalid)."""
        from bubblebox_cal.geometry import _ray_cache_kernel  # lazy: numba's import is ~0.3 s

        px = np.ascontiguousarray(np.asarray(pixels, float).reshape(-1, 2))
        t = self._table(name)
        bil = self.subpixel == "bilinear"
        # the tiles this call reads: each whole pixel's, and (bilinear) the four neighbours' of each sub-pixel
        with np.errstate(invalid="ignore"):
            inside = (px[:, 0] >= 0) & (px[:, 0] <= t.w - 1) & (px[:, 1] >= 0) & (px[:, 1] <= t.h - 1)
            r = np.rint(px)
            whole = (r[:, 0] == px[:, 0]) & (r[:, 1] == px[:, 1]) & inside
        keys = t.keys(r[whole, 0].astype(np.int64), r[whole, 1].astype(np.int64))
        if bil:
            k = np.flatnonzero(inside & ~whole)
            u0 = np.minimum(np.floor(px[k, 0]).astype(np.int64), t.w - 2)
            v0 = np.minimum(np.floor(px[k, 1]).astype(np.int64), t.h - 2)
            keys = np.concatenate([keys, t.keys(u0, v0), t.keys(u0 + 1, v0 + 1), t.keys(u0 + 1, v0),
                                   t.keys(u0, v0 + 1)])
        if len(keys):
            t.ensure(keys)
        o = np.empty((len(px), 3))
        d = np.empty((len(px), 3))
        status = np.empty(len(px), np.int8)
        _ray_cache_kernel.serve(px, t._pool, t._slot, t.tile, t.ntx, t.w, t.h, bil, o, d, status)
        self.bilinear_served += int(np.count_nonzero(status == 1))
        rest = np.flatnonzero(status == 2)
        if len(rest):
            if len(rest) > MEMO_MAX_BATCH:
                o[rest], d[rest] = self.rig.backproject(name, px[rest])
            else:
                self._memo_rays(name, px, rest, o, d)
        return o, d

    def _backproject_numpy(self, name: str, pixels: np.ndarray):
        """`backproject` in whole-array numpy (the reference the compiled look-up is tested against)."""
        px = np.asarray(pixels, float).reshape(-1, 2)
        t = self._table(name)
        with np.errstate(invalid="ignore"):
            r = np.rint(px)
            whole = ((r[:, 0] == px[:, 0]) & (r[:, 1] == px[:, 1]) & (r[:, 0] >= 0) & (r[:, 0] < t.w)
                     & (r[:, 1] >= 0) & (r[:, 1] < t.h))
        o = np.empty((len(px), 3))
        d = np.empty((len(px), 3))
        if whole.any():
            o[whole], d[whole] = t.rays(r[whole, 0].astype(int), r[whole, 1].astype(int))
        if self.subpixel == "bilinear" and not whole.all():
            done = self._bilinear(t, px, ~whole, o, d)
            whole = whole | done
        if not whole.all():
            rest = np.flatnonzero(~whole)
            if len(rest) > MEMO_MAX_BATCH:
                o[rest], d[rest] = self.rig.backproject(name, px[rest])
            else:
                self._memo_rays(name, px, rest, o, d)
        return o, d

    def _bilinear(self, t: RayTiles, px, want, o, d) -> np.ndarray:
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
        co, cd = t.rays(cu, cv)
        n = len(k)
        w = np.concatenate([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv])[:, None]
        O = (w * co).reshape(4, n, 3).sum(0)
        D = (w * cd).reshape(4, n, 3).sum(0)
        D /= np.sqrt(D[:, 0] * D[:, 0] + D[:, 1] * D[:, 1] + D[:, 2] * D[:, 2])[:, None]
        # all six finite <=> their sum is (rays: metres and unit vectors, no overflow)
        ok = np.isfinite(O[:, 0] + O[:, 1] + O[:, 2] + D[:, 0] + D[:, 1] + D[:, 2])
        o[k[ok]], d[k[ok]] = O[ok], D[ok]
        served = np.zeros(len(px), bool)
        served[k[ok]] = True
        self.bilinear_served += int(ok.sum())
        return served

    def _memo_rays(self, name, px, rest, o, d):
        memo = self._memo[name]
        keys = [px[k].tobytes() for k in rest]
        miss = [i for i, key in enumerate(keys) if key not in memo]
        if miss:
            uniq = list(dict.fromkeys(keys[i] for i in miss))
            mo, md = self.rig.backproject(name, np.frombuffer(b"".join(uniq), float).reshape(-1, 2))
            if len(memo) + len(uniq) > MEMO_MAX_ENTRIES:
                memo.clear()
            for key, a, b in zip(uniq, mo, md):
                memo[key] = (a, b)
            self.memo_misses += len(uniq)
        for k, key in zip(rest, keys):
            o[k], d[k] = memo[key]
