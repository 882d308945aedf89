"""Video compression of a rendered frame sequence (what a camera recording to a video file does to it).

`video_roundtrip` encodes the frames with an OpenCV/FFmpeg codec (inter-frame prediction included) into a
temporary file and decodes them again. JPEG (intra-frame) compression is `render.apply_sensor(jpeg_quality=)`.
"""
from __future__ import annotations

import os
import tempfile

import numpy as np

from bubblebox_core.errors import InputError

VIDEO_CODECS = ("mp4v", "MJPG", "XVID")


def video_roundtrip(frames: list[np.ndarray], codec: str = "mp4v", fps: float = 2.0) -> list[np.ndarray]:
    """uint8 (H, W) frames -> the same frames after encoding and decoding with `codec` (a FourCC)."""
    import cv2

    if not frames:
        return []
    if len(codec) != 4:
        raise InputError(f"video codec {codec!r}: give a FourCC such as {', '.join(VIDEO_CODECS)}")
    h, w = frames[0].shape[:2]
    ext = ".avi" if codec in ("MJPG", "XVID") else ".mp4"
    with tempfile.TemporaryDirectory(prefix="bubblebox-video-") as d:
        path = os.path.join(d, "frames" + ext)
        wr = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*codec), float(fps), (w, h), True)
        if not wr.isOpened():
            raise InputError(f"video codec {codec!r} is not available in this OpenCV build; use one of "
                             f"{', '.join(VIDEO_CODECS)}")
        for f in frames:
            wr.write(cv2.cvtColor(np.asarray(f, np.uint8), cv2.COLOR_GRAY2BGR))
        wr.release()
        cap = cv2.VideoCapture(path)
        out = []
        while True:
            ok, f = cap.read()
            if not ok:
                break
            out.append(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY))
        cap.release()
    if len(out) != len(frames):
        raise RuntimeError(f"video codec {codec!r}: wrote {len(frames)} frames, decoded {len(out)}")
    return out
