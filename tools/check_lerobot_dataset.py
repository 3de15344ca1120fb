#!/usr/bin/env python
"""Opens a dataset written by `pi0 collect` with lerobot's own LeRobotDataset and prints its
length, features and one frame. Proves the files are LeRobot v3.0 as lerobot reads them.

Setup:  scripts/lerobot-venv.sh (lerobot[pi,dataset] 0.6.1, Python 3.13)
Usage:  .venv-lerobot/bin/python tools/check_lerobot_dataset.py DATASET_DIR [--frame I]

Offline: HF_HUB_OFFLINE is set, so nothing is fetched from a hub. Not part of CI.
"""

import argparse
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from lerobot.datasets.lerobot_dataset import LeRobotDataset  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("root")
    ap.add_argument("--frame", type=int, default=0)
    args = ap.parse_args()
    root = os.path.abspath(args.root)
    ds = LeRobotDataset(repo_id="local/" + os.path.basename(root.rstrip("/")), root=root)
    print(f"LeRobotDataset at {root}")
    print(f"  codebase_version {ds.meta.info['codebase_version']}, fps {ds.fps}, robot {ds.meta.robot_type}")
    print(f"  len(ds) = {len(ds)} frames, {ds.num_episodes} episodes")
    print(f"  tasks: {list(ds.meta.tasks.index)}")
    print("  features:")
    for k, f in ds.features.items():
        print(f"    {k:<32} {f['dtype']:<8} {tuple(f['shape'])}")
    item = ds[args.frame]
    print(f"  frame {args.frame}:")
    for k, v in item.items():
        if hasattr(v, "shape"):
            desc = f"{type(v).__name__} {tuple(v.shape)} {v.dtype}"
            if v.numel() <= 8:
                desc += f" = {[round(float(x), 4) for x in v.flatten()]}"
            else:
                desc += f" range [{float(v.min()):.3f}, {float(v.max()):.3f}]"
            print(f"    {k:<32} {desc}")
        else:
            print(f"    {k:<32} {v!r}")
    stats = ds.meta.stats["observation.state"]
    print(f"  stats observation.state mean {[round(float(x), 3) for x in stats['mean']]}")


if __name__ == "__main__":
    main()
