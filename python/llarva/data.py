"""LeRobot datasets (codebase v3.0 as LeRobot 0.4 to 0.7 write them, v2.1 as LeRobot 0.3
does; image mode, and video mode through the ffmpeg binary), read by the Rust reader
``llarva-lerobot``.

>>> ds = llarva.data.read_lerobot("path/to/dataset")      # doctest: +SKIP
>>> episode = ds.read_episode(0)                          # doctest: +SKIP
>>> episode["images"].shape, episode["action"].shape     # doctest: +SKIP
((50, 96, 128, 3), (50, 6))
"""

from __future__ import annotations

import os
from typing import Optional

import numpy as np

from . import _native

__all__ = ["LeRobotDataset", "read_lerobot"]


class LeRobotDataset:
    """A LeRobot dataset folder: its version, frame rate, cameras and episodes."""

    def __init__(self, path: os.PathLike | str) -> None:
        self.path = os.fspath(path)
        self._native = _native.LeRobotDataset(self.path)

    @property
    def version(self) -> str:
        """The codebase version."""
        return self._native.version

    @property
    def fps(self) -> float:
        """Frames per second."""
        return self._native.fps

    @property
    def cameras(self) -> list:
        """The image features' keys."""
        return self._native.cameras

    @property
    def episodes(self) -> list:
        """Each episode as ``{"index", "task", "length"}``."""
        return [{"index": i, "task": t, "length": n} for i, t, n in self._native.episodes]

    def read_episode(self, index: int, camera: Optional[str] = None) -> dict:
        """Episode ``index``'s frames as arrays: ``images`` (N, H, W, 3) uint8 from ``camera``
        (default: the first image feature), ``state`` and ``action`` (N, D) float64,
        ``timestamp`` (N,) seconds."""
        images, height, width, states, actions, times = self._native.read_episode(index, camera)
        count = len(times)
        return {
            "images": np.frombuffer(images, dtype=np.uint8).reshape(count, height, width, 3),
            "state": np.asarray(states, dtype=np.float64),
            "action": np.asarray(actions, dtype=np.float64),
            "timestamp": np.asarray(times, dtype=np.float64),
        }

    def __len__(self) -> int:
        return len(self._native.episodes)

    def __repr__(self) -> str:
        return f"LeRobotDataset({self.path!r}, version={self.version}, episodes={len(self)})"


def read_lerobot(path: os.PathLike | str) -> LeRobotDataset:
    """Opens the LeRobot dataset folder ``path``."""
    return LeRobotDataset(path)
