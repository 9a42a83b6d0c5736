"""The Python package against the checkout's shipped model, samples and LeRobot fixtures."""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import llarva
from llarva import prompt

ROOT = pathlib.Path(__file__).resolve().parents[2]
MODEL = ROOT / "models" / "llarva-tiny"
SAMPLE = ROOT / "samples" / "open_drawer.png"
SAMPLE_DEPTH = ROOT / "samples" / "open_drawer_depth.png"
FIXTURES = ROOT / "llarva-lerobot" / "tests" / "fixtures"
INSTRUCTION = (
    'You are a Franka robot using the joint velocity control. The task is "open the top drawer", '
    "and the previous 2 steps are [[0.0, -0.7854], [0.01, -0.78]]. Can you predict the "
    "trajectory of the end-effector and the action of the next 1 steps?"
)


def test_an_instruction_round_trips_through_the_rust_grammar():
    parsed = prompt.parse_instruction(INSTRUCTION)
    assert parsed["task"] == "open the top drawer"
    assert parsed["control"] == "joint velocity"
    assert parsed["history"] == [[0.0, -0.7854], [0.01, -0.78]]
    assert parsed["horizon"] == 1 and parsed["ask_trace"]
    assert prompt.parse_instruction(prompt.format_instruction(parsed)) == parsed


def test_an_answer_round_trips_and_bad_text_is_a_value_error():
    text = "The trajectory: [[10, 20], [30, 40]]. The next action step: [0.1, -0.2, 1.0]"
    parsed = prompt.parse_response(text)
    assert parsed["trace"] == [{"x": 10, "y": 20}, {"x": 30, "y": 40}]
    assert prompt.format_response(parsed) == text
    with pytest.raises(ValueError, match="does not parse at byte 25"):
        prompt.parse_response("The trajectory: [[10, 20]")


def test_the_default_model_predicts_on_the_sample_as_the_binary_does():
    image = llarva.read_image(SAMPLE)
    assert image.shape == (128, 128, 3) and image.dtype == np.uint8
    depth = llarva.read_depth(SAMPLE_DEPTH, image.shape[:2])
    model = llarva.Model.open(MODEL)
    assert model.kind == "keyframe" and model.reads_depth
    with pytest.raises(ValueError, match="reads the frame's depth"):
        model.predict(image, task="open the top drawer")
    answer = model.predict(image, task="open the top drawer", depth=depth)
    assert len(answer["actions"]) == 1 and len(answer["actions"][0]) == 7
    (x, y), = answer["trace"]
    assert 0 <= x < 128 and 0 <= y < 128
    assert answer == model.predict(image, task="open the top drawer", depth=depth)
    binary = ROOT / "target" / "debug" / "llarva"
    if binary.exists():
        out = subprocess.run(
            [str(binary), "predict", str(SAMPLE), "--task", "open the top drawer", "--depth", str(SAMPLE_DEPTH),
             "--model", str(MODEL), "--json"],
            check=True, capture_output=True, text=True,
        )
        assert json.loads(out.stdout)["answer"] == answer["text"]


def test_bad_input_is_a_value_error_naming_what_is_wrong():
    with pytest.raises(ValueError, match="no-such-folder"):
        llarva.Model.open(ROOT / "no-such-folder")
    model = llarva.Model.open(MODEL)
    with pytest.raises(ValueError, match="uint8"):
        model.predict(np.zeros((128, 128, 3), dtype=np.float32), task="x")
    with pytest.raises(ValueError, match="shape"):
        model.predict(np.zeros((128, 128, 3), dtype=np.uint8), task="x", depth=np.zeros((4, 4)))
    with pytest.raises(ValueError, match="either"):
        model.predict(np.zeros((128, 128, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match="no_such_task"):
        llarva.sim.make("no_such_task")


@pytest.mark.parametrize("control", ["end-effector keyframe", "joint velocity"])
def test_the_env_passes_gymnasiums_checker(control):
    env = llarva.sim.make("pick_and_lift", control=control, render_mode="rgb_array")
    check_env(env, skip_render_check=False)
    obs, _ = env.reset(seed=5)
    assert env.observation_space.contains(obs)
    assert env.render().shape == (128, 128, 3)


def test_the_expert_solves_an_episode_through_the_env():
    env = gym.make("llarva/pick_and_lift-v0")
    obs, info = env.reset(seed=1)
    for _ in range(50):
        obs, reward, terminated, truncated, info = env.step(info["expert_action"])
        if terminated or truncated:
            break
    assert terminated and reward == 1.0 and info["success"]


def test_a_model_acts_in_the_env():
    env = llarva.sim.make("open_drawer")
    obs, info = env.reset(seed=2)
    model = llarva.Model.open(MODEL)
    answer = model.predict(obs["image"], task=info["description"], depth=obs["depth"], history=[obs["state"]])
    obs, reward, terminated, truncated, info = env.step(answer["actions"][0])
    assert info["step"] == 1


@pytest.mark.parametrize("fixture", ["lerobot-0.4.4", "lerobot-0.3.3"])
def test_a_lerobot_dataset_reads_as_lerobot_wrote_it(fixture):
    expected = json.loads((FIXTURES / fixture / "EXPECTED.json").read_text())
    dataset = llarva.data.read_lerobot(FIXTURES / fixture / "image")
    assert len(dataset) == expected["episodes"] and dataset.fps == expected["fps"]
    assert dataset.cameras == [expected["camera"]]
    assert [e["task"] for e in dataset.episodes] == expected["tasks_by_episode"]
    square = expected["square"]
    for e in dataset.episodes:
        episode, k = dataset.read_episode(e["index"]), e["index"]
        frames = expected["frames_per_episode"]
        assert episode["images"].shape == (frames, expected["height"], expected["width"], 3)
        f = np.arange(frames)[:, None]
        j = np.arange(episode["state"].shape[1])[None, :]
        np.testing.assert_array_equal(episode["state"], 1000 * k + 10 * f + j)
        np.testing.assert_array_equal(episode["action"], -(1000 * k + 10 * f + j))
        np.testing.assert_allclose(episode["timestamp"], np.arange(frames) / expected["fps"], atol=1e-6)
        x = square["X0"] + square["DX"] * 3
        y = square["Y0"] + square["DY"] * k
        assert list(episode["images"][3, y + 1, x + 1]) == square["colour_by_episode"][k]
        assert list(episode["images"][3, y - 1, x - 1]) == expected["background_by_episode"][k]


def test_a_bad_lerobot_folder_is_a_value_error_naming_it(tmp_path):
    with pytest.raises(ValueError, match=str(tmp_path.name)):
        llarva.data.read_lerobot(tmp_path)


def test_a_video_mode_dataset_decodes_with_ffmpeg_or_says_to_install_it():
    dataset = llarva.data.read_lerobot(FIXTURES / "lerobot-0.4.4" / "video")
    assert len(dataset) == 3
    if shutil.which(os.environ.get("LLARVA_FFMPEG", "ffmpeg")) is None:
        with pytest.raises(ValueError, match="install ffmpeg"):
            dataset.read_episode(0)
        return
    episode = dataset.read_episode(1)
    assert episode["images"].shape == (20, 128, 128, 3)
    # Frame 3 of episode 1: the green square at x = 8 + 4 * 3, y = 48 on a grey background.
    frame = episode["images"][3].astype(int)
    assert abs(frame[48 + 16, 20 + 16] - [0, 160, 0]).max() <= 8
    assert abs(frame[5, 5] - [200, 200, 200]).max() <= 8
