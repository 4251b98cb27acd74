"""Writes the tiny LeRobot datasets of crates/reward-train/tests/fixtures/lerobot with the real
`lerobot` package: Snake episodes rendered by `reward-head synth`, as lerobot records a robot.

Which layout comes out depends on the lerobot release that runs this script: 0.4.x writes v3.0
(several episodes per parquet and MP4 file), 0.3.x writes v2.1 (one file per episode). Both are
shipped; tools/README.md says which release made which. lerobot pulls torch, so it lives in a
virtualenv of its own, never the project's:

    reward-head synth --out runs/lerobot-src --count 3 --seed 5
    python3 -m venv ../lerobot-venv && ../lerobot-venv/bin/pip install lerobot==0.4.4
    ../lerobot-venv/bin/python tools/make_lerobot_fixture.py runs/lerobot-src \
        crates/reward-train/tests/fixtures/lerobot/v3.0

Every third of the 30 rendered frames is kept (10 frames an episode at 10 fps). The frames go to
two cameras (`observation.images.top`, and `observation.images.side`, the same frame mirrored).
`next.reward` rises linearly to the episode's reward at its last frame, and `next.success` is the
episode's success at its last frame (false before), as in lerobot's simulation datasets.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import shutil
from pathlib import Path

import numpy as np
from PIL import Image

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION, LeRobotDataset  # noqa: E402

FPS = 10
STRIDE = 3
SIZE = 64


def features() -> dict:
    camera = {
        "dtype": "video",
        "shape": (SIZE, SIZE, 3),
        "names": ["height", "width", "channels"],
    }
    return {
        "observation.images.top": camera,
        "observation.images.side": camera,
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["progress", "reward"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["a0", "a1"]},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("synth", type=Path, help="a `reward-head synth` output folder")
    parser.add_argument("out", type=Path, help="the dataset folder to write (replaced)")
    parser.add_argument("--episodes", type=int, default=3)
    args = parser.parse_args()

    lines = [json.loads(l) for l in (args.synth / "manifest.jsonl").read_text().splitlines() if l]
    if args.out.exists():
        shutil.rmtree(args.out)
    # lerobot 0.3 takes the task as an argument of add_frame, 0.4 as a key of the frame.
    task_argument = "task" in inspect.signature(LeRobotDataset.add_frame).parameters
    ds = LeRobotDataset.create(
        repo_id="reward-server/snake-tiny",
        fps=FPS,
        features=features(),
        root=args.out,
        robot_type="snake",
        use_videos=True,
    )
    for line in lines[: args.episodes]:
        paths = [args.synth / f for f in line["frames"]][::STRIDE]
        reward, success = float(line["reward"]), bool(line.get("success", False))
        for t, path in enumerate(paths):
            rgb = np.asarray(Image.open(path).convert("RGB"))
            progress = (t + 1) / len(paths)
            last = t == len(paths) - 1
            frame = {
                "observation.images.top": rgb,
                "observation.images.side": rgb[:, ::-1].copy(),
                "observation.state": np.array([progress, reward * progress], dtype=np.float32),
                "action": np.zeros(2, dtype=np.float32),
                "next.reward": np.array([reward * progress], dtype=np.float32),
                "next.success": np.array([success and last], dtype=bool),
            }
            if task_argument:
                ds.add_frame(frame, task=line["instruction"])
            else:
                frame["task"] = line["instruction"]
                ds.add_frame(frame)
        ds.save_episode()
    if hasattr(ds, "finalize"):
        ds.finalize()
    # Recording leftovers (the temporary PNGs) are not part of the dataset; lerobot leaves its
    # videos readable by their owner only.
    shutil.rmtree(args.out / "images", ignore_errors=True)
    for path in args.out.rglob("*"):
        path.chmod(0o755 if path.is_dir() else 0o644)
    print(f"wrote {args.out}: lerobot {CODEBASE_VERSION}, {args.episodes} episodes")


if __name__ == "__main__":
    main()
