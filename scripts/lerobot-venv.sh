#!/usr/bin/env bash
# The Python venv with lerobot 0.6.1 that the round-trip checks (tools/*.py) and the fixtures made
# with lerobot (low_level/tests/data/lerobot/) use. lerobot 0.5+ needs Python >= 3.12 and this
# machine's Debian (bookworm) has 3.11, so CPython 3.13 is built from Debian trixie's source package
# (sha256-pinned, from deb.debian.org) into third_party/python3.13; nothing else is downloaded from
# outside PyPI. Idempotent; about 10 minutes and 5 GB (torch's wheel and its CUDA libraries) the
# first time. Not part of setup.sh: the test suite does not need it.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
log() { printf '[lerobot-venv] %s\n' "$*" >&2; }
# shellcheck source=lib/debian.sh
source "$root/scripts/lib/debian.sh"

PY_VERSION=3.13.5
PY_ORIG_SHA256=93e583f243454e6e9e4588ca2c2662206ad961659863277afcdb96801647d640
PY_URL="https://deb.debian.org/debian/pool/main/p/python3.13/python3.13_${PY_VERSION}.orig.tar.xz"
prefix="$root/third_party/python3.13"
venv="${LEROBOT_VENV:-$root/.venv-lerobot}"

if [ ! -x "$prefix/bin/python3.13" ]; then
  ensure_debian_packages build-essential libssl-dev zlib1g-dev libbz2-dev libffi-dev \
    libsqlite3-dev liblzma-dev libreadline-dev libncurses-dev uuid-dev xz-utils curl
  tmp="$(mktemp -d)"
  trap 'rm -rf "$tmp"' EXIT
  log "fetching CPython $PY_VERSION's source (Debian trixie)"
  curl -fsSL -o "$tmp/python.tar.xz" "$PY_URL"
  echo "$PY_ORIG_SHA256  $tmp/python.tar.xz" | sha256sum --check --quiet - || {
    log "sha256 mismatch for $PY_URL: refusing to build it"; exit 1; }
  tar -xJf "$tmp/python.tar.xz" -C "$tmp"
  log "building CPython $PY_VERSION into $prefix"
  (cd "$tmp/Python-$PY_VERSION" && ./configure --quiet --prefix="$prefix" --with-ensurepip=install \
    && make -s -j"$(nproc)" && make -s install) >"$tmp/build.log" 2>&1 || {
    tail -40 "$tmp/build.log" >&2; log "the CPython build failed"; exit 1; }
fi

if ! "$venv/bin/python" -c "import lerobot.policies.pi0, lerobot.datasets.lerobot_dataset, datasets, torch" 2>/dev/null; then
  log "installing lerobot[pi,dataset]==0.6.1 and torch==2.11.0 into $venv"
  "$prefix/bin/python3.13" -m venv "$venv"
  "$venv/bin/pip" install --quiet --upgrade pip
  "$venv/bin/pip" install --quiet "lerobot[pi,dataset]==0.6.1" torch==2.11.0
fi
log "ready: $venv/bin/python ($("$venv/bin/python" -c 'import lerobot, torch; print("lerobot", lerobot.__version__, "torch", torch.__version__)'))"
