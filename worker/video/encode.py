"""H.264 in MP4 through PyAV (FFmpeg's libx264, which the PyPI wheels bundle), one frame at a time: the
writer holds no frames, so a long video costs the memory of one."""

from __future__ import annotations

import os
from fractions import Fraction
from pathlib import Path

import numpy as np

CODEC = "libx264"
PIX_FMT = "yuv420p"  # what every browser and player decodes; it needs even widths and heights


class Mp4Writer:
    """`with Mp4Writer(path, w, h, fps) as out: out.write(rgb_uint8)`. Written beside `path` and renamed over
    it on a clean close, so a reader never sees half a video and a failed run leaves only `*.tmp`."""

    def __init__(self, path: Path, width: int, height: int, fps: int, crf: int = 20, preset: str = "veryfast"):
        if width % 2 or height % 2:
            raise ValueError(f"H.264 in {PIX_FMT} needs an even width and height, not {width}×{height}")
        self.path = Path(path)
        self.tmp = self.path.with_name(self.path.name + ".tmp")
        self.width, self.height, self.fps = width, height, fps
        self.crf, self.preset = crf, preset
        self.frames = 0

    def __enter__(self) -> Mp4Writer:
        import av

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(self.tmp), mode="w", format="mp4")
        self.stream = self.container.add_stream(CODEC, rate=Fraction(self.fps, 1))
        self.stream.width, self.stream.height, self.stream.pix_fmt = self.width, self.height, PIX_FMT
        self.stream.options = {"crf": str(self.crf), "preset": self.preset}
        return self

    def write(self, rgb: np.ndarray) -> None:
        import av

        if rgb.shape != (self.height, self.width, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"frame {rgb.shape} {rgb.dtype}, expected ({self.height}, {self.width}, 3) uint8")
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        for packet in self.stream.encode(frame):
            self.container.mux(packet)
        self.frames += 1

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            if exc_type is None:
                for packet in self.stream.encode():  # flush the encoder's delayed frames
                    self.container.mux(packet)
        finally:
            self.container.close()
        if exc_type is None:
            os.replace(self.tmp, self.path)
        else:
            self.tmp.unlink(missing_ok=True)
