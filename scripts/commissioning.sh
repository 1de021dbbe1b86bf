#!/usr/bin/env bash
# The README's chapter "Commissioning a cell", followed from start to finish on a rendered
# cell: rig new -> rig print -> (mount) -> camera calibrate --live -> aim -> measure + calibrate
# -> check-config --watch -> run. Every step is the command a technician types at a real cell;
# only the camera (`sim:`, a rendered one) and the robot's joints (a replay of a path) stand in
# for the hardware. Outputs stay in target/commissioning to look at afterwards.
#
#   ./scripts/commissioning.sh
#
# Takes about 3 minutes on 2 cores. Idempotent: the work directory is made afresh each time.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/deps.sh

cargo build --quiet
cw=$PWD/${CARGO_TARGET_DIR:-target}/debug/cellwatch
demo=$PWD/demo/commissioning
work=target/commissioning
rm -rf "$work"
mkdir -p "$work"
cd "$work"
step() { printf '\n== %s\n' "$*"; }

step "1. Design the rigs (rig new) and print them (rig print: SVG at millimetre scale)"
$cw rig new --rigs rigs.toml --name world grid --cols 3 --rows 3 --marker-mm 70 --gap-mm 20
$cw rig new --rigs rigs.toml --name fixture-a grid --cols 2 --rows 2 --marker-mm 50 --gap-mm 15
$cw rig new --rigs rigs.toml --name calib grid --cols 6 --rows 4 --marker-mm 40
for rig in world fixture-a calib; do
  $cw rig print --rigs rigs.toml --board "$rig" --out "$rig.svg"
done
ls ./*.svg
echo "(print each at 100 %, check one marker's side with a ruler, glue flat: world on the table,"
echo " fixture-a on the fixture, calib on a stiff board to hold. The tool rig on the rendered"
echo " robot's flange is the virtual cell's own five-marker rig; on a real cell, rig new makes"
echo " one: cellwatch rig new --rigs rigs.toml --name tool three-face --edge-mm 80 --marker-mm 60)"

step "2. Calibrate the camera from the board held in front of it (camera calibrate --live)"
# Before there is a camera file, [camera] gives only the size.
cat > camera-setup.toml <<EOF
device_id = "cell-1"
state_dir = "state"
rigs = "rigs.toml"
[camera]
source = "sim:$demo/calib-scenario.toml"
fps = 10.0
width_px = 1280
height_px = 720
[world]
board = "world"
[[component]]
name = "calib"
board = "calib"
EOF
$cw camera calibrate --live --config camera-setup.toml --board calib --images camera-views \
  --out camera.yaml --report camera-report
echo "(the rendered camera is the default model of its size: fx = fy = 900 px, cx 642.5, cy 357.5 px)"

step "3. Aim and focus (aim): markers seen, their size, edge sharpness, position std per rig"
cat > cell.toml <<EOF
device_id = "cell-1"
state_dir = "state"
rigs = "rigs.toml"
[camera]
source = "sim:$demo/cell-scenario.toml"
intrinsics = "camera.yaml"
fps = 10.0
[world]
board = "world"
[[component]]
name = "fixture-a"
board = "fixture-a"
threshold_mm = 1.0
threshold_deg = 0.5
EOF
$cw aim --config cell.toml --frames 15

step "4. Measure the robot's path (measure) and calibrate base and tool (calibrate)"
# The robot's calibration program: 20 stops that show the tool rig, held 1.2 s each. On a real
# cell they come from the robot (rtde:HOST); here, a replay of the same joints.
$cw simulate --out path-source --poses 20 --frames 1 >/dev/null
awk -F, 'NR > 1 { n++; for (j = 1; j <= 6; j++) q[n, j] = $(j + 3) }
  END {
    print "ts,q1,q2,q3,q4,q5,q6"; t = 0
    for (k = 1; k <= n; k++) {
      if (k > 1) for (i = 1; i <= 40; i++) {          # 0.4 s move from the last stop
        line = sprintf("%.3f", t); s = i / 40
        for (j = 1; j <= 6; j++) line = line sprintf(",%.9f", q[k-1, j] + (q[k, j] - q[k-1, j]) * s)
        print line; t += 0.01
      }
      for (i = 0; i < 120; i++) {                     # 1.2 s still
        line = sprintf("%.3f", t)
        for (j = 1; j <= 6; j++) line = line sprintf(",%.9f", q[k, j])
        print line; t += 0.01
      }
    }
  }' path-source/poses.csv > joints.csv
# The rendered robot carries the virtual cell's tool rig: its rigs (the same world rig) are
# those of the session simulate wrote.
cat > measure.toml <<EOF
rigs = "path-source/session.toml"
[robot]
model = "ur3"
[camera]
source = "sim:default"
intrinsics = "camera.yaml"
fps = 10.0
[world]
board = "world"
[tool]
board = "tool"
[joints]
source = "replay:joints.csv"
timeout_s = 5.0
[protocol]
settle_s = 0.3
frames_per_pose = 2
EOF
$cw measure --config measure.toml --out session
$cw calibrate session --report calibration-report
echo "(the rendered cell's truth: $(tr -d '\n ' < path-source/truth.json | cut -c1-160)...)"

step "5. Thresholds the views can hold (check-config --watch)"
$cw check-config cell.toml --watch 30
# As the check says: the threshold goes to at least 5 times the filtered noise.
sed -i 's/^threshold_mm = 1.0$/threshold_mm = 2.5/' cell.toml
echo "(threshold_mm raised to 2.5 in cell.toml)"

step "6. Watch (run): fixture-a is pushed 3 mm at 25 s of the rendered cell"
$cw run --config cell.toml --exit-at-end 2>&1 | grep -E "moved|established|stopped|watching" || true
echo
echo "outputs in $work: the rig SVGs, camera.yaml, camera-report/, session/, calibration-report/"
