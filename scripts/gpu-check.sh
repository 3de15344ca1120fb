#!/usr/bin/env bash
# The checks for a machine with an NVIDIA GPU, in one go: the golden parity of both fixtures with
# `--device cuda`, a training step, and `bench policy` for the small and the 3.3B (`pi0`) presets.
# Writes every figure into one JSON file.
#
#   scripts/gpu-check.sh [OUT_DIR]          # builds target/release/pi0 with --features cuda
#   PI0_BIN=path/to/pi0 scripts/gpu-check.sh [OUT_DIR]   # uses a binary built already
#
# OUT_DIR defaults to $OUT (the device machine's folder that comes back), else reports/gpu-check.
# The script does not stop at a failed step: each step's exit status is in the JSON, and the
# script exits non-zero if any failed.
set -uo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
out="${1:-${OUT:-reports/gpu-check}}"
mkdir -p "$out"
log() { printf '[gpu-check] %s\n' "$*" >&2; }

if [ -z "${PI0_BIN:-}" ]; then
  # Kernels for this machine's GPU generation (9.0 -> 90), unless told.
  if [ -z "${CUDA_COMPUTE_CAP:-}" ]; then
    cap="$(nvidia-smi --query-gpu=compute_cap --format=csv,noheader 2>/dev/null | head -1 | tr -d .)"
    [ -z "$cap" ] || export CUDA_COMPUTE_CAP="$cap"
  fi
  # nvcc from PyPI when the machine has none (scripts/cuda-toolkit.sh).
  command -v nvcc >/dev/null || eval "$(scripts/cuda-toolkit.sh)"
  log "building pi0 with --features cuda"
  cargo build --release --features cuda -p orchestrator 2>"$out/build.log" || {
    log "the cuda build failed (see $out/build.log)"; }
  PI0_BIN="$root/target/release/pi0"
fi

device="${PI0_CHECK_DEVICE:-cuda}"   # cpu: the same run here, to try the script
step_timeout="${PI0_CHECK_STEP_TIMEOUT:-900}"   # seconds; a step past it has rc 124
steps=(
  "golden_pi0_reference|$PI0_BIN --device $device reference-check low_level/tests/data/pi0_reference"
  "golden_gqa_3cam|$PI0_BIN --device $device reference-check low_level/tests/data/golden_gqa_3cam"
  "train_step_small|$PI0_BIN --device $device bench train --preset small --batch 8 --iters 3"
  "bench_policy|$PI0_BIN --device $device bench policy --presets small,pi0 --iters 3"
)
failed=0
for s in "${steps[@]}"; do
  name="${s%%|*}"
  cmd="${s#*|}"
  log "$name: $cmd"
  t0="$(date +%s.%N)"
  timeout "$step_timeout" $cmd >"$out/$name.out" 2>"$out/$name.err"
  rc=$?
  t1="$(date +%s.%N)"
  [ "$rc" -eq 0 ] || failed=1
  printf '%s\n%s\n%s\n' "$rc" "$t0" "$t1" >"$out/$name.status"
done

python3 - "$out" "${steps[@]}" <<'PY'
import json, os, re, subprocess, sys

out, steps = sys.argv[1], sys.argv[2:]


def gpu():
    try:
        return subprocess.run(
            ["nvidia-smi", "--query-gpu=name,memory.total,driver_version", "--format=csv,noheader"],
            capture_output=True, text=True, check=True).stdout.strip()
    except Exception as e:  # no driver, no GPU: said so in the report
        return f"unknown ({e})"


report = {"gpu": gpu(), "steps": {}}
for s in steps:
    name, cmd = s.split("|", 1)
    rc, t0, t1 = open(os.path.join(out, name + ".status")).read().split()
    text = open(os.path.join(out, name + ".out")).read()
    step = {"command": cmd, "rc": int(rc), "wall_s": round(float(t1) - float(t0), 2)}
    if name.startswith("golden"):
        diffs = {m.group(1): float(m.group(2))
                 for m in re.finditer(r"^(\S+)\s+max abs diff (\S+)", text, re.M)}
        step["max_abs_diff"] = diffs
        step["worst"] = max(diffs.values()) if diffs else None
    else:
        # The benches end with their figures as one JSON line.
        for line in reversed(text.splitlines()):
            try:
                step["figures"] = json.loads(line)
                break
            except ValueError:
                continue
    err = open(os.path.join(out, name + ".err")).read().strip().splitlines()
    if int(rc) != 0:
        step["error"] = err[-5:]
    report["steps"][name] = step
path = os.path.join(out, "gpu-check.json")
with open(path, "w") as f:
    json.dump(report, f, indent=1)
print(path)
PY
exit "$failed"
