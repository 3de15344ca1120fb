#!/usr/bin/env bash
# Regenerates tests/data/golden_gqa_3cam/ with pi0_reference/make_golden.py at other sizes:
# 3 cameras, 2 KV heads (grouped queries), head_dim 8, chunk 5, 3 steps, 48px images with patch 12,
# state 7 / action 5, 6 token slots. Needs the lerobot venv of tools/bench_lerobot.py.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
src="$here/pi0_reference/make_golden.py"
py="${PYTHON:-$here/../../../.venv-lerobot/bin/python}"
tmp="$(mktemp -d)"
sed -e 's/^VOCAB = 300/VOCAB = 500/' -e 's/^IMG = 32/IMG = 48/' -e 's/^PATCH = 8/PATCH = 12/' \
  -e 's/^VISION = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64)/VISION = dict(hidden_size=48, num_hidden_layers=3, num_attention_heads=4, intermediate_size=96)/' \
  -e 's/^LM = modeling_pi0.GemmaConfig(width=64, depth=2, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16)/LM = modeling_pi0.GemmaConfig(width=100, depth=3, mlp_dim=160, num_heads=8, num_kv_heads=2, head_dim=8)/' \
  -e 's/^EXPERT = modeling_pi0.GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=8, num_kv_heads=1, head_dim=16)/EXPERT = modeling_pi0.GemmaConfig(width=40, depth=3, mlp_dim=72, num_heads=8, num_kv_heads=2, head_dim=8)/' \
  -e 's/^STATE_DIM = 6/STATE_DIM = 7/' -e 's/^ACTION_DIM = 6/ACTION_DIM = 5/' -e 's/^CHUNK = 8/CHUNK = 5/' \
  -e 's/^NUM_STEPS = 4/NUM_STEPS = 3/' -e 's/^TOK_LEN = 8/TOK_LEN = 6/' \
  -e 's|^CAMERAS = \["observation.images.base_0_rgb", "observation.images.left_wrist_0_rgb"\]|CAMERAS = ["observation.images.base_0_rgb", "observation.images.left_wrist_0_rgb", "observation.images.right_wrist_0_rgb"]|' \
  "$src" > "$tmp/make_golden.py"
"$py" "$tmp/make_golden.py" "$tmp/out"
out="$here/golden_gqa_3cam"
mkdir -p "$out/policy"
cp "$tmp"/out/{hf_configs.json,inputs.safetensors,outputs.safetensors} "$out/"
cp "$tmp"/out/policy/{config.json,model.safetensors} "$out/policy/"
rm -rf "$tmp"
