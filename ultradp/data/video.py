"""H.264 MP4 video of image sequences (the ultrasound cine), with PyAV's libx264.

Browsers play H.264 in MP4 (not OpenCV's default ``mp4v``); frames are encoded as yuv420p,
padded to even sizes."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import av
import numpy as np


def write_mp4(frames: Iterable[np.ndarray], path: str | Path, fps: float = 10.0) -> int:
    """Write grey (H × W uint8) or RGB (H × W × 3) frames to ``path``; returns the frame count."""
    count = 0
    with av.open(str(path), mode="w") as container:
        stream = None
        for frame in frames:
            rgb = np.repeat(frame[..., None], 3, axis=2) if frame.ndim == 2 else frame
            rgb = np.pad(rgb, ((0, rgb.shape[0] % 2), (0, rgb.shape[1] % 2), (0, 0)), mode="edge")
            if stream is None:
                stream = container.add_stream("libx264", rate=int(round(fps)))
                stream.width, stream.height = rgb.shape[1], rgb.shape[0]
                stream.pix_fmt = "yuv420p"
                stream.options = {"crf": "18"}
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")):
                container.mux(packet)
            count += 1
        if stream is not None:
            for packet in stream.encode():
                container.mux(packet)
    return count
