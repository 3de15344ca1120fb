"""Writes a small video-backed LeRobot dataset with lerobot 0.6.1's own writer
(`LeRobotDataset.create(use_videos=True)`: its default AV1 encoder, one MP4 per camera and chunk
file), then reads every frame back through lerobot's own decoder and keeps a few of them as PNGs,
for `low_level/tests/dataset.rs` to check this project's reader against: the same rows, tasks and
numbers, and frames within a decoder's rounding of lerobot's.

    .venv-lerobot/bin/python tools/make_lerobot_video_dataset.py OUT_DIR

The images are synthetic and move from frame to frame (a square crossing a gradient), so a frame
read from the wrong timestamp shows. The venv comes from `scripts/lerobot-venv.sh`.
"""

import argparse
import json
import os
import shutil
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402

SIZE = 64
FPS = 10
EPISODES = [(12, "pick up the blue cup"), (9, "put the blue cup in the dish bin")]
CAMERAS = ["base_0_rgb", "wrist_0_rgb"]
KEPT = [0, 5, 11, 12, 20]  # global frame indices kept as PNG (first, middle, episode edges, last)


def image(episode: int, t: int, cam: int) -> np.ndarray:
    y, x = np.mgrid[0:SIZE, 0:SIZE]
    img = np.stack([x * 4, y * 4, np.full_like(x, 64 + 96 * cam)], axis=-1).astype(np.uint8)
    s = 4 + 4 * t
    img[8 + 8 * episode : 24 + 8 * episode, s : s + 16] = (255, 255 - 40 * cam, 0)
    return img


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path)
    a = ap.parse_args()
    if a.out.exists():
        shutil.rmtree(a.out)
    names = ["shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3", "gripper"]
    features = {
        **{
            f"observation.images.{c}": {"dtype": "video", "shape": (SIZE, SIZE, 3), "names": ["height", "width", "channels"]}
            for c in CAMERAS
        },
        "observation.state": {"dtype": "float32", "shape": (7,), "names": names},
        "action": {"dtype": "float32", "shape": (7,), "names": names},
    }
    ds = LeRobotDataset.create(
        repo_id="local/lerobot_video", fps=FPS, features=features, root=a.out, robot_type="ur5e_sim", use_videos=True
    )
    for e, (n, task) in enumerate(EPISODES):
        for t in range(n):
            state = np.array([0.1 * e + 0.01 * t + 0.001 * j for j in range(7)], dtype=np.float32)
            ds.add_frame(
                {
                    **{f"observation.images.{c}": image(e, t, i) for i, c in enumerate(CAMERAS)},
                    "observation.state": state,
                    "action": state + 0.5,
                    "task": task,
                }
            )
        ds.save_episode()
    ds.finalize()

    # Read back with lerobot's own reader and decoder.
    back = LeRobotDataset(repo_id="local/lerobot_video", root=a.out)
    expected = a.out.parent / f"{a.out.name}-expected"
    if expected.exists():
        shutil.rmtree(expected)
    expected.mkdir()
    rows = []
    for i in range(len(back)):
        item = back[i]
        rows.append(
            {
                "index": int(item["index"]),
                "episode_index": int(item["episode_index"]),
                "frame_index": int(item["frame_index"]),
                "timestamp": float(item["timestamp"]),
                "task": item["task"],
                "state": [float(x) for x in item["observation.state"]],
            }
        )
        if i in KEPT:
            for c in CAMERAS:
                chw = item[f"observation.images.{c}"].numpy()  # float [0, 1], CHW
                hwc = np.clip(np.round(chw.transpose(1, 2, 0) * 255.0), 0, 255).astype(np.uint8)
                Image.fromarray(hwc).save(expected / f"frame{i:02d}_{c}.png")
    (expected / "rows.json").write_text(json.dumps({"video_backend": back._video_backend, "rows": rows}, indent=1) + "\n")
    print(f"{len(back)} frames, {back.num_episodes} episodes; decoded with {back._video_backend}; {expected}")


if __name__ == "__main__":
    main()
