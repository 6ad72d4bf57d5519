"""Sample media and a local stream server for tests (docs/design.md section 7: nothing downloaded)."""

from __future__ import annotations

import shutil
import socket
import subprocess
from pathlib import Path

import pytest

from vismem.core.errors import VismemError
from vismem.tools.samples import sample_video as _sample_video

FFMPEG = shutil.which("ffmpeg")
needs_ffmpeg = pytest.mark.skipif(
    FFMPEG is None, reason="the ffmpeg binary is absent (apt-get install -y ffmpeg)"
)


def sample_video(name: str = "bikes.mp4") -> Path:
    """Path of a bundled sample clip; fails the test naming the package to install if it is missing."""
    try:
        return _sample_video(name)
    except VismemError as error:
        pytest.fail(str(error), pytrace=False)


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A free port on 127.0.0.1 (test servers bind loopback only)."""
    with socket.socket(socket.AF_INET, kind) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _video_codec() -> list[str]:
    encoders = subprocess.run(
        [FFMPEG, "-hide_banner", "-encoders"], capture_output=True, text=True, timeout=20
    ).stdout
    if " libx264 " in encoders:
        return ["-c:v", "libx264", "-preset", "ultrafast", "-tune", "zerolatency", "-g", "10"]
    return ["-c:v", "mpeg4", "-q:v", "5", "-g", "10"]


class Streamer:
    """ffmpeg serving a clip in a loop, in real time, as MPEG-TS on 127.0.0.1 only."""

    def __init__(self, clip: Path, output: str) -> None:
        self.clip, self.output = clip, output
        self.process: subprocess.Popen | None = None

    def start(self) -> None:
        assert self.process is None
        command = [
            FFMPEG,
            "-hide_banner",
            "-loglevel",
            "error",
            "-nostdin",
            "-re",
            "-stream_loop",
            "-1",
            "-i",
            str(self.clip),
            "-an",
            *_video_codec(),
            "-f",
            "mpegts",
            self.output,
        ]
        self.process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def stop(self) -> None:
        if self.process is not None:
            self.process.kill()
            self.process.wait(timeout=10)
            self.process = None
