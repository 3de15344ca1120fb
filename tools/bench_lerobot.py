#!/usr/bin/env python
"""Times lerobot 0.6.1's PI0 `sample_actions` on CPU for the configurations of the Rust bench
(`pi0 bench policy`, or `cargo bench -p low_level`): one observation, every camera
present, a full prompt, random weights.

Setup:  scripts/lerobot-venv.sh (lerobot[pi,dataset] 0.6.1, torch 2.11.0, Python 3.13)
Usage:  .venv-lerobot/bin/python tools/bench_lerobot.py --preset small|pi0 --dtype float32|bfloat16 [--iters N] [--threads T]
        .venv-lerobot/bin/python tools/bench_lerobot.py --mode train --preset small --batch 8 [--iters N] [--autocast]
            (one training step: PI0's flow-matching forward, backward, torch AdamW, as `pi0 bench train`)

Nothing is downloaded. For `small`, the sizes lerobot hard-codes (Gemma variants, vocab, SigLIP) are replaced
just before its modules are built, the way low_level/tests/data/pi0_reference/make_golden.py does; `pi0` is lerobot's default
3.3B configuration with its own random initialisation.
"""

import argparse
import json
import os
import statistics
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import torch  # noqa: E402

from lerobot.configs import FeatureType, PolicyFeature  # noqa: E402
from lerobot.policies.pi0 import modeling_pi0  # noqa: E402
from lerobot.policies.pi0.configuration_pi0 import PI0Config  # noqa: E402

# Mirrors low_level's Pi0Config::small() (docs/architecture.md's CPU comparison configuration).
SMALL = {
    "vocab": 1000,
    "image": 96,
    "patch": 12,
    "vision": dict(hidden_size=128, num_hidden_layers=4, num_attention_heads=4, intermediate_size=512),
    "lm": modeling_pi0.GemmaConfig(width=256, depth=4, mlp_dim=1024, num_heads=8, num_kv_heads=1, head_dim=32),
    "expert": modeling_pi0.GemmaConfig(width=128, depth=4, mlp_dim=512, num_heads=8, num_kv_heads=1, head_dim=32),
    "cameras": ["base_0_rgb", "left_wrist_0_rgb"],
    "tokens": 16,
}
PI0 = {"image": 224, "cameras": ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"], "tokens": 48}


def inject_small_sizes():
    base_pg = modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma
    base_ex = modeling_pi0.PiGemmaForCausalLM
    s = SMALL

    def paligemma(config):
        config.vocab_size = s["vocab"]
        config._vocab_size = s["vocab"]  # noqa: SLF001
        config.image_token_index = s["vocab"]
        config.text_config.vocab_size = s["vocab"]
        for k, v in s["vision"].items():
            setattr(config.vision_config, k, v)
        config.vision_config.patch_size = s["patch"]
        config.vision_config.projection_dim = s["lm"].width
        config.projection_dim = s["lm"].width
        config.text_config.num_image_tokens = (s["image"] // s["patch"]) ** 2
        return base_pg(config=config)

    def expert(config):
        config.vocab_size = s["vocab"]
        return base_ex(config=config)

    modeling_pi0.get_gemma_config = lambda variant: {"gemma_2b": s["lm"], "gemma_300m": s["expert"]}[variant]
    modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma = paligemma
    modeling_pi0.PiGemmaForCausalLM = expert


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", choices=["small", "pi0"], default="small")
    ap.add_argument("--dtype", choices=["float32", "bfloat16"], default="float32")
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--mode", choices=["infer", "train"], default="infer")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--autocast", action="store_true",
                    help="train mode: the forward under torch.autocast('cpu', dtype=torch.bfloat16), "
                         "the counterpart of `pi0 bench train --bf16-products`")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    p = SMALL if args.preset == "small" else PI0
    if args.preset == "small":
        inject_small_sizes()

    cfg = PI0Config(
        device="cpu",
        dtype=args.dtype,
        chunk_size=50,
        n_action_steps=50,
        num_inference_steps=10,
        image_resolution=(p["image"], p["image"]),
        tokenizer_max_length=p["tokens"],
    )
    cfg.input_features = {
        **{f"observation.images.{c}": PolicyFeature(type=FeatureType.VISUAL, shape=(3, p["image"], p["image"])) for c in p["cameras"]},
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(32,)),
    }
    cfg.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(32,))}
    t0 = time.perf_counter()
    policy = modeling_pi0.PI0Policy(cfg).eval()
    build_s = time.perf_counter() - t0
    model = policy.model
    n_params = sum(x.numel() for x in model.parameters())

    g = torch.Generator().manual_seed(0)
    images = [torch.rand((1, 3, p["image"], p["image"]), generator=g) * 2 - 1 for _ in p["cameras"]]
    masks = [torch.ones(1, dtype=torch.bool) for _ in p["cameras"]]
    vocab = SMALL["vocab"] if args.preset == "small" else 257152
    tokens = torch.randint(1, vocab, (1, p["tokens"]), generator=g)
    tok_masks = torch.ones((1, p["tokens"]), dtype=torch.bool)
    state = torch.randn((1, 32), generator=g)
    noise = torch.randn((1, 50, 32), generator=g)

    if args.mode == "train":
        return train(args, model, p, n_params)

    times = []
    with torch.no_grad():
        for i in range(args.iters + 1):
            t = time.perf_counter()
            model.sample_actions(images, masks, tokens, tok_masks, state, noise=noise)
            if i > 0:
                times.append((time.perf_counter() - t) * 1e3)
    print(json.dumps({
        "preset": args.preset,
        "dtype": args.dtype,
        "threads": args.threads,
        "params_m": round(n_params / 1e6, 1),
        "build_s": round(build_s, 1),
        "iters": args.iters,
        "sample_actions_median_ms": round(statistics.median(times), 1),
        "sample_actions_min_ms": round(min(times), 1),
        "torch": torch.__version__,
    }))


def train(args, model, p, n_params):
    """Times forward + backward + AdamW on a random batch, split like the Rust bench."""
    model.train()
    b = args.batch
    g = torch.Generator().manual_seed(0)
    images = [torch.rand((b, 3, p["image"], p["image"]), generator=g) * 2 - 1 for _ in p["cameras"]]
    masks = [torch.ones(b, dtype=torch.bool) for _ in p["cameras"]]
    vocab = SMALL["vocab"] if args.preset == "small" else 257152
    tokens = torch.randint(1, vocab, (b, p["tokens"]), generator=g)
    tok_masks = torch.ones((b, p["tokens"]), dtype=torch.bool)
    state = torch.randn((b, 32), generator=g)
    actions = torch.randn((b, 50, 32), generator=g)
    noise = torch.randn((b, 50, 32), generator=g)
    t = torch.linspace(0.1, 0.9, b)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.9, 0.95), weight_decay=1e-10)
    fwd, bwd, upd = [], [], []
    for i in range(args.iters + 1):
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.autocast):
            losses = model.forward(images, masks, tokens, tok_masks, state, actions, noise=noise, time=t)
            loss = losses[:, :, :7].float().mean()
        t1 = time.perf_counter()
        opt.zero_grad()
        loss.backward()
        t2 = time.perf_counter()
        opt.step()
        t3 = time.perf_counter()
        if i > 0:
            fwd.append(t1 - t0)
            bwd.append(t2 - t1)
            upd.append(t3 - t2)
    f, bw, u = statistics.median(fwd), statistics.median(bwd), statistics.median(upd)
    print(json.dumps({
        "mode": "train",
        "preset": args.preset,
        "batch": b,
        "autocast_bf16": args.autocast,
        "threads": args.threads,
        "params_m": round(n_params / 1e6, 1),
        "forward_ms": round(f * 1e3, 1),
        "backward_ms": round(bw * 1e3, 1),
        "optimizer_ms": round(u * 1e3, 1),
        "step_ms": round((f + bw + u) * 1e3, 1),
        "samples_per_s": round(b / (f + bw + u), 2),
        "torch": torch.__version__,
    }))


if __name__ == "__main__":
    main()
