"""Writes lerobot 0.6.1's processor files for a PI0 policy folder: `policy_preprocessor.json`,
`policy_postprocessor.json` and their normalizer state (`*_normalizer_processor.safetensors`),
as `PI0Policy` checkpoints carry them, with the steps lerobot's `make_pi0_pre_post_processors`
builds (the tokenizer step needs the hub, so its entry is left out: the Rust side reads a
`tokenizer.json` from the folder instead).

    .venv-lerobot/bin/python tools/make_lerobot_processor.py CONFIG_JSON OUT_DIR [--seed N]
        [--state-mode MEAN_STD] [--action-mode MEAN_STD]

The statistics are random, seeded; the point is the file layout and the numbers a loader must
reproduce, so `expected.json` beside them holds a state and its normalized value, and a model
output and its unnormalized action, as lerobot's own steps compute them. The tests' fixtures
under low_level/tests/data/lerobot_processor*/ were made with this from
low_level/tests/data/pi0_reference/policy/config.json (the second with `--state-mode MIN_MAX --action-mode
QUANTILES --seed 1 --zero-range-dim 2`).
"""

import argparse
import json
from pathlib import Path

import torch
from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
from lerobot.policies.pi0.processor_pi0 import Pi0NewLineProcessor
from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    NormalizerProcessorStep,
    PolicyProcessorPipeline,
    RenameObservationsProcessorStep,
    UnnormalizerProcessorStep,
)
from lerobot.processor.relative_action_processor import (
    AbsoluteActionsProcessorStep,
    RelativeActionsProcessorStep,
)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("config", type=Path, help="a PI0Policy config.json")
    ap.add_argument("out", type=Path)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--state-mode", default=None)
    ap.add_argument("--action-mode", default=None)
    ap.add_argument("--zero-range-dim", type=int, default=None, help="give this dim min == max and q01 == q99")
    a = ap.parse_args()
    cfg = json.loads(a.config.read_text())
    if a.state_mode:
        cfg["normalization_mapping"]["STATE"] = a.state_mode
    if a.action_mode:
        cfg["normalization_mapping"]["ACTION"] = a.action_mode
    feats = {}
    for name, f in {**cfg["input_features"], **cfg["output_features"]}.items():
        feats[name] = PolicyFeature(type=FeatureType[f["type"]], shape=tuple(f["shape"]))
    norm_map = {FeatureType[k]: NormalizationMode[v] for k, v in cfg["normalization_mapping"].items()}
    g = torch.Generator().manual_seed(a.seed)
    stats = {}
    for name, f in feats.items():
        if f.type in (FeatureType.STATE, FeatureType.ACTION):
            n = f.shape[0]
            mean = torch.randn(n, generator=g)
            std = torch.rand(n, generator=g) + 0.1
            lo = mean - 2 * std
            hi = mean + 2 * std
            mn, mx = lo - 0.5, hi + 0.5
            if a.zero_range_dim is not None:
                k = a.zero_range_dim
                mx[k], hi[k] = mn[k], lo[k]
            stats[name] = {"mean": mean, "std": std, "min": mn, "max": mx, "q01": lo, "q99": hi}
    names = cfg.get("action_feature_names")
    relative = RelativeActionsProcessorStep(
        enabled=cfg.get("use_relative_actions", False),
        exclude_joints=cfg.get("relative_exclude_joints", ["gripper"]),
        action_names=names,
    )
    pre = PolicyProcessorPipeline(
        steps=[
            RenameObservationsProcessorStep(rename_map={}),
            AddBatchDimensionProcessorStep(),
            Pi0NewLineProcessor(),
            DeviceProcessorStep(device="cpu"),
            relative,
            NormalizerProcessorStep(features=feats, norm_map=norm_map, stats=stats),
        ],
        name="policy_preprocessor",
    )
    post = PolicyProcessorPipeline(
        steps=[
            UnnormalizerProcessorStep(features=feats, norm_map=norm_map, stats=stats),
            AbsoluteActionsProcessorStep(enabled=relative.enabled, relative_step=relative),
            DeviceProcessorStep(device="cpu"),
        ],
        name="policy_postprocessor",
    )
    a.out.mkdir(parents=True, exist_ok=True)
    pre.save_pretrained(a.out)
    post.save_pretrained(a.out)

    state_key = next(k for k, f in feats.items() if f.type == FeatureType.STATE)
    n_state, n_action = feats[state_key].shape[0], feats["action"].shape[0]
    state = torch.randn(1, n_state, generator=g)
    model_out = torch.randn(1, n_action, generator=g)
    norm = pre.steps[-1]
    normalized = norm._normalize_observation({state_key: state}, inverse=False)[state_key]
    unnorm = post.steps[0]
    action = unnorm._normalize_action(model_out, inverse=True)
    expected = {
        "state": state[0].tolist(),
        "state_normalized": normalized[0].tolist(),
        "model_action": model_out[0].tolist(),
        "action": action[0].tolist(),
        "norm_map": cfg["normalization_mapping"],
    }
    (a.out / "expected.json").write_text(json.dumps(expected, indent=1) + "\n")

if __name__ == "__main__":
    main()
