"""The capture-session layout on disk, shared by real capture, the virtual tank and every reader.

Layout (documented in docs/session-format.md)::

    SESSION/
      session.json          manifest (format, version, cameras, state, frames written per camera, ...)
      cam0/frames.jsonl     one JSON object per written frame, appended and fsynced after its image
      cam0/000000.png       lossless images, named by frame index (6 digits)
      cam1/...
      ground_truth/         optional (virtual tank): exact corners, poses, the true rig

Frame index `i` is the trigger count: frames with the same index in two cameras are one synchronized set.
Crash safety: each image is written atomically, then its line is appended to frames.jsonl and fsynced; a reader
trusts only lines whose image exists, and ignores a torn last line. The manifest is rewritten atomically.

`open_session(paths)` also accepts a plain folder of images (one camera) or two folders (stereo pairs).
"""
from __future__ import annotations

import dataclasses
import json
import os
import threading
import time
from pathlib import Path
from typing import Iterable, Sequence

from bubblebox_core.atomic import append_line_durable, atomic_write_bytes, atomic_write_json, sync_filesystem
from bubblebox_core.errors import InputError
from bubblebox_core.jsonio import check_header, parse_json_text

FORMAT = "bubblebox-session"
VERSION = 1
MANIFEST = "session.json"
FRAMES = "frames.jsonl"
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm")
STATES = ("recording", "complete", "aborted")


class SessionError(InputError):
    """A session on disk is missing, malformed or unreadable; the message names the file and the fix."""


@dataclasses.dataclass(frozen=True)
class CameraInfo:
    """One camera of a session: `name` is the folder name (cam0, cam1, ...); sizes in pixels."""
    name: str
    width: int
    height: int
    pixel_format: str = "Mono8"
    serial: str | None = None
    model: str | None = None

    def to_dict(self) -> dict:
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}


@dataclasses.dataclass(frozen=True)
class FrameRecord:
    """One written frame: index (trigger count), image path, and its metadata line (SI units: *_s seconds)."""
    camera: str
    frame: int
    path: Path
    meta: dict


class SessionWriter:
    """Writes a session incrementally and crash-safely.

    >>> with SessionWriter(out, [CameraInfo("cam0", 1024, 1024)], source="capture") as w:
    ...     w.write_frame("cam0", 0, image, timestamp_s=0.0)
    """

    def __init__(self, root: str | os.PathLike, cameras: Sequence[CameraInfo], *, source: str,
                 medium: str = "water", meta: dict | None = None, overwrite: bool = False,
                 durable: bool = True, manifest_interval_s: float = 1.0):
        self.root = Path(root)
        if (self.root / MANIFEST).exists() and not overwrite:
            raise SessionError(f"{self.root / MANIFEST}: a session already exists here; "
                               "choose another --out folder or remove it first")
        if not cameras:
            raise SessionError(f"{self.root}: a session needs at least one camera")
        names = [c.name for c in cameras]
        if len(set(names)) != len(names):
            raise SessionError(f"{self.root}: duplicate camera names {names}")
        self.cameras = list(cameras)
        self.durable = durable
        self.manifest_interval_s = manifest_interval_s
        self._written = {c.name: 0 for c in cameras}
        self._last_frame = {c.name: None for c in cameras}
        self._files = {}
        self._last_manifest = 0.0
        self._lock = threading.Lock()  # write_frame may be called from one thread per camera
        self.manifest = {
            "format": FORMAT,
            "version": VERSION,
            "source": source,
            "medium": medium,
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "cameras": [c.to_dict() for c in cameras],
            "state": "recording",
            "frames_written": dict(self._written),
            "meta": dict(meta or {}),
        }
        self.root.mkdir(parents=True, exist_ok=True)
        for c in cameras:
            (self.root / c.name).mkdir(exist_ok=True)
            self._files[c.name] = open(self.root / c.name / FRAMES, "a", encoding="utf-8")
        self._write_manifest()

    # -- writing
    def write_frame(self, camera: str, frame: int, image, *, ext: str = ".png",
                    encode_params: Sequence[int] | None = None, **meta) -> Path:
        """Write one image (numpy array, Mono8/Mono16/BGR8) losslessly; returns its path once it is durable.

        `encode_params` go to cv2.imencode (e.g. [cv2.IMWRITE_PNG_COMPRESSION, 1] for fast capture).
        Thread-safe across cameras: one thread per camera may call this concurrently.
        """
        import cv2  # local import: keeps the module light for readers

        if camera not in self._files:
            raise SessionError(f"{self.root}: unknown camera {camera!r}; cameras are {list(self._files)}")
        frame = int(frame)
        ok, buf = cv2.imencode(ext, image, list(encode_params or []))
        if not ok:
            raise SessionError(f"could not encode frame {frame} of {camera} as {ext}")
        name = f"{frame:06d}{ext}"
        path = atomic_write_bytes(self.root / camera / name, buf.tobytes(), durable=self.durable)
        record = {"frame": frame, "file": name, **_jsonable(meta)}
        append_line_durable(self._files[camera], json.dumps(record), durable=self.durable)
        with self._lock:
            self._written[camera] += 1
            self._last_frame[camera] = frame
            now = time.monotonic()
            if now - self._last_manifest >= self.manifest_interval_s:
                self._write_manifest()
        return path

    def write_frames(self, camera: str, items: Sequence[tuple[int, object, dict]], *, ext: str = ".png",
                     encode_params: Sequence[int] | None = None) -> list[Path]:
        """Write a batch of frames of one camera with one filesystem sync (group commit).

        items: (frame, image, meta). Each image is written atomically; then one syncfs makes all of them
        durable, and only then their lines are appended to frames.jsonl (fsynced once). Same crash-safety as
        write_frame: a line in frames.jsonl always has its complete image.
        """
        import cv2

        if camera not in self._files:
            raise SessionError(f"{self.root}: unknown camera {camera!r}; cameras are {list(self._files)}")
        paths, lines = [], []
        for frame, image, meta in items:
            frame = int(frame)
            ok, buf = cv2.imencode(ext, image, list(encode_params or []))
            if not ok:
                raise SessionError(f"could not encode frame {frame} of {camera} as {ext}")
            name = f"{frame:06d}{ext}"
            paths.append(atomic_write_bytes(self.root / camera / name, buf.tobytes(), durable=False))
            lines.append(json.dumps({"frame": frame, "file": name, **_jsonable(meta)}))
        if not lines:
            return []
        if self.durable:
            sync_filesystem(self.root / camera)
        append_line_durable(self._files[camera], "\n".join(lines), durable=self.durable)
        with self._lock:
            self._written[camera] += len(lines)
            self._last_frame[camera] = int(items[-1][0])
            if time.monotonic() - self._last_manifest >= self.manifest_interval_s:
                self._write_manifest()
        return paths

    def set_meta(self, **meta) -> None:
        with self._lock:
            self.manifest["meta"].update(_jsonable(meta))

    def flush_manifest(self) -> None:
        """Rewrite the manifest now (e.g. after set_meta), atomically."""
        with self._lock:
            self._write_manifest()

    def _write_manifest(self) -> None:
        self.manifest["frames_written"] = dict(self._written)
        self.manifest["last_frame"] = dict(self._last_frame)
        atomic_write_json(self.root / MANIFEST, self.manifest, durable=self.durable)
        self._last_manifest = time.monotonic()

    def close(self, state: str = "complete", error: str | None = None) -> None:
        if state not in STATES:
            raise InputError(f"state must be one of {STATES}")
        if not self._files:
            return
        with self._lock:
            for f in self._files.values():
                f.close()
            self._files = {}
            self.manifest["state"] = state
            if error:
                self.manifest["error"] = error
            self.manifest["closed_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
            self._write_manifest()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close("complete")
        else:
            self.close("aborted", error=f"{exc_type.__name__}: {exc}")
        return False


def _jsonable(meta: dict) -> dict:
    out = {}
    for k, v in meta.items():
        if hasattr(v, "item"):
            v = v.item()
        out[k] = v
    return out


class Session:
    """A session read from disk (or assembled from plain image folders). Read-only."""

    def __init__(self, root: Path, manifest: dict, frames: dict[str, list[FrameRecord]],
                 missing: list[str] | None = None):
        self.root = root
        self.manifest = manifest
        self._frames = frames
        # what the manifest and frames.jsonl say was written but is not on disk, one readable line each
        self.missing = list(missing or [])
        self._by_index = {cam: {r.frame: r for r in recs} for cam, recs in frames.items()}

    @property
    def cameras(self) -> list[str]:
        return [c["name"] for c in self.manifest["cameras"]]

    def camera_info(self, name: str) -> CameraInfo:
        for c in self.manifest["cameras"]:
            if c["name"] == name:
                return CameraInfo(**{k: c[k] for k in c if k in CameraInfo.__dataclass_fields__})
        raise SessionError(f"{self.root}: no camera {name!r}; cameras are {self.cameras}")

    @property
    def state(self) -> str:
        return self.manifest.get("state", "complete")

    @property
    def medium(self) -> str:
        return self.manifest.get("medium", "water")

    def frames(self, camera: str) -> list[FrameRecord]:
        try:
            return list(self._frames[camera])
        except KeyError:
            raise SessionError(f"{self.root}: no camera {camera!r}; cameras are {self.cameras}") from None

    def frame(self, camera: str, index: int) -> FrameRecord | None:
        return self._by_index.get(camera, {}).get(int(index))

    def synchronized_frames(self, cameras: Iterable[str] | None = None) -> list[int]:
        """Frame indices present in every listed camera (default: all), sorted."""
        cams = list(cameras) if cameras is not None else self.cameras
        sets = [set(self._by_index[c]) for c in cams]
        return sorted(set.intersection(*sets)) if sets else []

    def read_image(self, camera: str, index: int, flags: int | None = None):
        """Read one frame as a numpy array; raises SessionError naming the file if it is missing or corrupt."""
        import cv2

        rec = self.frame(camera, index)
        if rec is None:
            raise SessionError(f"{self.root}: camera {camera} has no frame {index}")
        img = cv2.imread(str(rec.path), cv2.IMREAD_UNCHANGED if flags is None else flags)
        if img is None:
            raise SessionError(f"{rec.path}: unreadable or truncated image")
        return img

    @property
    def ground_truth_dir(self) -> Path | None:
        p = self.root / "ground_truth"
        return p if p.is_dir() else None


def open_session(paths: str | os.PathLike | Sequence[str | os.PathLike]) -> Session:
    """Open a session folder, a plain folder of images (one camera, cam0), or two folders (stereo: cam0, cam1).

    Two folders are paired by file name where they share names, else by sorted order when the counts match.
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = [Path(p) for p in paths]
    for p in paths:
        if not p.exists():
            raise SessionError(f"{p}: no such session or folder")
        if not p.is_dir():
            raise SessionError(f"{p}: not a folder; give a session folder or folders of images")
    if len(paths) == 1 and (paths[0] / MANIFEST).exists():
        return _read_session_dir(paths[0])
    if len(paths) in (1, 2):
        return _folders_session(paths)
    raise SessionError(f"give one session folder, one image folder or two image folders, not {len(paths)}")


def _read_session_dir(root: Path) -> Session:
    mpath = root / MANIFEST
    try:
        text = mpath.read_text(encoding="utf-8")
    except OSError as e:
        raise SessionError(f"{mpath}: cannot read the session manifest ({e.strerror})") from None
    except UnicodeDecodeError:
        raise SessionError(f"{mpath}: not UTF-8 text; the session manifest is damaged") from None
    manifest = check_header(parse_json_text(text, f"{mpath}", error=SessionError), str(mpath), FORMAT, VERSION,
                            error=SessionError)
    cams = manifest.get("cameras")
    if not isinstance(cams, list) or not cams or not all(isinstance(c, dict) and "name" in c for c in cams):
        raise SessionError(f"{mpath}: field 'cameras' must be a non-empty list of objects with 'name'")
    names = []
    for i, c in enumerate(cams):
        name = c["name"]
        if not isinstance(name, str) or not name or name.startswith(".") or "/" in name or "\\" in name \
                or "\0" in name or len(name.encode("utf-8", "replace")) > 200:
            raise SessionError(f"{mpath}: cameras[{i}].name must be a folder name like 'cam0', got {name!r}")
        for k in ("width", "height"):
            v = c.get(k)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise SessionError(f"{mpath}: cameras[{i}].{k} must be a positive integer (pixels), got {v!r}")
        names.append(name)
    if len(set(names)) != len(names):
        raise SessionError(f"{mpath}: field 'cameras' names a camera twice ({names})")
    if not isinstance(manifest.get("meta", {}), dict):
        raise SessionError(f"{mpath}: field 'meta' must be an object")
    if manifest.get("state", "complete") not in STATES:
        raise SessionError(f"{mpath}: field 'state' is {manifest.get('state')!r}; expected one of {STATES}")
    written = manifest.get("frames_written")
    written = written if isinstance(written, dict) else {}
    frames: dict[str, list[FrameRecord]] = {}
    missing: list[str] = []
    for name in names:
        frames[name] = _read_frames_jsonl(root / name, name, missing)
        n = written.get(name)
        if not (root / name).is_dir():
            missing.append(f"{name}/: the camera folder is missing (the manifest lists camera {name}"
                           f"{f' with {n} frames written' if isinstance(n, int) and n else ''})")
        elif isinstance(n, int) and not isinstance(n, bool) and n > len(frames[name]):
            missing.append(f"{name}: the manifest says {n} frames were written, {len(frames[name])} are on disk")
    return Session(root, manifest, frames, missing)


def _read_frames_jsonl(cam_dir: Path, camera: str, missing: list[str] | None = None) -> list[FrameRecord]:
    path = cam_dir / FRAMES
    records: dict[int, FrameRecord] = {}
    if not path.exists():
        return []
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            lines = f.read().split("\n")
    except OSError as e:
        raise SessionError(f"{path}: cannot read ({e.strerror})") from None
    for lineno, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            d = json.loads(line)
            frame, file = d["frame"], d["file"]
            if isinstance(frame, bool) or not isinstance(frame, int) or frame < 0:
                raise ValueError("frame")
            if not isinstance(file, str) or not file or "/" in file or "\\" in file or file.startswith("."):
                raise ValueError("file")
            idx, img = frame, cam_dir / file
        except (json.JSONDecodeError, KeyError, TypeError, ValueError, RecursionError):
            if lineno >= len(lines) - 1:  # torn last line after a crash: the frame was never reported written
                continue
            raise SessionError(f"{path}:{lineno}: malformed frame record; expected JSON with 'frame' (a "
                               "non-negative integer) and 'file' (an image name in this folder)") from None
        try:
            exists = img.exists()
        except OSError as e:  # e.g. a file name longer than the filesystem allows
            raise SessionError(f"{path}:{lineno}: field 'file' {file[:40]!r}... is not a usable image name "
                               f"({e.strerror})") from None
        if exists:
            records[idx] = FrameRecord(camera, idx, img, d)
        elif missing is not None:
            missing.append(f"{camera}/{file}: listed in {FRAMES} (frame {idx}) but the image is missing")
    return [records[k] for k in sorted(records)]


def _list_images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS
                  and not p.name.startswith("."))


def _image_size(path: Path) -> tuple[int, int]:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise SessionError(f"{path}: unreadable image")
    return int(img.shape[1]), int(img.shape[0])


def _folders_session(folders: list[Path]) -> Session:
    lists = [_list_images(f) for f in folders]
    for f, lst in zip(folders, lists):
        if not lst:
            raise SessionError(f"{f}: no images ({', '.join(IMAGE_EXTENSIONS)}) and no {MANIFEST}")
    if len(folders) == 2:
        names = [{p.name: p for p in lst} for lst in lists]
        common = sorted(set(names[0]) & set(names[1]))
        if common:
            lists = [[names[0][n] for n in common], [names[1][n] for n in common]]
        elif len(lists[0]) == len(lists[1]):
            pass  # paired by sorted order
        else:
            raise SessionError(f"{folders[0]} and {folders[1]}: no file names in common and different counts "
                               f"({len(lists[0])} vs {len(lists[1])}); rename the pairs to match")
    cams, frames = [], {}
    for i, (f, lst) in enumerate(zip(folders, lists)):
        name = f"cam{i}"
        w, h = _image_size(lst[0])
        cams.append(CameraInfo(name, w, h, pixel_format="unknown").to_dict() | {"folder": str(f)})
        frames[name] = [FrameRecord(name, k, p, {"frame": k, "file": p.name}) for k, p in enumerate(lst)]
    manifest = {"format": FORMAT, "version": VERSION, "source": "folders", "medium": "unknown",
                "cameras": cams, "state": "complete",
                "frames_written": {c["name"]: len(frames[c["name"]]) for c in cams}, "meta": {}}
    return Session(folders[0], manifest, frames)
