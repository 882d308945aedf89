"""Deploying a bundle to the box: over OpenSSH (`user@host:/path`) or to a mounted directory.

The work on the target is done by store.py. For an ssh target, canonical.py + store.py + one request are
piped to `python3 -` on the box through the user's own `ssh` (argument list, no local shell; `-i`, `-o`,
`-F` and ~/.ssh/config apply). Before connecting, `ssh -G` with the very same arguments tells what ssh will
do; anything but a verified host key (StrictHostKeyChecking yes, or ssh's default ask, which the real
command turns into yes; no /dev/null known_hosts) is refused, however the option was spelled and wherever
it came from (-o, -F, Include, Match). The remote command is a constant; paths travel inside the request as
data, never through a shell.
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


_VERIFY_HINT = ("Add the box's host key to known_hosts (ssh-keyscan, then compare its fingerprint with the "
                "box's) or point -o UserKnownHostsFile=FILE at one")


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

    def _args(self, t: Target, *, strict: bool) -> list[str]:
        """ssh's arguments up to the host. `strict` puts StrictHostKeyChecking=yes first (ssh keeps the first
        value it obtains, so nothing later can relax it)."""
        args = []
        if self.config:
            args += ["-F", self.config]
        if self.identity:
            args += ["-i", self.identity]
        if strict:
            args += ["-o", "StrictHostKeyChecking=yes"]
        if self.batch:
            args += ["-o", "BatchMode=yes"]
        for o in self.options:
            args += ["-o", o]
        if t.port:
            args += ["-p", str(t.port)]
        if t.user:
            args += ["-l", t.user]
        return args

    def effective(self, t: Target, *, strict: bool = False) -> dict[str, list[str]]:
        """What ssh will use for this target: `ssh -G` with the same arguments, {keyword: [values]}."""
        cmd = ["ssh", "-G"] + self._args(t, strict=strict) + ["--", t.host]
        try:
            p = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, timeout=30)
        except FileNotFoundError:
            raise DeployError("the OpenSSH client `ssh` is not installed (Debian: apt-get install openssh-client)")
        except subprocess.TimeoutExpired:
            raise DeployError(f"`ssh -G` did not answer within 30 s for {t}; check your ssh configuration "
                              "(a Match exec that hangs?)")
        if p.returncode != 0:
            msg = p.stderr.decode("utf-8", "replace").strip()
            raise DeployError(f"ssh rejects these options for {t} (nothing was sent): {msg[-800:] or '(no message)'}"
                              "; check -o/-F/-i and your ~/.ssh/config")
        out: dict[str, list[str]] = {}
        for line in p.stdout.decode("utf-8", "replace").splitlines():
            key, _, value = line.partition(" ")
            out.setdefault(key.lower(), []).append(value)
        return out

    def check_host_keys(self, t: Target) -> None:
        """Raise DeployError unless ssh, with these arguments, accepts only host keys it already knows."""
        for strict in (False, True):
            eff = self.effective(t, strict=strict)
            shkc = (eff.get("stricthostkeychecking") or ["ask"])[0].lower()
            # "ask" (ssh's default) is fine: the real command puts StrictHostKeyChecking=yes first
            if shkc != "true" and (strict or shkc != "ask"):
                shown = {"false": "no", "true": "yes"}.get(shkc, shkc)
                raise DeployError(f"ssh would run with StrictHostKeyChecking {shown} for {t} (from your -o/-F "
                                  "options or ssh configuration), which accepts unverified host keys; bubblebox "
                                  f"never deploys that way. {_VERIFY_HINT}; if it comes from your ssh "
                                  "configuration, -o StrictHostKeyChecking=yes overrides it for this deploy")
            files = " ".join(eff.get("userknownhostsfile", [])).split()
            if "/dev/null" in files:
                raise DeployError(f"ssh would run with UserKnownHostsFile /dev/null for {t}, which hides the "
                                  f"known host keys; bubblebox never deploys that way. {_VERIFY_HINT}")

    def command(self, t: Target) -> list[str]:
        """The ssh command for a request; refuses (DeployError) anything that would not verify the host key."""
        self.check_host_keys(t)
        # the remote command is constant; ssh hands it to the remote shell, so quote the interpreter name
        return ["ssh"] + self._args(t, strict=True) + ["--", t.host, shlex.quote(self.remote_python) + " -"]


_STARTED = "BUBBLEBOX-STARTED"
_RESULT = "BUBBLEBOX-RESULT "


def _remote_program(req: dict) -> bytes:
    here = Path(__file__).parent
    head = f"import sys as _s\n_s.stdout.write({_STARTED!r} + '\\n')\n_s.stdout.flush()\n"
    src = (here / "canonical.py").read_text() + "\n" + (here / "store.py").read_text()
    tail = ("\nimport json as _json, sys as _sys\n"
            f"_REQUEST = _json.loads({json.dumps(req)!r})\n"
            "_result = run_request(_REQUEST)\n"
            f"_sys.stdout.write('\\n' + {_RESULT!r} + _json.dumps(_result) + '\\n')\n"
            "_sys.exit(0 if _result.get('ok') else 3)\n")
    return (head + src + tail).encode("utf-8")


def _die_with_parent():
    """A preexec_fn that makes the child get SIGKILL when this process dies (Linux PR_SET_PDEATHSIG), so a
    killed deploy never leaves an ssh client finishing the job unseen. None where prctl is unavailable."""
    try:
        import ctypes
        import signal
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError, ImportError):
        return None
    parent = os.getpid()

    def preexec():
        prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the parent died before prctl took effect
            os._exit(1)
    return preexec


def _pause_hook(req: dict) -> dict:
    """Test hook: BUBBLEBOX_DEPLOY_PAUSE_AT=STAGE and BUBBLEBOX_DEPLOY_PAUSE_FILE=FILE make the process that
    reaches STAGE write its pid to FILE and sleep (BUBBLEBOX_DEPLOY_PAUSE_SECONDS, default 120), so a test can
    kill it exactly there."""
    stage = os.environ.get("BUBBLEBOX_DEPLOY_PAUSE_AT")
    if stage:
        req["pause_at"] = {"stage": stage, "file": os.environ["BUBBLEBOX_DEPLOY_PAUSE_FILE"],
                           "seconds": float(os.environ.get("BUBBLEBOX_DEPLOY_PAUSE_SECONDS", 120))}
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
    # the box aborts before switching if this side is gone (it cannot tell anyone otherwise)
    req = dict(req, orphan_check=True)
    program = _remote_program(req)
    cmd = ssh.command(t)
    try:
        p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             close_fds=True, preexec_fn=_die_with_parent())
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
                          f"unless `bubblebox-cal deployed --on {t}` says so")
    text = out.decode("utf-8", "replace")
    for line in reversed(text.splitlines()):
        if line.startswith(_RESULT):
            try:
                return json.loads(line[len(_RESULT):])
            except ValueError:
                break
    msg = err.decode("utf-8", "replace").strip()
    low = msg.lower()
    said = f" ssh said: {msg[-800:]}" if msg else ""
    if _STARTED in text:
        raise DeployError(f"{t}: the bubblebox process on the box stopped before reporting a result (killed, out "
                          f"of memory, or the box rebooted; ssh exited with {p.returncode}).{said} The previous "
                          "bundle stays active unless the switch had already happened: check with "
                          f"`bubblebox-cal deployed --on {t}`, then deploy again")
    if "identification has changed" in low or "host key for" in low and "has changed" in low:
        hint = (" — the box's host key is not the one in your known_hosts: if the box was reinstalled, verify "
                "its new fingerprint out of band and update known_hosts; otherwise do not deploy")
    elif "host key is known" in low or "host key verification failed" in low:
        hint = (" — your known_hosts has no key for this host (never connected from here?). Get it with "
                "`ssh-keyscan HOST`, compare its fingerprint with the box's own (`ssh-keygen -lf "
                "/etc/ssh/ssh_host_ed25519_key.pub` on the box's console), then add it to known_hosts")
    elif p.returncode == 255:
        hint = " — ssh could not connect or log in (check the host, port, user, key and known_hosts)"
    elif "not found" in low or "no such file" in low:
        hint = f" — is {ssh.remote_python!r} installed on the box? (--remote-python PATH)"
    else:
        hint = ""
    raise DeployError(f"{t}: ssh exited with {p.returncode}{hint}.{said or ' ssh said nothing.'}")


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
           ssh: SshOptions | None = None, init: bool = False) -> dict:
    """Check the bundle here (schema, checksum, verdict), then upload, verify and activate it on the target.
    The target must already be a store (a directory with bundles/) unless `init` creates it."""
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
           "deployed_from": socket.gethostname(), "source_path": str(f.resolve()), "init": init}
    return request(target, req, ssh)


def rollback(target: Target, ssh: SshOptions | None = None) -> dict:
    return request(target, {"action": "rollback"}, ssh)


def deployed(target: Target, ssh: SshOptions | None = None) -> dict:
    return request(target, {"action": "status"}, ssh)


__all__ = ["Target", "SshOptions", "parse_target", "deploy", "rollback", "deployed", "DeployError",
           "DeployRefused", "check_deployable", "BundleError", "bundle_file"]
