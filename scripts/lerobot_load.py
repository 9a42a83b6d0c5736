#!/usr/bin/env python3
"""Load a dataset written by `llarva demos --format lerobot` with LeRobot itself, and compare
every frame with the episodes `llarva demos` wrote in its own format from the same scenes.

    HF_HUB_OFFLINE=1 python scripts/lerobot_load.py LEROBOT_DIR LLAVA_DIR TASK[,TASK...]

LEROBOT_DIR and LLAVA_DIR are two `llarva demos` outputs of the same flags, `--format lerobot`
and the default; the tasks are in the order `--task` gave them. Checks, per frame: the image
(exactly, the PNG round trip), `observation.state` where it is the joints, `action`, the task
text, the indices and timestamps; then the dataset's statistics, a `DataLoader` batch, and
(for a per-tick control mode) an action chunk through `delta_timestamps`, which makes LeRobot
check that the timestamps keep to the frame rate. Exits 1 on the first mismatch.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # everything is local

import numpy as np  # noqa: E402
import torch  # noqa: E402
from PIL import Image  # noqa: E402

import lerobot  # noqa: E402
from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

CAMERA = "observation.images.front"


def episodes_of(llava: Path, tasks: list[str]) -> list[Path]:
    """The episode folders of a `llarva demos` output, in the order it played them."""
    folders = []
    for task in tasks:
        folders += sorted((llava / "episodes" / task).iterdir())
    return folders


def main() -> int:
    lerobot_dir, llava_dir, tasks = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3].split(",")
    ds = LeRobotDataset("llarva/demos", root=lerobot_dir)
    folders = episodes_of(llava_dir, tasks)
    print(f"lerobot {lerobot.__version__}: {ds.num_episodes} episodes, {ds.num_frames} frames at {ds.fps} fps, "
          f"features {sorted(ds.features)}")
    assert ds.num_episodes == len(folders), (ds.num_episodes, len(folders))
    worst_image = 0
    i = 0
    for e, folder in enumerate(folders):
        episode = json.loads((folder / "episode.json").read_text())
        steps = episode["steps"][:-1]  # the last state has no action
        for t, step in enumerate(steps):
            item = ds[i]
            i += 1
            assert int(item["episode_index"]) == e and int(item["frame_index"]) == t, (e, t, item["episode_index"])
            assert item["task"] == episode["descriptions"][0], (item["task"], episode["descriptions"][0])
            assert abs(float(item["timestamp"]) - t / ds.fps) < 1e-6, item["timestamp"]
            action = np.array(step["action"], dtype=np.float32)
            assert np.array_equal(item["action"].numpy(), action), (e, t, item["action"], action)
            if episode["control"] != "EndEffectorKeyframe":
                joints = np.array(step["joint_positions"], dtype=np.float32)
                assert np.array_equal(item["observation.state"].numpy(), joints), (e, t)
            png = np.asarray(Image.open(folder / "front_rgb" / f"{t:06d}.png").convert("RGB"))
            image = item[CAMERA]  # C x H x W floats in [0, 1]
            got = (image.permute(1, 2, 0).numpy() * 255).round().astype(np.int16)
            worst_image = max(worst_image, int(np.abs(got - png).max()))
    assert i == ds.num_frames, (i, ds.num_frames)
    assert worst_image == 0, f"an image differs by {worst_image}/255"
    stats = ds.meta.stats
    assert stats is not None and set(stats) >= {CAMERA, "observation.state", "action"}, stats
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    print(f"every frame matches; a batch: {CAMERA} {tuple(batch[CAMERA].shape)}, action {tuple(batch['action'].shape)}")
    if ds.fps > 1:
        chunked = LeRobotDataset("llarva/demos", root=lerobot_dir,
                                 delta_timestamps={"action": [k / ds.fps for k in range(4)]})
        chunk = chunked[0]["action"]
        assert tuple(chunk.shape) == (4, len(steps[0]["action"])), chunk.shape
        first = json.loads((folders[0] / "episode.json").read_text())["steps"]
        expected = np.array([s["action"] for s in first[:4]], dtype=np.float32)
        assert np.array_equal(chunk.numpy(), expected), (chunk, expected)
        print(f"an action chunk of 4 through delta_timestamps: {tuple(chunk.shape)}, the episode's first 4 actions")
    print("ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
