#!/usr/bin/env bash
# Fuzzes cellwatch's parsers of outside input with cargo-fuzz (libFuzzer): measurement logs,
# replay files, session.toml, poses.csv, rig files, camera.yaml, measure configs, RTDE packages,
# MQTT joint payloads, MQTT requests (signed or not) and the state directory's outbox and
# seen-request files (targets in fuzz/fuzz_targets/). Not part of scripts/test.sh.
#
#   scripts/fuzz.sh [TARGET|all] [SECONDS]     default: all targets, 600 s each, one at a time
#
# libFuzzer runs in fork mode and goes on after a crash, timeout (10 s) or out-of-memory input
# (2 GiB), so one run collects every finding of its time.
# Each target's corpus is fuzz/corpus/TARGET (gitignored), seeded from fuzz/seeds/TARGET and,
# for measurement logs, the first rows of ../shared/datasets/vsb-ur3. A crash, timeout or
# out-of-memory input is written to fuzz/artifacts/TARGET/; the log of each run is
# fuzz/target/logs/TARGET.log and its last lines are the final statistics. Arguments after
# SECONDS go to libFuzzer. Reproduce a crash (its panic message and backtrace) with
#   (cd fuzz && RUSTC_BOOTSTRAP=1 cargo fuzz run -s none -a TARGET artifacts/TARGET/crash-...)
# then make it a test in tests/it/fuzz_regressions.rs.
#
# The stable toolchain is used with RUSTC_BOOTSTRAP=1 (libFuzzer needs unstable rustc flags).
# No sanitizer: cellwatch has no unsafe code and the parsers call no C++, so AddressSanitizer
# would halve the speed for nothing; debug assertions are on, so an integer overflow panics.
# The first build compiles every dependency with coverage instrumentation (fuzz/target).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/deps.sh

all=(measurement_log replay session_toml poses_csv rigs camera_yaml measure_config rtde mqtt_payload mqtt_request outbox_file)
target=${1:-all}
seconds=${2:-600}
shift $(( $# < 2 ? $# : 2 ))   # the rest goes to libFuzzer

if [ "$target" = all ]; then
  targets=("${all[@]}")
elif [[ " ${all[*]} " == *" $target "* ]]; then
  targets=("$target")
else
  echo "fuzz.sh: unknown target '$target'; one of: all ${all[*]}" >&2
  exit 2
fi
if ! [[ "$seconds" =~ ^[0-9]+$ ]]; then
  echo "fuzz.sh: SECONDS must be a whole number, got '$seconds'" >&2
  exit 2
fi

if ! cargo fuzz --version >/dev/null 2>&1; then
  echo "installing cargo-fuzz"
  cargo install cargo-fuzz --locked
fi
export RUSTC_BOOTSTRAP=1
mkdir -p fuzz/target/logs

# Largest input per target, bytes: a few times the largest seed, so mutations can grow them.
max_len() {
  case $1 in
    measurement_log) echo 16384 ;;
    camera_yaml | rtde) echo 4096 ;;
    mqtt_payload) echo 1024 ;;
    *) echo 8192 ;;
  esac
}
dict() {
  case $1 in
    session_toml | rigs | measure_config) echo fuzz/dict/toml.dict ;;
    *) echo "fuzz/dict/$1.dict" ;;
  esac
}
seed() {
  local corpus=fuzz/corpus/$1
  mkdir -p "$corpus"
  cp -n fuzz/seeds/"$1"/* "$corpus"/ 2>/dev/null || true
  local data=../shared/datasets/vsb-ur3
  if [ "$1" = measurement_log ] && [ -d "$data" ]; then
    for f in "$data"/*.csv; do
      [ -e "$corpus/vsb-$(basename "$f")" ] || head -n 20 "$f" >"$corpus/vsb-$(basename "$f")"
    done
  fi
}

flags=(--sanitizer none --debug-assertions)
status=0
for t in "${targets[@]}"; do
  seed "$t"
  log=fuzz/target/logs/$t.log
  # Scratch session directories (session_toml, poses_csv, measure_config), one per target.
  export CELLWATCH_FUZZ_TMP="$PWD/fuzz/target/scratch/$t"
  mkdir -p "$CELLWATCH_FUZZ_TMP"
  echo "== $t: ${seconds} s, corpus fuzz/corpus/$t, log $log"
  set +e
  (cd fuzz && nice -n 19 cargo fuzz run "${flags[@]}" "$t" "corpus/$t" -- \
      -max_total_time="$seconds" -timeout=10 -rss_limit_mb=2048 -max_len="$(max_len "$t")" \
      -dict="../$(dict "$t")" -fork=1 -ignore_crashes=1 -ignore_timeouts=1 -ignore_ooms=1 \
      "$@") >"$log" 2>&1
  rc=$?
  set -e
  rm -rf "${CELLWATCH_FUZZ_TMP:?}"
  # The last status line: '#EXECUTIONS: cov: .. ft: .. corp: .. exec/s: .. oom/timeout/crash: ..'
  grep -E '^#[0-9]+: cov:' "$log" | tail -n 1 || true
  grep -E 'panicked at|CRASH|TIMEOUT|OOM|deadly signal' "$log" | sort | uniq -c | sort -rn | head -n 20 || true
  echo "corpus: $(find "fuzz/corpus/$t" -type f | wc -l) inputs; findings: $(find "fuzz/artifacts/$t" -type f 2>/dev/null | wc -l) files in fuzz/artifacts/$t"
  if [ "$rc" -ne 0 ]; then
    echo "== $t: libFuzzer exited $rc: see $log and fuzz/artifacts/$t/" >&2
    status=1
  fi
done
exit $status
