#!/usr/bin/env bash
# Whole-process wall times of identify and calibrate, the figures of the README's "How fast"
# table: each command run RUNS times (default 11) after one warm-up, min / median / max in ms.
#   scripts/time-commands.sh                 # target/release/cellwatch (built if missing)
#   CELLWATCH=/path/to/cellwatch RUNS=21 scripts/time-commands.sh
# Inputs, made in a temporary directory: the published expA-cam1 log three times over (7500
# measurements, stops renumbered +1000 and +2000) and a simulated 80-image session at 1280x720
# (`cellwatch simulate`: 40 poses x 2 frames). Needs ../shared/datasets/vsb-ur3.
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${RUNS:-11}
BIN=${CELLWATCH:-target/release/cellwatch}
if [[ ! -x $BIN ]]; then
    # shellcheck source=deps.sh
    source scripts/deps.sh
    cargo build --release --bin cellwatch
fi
LOG_SOURCE=../shared/datasets/vsb-ur3/expA-cam1.csv
[[ -f $LOG_SOURCE ]] || { echo "time-commands: $LOG_SOURCE is missing" >&2; exit 2; }
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT

awk -F, 'NR == 1 { print; next }
         NF > 1 { rows[++n] = $0 }
         END {
             for (k = 0; k < 3; k++)
                 for (i = 1; i <= n; i++) {
                     row = rows[i]; pose = substr(row, 1, index(row, ",") - 1)
                     printf "%.1f%s\n", pose + 1000 * k, substr(row, index(row, ","))
                 }
         }' "$LOG_SOURCE" > "$WORK/log7500.csv"
"$BIN" simulate --out "$WORK/session80" > /dev/null

# min, median and max of the numbers on stdin
stats() { sort -n | awk '{ v[NR] = $1 } END { printf "%8.1f %8.1f %8.1f\n", v[1], v[int((NR + 1) / 2)], v[NR] }'; }

time_command() {
    local label=$1
    shift
    "$@" > /dev/null 2>&1 || true # warm-up (and the page cache)
    for _ in $(seq "$RUNS"); do
        # bash's own clock (microseconds), no process started around the command
        local start=${EPOCHREALTIME/./}
        "$@" > /dev/null 2>&1 || true
        local end=${EPOCHREALTIME/./}
        echo $(((end - start) / 1000)).$(((end - start) % 1000 / 100))
    done | stats | sed "s/^/$(printf '%-44s' "$label")/"
}

printf '%-44s %8s %8s %8s\n' "command ($RUNS runs, wall ms)" min median max
time_command "--version" "$BIN" --version
time_command "identify 7500, --no-held-out" "$BIN" identify --robot ur3 --log "$WORK/log7500.csv" --no-held-out
time_command "identify 7500 (with 5 held-out folds)" "$BIN" identify --robot ur3 --log "$WORK/log7500.csv"
time_command "calibrate 80 images 1280x720, --no-held-out" "$BIN" calibrate "$WORK/session80" --no-held-out
time_command "calibrate 80 images 1280x720" "$BIN" calibrate "$WORK/session80"
