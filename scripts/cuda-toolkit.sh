#!/usr/bin/env bash
# The part of the CUDA toolkit that `cargo build --features cuda` needs, from PyPI: nvcc with
# its NVVM and CRT, the runtime's headers and library, and CCCL, into third_party/cuda (no GPU
# and no system toolkit needed to compile). Prints the environment to build with (and to run the
# binary, which links the runtime's libcudart.so.13; the GPU driver's libcuda comes from the system):
#
#   eval "$(scripts/cuda-toolkit.sh)" && cargo build --release --features cuda
#
# 13.4 because cudarc 0.19.10 (candle 0.11's) knows CUDA up to 13.4. CUDA_COMPUTE_CAP picks the
# GPU generation the kernels are compiled for (default 80: A100; 90 for H100/H200).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
dest="$root/third_party/cuda"
log() { printf '[cuda-toolkit] %s\n' "$*" >&2; }

wheels=(
  nvidia-cuda-nvcc==13.4.92
  nvidia-nvvm==13.4.92
  nvidia-cuda-crt==13.4.92
  nvidia-cuda-runtime==13.4.92
  nvidia-cuda-cccl==13.3.5.0.6
)
if [ ! -x "$dest/bin/nvcc" ] || [ ! -f "$dest/nvvm/bin/cicc" ]; then
  tmp="$(mktemp -d)"
  trap 'rm -rf "$tmp"' EXIT
  log "fetching ${wheels[*]}"
  python3 -m pip download --quiet --no-deps --only-binary=:all: \
    --platform manylinux2014_x86_64 --python-version 3.11 --implementation cp \
    "${wheels[@]}" -d "$tmp"
  python3 - "$tmp" <<'PY'
import glob, os, sys, zipfile
tmp = sys.argv[1]
for w in sorted(glob.glob(os.path.join(tmp, "*.whl"))):
    zipfile.ZipFile(w).extractall(os.path.join(tmp, "x"))
PY
  rm -rf "$dest"
  mv "$tmp/x/nvidia/cu13" "$dest"
  chmod +x "$dest"/bin/* "$dest"/nvvm/bin/*
  # candle-kernels links -lcudart; the wheel ships only the versioned library.
  ln -sf libcudart.so.13 "$dest/lib/libcudart.so"
  log "CUDA $("$dest/bin/nvcc" --version | sed -n 's/.*release \([0-9.]*\).*/\1/p') in $dest"
fi
cat <<EOF
export PATH="$dest/bin:\$PATH"
export CUDA_ROOT="$dest" CUDA_PATH="$dest" CUDA_HOME="$dest"
export LIBRARY_PATH="$dest/lib\${LIBRARY_PATH:+:\$LIBRARY_PATH}"
export LD_LIBRARY_PATH="$dest/lib\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
export CUDA_COMPUTE_CAP="\${CUDA_COMPUTE_CAP:-80}"
EOF
