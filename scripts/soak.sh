#!/usr/bin/env bash
# Soak: `cellwatch run` on a rendered cell for a long time, as fast as it can render (the
# cell's frame clock, not the wall clock), against a mosquitto that is stopped for 5 s every
# 10 minutes, with a fixture pushed 3 mm and back every 300 s of frame time and a pallet hidden
# now and then. Every 30 s it samples the process and its state directory; at the end it
# writes the samples, a summary and a chart. Not part of scripts/test.sh.
#
#   scripts/soak.sh [HOURS] [OUT_DIR]      default 2 h, target/soak
#
#   CELLWATCH_BIN   the binary to soak (default target/release/cellwatch, built if missing)
#   SOAK_NICE       nice level of the soaked process (default 0)
#
# OUT_DIR/samples.csv: wall_s, frames (from the last …/stats), rss_kib (VmRSS), fds (open file
#   descriptors), threads, outbox_files, state_kib (du of the state directory), layout_versions,
#   events_received (what a subscriber got on …/events), broker_restarts.
# OUT_DIR/summary.txt: first and last samples, the largest values, and the change of each over
#   the second half of the run (flat is what a box that runs for years needs).
# OUT_DIR/soak.svg: rss_kib, fds, outbox_files and state_kib against frames.
# OUT_DIR/run.log is the appliance's log, OUT_DIR/broker.log the broker's.
set -euo pipefail
cd "$(dirname "$0")/.."
hours=${1:-2}
out=${2:-target/soak}
bin=${CELLWATCH_BIN:-target/release/cellwatch}
if [[ ! -x $bin ]]; then
  source scripts/deps.sh
  cargo build --release --bin cellwatch
fi
bin=$(realpath "$bin")
command -v mosquitto_sub >/dev/null || { echo "soak: mosquitto-clients are needed (scripts/deps.sh)" >&2; exit 2; }
rm -rf "$out"
mkdir -p "$out/state"
out=$(cd "$out" && pwd)
end_s=$(python3 -c "print(int(float('$hours') * 3600))")

# The cell: 10 fps of frame time; moves and hides generated for far longer than the run lasts.
cp demo/rigs.toml "$out/rigs.toml"
python3 - "$out/scenario.toml" <<'EOF'
import sys
lines = [
    "fps = 10.0", "duration_s = 900000.0", "supersampling = 2",
    "camera_position_mm = [350.0, -450.0, 800.0]", "camera_target_mm = [20.0, 60.0, 0.0]",
    "[[component]]", 'rig = "fixture-a"', "translation_mm = [230.0, 60.0, 0.0]", "rotation_deg = [0.0, 0.0, 10.0]",
    "[[component]]", 'rig = "pallet"', "translation_mm = [-170.0, 150.0, 0.0]",
]
for k in range(3000):
    t = 300.0 * k
    lines += ["[[move]]", f"at_s = {t + 100.0}", 'rig = "fixture-a"', "translation_mm = [3.0, 0.0, 0.0]",
              "[[move]]", f"at_s = {t + 200.0}", 'rig = "fixture-a"', "translation_mm = [-3.0, 0.0, 0.0]"]
    if k % 4 == 0:
        lines += ["[[hide]]", 'rig = "pallet"', f"from_s = {t + 250.0}", f"to_s = {t + 254.0}"]
open(sys.argv[1], "w").write("\n".join(lines) + "\n")
EOF

port=
for _ in $(seq 50); do
  port=$(shuf -i 20000-60000 -n 1)
  (echo > "/dev/tcp/127.0.0.1/$port") 2>/dev/null || break
done
printf 'listener %s 127.0.0.1\nallow_anonymous true\npersistence false\n' "$port" > "$out/mosquitto.conf"
cat > "$out/run.toml" <<EOF
device_id = "soak-cell"
state_dir = "state"
rigs = "rigs.toml"
[monitor]
stats_interval_s = 60.0
[camera]
source = "sim:scenario.toml"
fps = 10.0
width_px = 960
height_px = 540
[world]
board = "world"
[[component]]
name = "fixture-a"
board = "fixture-a"
[[component]]
name = "pallet"
board = "pallet"
[mqtt]
url = "mqtt://127.0.0.1:$port"
commands = true
EOF

pids=()
cleanup() {
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
  pkill -f "mosquitto -c $out/mosquitto.conf" 2>/dev/null || true
  pkill -f "mosquitto_sub -p $port" 2>/dev/null || true
}
trap cleanup EXIT

broker_up() {
  /usr/sbin/mosquitto -c "$out/mosquitto.conf" >> "$out/broker.log" 2>&1 &
  broker=$!
  for _ in $(seq 50); do (echo > "/dev/tcp/127.0.0.1/$port") 2>/dev/null && break; sleep 0.1; done
}
broker_up
restarts=0

# Subscribers that come back after each broker restart.
( while true; do mosquitto_sub -p "$port" -t 'cellwatch/soak-cell/stats' >> "$out/stats.jsonl" 2>/dev/null || true; sleep 1; done ) &
pids+=($!)
( while true; do mosquitto_sub -p "$port" -q 1 -i soak-events -c -t 'cellwatch/soak-cell/events' >> "$out/events.jsonl" 2>/dev/null || true; sleep 1; done ) &
pids+=($!)

(cd "$out" && exec nice -n "${SOAK_NICE:-0}" "$bin" run --config run.toml) 2> "$out/run.log" &
cw=$!
pids+=("$cw")

echo "wall_s,frames,rss_kib,fds,threads,outbox_files,state_kib,layout_versions,events_received,broker_restarts" > "$out/samples.csv"
start=$(date +%s)
next_restart=600
while true; do
  now=$(( $(date +%s) - start ))
  if ! kill -0 "$cw" 2>/dev/null; then
    echo "soak: cellwatch ended after $now s; see $out/run.log" >&2
    exit 1
  fi
  if (( now >= next_restart )); then
    kill "$broker"; wait "$broker" 2>/dev/null || true
    sleep 5
    broker_up
    restarts=$((restarts + 1))
    next_restart=$((next_restart + 600))
  fi
  frames=$(tail -n 1 "$out/stats.jsonl" 2>/dev/null | python3 -c "import json,sys
try: print(json.loads(sys.stdin.read())['frames'])
except Exception: print(0)")
  rss=$(awk '/^VmRSS/ {print $2}' "/proc/$cw/status")
  threads=$(awk '/^Threads/ {print $2}' "/proc/$cw/status")
  fds=$(ls "/proc/$cw/fd" | wc -l)
  # (Directories that do not exist yet count 0.)
  outbox=$( (find "$out/state/outbox" -maxdepth 1 -name '*.msg' 2>/dev/null || true) | wc -l)
  state_kib=$( (du -sk "$out/state" 2>/dev/null || echo 0) | cut -f1)
  layouts=$( (find "$out/state/layout" -name 'layout-*.json' 2>/dev/null || true) | wc -l)
  events=$( (cat "$out/events.jsonl" 2>/dev/null || true) | wc -l)
  echo "$now,$frames,$rss,$fds,$threads,$outbox,$state_kib,$layouts,$events,$restarts" >> "$out/samples.csv"
  (( now >= end_s )) && break
  sleep 30
done
kill -TERM "$cw"; wait "$cw" || true

python3 - "$out" <<'EOF'
import csv, sys
out = sys.argv[1]
rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(open(f"{out}/samples.csv"))]
keys = ["frames", "rss_kib", "fds", "threads", "outbox_files", "state_kib", "layout_versions", "events_received"]
half = rows[len(rows) // 2]
last = rows[-1]
lines = [f"soak of {last['wall_s'] / 3600:.2f} h, {int(last['frames'])} frames, {int(last['broker_restarts'])} broker restarts, {len(rows)} samples", ""]
lines.append(f"{'':18}{'first':>12}{'half':>12}{'last':>12}{'max':>12}{'2nd half':>12}")
for k in keys:
    first, mid, end, top = rows[0][k], half[k], last[k], max(r[k] for r in rows)
    lines.append(f"{k:18}{first:12.0f}{mid:12.0f}{end:12.0f}{top:12.0f}{end - mid:+12.0f}")
open(f"{out}/summary.txt", "w").write("\n".join(lines) + "\n")
print("\n".join(lines))

# The chart: each series scaled to its own maximum, against frames.
W, H, M = 900, 420, 50
xs = [r["frames"] for r in rows]
x_max = max(xs) or 1
colors = {"rss_kib": "#1f77b4", "fds": "#d62728", "outbox_files": "#2ca02c", "state_kib": "#9467bd"}
svg = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" font-size="12">',
       f'<rect width="{W}" height="{H}" fill="white"/>',
       f'<text x="{M}" y="20">cellwatch soak: {int(last["frames"])} frames, {last["wall_s"] / 3600:.2f} h, {int(last["broker_restarts"])} broker restarts (each series / its maximum)</text>',
       f'<line x1="{M}" y1="{H - M}" x2="{W - M}" y2="{H - M}" stroke="black"/>',
       f'<line x1="{M}" y1="{M}" x2="{M}" y2="{H - M}" stroke="black"/>',
       f'<text x="{W // 2}" y="{H - 15}" text-anchor="middle">frames</text>']
for i, (k, c) in enumerate(colors.items()):
    top = max(r[k] for r in rows) or 1
    pts = " ".join(f"{M + (W - 2 * M) * x / x_max:.1f},{H - M - (H - 2 * M) * r[k] / top:.1f}" for x, r in zip(xs, rows))
    svg.append(f'<polyline fill="none" stroke="{c}" stroke-width="1.5" points="{pts}"/>')
    svg.append(f'<text x="{W - M - 230}" y="{M + 16 * i}" fill="{c}">{k} (max {top:.0f})</text>')
svg.append("</svg>")
open(f"{out}/soak.svg", "w").write("\n".join(svg) + "\n")
EOF
echo "soak: $out/samples.csv, $out/summary.txt, $out/soak.svg"
