"""Compiled (numba) look-up of `CachedRig.backproject`: whole-pixel rays from the tiles and bilinear sub-pixel
rays from the four surrounding whole-pixel rays, in one pass over the points.

The same arithmetic as the numpy path it replaces (`ray_cache.CachedRig._serve_numpy`; agreement tested in
tests/cal/reconstruction/test_reconstruction_speed.py): the numpy path's ~40 small array operations per call
(index tests, fancy gathers, concatenations) were the largest geometry cost of a reconstructed frame after
the flat-port kernel (issue 19). The tiles a call needs are filled before (`RayTiles.ensure`).
"""
from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, error_model="numpy")
def serve(px, pool, slot, tile, ntx, w, h, bilinear, o, d, status):
    """px (N,2) -> o, d (N,3) written where served; status (N,) 0 whole pixel, 1 bilinear, 2 not served (the
    exact path's: off the image, sub-pixel without `bilinear`, or a neighbour's ray invalid)."""
    for i in range(px.shape[0]):
        u, v = px[i, 0], px[i, 1]
        ru, rv = np.rint(u), np.rint(v)
        if ru == u and rv == v and ru >= 0 and ru < w and rv >= 0 and rv < h:
            iu, iv = int(ru), int(rv)
            row = slot[(iv // tile) * ntx + iu // tile]
            loc = (iv % tile) * tile + iu % tile
            for k in range(3):
                o[i, k] = pool[row, loc, k]
                d[i, k] = pool[row, loc, 3 + k]
            status[i] = 0
            continue
        status[i] = 2
        if not (bilinear and u >= 0 and u <= w - 1 and v >= 0 and v <= h - 1):
            continue
        u0 = min(int(math.floor(u)), w - 2)
        v0 = min(int(math.floor(v)), h - 2)
        fu, fv = u - u0, v - v0
        wt0, wt1, wt2, wt3 = (1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv
        O0 = O1 = O2 = D0 = D1 = D2 = 0.0
        for c in range(4):
            cu = u0 + (c & 1)
            cv = v0 + (c >> 1)
            wt = wt0 if c == 0 else (wt1 if c == 1 else (wt2 if c == 2 else wt3))
            row = slot[(cv // tile) * ntx + cu // tile]
            loc = (cv % tile) * tile + cu % tile
            if c == 0:
                O0, O1, O2 = wt * pool[row, loc, 0], wt * pool[row, loc, 1], wt * pool[row, loc, 2]
                D0, D1, D2 = wt * pool[row, loc, 3], wt * pool[row, loc, 4], wt * pool[row, loc, 5]
            else:
                O0 += wt * pool[row, loc, 0]
                O1 += wt * pool[row, loc, 1]
                O2 += wt * pool[row, loc, 2]
                D0 += wt * pool[row, loc, 3]
                D1 += wt * pool[row, loc, 4]
                D2 += wt * pool[row, loc, 5]
        nd = np.sqrt(D0 * D0 + D1 * D1 + D2 * D2)
        D0, D1, D2 = D0 / nd, D1 / nd, D2 / nd
        if np.isfinite(O0 + O1 + O2 + D0 + D1 + D2):
            o[i, 0], o[i, 1], o[i, 2] = O0, O1, O2
            d[i, 0], d[i, 1], d[i, 2] = D0, D1, D2
            status[i] = 1
