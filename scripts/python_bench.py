#!/usr/bin/env python3
"""The Python package's speed beside the Rust it wraps, measured in one run (issue 41).

    python scripts/python_bench.py [--llarva target/release/llarva] [--rounds 5]

Prints medians over rounds:
- the gymnasium env's steps/s (pick_and_lift, joint velocity, the expert's actions, frames
  rendered), the native `Sim` under it without numpy, and `llarva bench --sim --quick`'s
  "control step with render" (the Rust `Env` with the same expert, on the same task);
- `Model.predict` on samples/open_drawer.png with the shipped default (model loaded once),
  and `llarva predict` on the same files (a process each: start, load, one prediction);
- LeRobot image frames read and decoded per second by `llarva.data` on the shared fixtures.
Install the package first (`pip install ./python`; a release build for figures).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import subprocess
import time

import llarva
from llarva import _native

ROOT = pathlib.Path(__file__).resolve().parents[1]


def rate(rounds: int, count: int, body) -> float:
    """Median calls/s of `body` over `rounds` rounds of `count` calls."""
    rates = []
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(count):
            body()
        rates.append(count / (time.perf_counter() - start))
    return statistics.median(rates)


def env_rates(rounds: int, steps: int) -> tuple[float, float]:
    env = llarva.sim.make("pick_and_lift", control="joint velocity")
    state = {"info": env.reset(seed=0)[1], "seed": 0}

    def gym_step():
        _, _, terminated, truncated, info = env.step(state["info"]["expert_action"])
        state["info"] = info
        if terminated or truncated:
            state["seed"] += 1
            state["info"] = env.reset(seed=state["seed"])[1]

    sim = _native.Sim("pick_and_lift", "Franka", "joint velocity", True)
    sim.reset(0)
    native = {"seed": 0}

    def native_step():
        _, success, done = sim.step(sim.expert_action())
        if done:
            native["seed"] += 1
            sim.reset(native["seed"])

    return rate(rounds, steps, gym_step), rate(rounds, steps, native_step)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--llarva", default=str(ROOT / "target" / "release" / "llarva"))
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()

    gym_rate, native_rate = env_rates(args.rounds, 200)
    bench = subprocess.run([args.llarva, "bench", "--sim", "--quick", "--json"], check=True,
                           capture_output=True, text=True)
    rust_rate = json.loads(bench.stdout)["control_with_render_per_s"]
    print(f"env steps/s (pick_and_lift, joint velocity, rendered): gymnasium {gym_rate:.0f}, "
          f"native Sim {native_rate:.0f}, Rust Env (llarva bench --sim --quick) {rust_rate:.0f}; "
          f"gymnasium / Rust {gym_rate / rust_rate:.2f}")

    model = llarva.Model.open(ROOT / "models" / "llarva-tiny")
    image = llarva.read_image(ROOT / "samples" / "open_drawer.png")
    depth = llarva.read_depth(ROOT / "samples" / "open_drawer_depth.png", image.shape[:2])
    calls = []
    for _ in range(30):
        start = time.perf_counter()
        model.predict(image, task="open the top drawer", depth=depth)
        calls.append(time.perf_counter() - start)
    runs = []
    for _ in range(args.rounds):
        start = time.perf_counter()
        subprocess.run([args.llarva, "predict", str(ROOT / "samples" / "open_drawer.png"), "--task",
                        "open the top drawer", "--depth", str(ROOT / "samples" / "open_drawer_depth.png")],
                       check=True, capture_output=True)
        runs.append(time.perf_counter() - start)
    print(f"predict (shipped default, samples/open_drawer.png): Model.predict p50 "
          f"{1e3 * statistics.median(calls):.1f} ms; `llarva predict` process p50 "
          f"{1e3 * statistics.median(runs):.1f} ms (start, load, one prediction)")

    fixtures = ROOT / "llarva-lerobot" / "tests" / "fixtures"
    for fixture in ["lerobot-0.4.4/image", "lerobot-0.3.3/image"]:
        dataset = llarva.data.read_lerobot(fixtures / fixture)
        frames = sum(e["length"] for e in dataset.episodes)

        def read_all():
            for e in dataset.episodes:
                dataset.read_episode(e["index"])

        print(f"LeRobot {fixture}: {frames * rate(args.rounds, 3, read_all):.0f} frames/s read and decoded")


if __name__ == "__main__":
    main()
