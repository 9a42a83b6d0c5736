"""LLARVA from Python, on the llarva-rs libraries.

- :class:`Model` opens a model folder and predicts the visual trace and the next actions for
  one camera frame and one instruction.
- :mod:`llarva.prompt` parses and writes instructions and answers in LLARVA's text format.
- :mod:`llarva.sim` makes the simulator a ``gymnasium.Env``, with the scripted expert's action
  in ``info["expert_action"]``.
- :mod:`llarva.data` reads LeRobot datasets (v3.0 and v2.1, image mode).

Every error of the Rust side is a ``ValueError`` with the message the ``llarva`` binary prints.
"""

from __future__ import annotations

import os
from typing import Any, Optional, Sequence

import numpy as np

from . import _native, data, prompt, sim

__all__ = ["Model", "read_image", "read_depth", "data", "prompt", "sim", "__version__"]
__version__: str = _native.__version__


def _rgb_bytes(image: Any, what: str = "image") -> tuple[bytes, int, int]:
    """An (H, W, 3) uint8 array's bytes and shape; grey (H, W) and RGBA are converted."""
    array = np.asarray(image)
    if array.ndim == 2:
        array = np.repeat(array[:, :, None], 3, axis=2)
    if array.ndim != 3 or array.shape[2] not in (3, 4):
        raise ValueError(f"{what} must be an (H, W, 3) uint8 array, not shape {array.shape}")
    if array.dtype != np.uint8:
        raise ValueError(f"{what} must be uint8 (0-255), not {array.dtype}")
    array = np.ascontiguousarray(array[:, :, :3])
    return array.tobytes(), array.shape[0], array.shape[1]


def read_image(path: os.PathLike | str) -> np.ndarray:
    """An image file (PNG or JPEG; grey, RGB or RGBA; 8 or 16 bit) as an (H, W, 3) uint8 array."""
    pixels, height, width = _native.read_image(os.fspath(path))
    return np.frombuffer(pixels, dtype=np.uint8).reshape(height, width, 3).copy()


def read_depth(path: os.PathLike | str, shape: tuple[int, int]) -> np.ndarray:
    """A depth PNG (16-bit grey, millimetres, 0 where nothing is hit), as ``llarva demos`` and
    ``samples/`` keep them, as an (H, W) float32 array in metres (inf where nothing is hit);
    ``shape`` is the frame's (H, W), which the file must have."""
    height, width = shape
    depth = _native.read_depth(os.fspath(path), int(height), int(width))
    return np.frombuffer(depth, dtype=np.float32).reshape(height, width).copy()


class Model:
    """A model folder opened for prediction (the LLaVA-style model with its LoRA adapter, or
    the keyframe model the folder's adapter holds).

    >>> model = llarva.Model.open("models/llarva-tiny")           # doctest: +SKIP
    >>> model.predict(image, task="open the top drawer", depth=depth)["actions"]  # doctest: +SKIP
    """

    def __init__(self, native: Any) -> None:
        self._native = native

    @classmethod
    def open(cls, path: Optional[os.PathLike | str] = None, adapter: Optional[str] = None) -> "Model":
        """Opens ``path`` (default: ``$LLARVA_MODEL``) with ``adapter`` (a folder, a name
        under the model's ``adapters/``, ``"none"``, or by default its ``default_adapter``)."""
        if path is None:
            path = os.environ.get("LLARVA_MODEL")
            if path is None:
                raise ValueError("no model folder given: pass a path, or set LLARVA_MODEL")
        return cls(_native.Model.open(os.fspath(path), None if adapter is None else os.fspath(adapter)))

    @property
    def kind(self) -> str:
        """``"llarva"`` (the LLaVA-style model) or ``"keyframe"``."""
        return self._native.kind

    @property
    def reads_depth(self) -> bool:
        """Whether :meth:`predict` needs ``depth``."""
        return self._native.reads_depth

    def predict(
        self,
        image: Any,
        instruction: Optional[str] = None,
        *,
        task: Optional[str] = None,
        history: Optional[Sequence[Sequence[float]]] = None,
        steps: Optional[int] = None,
        trace: bool = True,
        robot: str = "Franka",
        control: Optional[str] = None,
        depth: Optional[Any] = None,
        keyframe: int = 0,
    ) -> dict:
        """The answer for one camera frame.

        Give either ``instruction`` (a whole instruction's text, which then sets the robot,
        control mode, task, history, steps and whether to ask for the trace) or ``task`` (the
        task in words; the rest from the keyword arguments, each left out as the model was
        trained). ``depth`` is an (H, W) float array in metres, for models that read depth.

        Returns ``{"text": str, "actions": list of lists, "trace": list of (x, y) or None}``.
        """
        if (instruction is None) == (task is None):
            raise ValueError("give either an instruction's text or task=")
        if instruction is not None:
            parsed = prompt.parse_instruction(instruction)
            task, robot = parsed["task"], parsed["robot"]
            control = prompt.control_text(parsed["control"])
            history, steps, trace = parsed["history"], parsed["horizon"], parsed["ask_trace"]
        pixels, height, width = _rgb_bytes(image)
        depth_bytes = None
        if depth is not None:
            depth = np.asarray(depth, dtype=np.float32)
            if depth.shape != (height, width):
                raise ValueError(f"depth must have the image's shape {(height, width)}, not {depth.shape}")
            depth_bytes = np.ascontiguousarray(depth).tobytes()
        text, actions, points = self._native.predict(
            pixels,
            height,
            width,
            task,
            robot,
            control,
            None if history is None else [[float(v) for v in s] for s in np.asarray(history, dtype=np.float64)],
            steps,
            trace,
            depth_bytes,
            keyframe,
        )
        return {"text": text, "actions": actions, "trace": points}
