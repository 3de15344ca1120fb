#!/usr/bin/env bash
# One-time (idempotent) setup of a fresh machine: system packages for headless rendering, the
# eval charts' font and the web page's browser test, and the MuJoCo 3.17.0 C library, taken from
# its PyPI wheel (the build never downloads anything itself).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"

MUJOCO_VERSION=3.17.0
MUJOCO_WHEEL_SHA256=d66928d86a2d1b601bbaa4dc11db50214d17d5301bb8afd84721313b67ff0874
dest="$root/third_party/mujoco"

log() { printf '[setup] %s\n' "$*" >&2; }

# --- Debian packages -------------------------------------------------------------------------
# Mesa's software EGL for the offscreen renderer; DejaVu for the text in `pi0 eval`'s chart;
# Chromium for the test that loads the server's web page headless.
need_pkgs=()
for pkg in libegl1 libegl-mesa0 libgl1-mesa-dri fonts-dejavu-core chromium; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || need_pkgs+=("$pkg")
done
if [ ${#need_pkgs[@]} -gt 0 ]; then
  log "installing ${need_pkgs[*]}"
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_pkgs[@]}"
fi

# --- MuJoCo C library from the PyPI wheel ---------------------------------------------------
if [ ! -f "$dest/lib/libmujoco.so.$MUJOCO_VERSION" ] || [ ! -f "$dest/include/mujoco/mujoco.h" ]; then
  tmp="$(mktemp -d)"
  trap 'rm -rf "$tmp"' EXIT
  log "fetching the mujoco==$MUJOCO_VERSION wheel"
  python3 -m pip download --quiet --no-deps --only-binary=:all: \
    --platform manylinux_2_28_x86_64 --python-version 3.11 --implementation cp \
    "mujoco==$MUJOCO_VERSION" -d "$tmp"
  wheel="$(ls "$tmp"/mujoco-"$MUJOCO_VERSION"-*.whl)"
  echo "$MUJOCO_WHEEL_SHA256  $wheel" | sha256sum --check --quiet - || {
    log "sha256 mismatch for $wheel: refusing to install it"; exit 1; }
  python3 - "$wheel" "$tmp/x" <<'PY'
import sys, zipfile
wheel, out = sys.argv[1], sys.argv[2]
with zipfile.ZipFile(wheel) as z:
    for name in z.namelist():
        if name == "mujoco/libmujoco.so.3.17.0" or name.startswith("mujoco/include/"):
            z.extract(name, out)
PY
  rm -rf "$dest"
  mkdir -p "$dest/lib"
  mv "$tmp/x/mujoco/include" "$dest/include"
  mv "$tmp/x/mujoco/libmujoco.so.$MUJOCO_VERSION" "$dest/lib/"
  log "MuJoCo $MUJOCO_VERSION installed in $dest"
fi
# The crate links against libmujoco.so; the loader asks for the versioned soname.
ln -sf "libmujoco.so.$MUJOCO_VERSION" "$dest/lib/libmujoco.so"

# --- candle-core with the gradient-accumulation patch -----------------------------------------
# Cargo.toml's [patch.crates-io] builds candle-core from here: the crates.io 0.11.1 source (the
# same checksum as Cargo.lock's) rewritten by scripts/patch_candle.py, which says why.
CANDLE_VERSION=0.11.1
CANDLE_CRATE_SHA256=d11c8be87cfbaef9ebb62fb3f850d1fc8e00cc1d11d393fdbe55a4d5c2cdb325
candle_dest="$root/third_party/candle-core"
candle_stamp="$CANDLE_CRATE_SHA256 $(sha256sum "$root/scripts/patch_candle.py" | cut -d' ' -f1)"
if [ "$(cat "$candle_dest/.pi0-patch" 2>/dev/null)" != "$candle_stamp" ]; then
  ctmp="$(mktemp -d)"
  crate="$ctmp/candle-core-$CANDLE_VERSION.crate"
  cached="$(ls "${CARGO_HOME:-$HOME/.cargo}"/registry/cache/*/candle-core-$CANDLE_VERSION.crate 2>/dev/null | head -1 || true)"
  if [ -n "$cached" ]; then
    cp "$cached" "$crate"
  else
    log "fetching candle-core $CANDLE_VERSION from crates.io"
    python3 -c 'import sys, urllib.request; urllib.request.urlretrieve(sys.argv[1], sys.argv[2])' \
      "https://static.crates.io/crates/candle-core/candle-core-$CANDLE_VERSION.crate" "$crate"
  fi
  echo "$CANDLE_CRATE_SHA256  $crate" | sha256sum --check --quiet - || {
    log "sha256 mismatch for $crate: refusing to use it"; rm -rf "$ctmp"; exit 1; }
  tar -xzf "$crate" -C "$ctmp"
  python3 "$root/scripts/patch_candle.py" "$ctmp/candle-core-$CANDLE_VERSION" || { rm -rf "$ctmp"; exit 1; }
  rm -rf "$candle_dest"
  mkdir -p "$root/third_party"
  mv "$ctmp/candle-core-$CANDLE_VERSION" "$candle_dest"
  echo "$candle_stamp" > "$candle_dest/.pi0-patch"
  rm -rf "$ctmp"
  log "candle-core $CANDLE_VERSION patched in $candle_dest"
fi

# --- openpi's own client, for the test that drives `pi0 serve-policy` with it -----------------
OPENPI_VENV="$root/.venv-openpi"
if ! "$OPENPI_VENV/bin/python" -c "import openpi_client.websocket_client_policy" 2>/dev/null; then
  log "installing openpi-client 0.1.2 into $OPENPI_VENV"
  python3 -m venv "$OPENPI_VENV"
  # 0.1.2 imports typing_extensions without declaring it.
  "$OPENPI_VENV/bin/pip" install --quiet openpi-client==0.1.2 typing_extensions==4.16.0
fi
