"""Rollout videos as H.264 MP4 (yuv420p), which browsers and common players play.

OpenCV's own ``mp4v`` (MPEG-4 part 2) plays in few browsers; the ffmpeg binary that the
``imageio-ffmpeg`` wheel ships (a dependency of ``moviepy``, which Gymnasium's ``RecordVideo``
needs anyway) encodes H.264 with libx264 instead.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ocdrive_env.spec import FRAME_HZ


class H264Writer:
    """Write RGB frames ``uint8[H, W, 3]`` to ``path`` at ``fps``, H.264 in an MP4 container.

    The first frame fixes the size; frames of odd width or height are padded by one black
    column or row (yuv420p needs even sides). ``close()`` finishes the file (also on ``with``).
    """

    def __init__(self, path: str | Path, fps: float = FRAME_HZ, quality: int = 23) -> None:
        self.path, self.fps, self.crf = Path(path), float(fps), int(quality)
        self._gen = None
        self._shape: tuple[int, int] | None = None
        self.frames = 0

    def _open(self, h: int, w: int) -> None:
        import imageio_ffmpeg

        self._shape = (h + h % 2, w + w % 2)
        self._gen = imageio_ffmpeg.write_frames(
            str(self.path), (self._shape[1], self._shape[0]), fps=self.fps, codec="libx264",
            pix_fmt_in="rgb24", pix_fmt_out="yuv420p", macro_block_size=1,
            output_params=["-crf", str(self.crf), "-movflags", "+faststart"], ffmpeg_log_level="error")
        self._gen.send(None)

    def write(self, rgb: np.ndarray) -> None:
        """Append one frame (``uint8[H, W, 3]``, RGB)."""
        rgb = np.asarray(rgb, np.uint8)
        if self._gen is None:
            self._open(*rgb.shape[:2])
        h, w = self._shape
        if rgb.shape[:2] != (h, w):
            pad = np.zeros((h, w, 3), np.uint8)
            pad[:min(h, rgb.shape[0]), :min(w, rgb.shape[1])] = rgb[:h, :w]
            rgb = pad
        self._gen.send(np.ascontiguousarray(rgb))
        self.frames += 1

    def close(self) -> None:
        if self._gen is not None:
            self._gen.close()
            self._gen = None

    def __enter__(self) -> "H264Writer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def video_codec(path: str | Path) -> str:
    """The codec name of the first video stream of ``path`` (e.g. ``"h264"``), read by ffmpeg."""
    import re
    import subprocess

    import imageio_ffmpeg

    err = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path)],
                         capture_output=True, text=True).stderr
    m = re.search(r"Video: (\w+)", err)
    return m.group(1) if m else ""
