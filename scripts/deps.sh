#!/usr/bin/env bash
# Installs what cellwatch needs to build and test on Debian 12, only what is missing.
# Idempotent and non-interactive; sourced by demo.sh and test.sh.
set -euo pipefail

# libcamera-dev: the `libcamera` cargo feature (libcamera:<index> cameras); v4l-utils:
# v4l2-ctl, to list and inspect V4L2 cameras (v4l2:/dev/videoN).
packages=(pkg-config clang libclang-dev libopencv-dev libopencv-contrib-dev mosquitto mosquitto-clients openssl systemd libcamera-dev v4l-utils python3-venv)
missing=()
for p in "${packages[@]}"; do
  # Compared, not piped into `grep -q`: under pipefail a grep that quits early can fail the pipe.
  [ "$(dpkg-query -W -f='${Status}' "$p" 2>/dev/null || true)" = "install ok installed" ] || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "installing: ${missing[*]}"
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

if ! command -v cargo >/dev/null 2>&1; then
  [ -x "$HOME/.cargo/bin/cargo" ] && export PATH="$HOME/.cargo/bin:$PATH"
fi
if ! command -v cargo >/dev/null 2>&1; then
  echo "cellwatch needs a Rust toolchain (1.88 or newer; Debian 12's own cargo is too old): install it with rustup, then run this again" >&2
  exit 1
fi
