"""Deploying a bundle to the box: over OpenSSH (`user@host:/path`) or to a mounted directory.

The work on the target is done by store.py. For an ssh target, canonical.py + store.py + one request are
piped to `python3 -` on the box through the user's own `ssh` (argument list, no local shell; host keys are
checked exactly as the user's ssh checks them — we never weaken StrictHostKeyChecking; `-i`, `-o`, `-F` and
~/.ssh/config apply). The remote command is a constant; paths travel inside the request as data, never
through a shell.
"""
from __future__ import annotations

import base64
import dataclasses
import getpass
import hashlib
import json
import os
import re
import shlex
import socket
import subprocess
from pathlib import Path

from bubblebox_cal.bundle import store
from bubblebox_cal.bundle.errors import BundleError
from bubblebox_cal.bundle.format import bundle_file, read_bundle
from bubblebox_core.errors import BubbleboxError


class DeployError(BubbleboxError):
    """The deploy, rollback or status request failed; nothing was changed unless the message says so."""
    exit_code = 1  # the deploy ran and did not complete: a failed operation, not bad input


class DeployRefused(DeployError):
    """The bundle's verdict does not allow deploying it (FAIL, NOT_VALIDATED, WARN without force)."""


# options that would make ssh accept an unknown or changed host key: never allowed
_UNSAFE = re.compile(r"^\s*(stricthostkeychecking\s*[= ]\s*(no|off|false|accept-new)"
                     r"|userknownhostsfile\s*[= ]\s*/dev/null)\s*$", re.I)


@dataclasses.dataclass(frozen=True)
class Target:
    """A deploy target: local directory (`host` None) or `[user@]host:path` / `ssh://[user@]host[:port]/path`."""
    path: str
    host: str | None = None
    user: str | None = None
    port: int | None = None

    @property
    def remote(self) -> bool:
        return self.host is not None

    def __str__(self):
        if not self.remote:
            return self.path
        return f"{self.user + '@' if self.user else ''}{self.host}:{self.path}"


def parse_target(text: str) -> Target:
    """`/mnt/box/cal` (local), `user@host:/opt/cal`, `host:cal` (relative to the remote home),
    `ssh://user@host:2222/opt/cal`. Like scp, a colon before the first slash means a remote host."""
    m = re.fullmatch(r"ssh://(?:([^@/]+)@)?(\[[^\]]+\]|[^:/]+)(?::(\d+))?(/.*)", text)
    if m:
        return Target(m[4], m[2].strip("[]"), m[1], int(m[3]) if m[3] else None)
    m = re.fullmatch(r"(?:([^@/:]+)@)?(\[[^\]]+\]|[^:/]+):(.*)", text)
    if m and not os.path.exists(text):
        if not m[3]:
            raise DeployError(f"target {text!r}: give a directory after the colon, e.g. {text}/opt/bubblebox/cal")
        return Target(m[3], m[2].strip("[]"), m[1])
    return Target(text)


@dataclasses.dataclass(frozen=True)
class SshOptions:
    """How to reach a remote target. Everything else comes from the user's ssh configuration."""
    identity: str | None = None
    config: str | None = None
    options: tuple[str, ...] = ()
    remote_python: str = "python3"
    batch: bool = True
    timeout_s: float = 120.0

    def command(self, t: Target) -> list[str]:
        for o in self.options:
            if _UNSAFE.match(o):
                raise DeployError(f"ssh option {o!r} would accept unverified host keys; bubblebox never deploys "
                                  "that way. Add the box's host key to known_hosts (ssh-keyscan, then compare "
                                  "its fingerprint with the box's) or point -o UserKnownHostsFile=FILE at one")
        cmd = ["ssh"]
        if self.config:
            cmd += ["-F", self.config]
        if self.identity:
            cmd += ["-i", self.identity]
        if self.batch:
            cmd += ["-o", "BatchMode=yes"]
        for o in self.options:
            cmd += ["-o", o]
        if t.port:
            cmd += ["-p", str(t.port)]
        if t.user:
            cmd += ["-l", t.user]
        # the remote command is constant; ssh hands it to the remote shell, so quote the interpreter name
        cmd += ["--", t.host, shlex.quote(self.remote_python) + " -"]
        return cmd


def _remote_program(req: dict) -> bytes:
    here = Path(__file__).parent
    src = (here / "canonical.py").read_text() + "\n" + (here / "store.py").read_text()
    tail = ("\nimport json as _json, sys as _sys\n"
            f"_REQUEST = _json.loads({json.dumps(req)!r})\n"
            "_result = run_request(_REQUEST)\n"
            "_sys.stdout.write('\\nBUBBLEBOX-RESULT ' + _json.dumps(_result) + '\\n')\n"
            "_sys.exit(0 if _result.get('ok') else 3)\n")
    return (src + tail).encode("utf-8")


def _pause_hook(req: dict) -> dict:
    """Test hook: BUBBLEBOX_DEPLOY_PAUSE_AT=STAGE and BUBBLEBOX_DEPLOY_PAUSE_FILE=FILE make the process that
    reaches STAGE write its pid to FILE and sleep, so a test can kill it exactly there."""
    stage = os.environ.get("BUBBLEBOX_DEPLOY_PAUSE_AT")
    if stage:
        req["pause_at"] = {"stage": stage, "file": os.environ["BUBBLEBOX_DEPLOY_PAUSE_FILE"]}
    return req


def request(t: Target, req: dict, ssh: SshOptions | None = None) -> dict:
    """Run one store request on the target and return its result (raises DeployError on failure)."""
    req = _pause_hook(dict(req, target=t.path))
    if not t.remote:
        res = store.run_request(req)
    else:
        res = _ssh_request(t, req, ssh or SshOptions())
    if not res.get("ok"):
        raise DeployError(f"{t}: {res.get('error')}")
    return res


def _ssh_request(t: Target, req: dict, ssh: SshOptions) -> dict:
    program = _remote_program(req)
    cmd = ssh.command(t)
    try:
        p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             close_fds=True)
    except FileNotFoundError:
        raise DeployError("the OpenSSH client `ssh` is not installed (Debian: apt-get install openssh-client)")
    pause = req.get("pause_at") or {}
    try:
        if pause.get("stage") == "transfer":  # test hook: stop half-way through the upload
            p.stdin.write(program[: len(program) // 2])
            p.stdin.flush()
            store._fault(req, "transfer")
        out, err = p.communicate(program, timeout=ssh.timeout_s)
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
        raise DeployError(f"{t}: no answer from the box within {ssh.timeout_s:.0f} s; nothing was switched "
                          "unless `bubblebox-cal deployed --on` says so")
    text = out.decode("utf-8", "replace")
    for line in reversed(text.splitlines()):
        if line.startswith("BUBBLEBOX-RESULT "):
            return json.loads(line[len("BUBBLEBOX-RESULT "):])
    msg = err.decode("utf-8", "replace").strip()
    hint = ""
    if "host key" in msg.lower() or "identification has changed" in msg.lower():
        hint = (" — the box's host key is not the one in your known_hosts: if the box was reinstalled, verify "
                "its new fingerprint out of band and update known_hosts; otherwise do not deploy")
    elif p.returncode == 255:
        hint = " — ssh could not connect or log in (check the host, port, user, key and known_hosts)"
    elif "not found" in msg:
        hint = f" — is {ssh.remote_python!r} installed on the box? (--remote-python PATH)"
    raise DeployError(f"{t}: ssh exited with {p.returncode}{hint}. ssh said: {msg[-800:] or '(nothing)'}")


def check_deployable(doc: dict, *, force: bool = False) -> None:
    """Raise DeployRefused unless the bundle's verdict allows deploying it."""
    v = doc["validation"]
    verdict = v["verdict"]
    if verdict == "FAIL":
        raise DeployRefused(f"bundle {doc['bundle_id']} FAILED validation ({v['reason']}); it will not be "
                            "deployed. Recalibrate or investigate with `bubblebox-cal validate`")
    if verdict == "NOT_VALIDATED":
        raise DeployRefused(f"bundle {doc['bundle_id']} is NOT_VALIDATED ({v['reason']}); run "
                            "`bubblebox-cal validate BUNDLE --session SESSION --target SPEC` first")
    if verdict == "WARN" and not force:
        raise DeployRefused(f"bundle {doc['bundle_id']} has verdict WARN ({v['reason']}); deploy it anyway "
                            "only with --force")


def deploy(bundle_path, target: Target, *, force: bool = False, keep: int = 5,
           ssh: SshOptions | None = None) -> dict:
    """Check the bundle here (schema, checksum, verdict), then upload, verify and activate it on the target."""
    if keep < 1:
        raise DeployError("--keep must be at least 1")
    doc, f = read_bundle(bundle_path)
    check_deployable(doc, force=force)
    data = f.read_bytes()
    try:
        user = getpass.getuser()
    except (KeyError, OSError):  # no login name and no passwd entry (containers)
        user = None
    req = {"action": "deploy", "data_b64": base64.b64encode(data).decode("ascii"),
           "sha256": hashlib.sha256(data).hexdigest(), "keep": keep, "force": force, "deployed_by": user,
           "deployed_from": socket.gethostname(), "source_path": str(f.resolve())}
    return request(target, req, ssh)


def rollback(target: Target, ssh: SshOptions | None = None) -> dict:
    return request(target, {"action": "rollback"}, ssh)


def deployed(target: Target, ssh: SshOptions | None = None) -> dict:
    return request(target, {"action": "status"}, ssh)


__all__ = ["Target", "SshOptions", "parse_target", "deploy", "rollback", "deployed", "DeployError",
           "DeployRefused", "check_deployable", "BundleError", "bundle_file"]
