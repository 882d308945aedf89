"""The bundle store on the box: deploy (atomic), rollback, status. Standard library only.

This file runs in two ways: imported, for `deploy --to /mounted/path`; and sent verbatim (after
canonical.py) over ssh to `python3 -` on the box for `deploy --to user@host:/path`, so the very same code
does the work on both. Keep it Python 3.7 compatible, stdlib only, and free of package-relative imports
except the guarded one below.

Layout of a target directory (docs/deploy.md)::

    TARGET/active -> bundles/000007-3fa4c1d29b0e   symlink, switched by rename(2): the box loads TARGET/active
    TARGET/bundles/000007-3fa4c1d29b0e/bundle.json the bundle, byte for byte as uploaded
    TARGET/bundles/000007-3fa4c1d29b0e/deployed.json  {deployed_utc, previous, sha256, verdict, ...}
    TARGET/bundles/.incoming-*                     uploads in progress (or interrupted; removed next time)
    TARGET/.lock                                   flock against concurrent deploys

A deploy: write bundles/.incoming-X/bundle.json + fsync, read it back and check the SHA-256 of the bytes and
the bundle's own content checksum, write deployed.json, rename the directory to bundles/NNNNNN-SHA12, make a
temporary symlink and rename it over `active`, fsync. Until that last rename the previous bundle is active
and untouched; after it, the new one is complete. Rollback follows deployed.json's `previous`.
"""
import base64
import datetime
import errno
import fcntl
import hashlib
import json
import os
import re
import shutil
import socket
import sys
import time

try:
    from bubblebox_cal.bundle.canonical import checksum_problem
except ImportError:  # running on the box as one program, canonical.py prepended
    pass

ACTIVE = "active"
BUNDLES = "bundles"
BUNDLE_FILE = "bundle.json"
META_FILE = "deployed.json"
ENTRY_RE = re.compile(r"^(\d{6})-([0-9a-f]{12})$")
STAGES = ("uploaded", "verified", "stored", "linked", "switched")


class StoreError(Exception):
    """A deploy/rollback/status on the target cannot be done; the message says why and what to do."""


def _utc():
    return datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _fsync_dir(path):
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_durable(path, data):
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _fault(req, stage):
    """Test hook: pause at a named stage so a test can kill this process there (docs/deploy.md)."""
    fault = req.get("pause_at")
    if fault and fault.get("stage") == stage:
        with open(fault["file"], "w") as f:
            f.write(str(os.getpid()))
        time.sleep(float(fault.get("seconds", 120)))


def _entries(bundles):
    """[(seq, name)] of complete entries, oldest first."""
    out = []
    try:
        names = os.listdir(bundles)
    except FileNotFoundError:
        return out
    for n in names:
        m = ENTRY_RE.match(n)
        if m and os.path.isfile(os.path.join(bundles, n, BUNDLE_FILE)):
            out.append((int(m.group(1)), n))
    return sorted(out)


def _active_name(target):
    link = os.path.join(target, ACTIVE)
    try:
        dest = os.readlink(link)
    except FileNotFoundError:
        return None
    except OSError as e:
        if e.errno == errno.EINVAL:
            raise StoreError("%s exists but is not a symlink; move it away (the store manages it)" % link)
        raise
    name = os.path.basename(dest.rstrip("/"))
    return name


def _meta(target, name):
    try:
        with open(os.path.join(target, BUNDLES, name, META_FILE), "rb") as f:
            meta = json.loads(f.read().decode("utf-8"))
        return meta if isinstance(meta, dict) else {}
    except (OSError, ValueError, RecursionError):
        return {}


def _check_bundle_bytes(data, where):
    """(doc, None) or (None, problem) for the bytes of a bundle file."""
    try:
        doc = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        return None, "%s is not valid JSON (%s)" % (where, e)
    if not isinstance(doc, dict) or doc.get("format") != "bubblebox-calibration-bundle":
        return None, "%s is not a bubblebox calibration bundle" % where
    try:
        problem = checksum_problem(doc)
    except RecursionError:
        problem = "nested too deeply to be a bundle"
    if problem:
        return None, "%s: %s" % (where, problem)
    v = doc.get("validation")
    if not isinstance(v, dict) or v.get("verdict") not in ("PASS", "WARN", "FAIL", "NOT_VALIDATED") \
            or not isinstance(doc.get("bundle_id"), str):
        return None, "%s has no validation.verdict or bundle_id; it is not a complete bundle" % where
    return doc, None


class _Lock:
    def __init__(self, target):
        self.path = os.path.join(target, ".lock")

    def __enter__(self):
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self.fd)
            raise StoreError("another deploy is running on %s (it holds %s); wait for it" % (
                os.path.dirname(self.path), self.path))
        return self

    def __exit__(self, *exc):
        os.close(self.fd)


def _cleanup(target, bundles):
    """Remove interrupted uploads and stray temporary links (never a complete entry)."""
    removed = []
    for n in os.listdir(bundles):
        if n.startswith(".incoming-"):
            shutil.rmtree(os.path.join(bundles, n), ignore_errors=True)
            removed.append(n)
    for n in os.listdir(target):
        if n.startswith(".active.tmp-"):
            try:
                os.unlink(os.path.join(target, n))
                removed.append(n)
            except OSError:
                pass
    return removed


def _switch(target, name, req):
    """Point `active` at bundles/NAME atomically: temp symlink + rename(2) + fsync of the directory."""
    tmp = os.path.join(target, ".active.tmp-%d-%s" % (os.getpid(), os.urandom(3).hex()))
    os.symlink(os.path.join(BUNDLES, name), tmp)
    _fault(req, "linked")
    os.replace(tmp, os.path.join(target, ACTIVE))
    _fsync_dir(target)


def _prune(target, keep):
    """Keep the newest `keep` entries, the active one and its rollback target."""
    bundles = os.path.join(target, BUNDLES)
    entries = _entries(bundles)
    active = _active_name(target)
    protect = {active, _meta(target, active).get("previous") if active else None}
    newest = {n for _, n in entries[-keep:]} if keep > 0 else set()
    removed = []
    for _, n in entries:
        if n not in newest and n not in protect:
            shutil.rmtree(os.path.join(bundles, n), ignore_errors=True)
            removed.append(n)
    if removed:
        _fsync_dir(bundles)
    return removed


def _prepare(target, init=False):
    """The store's absolute path. Only `init` creates it: a mistyped path or an unmounted medium must not
    quietly receive the bundle instead of the box."""
    target = os.path.abspath(os.path.expanduser(target))
    if os.path.exists(target) and not os.path.isdir(target):
        raise StoreError("%s is not a directory; give the deploy target directory" % target)
    if not os.path.isdir(os.path.join(target, BUNDLES)):
        if not init:
            what = "is not a bundle store (no %s/ inside)" % BUNDLES if os.path.isdir(target) else "does not exist"
            raise StoreError("%s %s; nothing was written. Check the path (is the medium mounted?), or pass "
                             "--init to create a new store there" % (target, what))
        os.makedirs(os.path.join(target, BUNDLES), exist_ok=True)
    return target


def _client_present(req):
    """Over ssh: write a line the deploying side would read; if it is gone (killed), stop before switching
    rather than change the box with nobody told."""
    if not req.get("orphan_check"):
        return
    try:
        sys.stdout.write("BUBBLEBOX-SWITCHING\n")
        sys.stdout.flush()
    except (OSError, ValueError):
        raise StoreError("the deploying computer went away before the switch; the new bundle is stored but "
                         "not active, nothing changed")


def deploy(req):
    target = _prepare(req["target"], bool(req.get("init")))
    bundles = os.path.join(target, BUNDLES)
    data = base64.b64decode(req["data_b64"])
    with _Lock(target):
        cleaned = _cleanup(target, bundles)
        active = _active_name(target)
        active_meta = _meta(target, active) if active else {}
        if active and active_meta.get("sha256") == req["sha256"]:
            return dict(status(target), action="deploy", changed=False, cleaned=cleaned,
                        message="this bundle is already active on %s; nothing changed" % target)
        incoming = os.path.join(bundles, ".incoming-%d-%s" % (os.getpid(), os.urandom(4).hex()))
        os.mkdir(incoming)
        path = os.path.join(incoming, BUNDLE_FILE)
        _write_durable(path, data)
        _fault(req, "uploaded")
        # verify what landed on the box's disk, not what we meant to send
        with open(path, "rb") as f:
            landed = f.read()
        got = hashlib.sha256(landed).hexdigest()
        if got != req["sha256"]:
            shutil.rmtree(incoming, ignore_errors=True)
            raise StoreError("upload corrupted: the file on %s hashes to %s, expected %s; nothing changed, "
                             "deploy again" % (socket.gethostname(), got, req["sha256"]))
        doc, problem = _check_bundle_bytes(landed, path)
        if problem:
            shutil.rmtree(incoming, ignore_errors=True)
            raise StoreError("refusing to activate: %s; nothing changed" % problem)
        verdict = doc["validation"]["verdict"]
        if verdict in ("FAIL", "NOT_VALIDATED") or (verdict == "WARN" and not req.get("force")):
            shutil.rmtree(incoming, ignore_errors=True)
            raise StoreError("refusing to activate a %s bundle on the box%s" % (
                verdict, " without --force" if verdict == "WARN" else ""))
        _fault(req, "verified")
        meta = {"deployed_utc": _utc(), "previous": active, "sha256": got,
                "content_sha256": doc["checksum"]["sha256"], "bundle_id": doc["bundle_id"], "verdict": verdict,
                "forced": bool(req.get("force")), "deployed_by": req.get("deployed_by"),
                "deployed_from": req.get("deployed_from"), "source_path": req.get("source_path")}
        _write_durable(os.path.join(incoming, META_FILE), json.dumps(meta, indent=1).encode("utf-8"))
        _fsync_dir(incoming)
        seq = max([s for s, _ in _entries(bundles)] or [0]) + 1
        name = "%06d-%s" % (seq, doc["checksum"]["sha256"][:12])
        os.rename(incoming, os.path.join(bundles, name))
        _fsync_dir(bundles)
        _fault(req, "stored")
        _client_present(req)
        _switch(target, name, req)
        _fault(req, "switched")
        pruned = _prune(target, int(req.get("keep", 5)))
        return dict(status(target), action="deploy", changed=True, previous=active, pruned=pruned,
                    cleaned=cleaned, message="activated %s on %s" % (name, target))


def rollback(req):
    t = os.path.abspath(os.path.expanduser(req["target"]))
    if not os.path.isdir(os.path.join(t, BUNDLES)):
        raise StoreError("%s is not a bundle store (nothing was ever deployed there); nothing to roll back. "
                         "Check the path (is the medium mounted?)" % t)
    target = _prepare(req["target"])
    with _Lock(target):
        active = _active_name(target)
        if active is None:
            raise StoreError("%s has no active bundle; nothing to roll back" % target)
        prev = _meta(target, active).get("previous")
        if not prev:
            raise StoreError("the active bundle %s was the first one deployed on %s; there is nothing to "
                             "roll back to" % (active, target))
        _client_present(req)
        f = os.path.join(target, BUNDLES, prev, BUNDLE_FILE)
        try:
            with open(f, "rb") as fh:
                data = fh.read()
        except FileNotFoundError:
            raise StoreError("the previous bundle %s is no longer on %s (pruned); deploy a bundle instead"
                             % (prev, target))
        _, problem = _check_bundle_bytes(data, f)
        if problem:
            raise StoreError("not rolling back: %s" % problem)
        _switch(target, prev, req)
        return dict(status(target), action="rollback", changed=True, previous=active,
                    message="rolled back %s -> %s on %s" % (active, prev, target))


def status(target):
    target = os.path.abspath(os.path.expanduser(target))
    if not os.path.isdir(target):
        raise StoreError("%s does not exist or is not a directory; nothing is deployed there" % target)
    bundles = os.path.join(target, BUNDLES)
    active = _active_name(target)
    out = {"target": target, "host": socket.gethostname(), "active_path": os.path.join(target, ACTIVE),
           "active": None, "entries": []}
    for seq, n in _entries(bundles):
        m = _meta(target, n)
        out["entries"].append({"name": n, "seq": seq, "bundle_id": m.get("bundle_id"),
                               "verdict": m.get("verdict"), "deployed_utc": m.get("deployed_utc"),
                               "previous": m.get("previous"), "active": n == active})
    if active:
        f = os.path.join(bundles, active, BUNDLE_FILE)
        try:
            with open(f, "rb") as fh:
                data = fh.read()
            doc, problem = _check_bundle_bytes(data, f)
            recorded = _meta(target, active).get("sha256")
            if problem is None and recorded and hashlib.sha256(data).hexdigest() != recorded:
                problem = ("%s was changed after it was deployed (its bytes no longer hash to the sha256 in %s)"
                           % (f, META_FILE))
        except OSError as e:
            doc, problem = None, "cannot read %s (%s)" % (f, e.strerror)
        info = {"name": active, "intact": problem is None, "problem": problem}
        info.update({k: v for k, v in _meta(target, active).items() if k in (
            "deployed_utc", "previous", "sha256", "bundle_id", "verdict", "forced", "deployed_by")})
        if doc:
            info.update({"bundle_id": doc["bundle_id"], "created_utc": doc["created_utc"],
                         "verdict": doc["validation"]["verdict"], "reason": doc["validation"]["reason"],
                         "content_sha256": doc["checksum"]["sha256"]})
        out["active"] = info
    return out


def run_request(req):
    """One request {"action": "deploy"|"rollback"|"status", "target": ..., ...} -> result dict.
    Errors come back as {"ok": False, "error": message}."""
    try:
        if req["action"] == "deploy":
            res = deploy(req)
        elif req["action"] == "rollback":
            res = rollback(req)
        elif req["action"] == "status":
            res = status(req["target"])
        else:
            raise StoreError("unknown action %r" % req["action"])
    except StoreError as e:
        return {"ok": False, "error": str(e)}
    except OSError as e:
        return {"ok": False, "error": "%s: %s" % (getattr(e, "filename", None) or req.get("target"), e.strerror)}
    res["ok"] = True
    return res
