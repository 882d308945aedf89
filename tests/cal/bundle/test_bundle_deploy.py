"""Deploying bundles to a real sshd on 127.0.0.1 (and to a directory): atomic switch, verdict gates, keep-N,
rollback, host-key verification, no shell interpolation, and interrupted deploys at every stage."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bubblebox_cal.bundle import load_bundle
from bubblebox_cal.bundle.format import make_bundle, with_validation, write_bundle
from bundle_helpers import stereo_rig
from sshd_helpers import Sshd

pytestmark = pytest.mark.xdist_group("sshd")

CLI = [sys.executable, "-m", "bubblebox_cal"]


@pytest.fixture(scope="module")
def sshd(tmp_path_factory):
    s = Sshd(tmp_path_factory.mktemp("sshd"))
    yield s
    s.stop()


def bundle(tmp_path, name, verdict="PASS"):
    doc = make_bundle(stereo_rig(), water=1.34, method="test", operator="tester", bundle_id=name)
    if verdict != "NOT_VALIDATED":
        doc = with_validation(doc, {"verdict": verdict, "reason": f"test {verdict}", "checks": [],
                                    "validated_utc": "2026-01-01T00:00:00Z", "profile": {"name": "test"}})
    write_bundle(doc, tmp_path / f"{name}.json")
    return tmp_path / f"{name}.json", doc["checksum"]["sha256"]


def cli(*args, env=None, check=None):
    p = subprocess.run(CLI + [str(a) for a in args], capture_output=True, text=True, env=env, timeout=120)
    if check is not None:
        assert p.returncode == check, p.stdout + p.stderr
    return p


def ssh_args(sshd):
    return ["-F", sshd.client_config]


def active_sha(target: Path):
    return load_bundle(target / "active").info.sha256


@pytest.fixture
def box(tmp_path):
    # a path a shell would mangle: spaces, $(...), quotes, a semicolon
    t = tmp_path / "box root" / "cal $(touch PWNED) ;'x"
    return t


def test_deploy_rollback_and_status_over_ssh(sshd, tmp_path, box):
    a, sha_a = bundle(tmp_path, "A")
    b, sha_b = bundle(tmp_path, "B")
    to = f"box:{box}"
    r = cli("deploy", a, "--to", to, *ssh_args(sshd), check=1)
    assert "does not exist" in r.stderr and "--init" in r.stderr and not box.exists()
    r = cli("deploy", "--rollback", "--to", to, *ssh_args(sshd), check=1)
    assert "nothing to roll back" in r.stderr and "--init" not in r.stderr and not box.exists()
    cli("deploy", a, "--to", to, *ssh_args(sshd), "--init", check=0)
    assert active_sha(box) == sha_a
    assert os.readlink(box / "active").startswith("bundles/000001-" + sha_a[:12])
    r = cli("deploy", b, "--to", to, *ssh_args(sshd), "--json", check=0)
    res = json.loads(r.stdout)
    assert res["active"]["bundle_id"] == "B" and res["active"]["intact"] and res["previous"].startswith("000001-")
    assert active_sha(box) == sha_b
    # the bytes on the box are the bytes we sent
    assert (box / "active" / "bundle.json").read_bytes() == b.read_bytes()
    st = json.loads(cli("deployed", "--on", to, *ssh_args(sshd), "--json", check=0).stdout)
    assert st["active"]["bundle_id"] == "B" and [e["bundle_id"] for e in st["entries"]] == ["A", "B"]
    # a box without that interpreter: the transfer fails, nothing changes
    r = cli("deploy", a, "--to", to, *ssh_args(sshd), "--remote-python", "/nonexistent/python3", check=1)
    assert "/nonexistent/python3" in r.stderr and active_sha(box) == sha_b
    cli("deploy", "--rollback", "--to", to, *ssh_args(sshd), check=0)
    assert active_sha(box) == sha_a
    r = cli("deploy", "--rollback", "--to", to, *ssh_args(sshd), check=1)
    assert "first one deployed" in r.stderr
    # nothing was ever evaluated by a shell
    assert not list(tmp_path.rglob("PWNED")) and not (Path.home() / "PWNED").exists()


def test_plain_options_target_and_wrong_host_key(sshd, tmp_path, box):
    a, sha_a = bundle(tmp_path, "A")
    base = ["-F", "/dev/null", "-i", sshd.user_key, "-o", "IdentitiesOnly=yes"]
    to = f"ssh://root@127.0.0.1:{sshd.port}{box}"
    r = cli("deploy", a, "--to", to, *base, "-o", f"UserKnownHostsFile={sshd.wrong_known_hosts}",
            "-o", f"GlobalKnownHostsFile={sshd.wrong_known_hosts}", check=1)
    assert "host key" in r.stderr.lower()
    assert not box.exists()  # the box was never touched
    r = cli("deploy", a, "--to", to, *base, "-o", "StrictHostKeyChecking=no", check=1)
    assert "unverified host keys" in r.stderr
    cli("deploy", a, "--to", to, *base, "-o", f"UserKnownHostsFile={sshd.known_hosts}",
        "-o", f"GlobalKnownHostsFile={sshd.known_hosts}", "--init", check=0)
    assert active_sha(box) == sha_a


def test_verdict_gates(sshd, tmp_path, box):
    to = f"box:{box}"
    for verdict in ("FAIL", "NOT_VALIDATED", "WARN"):
        f, _ = bundle(tmp_path, verdict.replace("_", "-"), verdict)
        r = cli("deploy", f, "--to", to, *ssh_args(sshd), "--init", check=1)
        assert "refused" in r.stderr and verdict in r.stderr
        assert not (box / "active").exists()
    for verdict in ("FAIL", "NOT_VALIDATED"):
        f, _ = bundle(tmp_path, verdict.replace("_", "-"), verdict)
        cli("deploy", f, "--to", to, *ssh_args(sshd), "--force", check=1)
    f, sha = bundle(tmp_path, "W", "WARN")
    cli("deploy", f, "--to", to, *ssh_args(sshd), "--force", "--init", check=0)
    assert active_sha(box) == sha
    assert json.loads((box / "active" / "deployed.json").read_text())["forced"] is True


def test_corrupt_bundle_is_not_deployed(tmp_path, box):
    f, _ = bundle(tmp_path, "A")
    f.write_text(f.read_text().replace("1200.0", "1200.5", 1))
    r = cli("deploy", f, "--to", box, check=2)
    assert "SHA-256" in r.stderr and not box.exists()


def test_keep_last_n_on_a_mounted_directory(tmp_path, box):
    from bubblebox_cal.bundle.deploy import deploy, parse_target
    shas = []
    for i in range(5):
        f, sha = bundle(tmp_path, f"K{i}")
        deploy(f, parse_target(str(box)), keep=2, init=i == 0)
        shas.append(sha)
    entries = sorted(p.name for p in (box / "bundles").iterdir())
    assert [e[:6] for e in entries] == ["000004", "000005"]
    assert [e[7:] for e in entries] == [shas[3][:12], shas[4][:12]]
    assert active_sha(box) == shas[4]
    # redeploying the active bundle changes nothing
    res = deploy(f, parse_target(str(box)), keep=2)
    assert res["changed"] is False


def lib_ssh(extra):
    from bubblebox_cal.bundle.deploy import SshOptions
    return SshOptions(config=str(extra[1])) if extra else None


def _interrupted(stage, to, extra, tmp_path, box, kill_remote):
    from bubblebox_cal.bundle.deploy import deploy, parse_target
    a, sha_a = bundle(tmp_path, "A")
    b, sha_b = bundle(tmp_path, "B")
    deploy(a, parse_target(to), ssh=lib_ssh(extra), init=True)
    pause = tmp_path / "paused.pid"
    env = dict(os.environ, BUBBLEBOX_DEPLOY_PAUSE_AT=stage, BUBBLEBOX_DEPLOY_PAUSE_FILE=str(pause))
    p = subprocess.Popen(CLI + ["deploy", str(b), "--to", to] + [str(x) for x in extra], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.monotonic() + 60
    while not (pause.exists() and pause.read_text()):
        assert p.poll() is None, p.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.02)
    pid = int(pause.read_text())
    os.kill(pid, signal.SIGKILL)  # the process doing the work at that stage (on the box, or the CLI)
    if kill_remote:
        os.killpg(p.pid, signal.SIGKILL)  # and the deploy command with its ssh client
    p.wait(60)
    return sha_a, sha_b


STAGES_BEFORE_SWITCH = ["uploaded", "verified", "stored", "linked"]


@pytest.mark.parametrize("stage", ["transfer"] + STAGES_BEFORE_SWITCH + ["switched"])
def test_killed_ssh_deploy_leaves_a_working_bundle(sshd, tmp_path, box, stage):
    to = f"box:{box}"
    sha_a, sha_b = _interrupted(stage, to, ssh_args(sshd), tmp_path, box, kill_remote=True)
    time.sleep(0.2)  # let the box side notice the dropped connection
    expected = sha_b if stage == "switched" else sha_a
    assert active_sha(box) == expected  # load_bundle checks schema + checksum of the active bundle
    from bubblebox_cal.bundle.deploy import deploy, deployed, parse_target
    st = deployed(parse_target(to), lib_ssh(ssh_args(sshd)))
    assert st["active"]["intact"] and st["active"]["content_sha256"] == expected
    # the next deploy cleans up and succeeds
    deploy(tmp_path / "B.json", parse_target(to), ssh=lib_ssh(ssh_args(sshd)))
    assert active_sha(box) == sha_b
    assert not [n for n in os.listdir(box / "bundles") if n.startswith(".")]
    assert not [n for n in os.listdir(box) if n.startswith(".active.tmp")]


@pytest.mark.parametrize("stage", STAGES_BEFORE_SWITCH)
def test_killed_local_deploy_leaves_the_previous_bundle(tmp_path, box, stage):
    sha_a, sha_b = _interrupted(stage, str(box), [], tmp_path, box, kill_remote=False)
    assert active_sha(box) == sha_a
    from bubblebox_cal.bundle.deploy import deploy, parse_target
    deploy(tmp_path / "B.json", parse_target(str(box)))
    assert active_sha(box) == sha_b


def test_box_side_repeats_the_gates_and_reports_damage(tmp_path, box):
    """The store on the box re-checks what landed (a sender that skipped the local gate is still refused), and
    `deployed` / `--rollback` notice a damaged bundle on the box."""
    import base64
    import hashlib

    from bubblebox_cal.bundle import store
    from bubblebox_cal.bundle.deploy import DeployError, deploy, deployed, parse_target, rollback
    w, _ = bundle(tmp_path, "W", "WARN")
    data = w.read_bytes()
    req = {"action": "deploy", "target": str(box), "data_b64": base64.b64encode(data).decode(),
           "sha256": hashlib.sha256(data).hexdigest()}
    res = store.run_request(req)
    assert not res["ok"] and "does not exist" in res["error"] and not box.exists()
    req["init"] = True
    res = store.run_request(req)
    assert not res["ok"] and "WARN bundle" in res["error"]
    res = store.run_request(dict(req, sha256="0" * 64))  # bytes that do not match what the sender meant
    assert not res["ok"] and "upload corrupted" in res["error"]
    assert not (box / "active").exists() and not [p for p in (box / "bundles").iterdir()]
    a, _ = bundle(tmp_path, "A")
    b, _ = bundle(tmp_path, "B")
    t = parse_target(str(box))
    deploy(a, t)
    deploy(b, t)
    first = sorted((box / "bundles").iterdir())[0] / "bundle.json"
    first.write_text(first.read_text().replace("1200.0", "1200.1", 1))  # bit rot in the rollback target
    with pytest.raises(DeployError, match="not rolling back"):
        rollback(t)
    active = box / "active" / "bundle.json"
    text = active.read_text()
    active.write_text(json.dumps(json.loads(text)))  # same content, re-serialized: not what was deployed
    st = deployed(t)
    assert st["active"]["intact"] is False and "changed after it was deployed" in st["active"]["problem"]
    r = cli("validate", box / "active", "--observations", tmp_path / "none.json", check=2)
    assert "never rewritten in place" in r.stderr
    active.write_text(text[:100])
    st = deployed(t)
    assert st["active"]["intact"] is False and "not valid JSON" in st["active"]["problem"]
    r = cli("deployed", "--on", box, check=1)
    assert "DAMAGED" in r.stdout


def test_concurrent_deploys_are_serialized(tmp_path, box):
    from bubblebox_cal.bundle.deploy import DeployError, deploy, parse_target
    a, sha_a = bundle(tmp_path, "A")
    b, _ = bundle(tmp_path, "B")
    pause = tmp_path / "paused.pid"
    env = dict(os.environ, BUBBLEBOX_DEPLOY_PAUSE_AT="uploaded", BUBBLEBOX_DEPLOY_PAUSE_FILE=str(pause))
    p = subprocess.Popen(CLI + ["deploy", str(a), "--to", str(box), "--init"], env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while not (pause.exists() and pause.read_text()):
            assert p.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
        with pytest.raises(DeployError, match="another deploy is running"):
            deploy(b, parse_target(str(box)))
    finally:
        p.kill()
        p.wait(30)
    deploy(b, parse_target(str(box)))  # the killed holder's lock went with it


def _unknown_host_config(sshd, tmp_path, body):
    """An ssh -F file for Host `box` whose known_hosts does not have the box's key, plus `body`."""
    empty = tmp_path / "empty_known_hosts"
    empty.write_text("")
    cfg = tmp_path / "ssh_config_unknown"
    cfg.write_text(f"{body}\nHost box\n  HostName 127.0.0.1\n  Port {sshd.port}\n  User root\n"
                   f"  IdentityFile {sshd.user_key}\n  IdentitiesOnly yes\n  UserKnownHostsFile {empty}\n"
                   f"  GlobalKnownHostsFile {empty}\n")
    return cfg, empty


# every spelling that makes ssh accept an unknown host key, through each way options reach ssh
BYPASSES = [
    ["-o", 'StrictHostKeyChecking="no"'],
    ["-o", "StrictHostKeyChecking\tno"],
    ["-o", "StrictHostKeyChecking = no"],
    ["-o", "stricthostkeychecking=OFF"],
    ["-o", "StrictHostKeyChecking=false"],
    ["-o", "StrictHostKeyChecking accept-new"],
    ["-o", '"StrictHostKeyChecking" "accept-new"'],
    ["-o", "UserKnownHostsFile=/dev/null"],
    ["-o", 'UserKnownHostsFile "/dev/null"'],
]
CONFIG_BYPASSES = [
    "Host *\n  StrictHostKeyChecking no",
    'Host box\n  StrictHostKeyChecking "accept-new"',
    "Match originalhost box\n  StrictHostKeyChecking=no",
    "INCLUDE",  # replaced by an Include of a file that says `StrictHostKeyChecking no`
]


@pytest.mark.parametrize("how", range(len(BYPASSES) + len(CONFIG_BYPASSES)))
def test_host_key_check_cannot_be_bypassed(sshd, tmp_path, box, how):
    """Decided from `ssh -G` (what ssh will do), not from the option text: nothing reaches the unknown host,
    nothing is deployed, known_hosts stays empty."""
    a, _ = bundle(tmp_path, "A")
    if how < len(BYPASSES):
        cfg, empty = _unknown_host_config(sshd, tmp_path, "")
        extra = BYPASSES[how]
    else:
        body = CONFIG_BYPASSES[how - len(BYPASSES)]
        if body == "INCLUDE":
            inc = tmp_path / "included.conf"
            inc.write_text("StrictHostKeyChecking\tno\n")
            body = f"Include {inc}"
        cfg, empty = _unknown_host_config(sshd, tmp_path, body)
        extra = []
    r = cli("deploy", a, "--to", f"box:{box}", "-F", cfg, *extra, "--init", check=1)
    assert "never deploys that way" in r.stderr, r.stderr
    assert not box.exists() and empty.read_text() == ""
    if not extra:  # from the configuration: an explicit -o StrictHostKeyChecking=yes wins, the unknown key is refused
        r = cli("deploy", a, "--to", f"box:{box}", "-F", cfg, "-o", "StrictHostKeyChecking=yes", "--init", check=1)
        assert "has no key for this host" in r.stderr and not box.exists() and empty.read_text() == ""


def test_unknown_host_is_refused_with_the_right_hint(sshd, tmp_path, box):
    """ssh's default (ask) is run as StrictHostKeyChecking=yes: a never-seen host is refused, and the hint says
    it is unknown (not that its key changed)."""
    a, _ = bundle(tmp_path, "A")
    cfg, empty = _unknown_host_config(sshd, tmp_path, "")
    for extra in ([], ["--interactive"], ["-o", "StrictHostKeyChecking=yes"]):
        r = cli("deploy", a, "--to", f"box:{box}", "-F", cfg, *extra, "--init", check=1)
        assert "has no key for this host" in r.stderr and "reinstalled" not in r.stderr, r.stderr
        assert not box.exists() and empty.read_text() == ""
    r = cli("deploy", a, "--to", f"box:{box}", "-F", sshd.client_config, "-o", f"UserKnownHostsFile="
            f"{sshd.wrong_known_hosts}", "-o", f"GlobalKnownHostsFile={sshd.wrong_known_hosts}", "--init", check=1)
    assert "reinstalled" in r.stderr and not box.exists()
    r = cli("deploy", a, "--to", f"box:{box}", "-F", cfg, "-o", "NoSuchOption=1", "--init", check=1)
    assert "ssh rejects these options" in r.stderr and "nosuchoption" in r.stderr.lower()


def _children(pid):
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        out += [int(c) for c in (task / "children").read_text().split()]
    return out


def _gone(pid):
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] in "ZX"
    except FileNotFoundError:
        return True


def test_killed_deploy_leaves_no_ssh_child_and_no_switch(sshd, tmp_path, box):
    """SIGKILL of the deploy command alone: its ssh client dies with it (PR_SET_PDEATHSIG), and the box-side
    process, finding nobody to report to, does not switch."""
    from bubblebox_cal.bundle.deploy import deploy, parse_target
    to = f"box:{box}"
    a, sha_a = bundle(tmp_path, "A")
    b, _ = bundle(tmp_path, "B")
    deploy(a, parse_target(to), ssh=lib_ssh(ssh_args(sshd)), init=True)
    pause = tmp_path / "paused.pid"
    env = dict(os.environ, BUBBLEBOX_DEPLOY_PAUSE_AT="stored", BUBBLEBOX_DEPLOY_PAUSE_FILE=str(pause),
               BUBBLEBOX_DEPLOY_PAUSE_SECONDS="1.5")
    p = subprocess.Popen(CLI + ["deploy", str(b), "--to", to, *map(str, ssh_args(sshd))], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while not (pause.exists() and pause.read_text()):
        assert p.poll() is None, p.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.02)
    remote = int(pause.read_text())
    kids = _children(p.pid)
    assert kids and all("ssh" in Path(f"/proc/{k}/cmdline").read_text() for k in kids)
    p.kill()
    p.wait(30)
    deadline = time.monotonic() + 10
    while not all(_gone(k) for k in kids):
        assert time.monotonic() < deadline, "the ssh child outlived the killed deploy"
        time.sleep(0.02)
    deadline = time.monotonic() + 30
    while not _gone(remote):  # the box side wakes up, finds the client gone, stops
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert active_sha(box) == sha_a


def test_box_side_killed_is_reported_as_such(sshd, tmp_path, box):
    sha_a, _ = _interrupted("verified", f"box:{box}", ssh_args(sshd), tmp_path, box, kill_remote=False)
    # _interrupted waited for the CLI; run it again to read its message
    pause = tmp_path / "paused.pid"
    pause.unlink()
    env = dict(os.environ, BUBBLEBOX_DEPLOY_PAUSE_AT="verified", BUBBLEBOX_DEPLOY_PAUSE_FILE=str(pause))
    p = subprocess.Popen(CLI + ["deploy", str(tmp_path / "B.json"), "--to", f"box:{box}",
                                *map(str, ssh_args(sshd))], env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not (pause.exists() and pause.read_text()):
        assert p.poll() is None and time.monotonic() < deadline
        time.sleep(0.02)
    os.kill(int(pause.read_text()), signal.SIGKILL)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 1
    assert "stopped before reporting a result" in err and "could not connect" not in err, err
    assert active_sha(box) == sha_a
