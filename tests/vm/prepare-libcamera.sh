#!/usr/bin/env bash
# Host side of the libcamera stage: what the uvc stage stages (binaries, rigs, the cell, its
# frames, uvc_gadget), a cellwatch built with the `libcamera` feature, and the qemu devices:
# the PCI xHCI controller qemu-xhci (on the pc machine a PCI device of the root bus has an ACPI
# node, which libcamera's UVC pipeline names the camera by) with a usb-redir device on it,
# whose chardev connects to host-libcamera.sh's camera (uvc_gadget usbredir) on a free
# loopback port; reconnect=1: qemu connects again within 1 s whenever the camera closes the
# connection (an unplug), and does not fail when the camera is not listening yet.
set -euo pipefail
share=$CELLWATCH_VM_SHARE
here=$(cd "$(dirname "$0")" && pwd)
bash "$here/prepare-uvc.sh"
# grep reads all of ldd's output (no -q): under pipefail a grep that quits at the first match
# leaves ldd writing into a closed pipe, and the SIGPIPE fails the check at random.
if ! ldd "$share/bin/cellwatch" | grep 'libcamera\.so' >/dev/null; then
  echo "prepare-libcamera: $CELLWATCH_TARGET/debug/cellwatch is built without the libcamera feature (cargo build --profile test --features libcamera --bin cellwatch --examples)" >&2
  exit 1
fi
# A loopback port nothing listens on.
port=""
for _ in $(seq 50); do
  p=$((20000 + RANDOM % 20000))
  if [ -z "$(ss -Htln "sport = :$p")" ]; then port=$p; break; fi
done
[ -n "$port" ] || { echo "prepare-libcamera: no free loopback port" >&2; exit 1; }
echo "$port" >"$share/usbredir-port"
printf '%s\n' -device qemu-xhci,id=xhci \
  -chardev "socket,id=usbredircam,host=127.0.0.1,port=$port,reconnect=1" \
  -device usb-redir,chardev=usbredircam,bus=xhci.0,id=camera >"$share/qemu-args"
