"""Loads a folder written by `pi0 export lerobot` with lerobot 0.6.1's own `PI0Policy.from_pretrained`
and processor pipelines, runs one observation through them with a fixed noise, and writes the
action chunk lerobot gives (after its postprocessor: unnormalized, absolute), to compare with
`pi0 infer` on the same observation and noise.

    .venv-lerobot/bin/python tools/check_lerobot_export.py EXPORT_DIR --observation OBS_DIR \
        --noise NOISE.npy --out ACTIONS.npy [--tokens-out TOKENS.json]

OBS_DIR holds one PNG per camera (`<camera>.png`, any size: lerobot resizes with padding) and
`observation.json` ({"state": [...], "prompt": "..."}). The venv comes from
`scripts/lerobot-venv.sh`. Nothing is downloaded: the tokenizer is the folder's own (or one
given with --tokenizer).

lerobot's π0 builds only its gemma_2b / gemma_300m / So400m sizes. A folder with an
`hf_configs.json` (a model of other sizes) is built with its sizes injected the way
low_level/tests/data/pi0_reference/make_golden.py does it: the names `get_gemma_config`,
`PaliGemmaForConditionalGenerationWithPiGemma` and `PiGemmaForCausalLM` inside
`lerobot.policies.pi0.modeling_pi0` are wrapped to set the sizes lerobot hard-codes, just before
the real classes are built; everything else is lerobot's, unchanged.
"""

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from PIL import Image  # noqa: E402

from lerobot.policies.factory import make_pre_post_processors  # noqa: E402
from lerobot.policies.pi0 import modeling_pi0  # noqa: E402


def inject_sizes(hf: dict, image_size: int) -> None:
    text, expert, vision = hf["paligemma_text_config"], hf["gemma_expert_config"], hf["paligemma_vision_config"]

    def gemma(c):
        return modeling_pi0.GemmaConfig(
            width=c["hidden_size"],
            depth=c["num_hidden_layers"],
            mlp_dim=c["intermediate_size"],
            num_heads=c["num_attention_heads"],
            num_kv_heads=c["num_key_value_heads"],
            head_dim=c["head_dim"],
        )

    lm, ex = gemma(text), gemma(expert)
    vocab = text["vocab_size"]
    orig_paligemma = modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma
    orig_expert = modeling_pi0.PiGemmaForCausalLM

    def paligemma(config):
        config.vocab_size = vocab
        config._vocab_size = vocab  # noqa: SLF001
        config.image_token_index = vocab
        config.text_config.vocab_size = vocab
        for k in ("hidden_size", "num_hidden_layers", "num_attention_heads", "intermediate_size", "patch_size"):
            setattr(config.vision_config, k, vision[k])
        config.vision_config.layer_norm_eps = vision.get("layer_norm_eps", 1e-6)
        assert config.vision_config.image_size == image_size, (config.vision_config.image_size, image_size)
        config.vision_config.projection_dim = lm.width
        config.projection_dim = lm.width
        config.text_config.num_image_tokens = (image_size // vision["patch_size"]) ** 2
        config.text_config.rms_norm_eps = text.get("rms_norm_eps", 1e-6)
        return orig_paligemma(config=config)

    def expert_model(config):
        config.vocab_size = vocab
        config.rms_norm_eps = expert.get("rms_norm_eps", 1e-6)
        return orig_expert(config=config)

    modeling_pi0.get_gemma_config = lambda variant: {"gemma_2b": lm, "gemma_300m": ex}[variant]
    modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma = paligemma
    modeling_pi0.PiGemmaForCausalLM = expert_model


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("folder", type=Path, help="a folder written by `pi0 export lerobot`")
    ap.add_argument("--observation", type=Path, required=True)
    ap.add_argument("--noise", type=Path, required=True, help="[chunk_size, max_action_dim] (a leading 1 allowed)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--tokens-out", type=Path, default=None, help="write the tokenizer step's ids and mask (JSON)")
    ap.add_argument("--tokenizer", default=None, help="a tokenizer folder or name, for the tokenizer step")
    a = ap.parse_args()

    config = json.loads((a.folder / "config.json").read_text())
    hf_path = a.folder / "hf_configs.json"
    if hf_path.exists():
        inject_sizes(json.loads(hf_path.read_text()), config["image_resolution"][0])
    torch.manual_seed(0)
    policy = modeling_pi0.PI0Policy.from_pretrained(str(a.folder))
    policy.eval()
    overrides = {"tokenizer_processor": {"tokenizer_name": a.tokenizer}} if a.tokenizer else {}
    pre, post = make_pre_post_processors(
        policy.config, pretrained_path=str(a.folder), preprocessor_overrides=overrides
    )

    obs = json.loads((a.observation / "observation.json").read_text())
    batch = {"observation.state": torch.tensor(obs["state"], dtype=torch.float32), "task": obs["prompt"]}
    for key in config["input_features"]:
        if not key.startswith("observation.images."):
            continue
        png = a.observation / f"{key.removeprefix('observation.images.')}.png"
        if png.exists():
            img = np.asarray(Image.open(png).convert("RGB"), dtype=np.float32) / 255.0
            batch[key] = torch.from_numpy(img).permute(2, 0, 1).contiguous()
    batch = pre(batch)
    noise = torch.from_numpy(np.load(a.noise).astype(np.float32)).reshape(1, config["chunk_size"], config["max_action_dim"])
    with torch.no_grad():
        actions = policy.predict_action_chunk(batch, noise=noise)
        actions = post(actions)
    out = actions[0].cpu().numpy().astype(np.float32)
    np.save(a.out, out)
    tokens = {
        "prompt": obs["prompt"],
        "ids": batch["observation.language.tokens"][0].tolist(),
        "mask": batch["observation.language.attention_mask"][0].int().tolist(),
    }
    if a.tokens_out:
        a.tokens_out.write_text(json.dumps(tokens) + "\n")
    print(json.dumps({"folder": str(a.folder), "shape": list(out.shape), **tokens}))


if __name__ == "__main__":
    main()
