"""`reconstruct-batch` on real Dask parts: an embedded LocalCluster of processes, and a `dask scheduler` with two
`dask worker` processes started here on localhost (free ports chosen by the OS per run). The truth is the
one-process `bubblebox-cal reconstruct` of each sequence: the batch's files must be byte-identical, seams
included (segments cut through the tracks), with a worker killed mid-run, and after an interrupted run
(whose finished segments are not recomputed: same file, same inode).

Tiny sequences (512 x 512 flat-port cameras, 5-6 bubbles, 12-20 frames) keep this in seconds."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bubblebox_cal.bundle import world
from bubblebox_cal.bundle.format import make_bundle, with_validation, write_bundle
from bubblebox_cal.cli import main
from bubblebox_cal.reconstruction.uncertainty import QUANTITIES
from bubblebox_cal.simulation.rig_file import load_rig, preset_path
from bubblebox_core.errors import DASK_INSTALL

REPO = Path(__file__).resolve().parents[3]
DASK = Path(sys.executable).with_name("dask")
SEQS = {"dive-a": (6, 20, 3), "dive-b": (5, 12, 5)}   # bubbles, frames, seed
SEG = 7   # frames per segment: seams at 7 and 14 cut through tracks of 12-20 frames
pytestmark = pytest.mark.xdist_group("reconstruct-batch")
CLI = "import sys; from bubblebox_cal.cli import main; sys.exit(main(sys.argv[1:]))"


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    return env


def _small_rig(path):
    """The flat-port Bubble Box preset with its cameras at 512 x 512 (the lens scaled by 1/2)."""
    text = preset_path("bubblebox-flatport").read_text()
    lens = ('[cameras.lens]\nmodel = "OPENCV"\nparameters = [365.6, 365.8, 256.15, 254.55, -0.052, 0.011, 0.0002, '
            '-0.00015]\nwidth = 512\nheight = 512\n')
    lines = []
    for line in text.splitlines():
        lines.append(line)
        if line.startswith('default = "flatport"'):
            lines.append(lens)
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def cruise(tmp_path_factory):
    d = tmp_path_factory.mktemp("cruise")
    rig_file = _small_rig(d / "small.toml")
    vr = load_rig(rig_file)
    doc = make_bundle(vr.rig("water"), water=vr.water_index, method="test: true rig", operator="tester",
                      world=world.section(np.eye(4), "nominal-rig-file"), calibration_covariance=_COVARIANCE)
    doc = with_validation(doc, {"verdict": "PASS", "reason": "test verdict", "checks": [],
                                "validated_utc": "2026-01-01T00:00:00Z", "profile": {"name": "test"}})
    bundle = write_bundle(doc, d / "bundle.json")
    root = d / "cruise"
    ref = d / "ref"
    rcs = {}
    for name, (n, frames, seed) in SEQS.items():
        assert main(["simulate-bubbles", "--rig", str(rig_file), "--bubbles", str(n), "--frames", str(frames),
                     "--seed", str(seed), "--diameter-mm", "3:5", "--out", str(root / name), "--no-progress"]) == 0
        rcs[name] = main(["reconstruct", str(bundle), str(root / name), "--out", str(ref / name), "--no-progress",
                          "--no-plots"])
    (root / "notes").mkdir()   # not a session: skipped and named
    return {"dir": d, "root": root, "bundle": bundle, "ref": ref, "rc": max(rcs.values())}


# cam1's pose (0.2 mrad, 0.1 mm) and both port distances (50 um), uncorrelated: the error bars' calibration share
_COVARIANCE = {"parameters": [{"camera": "cam1", "block": "pose", "name": n} for n in ("rx", "ry", "rz", "tx", "ty", "tz")]
               + [{"camera": c, "block": "housing", "name": "distance"} for c in ("cam0", "cam1")],
               "covariance": np.diag(np.square([2e-4] * 3 + [1e-4] * 3 + [5e-5] * 2)).tolist(), "source": "test"}


def _assert_same_as_reference(cruise, out):
    for name in SEQS:
        # the check covers the error bars' calibration share (the bundle's covariance reached the batch)
        ref_rows = json.loads((cruise["ref"] / name / "bubbles.json").read_text())["bubbles"]
        stereo = [r for r in ref_rows if not r["monocular"]]
        assert stereo and all(r[f"{q}_std_calibration"] > 0 for r in stereo for q in QUANTITIES), name
        for f in ("bubbles.csv", "bubbles.json"):
            assert (out / name / f).read_bytes() == (cruise["ref"] / name / f).read_bytes(), (name, f)
        s = json.loads((out / name / "summary.json").read_text())
        r = json.loads((cruise["ref"] / name / "summary.json").read_text())
        s.pop("plots", None)
        assert s == r, name


def _batch_args(cruise, out, *extra, progress=False):
    return ["reconstruct-batch", str(cruise["root"]), "--bundle", str(cruise["bundle"]), "--out", str(out),
            "--segment-frames", str(SEG), *([] if progress else ["--no-progress"]), *extra]


def test_reference_has_tracks_across_the_seams(cruise):
    """The check is not empty: bubbles tracked through the segment boundaries, in every sequence."""
    for name, (n, frames, _) in SEQS.items():
        rows = json.loads((cruise["ref"] / name / "bubbles.json").read_text())["bubbles"]
        assert len(rows) >= n - 1
        assert any(r["frames"][0] < SEG <= r["frames"][-1] for r in rows), name


def test_local_cluster_gives_the_one_process_result(cruise, capsys):
    out = cruise["dir"] / "local"
    rc = main(_batch_args(cruise, out, "--workers", "2", "--json"))
    assert rc == cruise["rc"]
    doc = json.loads(capsys.readouterr().out)
    _assert_same_as_reference(cruise, out)
    assert doc["batch"]["workers"] == 2 and doc["batch"]["segments_computed"] == 3 + 2
    # the cruise summary: one row per dive, equal to that dive's summary.json; the skipped folder named
    on_disk = json.loads((out / "cruise-summary.json").read_text())
    assert on_disk["format"] == "bubblebox-cruise-summary" and [r["sequence"] for r in on_disk["dives"]] == list(SEQS)
    for row in on_disk["dives"]:
        s = json.loads((out / row["sequence"] / "summary.json").read_text())
        assert row["count"] == s["count"] and row["flux_m3_s"] == s["flux_m3_s"] and row["frames"] == s["frames"]
    assert on_disk["totals"]["count"] == sum(r["count"] for r in on_disk["dives"])
    assert [Path(s["folder"]).name for s in on_disk["skipped"]] == ["notes"]
    html = (out / "report.html").read_text()
    assert "dive-a/report.html" in html and "dive-b/report.html" in html and (out / "cruise-dives.png").is_file()
    _browse(out)
    # a second run reuses every segment and starts no cluster
    rc = main(_batch_args(cruise, out, "--json"))
    doc = json.loads(capsys.readouterr().out)
    assert rc == cruise["rc"] and doc["batch"]["segments_reused"] == 5 and doc["batch"]["segments_computed"] == 0
    assert doc["batch"]["workers"] == 0
    _assert_same_as_reference(cruise, out)
    # a damaged stored segment: exit 2 naming the file and the fix, no traceback
    seg = sorted((out / ".segments").rglob("*.pkl"))[1]
    seg.write_bytes(seg.read_bytes()[:100])
    assert main(_batch_args(cruise, out)) == 2
    err = capsys.readouterr().err
    assert str(seg) in err and "delete the file and rerun" in err and "Traceback" not in err


def _browse(out):
    """The cruise report in headless Chromium: its verdict, the dive table, the plot decoded, and each dive's
    link opening that dive's report."""
    from selenium.webdriver.common.by import By

    from test_html_reports import _chromium, _open

    drv = _chromium()
    try:
        assert len(_open(drv, out / "report.html")) == 1
        table = drv.find_elements(By.TAG_NAME, "table")
        assert any("dive-a" in t.text and "dive-b" in t.text for t in table)
        hrefs = [a.get_attribute("href") for a in drv.find_elements(By.CSS_SELECTOR, "#links a")]
        assert [h.rsplit("/", 2)[-2] for h in hrefs] == list(SEQS)
        for h in hrefs:
            drv.get(h)
            assert drv.find_element(By.ID, "verdict").is_displayed() and "bubble reconstruction" in drv.title
    finally:
        drv.quit()


@pytest.fixture
def dask_cluster(tmp_path):
    """A `dask scheduler` and two single-thread `dask worker` processes (no nanny: a killed worker stays dead)
    on 127.0.0.1, ports chosen by the OS; yields (address, {worker address: pid}, Client)."""
    from distributed import Client

    sf = tmp_path / "scheduler.json"
    logs = [open(tmp_path / f"log{i}.txt", "w") for i in range(3)]
    procs = [subprocess.Popen([str(DASK), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                               "--scheduler-file", str(sf)], stdout=logs[0], stderr=subprocess.STDOUT, env=_env())]
    try:
        t0 = time.monotonic()
        while not sf.exists() and time.monotonic() - t0 < 60:
            time.sleep(0.1)
        for i in (1, 2):
            procs.append(subprocess.Popen([str(DASK), "worker", "--scheduler-file", str(sf), "--nthreads", "1",
                                           "--no-nanny", "--no-dashboard", "--host", "127.0.0.1", "--name", f"w{i}"],
                                          stdout=logs[i], stderr=subprocess.STDOUT, env=_env()))
        client = Client(scheduler_file=str(sf), timeout=60)
        try:
            client.wait_for_workers(2, timeout=60)
            pids = client.run(os.getpid)
            yield json.loads(sf.read_text())["address"], pids, client
        finally:
            client.close()
    finally:
        for p in procs[::-1]:   # the workers first (SIGKILL: what they compute is of no use now), the scheduler
            if p.poll() is None:
                p.kill() if p is not procs[0] else p.terminate()
        for p in procs[::-1]:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in logs:
            f.close()


def _segment_files(out):
    return sorted((out / ".segments").rglob("*.pkl")) if (out / ".segments").exists() else []


def test_scheduler_with_a_worker_killed_mid_run(cruise, dask_cluster):
    addr, pids, client = dask_cluster
    out = cruise["dir"] / "killed"
    p = subprocess.Popen([sys.executable, "-c", CLI, *_batch_args(cruise, out, "--scheduler", addr,
                                                                  "--segment-frames", "3", progress=True)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    killed = None
    t0 = time.monotonic()
    while killed is None and p.poll() is None and time.monotonic() - t0 < 120:
        busy = {w: ts for w, ts in client.processing().items() if ts}
        if busy and _segment_files(out):   # one segment stored, another one on a worker right now: kill it
            killed = sorted(busy)[0]
            os.kill(pids[killed], signal.SIGKILL)
        time.sleep(0.02)
    stdout, stderr = p.communicate(timeout=300)
    assert killed is not None, "the run finished before a worker could be killed"
    assert p.returncode == cruise["rc"], stderr
    doc = json.loads((out / "cruise-summary.json").read_text())
    assert doc["batch"]["segments_computed"] == doc["batch"]["segments_total"] == 7 + 4
    # progress outside a terminal: plain lines over the cruise's frames, then one summary line per dive
    assert "reconstructing: 32/32 frame (100 %)" in stderr and "2/2 sequences written" in stderr
    assert "dive-a: " in stdout and "dive-b: " in stdout and "segments: 11 computed, 0 reused of 11" in stdout
    _assert_same_as_reference(cruise, out)
    assert killed not in client.scheduler_info()["workers"]   # it did die


def test_resume_after_an_interrupted_run_recomputes_nothing_finished(cruise, dask_cluster):
    addr, _, _ = dask_cluster
    out = cruise["dir"] / "resumed"
    args = _batch_args(cruise, out, "--scheduler", addr, "--json", "--segment-frames", "2")
    p = subprocess.Popen([sys.executable, "-c", CLI, *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         env=_env())
    t0 = time.monotonic()
    while len(_segment_files(out)) < 2 and p.poll() is None and time.monotonic() - t0 < 120:
        time.sleep(0.01)
    p.send_signal(signal.SIGKILL)   # the client dies: no cleanup, no summary
    p.wait(timeout=30)
    before = {f: (f.stat().st_ino, f.stat().st_mtime_ns) for f in _segment_files(out)}
    total = 10 + 6
    assert 2 <= len(before) < total, "the interrupted run was not interrupted"
    assert not (out / "cruise-summary.json").exists()
    q = subprocess.run([sys.executable, "-c", CLI, *args], capture_output=True, text=True, env=_env(), timeout=300)
    assert q.returncode == cruise["rc"], q.stderr
    doc = json.loads(q.stdout)
    # (workers may finish the segments they were running when the client died: those are reused too)
    assert len(before) <= doc["batch"]["segments_reused"] < total
    assert doc["batch"]["segments_computed"] == total - doc["batch"]["segments_reused"]
    for f, stamp in before.items():   # never rewritten
        assert (f.stat().st_ino, f.stat().st_mtime_ns) == stamp, f
    assert len(_segment_files(out)) == total
    _assert_same_as_reference(cruise, out)


def test_bad_input_and_missing_dask(cruise, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["reconstruct-batch", str(empty), "--bundle", str(cruise["bundle"]), "--out",
                 str(tmp_path / "o"), "--no-progress"]) == 2
    assert "no sequence found" in capsys.readouterr().err
    # one sequence given as the cruise: named, with the command to use
    assert main(["reconstruct-batch", str(cruise["root"] / "dive-a"), "--bundle", str(cruise["bundle"]), "--out",
                 str(tmp_path / "o"), "--no-progress"]) == 2
    assert "bubblebox-cal reconstruct" in capsys.readouterr().err
    # no Dask: one line with the install command, before any work
    hide = ("import sys; sys.modules['distributed'] = None; from bubblebox_cal.cli import main; "
            "sys.exit(main(sys.argv[1:]))")
    p = subprocess.run([sys.executable, "-c", hide, *_batch_args(cruise, tmp_path / "nodask")], capture_output=True,
                       text=True, env=_env(), timeout=120)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and DASK_INSTALL in lines[0] and "Traceback" not in p.stderr
    assert not (tmp_path / "nodask").exists()
    # a scheduler nobody runs: exit 2 naming the option
    env = _env()
    env["DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT"] = "2s"
    p = subprocess.run([sys.executable, "-c", CLI, *_batch_args(cruise, tmp_path / "nosched", "--scheduler",
                                                                "tcp://127.0.0.1:9")],
                       capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 2 and "--scheduler tcp://127.0.0.1:9" in p.stderr and "Traceback" not in p.stderr
