"""Bundle benchmarks: load_bundle cost vs plain JSON parsing, import cost on a fresh interpreter, deploy to a
directory vs one atomic write, and the validation gates' sensitivity to rig errors.

    .venv/bin/python benchmarks/bundle_bench.py
"""
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from bubblebox_cal.bundle import load_bundle  # noqa: E402
from bubblebox_cal.bundle.deploy import deploy, parse_target  # noqa: E402
from bubblebox_cal.bundle.format import make_bundle, with_validation, write_bundle  # noqa: E402
from bubblebox_cal.bundle.validation import validate_observations  # noqa: E402
from bubblebox_cal.calibration.targets import parse_target as board_spec  # noqa: E402
from bubblebox_cal.geometry.rig import Rig  # noqa: E402
from bubblebox_core.atomic import atomic_write_bytes  # noqa: E402
from bundle_helpers import board_poses, rot, stereo_rig, synthetic_observations  # noqa: E402


def best(f, n=20):
    t = []
    for _ in range(n):
        t0 = time.perf_counter()
        f()
        t.append(time.perf_counter() - t0)
    return min(t)


def main():
    tmp = Path(tempfile.mkdtemp())
    rig = stereo_rig("OPENCV")
    doc = with_validation(make_bundle(rig, water=1.34, method="bench"),
                          {"verdict": "PASS", "reason": "bench", "checks": [], "validated_utc": "2026-01-01T00:00:00Z",
                           "profile": {}})
    f = write_bundle(doc, tmp / "b.json")
    data = f.read_bytes()
    t_json = best(lambda: json.loads(data))
    t_load = best(lambda: load_bundle(f))
    print(f"load_bundle {t_load * 1e3:.2f} ms vs json.loads {t_json * 1e3:.3f} ms: ratio {t_load / t_json:.0f}x "
          f"({len(data)} bytes)")
    code_np = "import numpy"
    code_bb = f"import bubblebox_cal; bubblebox_cal.load_bundle({str(f)!r})"
    t = {}
    for name, code in (("numpy", code_np), ("load_bundle", code_bb)):
        t[name] = best(lambda: subprocess.run([sys.executable, "-c", code], check=True), n=5)
    print(f"fresh interpreter: import numpy {t['numpy'] * 1e3:.0f} ms, import + load_bundle "
          f"{t['load_bundle'] * 1e3:.0f} ms: ratio {t['load_bundle'] / t['numpy']:.2f}")
    box = tmp / "box"
    i = [0]

    def one_deploy():
        i[0] += 1
        d = write_bundle(with_validation(doc, dict(doc["validation"], reason=f"bench {i[0]}")), tmp / "d.json")
        deploy(d, parse_target(str(box)), init=True)
    t_dep = best(one_deploy, n=10)
    t_w = best(lambda: atomic_write_bytes(tmp / "w.json", data), n=10)
    print(f"deploy to a directory {t_dep * 1e3:.1f} ms vs one atomic write {t_w * 1e3:.2f} ms: ratio "
          f"{t_dep / t_w:.0f}x (includes writing the bundle and re-reading it)")

    board = board_spec("checkerboard:9x6:0.02")
    obs = synthetic_observations(rig, board, board_poses(board), sigma_px=0.3)
    base = np.array([0.3, 0, 0.3]) / np.linalg.norm([0.3, 0, 0.3])
    perp = np.cross(base, [0, 1, 0])
    cases = [("true rig", np.eye(3), np.zeros(3))]
    for mm in (0.25, 0.5, 1.0):
        cases += [(f"{mm} mm along baseline", np.eye(3), mm * 1e-3 * base),
                  (f"{mm} mm vertical", np.eye(3), mm * 1e-3 * np.array([0, 1, 0])),
                  (f"{mm} mm horizontal, perpendicular to baseline", np.eye(3), mm * 1e-3 * perp)]
    for deg in (0.1, 0.25, 0.5):
        cases += [(f"{deg} deg about cam1 {a}", rot(v, deg), np.zeros(3))
                  for a, v in (("x", [1, 0, 0]), ("y", [0, 1, 0]), ("z", [0, 0, 1]))]
    t0 = time.perf_counter()
    print("\n| cam1 error | verdict | reprojection cam0 px | epipolar mm | scale error % |\n|---|---|---|---|---|")
    for label, R, t in cases:
        T = rig.rig_from_camera["cam1"].copy()
        T[:3, :3] = T[:3, :3] @ R
        T[:3, 3] += t
        v = validate_observations(Rig(rig.cameras, {"cam0": np.eye(4), "cam1": T}), obs, board)
        c = {(x["name"], x.get("camera")): x for x in v["checks"]}
        print(f"| {label} | {v['verdict']} | {c[('reprojection_rms_px', 'cam0')]['value']:.2f} | "
              f"{c[('epipolar_rms_m', None)]['value'] * 1e3:.3f} | {c[('scale_error', None)]['value'] * 100:.3f} |")
    n = len(cases)
    print(f"\nvalidate_observations: {(time.perf_counter() - t0) / n * 1e3:.0f} ms per run "
          f"({sum(len(d) for d in obs.values())} views, {v['data']['triangulated']} corners)")


if __name__ == "__main__":
    main()
