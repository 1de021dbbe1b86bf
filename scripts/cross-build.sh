#!/usr/bin/env bash
# Builds an aarch64 (arm64) `cellwatch` on a Debian 12 x86-64 machine, and checks it.
#
#   scripts/cross-build.sh            all steps: tools, sysroot, build, emulate, native-check
#   scripts/cross-build.sh STEP...    only those steps (tools sysroot build emulate native-check)
#
# - tools: the cross compilers (gcc/g++-aarch64-linux-gnu), qemu-user-static and file from
#   apt, only what is missing; the Rust target aarch64-unknown-linux-gnu from rustup.
# - sysroot: OpenCV's arm64 packages and everything they depend on, unpacked (dpkg -x) into a
#   folder of the build. They are resolved and downloaded by apt with its own state folder,
#   architecture arm64 and the host's package sources: nothing is installed on the host and
#   the host's dpkg (its architectures, its package list) is never touched. Never
#   `apt-get install libopencv-dev:arm64` instead: the arm64 -dev packages are not
#   co-installable with the amd64 ones, so apt removes the native OpenCV and the native
#   build breaks.
# - build: `cargo build --release --target aarch64-unknown-linux-gnu --features libcamera`
#   (the Raspberry Pi camera path; CELLWATCH_CROSS_FEATURES overrides, "" for none), with the opencv
#   crate pointed at the sysroot (OPENCV_INCLUDE_PATHS, OPENCV_LINK_PATHS, OPENCV_LINK_LIBS;
#   the binding generator's clang parses the sysroot's OpenCV headers), the C++ glue and
#   `ring` compiled by the cross compilers, and the linker finding the sysroot's libraries.
# - emulate: where qemu-aarch64-static is present, runs `cellwatch --version` and an
#   `identify` of a published log under emulation with the sysroot as the library root, and
#   compares the JSON with the native binary's (OpenCV is slow under qemu-user, so the
#   emulated run is kept to the solver).
# - native-check: `cargo build --release` for the host still works (the host's OpenCV is
#   intact) and the native binary runs.
#
# Everything runs at nice 19 (the machine is shared). Folders (override by environment):
#   CELLWATCH_CROSS_DIR   the sysroot and apt's state   (default: build/cross-arm64)
#   CARGO_TARGET_DIR      cargo's target folder          (default: target)
# The binary: $CARGO_TARGET_DIR/aarch64-unknown-linux-gnu/release/cellwatch.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD

target=aarch64-unknown-linux-gnu
multiarch=aarch64-linux-gnu
cross_dir=${CELLWATCH_CROSS_DIR:-$root/build/cross-arm64}
sysroot=$cross_dir/sysroot
aptdir=$cross_dir/apt
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$root/target}
cross_bin=$CARGO_TARGET_DIR/$target/release/cellwatch
native_bin=$CARGO_TARGET_DIR/release/cellwatch
dataset=${CELLWATCH_DATASET:-$root/../shared/datasets/vsb-ur3/simB.csv}

# The OpenCV modules cellwatch links (Cargo.toml's opencv features and what they need).
opencv_libs=(opencv_core opencv_imgproc opencv_calib3d opencv_features2d opencv_flann opencv_aruco)
# arm64 packages for the sysroot: headers and libraries of those modules; apt adds every
# dependency (libc6, libstdc++6, TBB, LAPACK, ...). The contrib -dev package is taken alone
# (its dependencies are every OpenCV -dev package): only its aruco headers are needed, and
# the contrib runtime library comes with all its dependencies.
sysroot_packages=(libopencv-core-dev libopencv-imgproc-dev libopencv-calib3d-dev
  libopencv-features2d-dev libopencv-flann-dev libopencv-contrib406 libc6 libstdc++6 libgcc-s1
  libcamera-dev)
# The cargo features of the arm64 build: libcamera for the Raspberry Pi cameras (Debian 12's
# libcamera 0.0.3, which the libcamera crate 0.3 builds against).
features=${CELLWATCH_CROSS_FEATURES-libcamera}
sysroot_headers_only=(libopencv-contrib-dev)

nice_run() { nice -n 19 "$@"; }
say() { printf '=== %s\n' "$*"; }
die() { printf 'cross-build: %s\n' "$*" >&2; exit 1; }

as_root() {
  if [ "$(id -u)" -eq 0 ]; then "$@"; else sudo "$@"; fi
}

step_tools() {
  local packages=(gcc-aarch64-linux-gnu g++-aarch64-linux-gnu qemu-user-static file clang libclang-dev)
  local missing=() p
  for p in "${packages[@]}"; do
    [ "$(dpkg-query -W -f='${Status}' "$p" 2>/dev/null || true)" = "install ok installed" ] || missing+=("$p")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    say "installing host tools: ${missing[*]}"
    as_root apt-get update -qq
    DEBIAN_FRONTEND=noninteractive as_root apt-get install -y -qq "${missing[@]}" >/dev/null
  fi
  command -v rustup >/dev/null || die "rustup is needed to add the Rust target $target (Debian 12's own Rust, 1.63, is older than cellwatch's rust-version)"
  # grep reads all of rustup's list (no -q): under pipefail an early quit can fail the pipe.
  if ! rustup target list --installed | grep -x "$target" >/dev/null; then
    say "adding the Rust target $target"
    rustup target add "$target" || die "rustup could not download the standard library for $target.
  It must match the toolchain exactly ($(rustc --version)); Debian's libstd-rust-dev:arm64 is
  rustc 1.63's and does not fit. Without a reachable rustup distribution server, copy
  lib/rustlib/$target of the same toolchain release from another machine into
  $(rustc --print sysroot)/lib/rustlib/."
  fi
}

apt_opts() {
  printf '%s\n' \
    -o "APT::Architecture=arm64" -o "APT::Architectures::=arm64" \
    -o "Dir::State=$aptdir/state" -o "Dir::State::Lists=$aptdir/state/lists" \
    -o "Dir::State::status=$aptdir/state/status" -o "Dir::Cache=$aptdir/cache" \
    -o "Dir::Etc::SourceList=$aptdir/sources.list" -o "Dir::Etc::SourceParts=$aptdir/sources.list.d" \
    -o "Dir::Etc::Preferences=$aptdir/preferences" -o "Dir::Etc::PreferencesParts=$aptdir/preferences.d" \
    -o "APT::Install-Recommends=false" -o "APT::Get::AllowUnauthenticated=false" \
    -o "APT::Sandbox::User=root"
}

# What maintainer scripts would have done on an installed system and dpkg -x does not:
# Debian's alternatives for BLAS and LAPACK (libblas.so.3, liblapack.so.3, which OpenCV's core
# links) point into blas/ and lapack/ (the reference implementations the sysroot holds).
sysroot_alternatives() {
  local libdir=$1/usr/lib/$multiarch alt name
  for alt in "$libdir"/blas/lib*.so.3 "$libdir"/lapack/lib*.so.3; do
    [ -e "$alt" ] || continue
    name=$(basename "$alt")
    [ -e "$libdir/$name" ] || ln -s "$(basename "$(dirname "$alt")")/$name" "$libdir/$name"
  done
}

step_sysroot() {
  command -v apt-get >/dev/null || die "apt-get is needed to fetch the arm64 packages"
  # A sysroot of an older version of this script (without libcamera) is fetched again.
  if [ -f "$sysroot/.complete" ] && [ ! -f "$sysroot/usr/lib/$multiarch/pkgconfig/libcamera.pc" ]; then
    say "the sysroot lacks libcamera: fetching it again"
    rm -f "$sysroot/.complete"
  fi
  if [ -f "$sysroot/.complete" ]; then
    say "sysroot present: $sysroot (delete it to fetch again)"
    sysroot_alternatives "$sysroot"
    return
  fi
  mkdir -p "$aptdir/state/lists/partial" "$aptdir/cache/archives/partial" \
    "$aptdir/sources.list.d" "$aptdir/preferences.d" "$aptdir/debs"
  : >"$aptdir/state/status"
  : >"$aptdir/preferences"
  # The host's own package sources (the same mirrors, the same keys), for arm64.
  rm -f "$aptdir/sources.list.d/"*
  if [ -f /etc/apt/sources.list ]; then cp /etc/apt/sources.list "$aptdir/sources.list"; else : >"$aptdir/sources.list"; fi
  local f
  for f in /etc/apt/sources.list.d/*.list /etc/apt/sources.list.d/*.sources; do
    if [ -f "$f" ]; then cp "$f" "$aptdir/sources.list.d/"; fi
  done
  local opts
  mapfile -t opts < <(apt_opts)
  say "apt (arm64, private state in $aptdir): update"
  nice_run apt-get "${opts[@]}" update -qq
  say "apt: resolving and downloading ${sysroot_packages[*]} and their dependencies"
  nice_run apt-get "${opts[@]}" install -y -qq --download-only "${sysroot_packages[@]}" >/dev/null
  (cd "$aptdir/debs" && nice_run apt-get "${opts[@]}" download -qq "${sysroot_headers_only[@]}")
  local part=$sysroot.partial
  rm -rf "$part"
  mkdir -p "$part"
  local deb n=0
  for deb in "$aptdir/cache/archives/"*.deb "$aptdir/debs/"*.deb; do
    dpkg-deb --info "$deb" >/dev/null 2>&1 || die "not a Debian package: $deb"
    nice_run dpkg -x "$deb" "$part"
    n=$((n + 1))
  done
  # Debian 12 is merged-/usr on an installed system; the packages still ship /lib: merge.
  for f in lib lib64 bin sbin; do
    if [ -d "$part/$f" ] && [ ! -L "$part/$f" ]; then
      mkdir -p "$part/usr/$f"
      cp -a "$part/$f/." "$part/usr/$f/"
      rm -rf "${part:?}/$f"
      ln -s "usr/$f" "$part/$f"
    fi
  done
  # Package symlinks that are absolute (/usr/lib/...) point at the host: make them relative.
  local link dest
  while IFS= read -r -d '' link; do
    dest=$(readlink "$link")
    case "$dest" in
      /*) ln -sfn "$(realpath -m --relative-to="$(dirname "$link")" "$part$dest")" "$link" ;;
    esac
  done < <(find "$part" -type l -print0)
  sysroot_alternatives "$part"
  rm -rf "$sysroot"
  mv "$part" "$sysroot"
  printf '%s\n' "$n packages" >"$sysroot/.complete"
  say "sysroot: $n arm64 packages unpacked into $sysroot ($(du -sh "$sysroot" | cut -f1))"
}

# In a subshell: its cross environment (OpenCV in the sysroot, the cross compilers) must not
# reach the native builds of the later steps.
step_build() (
  [ -f "$sysroot/.complete" ] || die "no sysroot at $sysroot: run the sysroot step first"
  local libdir=$sysroot/usr/lib/$multiarch
  local l
  for l in "${opencv_libs[@]}"; do
    [ -e "$libdir/lib$l.so" ] || die "the sysroot has no lib$l.so in $libdir"
  done
  local link_libs
  link_libs=$(IFS=,; echo "${opencv_libs[*]}")
  # The multiarch folder holds cvconfig.h (the build's configuration): name it, the crate's
  # environment probe does not look for it.
  export OPENCV_INCLUDE_PATHS=$sysroot/usr/include/opencv4,$sysroot/usr/include/$multiarch/opencv4
  export OPENCV_LINK_PATHS=$libdir
  export OPENCV_LINK_LIBS=$link_libs
  # The binding generator's clang parses OpenCV's arm64 headers (the sysroot's) with the
  # host's C and C++ system headers, which it finds itself: `--target=aarch64-linux-gnu` would
  # mix those with aarch64 defines and fail (gnu/stubs-32.h). The generated Rust is the same
  # for both 64-bit Linux targets; the C++ glue is compiled by the cross g++.
  unset OPENCV_CLANG_ARGS
  export CC_aarch64_unknown_linux_gnu=$multiarch-gcc
  export CXX_aarch64_unknown_linux_gnu=$multiarch-g++
  export AR_aarch64_unknown_linux_gnu=$multiarch-ar
  export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=$multiarch-gcc
  # The linker takes libc and every library from the sysroot (--sysroot: the absolute paths in
  # its libc.so linker script are read inside it); the libraries need each other at link time
  # (-rpath-link), not at run time.
  export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUSTFLAGS="-C link-arg=--sysroot=$sysroot -C link-arg=-Wl,-rpath-link,$libdir"
  # pkg-config (libcamera) looks in the sysroot for the target only: the libcamera crate's
  # build script links libcamera-sys for the host, against the host's libcamera.
  export PKG_CONFIG_ALLOW_CROSS=1
  export PKG_CONFIG_SYSROOT_DIR_aarch64_unknown_linux_gnu=$sysroot
  export PKG_CONFIG_LIBDIR_aarch64_unknown_linux_gnu=$libdir/pkgconfig:$sysroot/usr/share/pkgconfig
  local feature_args=()
  [ -z "$features" ] || feature_args=(--features "$features")
  say "cargo build --release --target $target ${feature_args[*]} (nice 19)"
  nice_run cargo build --release --locked --target "$target" --bin cellwatch "${feature_args[@]}"
  say "built: $(file -b "$cross_bin")"
)

step_emulate() {
  [ -x "$cross_bin" ] || die "no cross-built binary at $cross_bin: run the build step first"
  if ! command -v qemu-aarch64-static >/dev/null; then
    say "qemu-aarch64-static is not installed: the emulated run is skipped"
    return
  fi
  local qemu=(nice -n 19 qemu-aarch64-static -L "$sysroot")
  say "emulated: cellwatch --version"
  "${qemu[@]}" "$cross_bin" --version
  if [ ! -f "$dataset" ]; then
    say "no dataset at $dataset: the emulated identify is skipped"
    return
  fi
  [ -x "$native_bin" ] || (nice_run cargo build --release --locked --bin cellwatch)
  local out=$cross_dir/compare
  mkdir -p "$out"
  say "native:   cellwatch identify --robot ur3 --log $dataset --json"
  nice_run "$native_bin" identify --robot ur3 --log "$dataset" --json >"$out/native.json"
  say "emulated: the same under qemu-aarch64"
  "${qemu[@]}" "$cross_bin" identify --robot ur3 --log "$dataset" --json >"$out/emulated.json"
  if cmp -s "$out/native.json" "$out/emulated.json"; then
    say "the emulated identify printed the same JSON as the native one ($(wc -c <"$out/native.json") bytes, identical)"
  else
    say "the JSON differs (first lines of the diff follow; numbers are compared next)"
    diff "$out/native.json" "$out/emulated.json" | head -20 || true
    python3 - "$out/native.json" "$out/emulated.json" <<'PY'
import json, sys
a, b = (json.load(open(p)) for p in sys.argv[1:3])
worst = [0.0, ""]
def walk(x, y, path):
    if isinstance(x, dict) and isinstance(y, dict):
        if x.keys() != y.keys():
            sys.exit(f"keys differ at {path or '/'}")
        for k in x:
            walk(x[k], y[k], f"{path}/{k}")
    elif isinstance(x, list) and isinstance(y, list):
        if len(x) != len(y):
            sys.exit(f"lengths differ at {path}")
        for i, (u, v) in enumerate(zip(x, y)):
            walk(u, v, f"{path}/{i}")
    elif isinstance(x, (int, float)) and isinstance(y, (int, float)) and not isinstance(x, bool):
        rel = abs(x - y) / max(abs(x), abs(y), 1e-12)
        if rel > worst[0]:
            worst[:] = [rel, path]
    elif x != y:
        sys.exit(f"values differ at {path}: {x!r} vs {y!r}")
print(f"=== same structure and words; largest relative difference of a number: {worst[0]:.3g} at {worst[1] or '-'}")
sys.exit(1 if worst[0] > 1e-9 else 0)
PY
  fi
}

step_native_check() {
  say "native build after the cross build: cargo build --release (host OpenCV must be intact)"
  [ "$(dpkg-query -W -f='${Status}' libopencv-dev 2>/dev/null || true)" = "install ok installed" ] \
    || die "the host's libopencv-dev is not installed any more"
  local arm64_installed
  arm64_installed=$(dpkg-query -W -f='${Architecture}\n' 2>/dev/null | grep -c '^arm64$' || true)
  [ "$arm64_installed" -eq 0 ] || die "$arm64_installed arm64 packages are installed on the host: the sysroot must stay the only place of arm64 files"
  say "host: no arm64 package installed, foreign architectures: '$(dpkg --print-foreign-architectures | paste -sd' ')'"
  # Recompile and relink the binary crate, so the link against the host's OpenCV really runs.
  touch src/main.rs
  nice_run cargo build --release --locked --bin cellwatch
  "$native_bin" --version
  say "native: $(file -b "$native_bin")"
}

steps=("$@")
[ ${#steps[@]} -gt 0 ] || steps=(tools sysroot build emulate native-check)
for s in "${steps[@]}"; do
  case "$s" in
    tools) step_tools ;;
    sysroot) step_sysroot ;;
    build) step_build ;;
    emulate) step_emulate ;;
    native-check) step_native_check ;;
    *) die "unknown step '$s' (tools sysroot build emulate native-check)" ;;
  esac
done
