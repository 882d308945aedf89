"""The figures behind docs/architecture.md "Library decisions": UNESCO 1983 depth -> pressure (geometry/water.py)
against TEOS-10 `gsw`, and canonical.py against the `rfc8785` package (every bundle.json under --bundles, random
doubles), each with its timing.

    .venv/bin/python benchmarks/bench_library_decisions.py [--bundles /tmp]

Needs the test extra (gsw, rfc8785).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import random
import struct
import time
from pathlib import Path

import gsw
import numpy as np
import rfc8785

from bubblebox_cal.bundle.canonical import CHECKSUM_FIELD, canonical_bytes
from bubblebox_cal.geometry.water import pressure_from_depth, seawater_index


def _time(f, n):
    t = time.perf_counter()
    for _ in range(n):
        f()
    return (time.perf_counter() - t) / n


def water() -> dict:
    z = np.array([100.0, 1500.0, 4000.0, 6000.0, 11000.0])
    out = {"dp_dbar": {}}
    for lat in (0.0, 45.0, 80.0):
        out["dp_dbar"][lat] = dict(zip(z.tolist(), (pressure_from_depth(z, lat) - gsw.p_from_z(-z, lat)).tolist()))
    out["dn"] = {d: seawater_index(3.0, 35.0, pressure_from_depth(d, 45.0), 550e-9, extrapolate=True)
                 - seawater_index(3.0, 35.0, float(gsw.p_from_z(-d, 45.0)), 550e-9, extrapolate=True)
                 for d in (1500.0, 6000.0)}
    zs = np.linspace(0, 6000, 10000)
    out["scalar_ms"] = {"unesco": _time(lambda: pressure_from_depth(1500.0, 45.0), 2000) * 1e3,
                        "gsw": _time(lambda: gsw.p_from_z(-1500.0, 45.0), 2000) * 1e3}
    out["vector_10000_ms"] = {"unesco": _time(lambda: pressure_from_depth(zs, 45.0), 20) * 1e3,
                              "gsw": _time(lambda: gsw.p_from_z(-zs, 45.0), 20) * 1e3}
    return out


def canonical(root: Path) -> dict:
    n = ok = same = 0
    sample = None
    for f in sorted(root.rglob("bundle.json")):
        try:
            doc = json.loads(f.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if not isinstance(doc, dict) or CHECKSUM_FIELD not in doc:
            continue
        body = {k: v for k, v in doc.items() if k != CHECKSUM_FIELD}
        n += 1
        b = rfc8785.dumps(body)
        same += canonical_bytes(body) == b
        ok += hashlib.sha256(b).hexdigest() == doc[CHECKSUM_FIELD].get("sha256")
        sample = sample or body
    rng = random.Random(1)
    vals = [struct.unpack("<d", struct.pack("<Q", rng.getrandbits(64)))[0] for _ in range(200000)]
    vals = [v for v in vals if v == v and abs(v) != float("inf")]
    out = {"bundles": n, "byte_identical": same, "checksum_reproduced_by_rfc8785": ok, "doubles": len(vals),
           "doubles_differing": sum(canonical_bytes(v) != rfc8785.dumps(v) for v in vals)}
    if sample is not None:
        out["per_bundle_ms"] = {"ours": _time(lambda: canonical_bytes(sample), 50) * 1e3,
                                "rfc8785": _time(lambda: rfc8785.dumps(sample), 50) * 1e3}
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundles", default="/tmp", help="folder searched for bundle.json files (default /tmp)")
    a = ap.parse_args()
    print(json.dumps({"water": water(), "canonical": canonical(Path(a.bundles))}, indent=2))


if __name__ == "__main__":
    main()
