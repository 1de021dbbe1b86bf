#!/usr/bin/env bash
# Checks the Home Assistant discovery messages the box publishes with Home Assistant's own
# code (tests/ha/validate.py): the discovery schema of each platform and the templates on
# sample payloads. Installs homeassistant 2024.3.3 from PyPI into target/ha-venv (once, about
# 3 minutes; the last release that runs on Debian 12's Python 3.11), runs the demo cell with
# discovery on against a private mosquitto, and validates every retained config it left.
#
#   scripts/ha-validate.sh          # exit 0: every message passed
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/deps.sh

venv=target/ha-venv
ha_version=2024.3.3
if ! "$venv/bin/python" -c "import homeassistant.const as c, sys; sys.exit(c.__version__ != '$ha_version')" 2>/dev/null; then
  echo "installing homeassistant $ha_version into $venv (a few minutes)"
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q --disable-pip-version-check "homeassistant==$ha_version"
fi
cargo build --release --bin cellwatch 2>&1 | tail -n 1

work=$(mktemp -d)
broker_pid=""
cleanup() { [ -z "$broker_pid" ] || kill "$broker_pid" 2>/dev/null || true; rm -rf "$work"; }
trap cleanup EXIT
port=$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
printf 'listener %s 127.0.0.1\nallow_anonymous true\npersistence false\n' "$port" >"$work/mosquitto.conf"
/usr/sbin/mosquitto -c "$work/mosquitto.conf" >"$work/mosquitto.log" 2>&1 &
broker_pid=$!
cp demo/rigs.toml "$work/"
# The demo's cell, one second of it.
sed 's/^duration_s = .*/duration_s = 1.0/' demo/scenario.toml >"$work/scenario.toml"
sed -e "s|^state_dir = .*|state_dir = \"state\"|" demo/run.toml >"$work/run.toml"
python3 - "$work/run.toml" "$port" <<'PY'
import re, sys
path, port = sys.argv[1], sys.argv[2]
text = open(path).read()
text = re.sub(r"(?ms)^\[mqtt\].*?(?=^\[|\Z)", "", text)
text += f'\n[mqtt]\nurl = "mqtt://127.0.0.1:{port}"\ndiscovery = true\n'
open(path, "w").write(text)
PY
sleep 0.5
target/release/cellwatch run --exit-at-end --config "$work/run.toml" >/dev/null 2>"$work/run.log" \
  || { cat "$work/run.log"; exit 1; }
mosquitto_sub -h 127.0.0.1 -p "$port" -t 'homeassistant/#' -F '%t	%p' -W 3 >"$work/discovery.txt" 2>/dev/null || true
"$venv/bin/python" tests/ha/validate.py "$work/discovery.txt"
