#!/usr/bin/env bash
# Make the Python venv for the independent Sparkplug B host (tests/sparkplug/host.py).
#
#   tests/sparkplug/setup-venv.sh [VENV]      (default target/sparkplug-venv)
#
# VENV is relative to the repository root unless absolute. Idempotent: creates the
# venv if it has no python, installs pysparkplug (which brings paho-mqtt<2 and
# protobuf) only when the venv cannot import pysparkplug 0.6.1. Prints one line.
set -euo pipefail

PYSPARKPLUG_VERSION=0.6.1

repo_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
venv="${1:-target/sparkplug-venv}"
case "$venv" in
    /*) ;;
    *) venv="$repo_root/$venv" ;;
esac
python="${PYTHON:-python3}"

have_pysparkplug() {
    [ -x "$venv/bin/python" ] || return 1
    "$venv/bin/python" -c "
import sys, pysparkplug
sys.exit(0 if pysparkplug.__version__ == '$PYSPARKPLUG_VERSION' else 1)
" >/dev/null 2>&1
}

if have_pysparkplug; then
    echo "sparkplug venv: $venv already has pysparkplug $PYSPARKPLUG_VERSION"
    exit 0
fi

# Parallel callers (cargo runs tests on threads) take turns: one installs, the
# others then find it installed.
start=$SECONDS
mkdir -p "$(dirname "$venv")"
if command -v flock >/dev/null 2>&1; then
    exec 9>"$venv.lock"
    flock 9
    if have_pysparkplug; then
        echo "sparkplug venv: $venv already has pysparkplug $PYSPARKPLUG_VERSION (installed by a parallel run)"
        exit 0
    fi
fi

created=""
venv_args=()
if [ -f "$venv/pyvenv.cfg" ] && ! "$venv/bin/python" -c 'pass' >/dev/null 2>&1; then
    venv_args=(--clear)  # a venv whose python no longer runs (its base python went away)
fi
if [ ! -x "$venv/bin/python" ] || [ "${#venv_args[@]}" -gt 0 ]; then
    if ! command -v "$python" >/dev/null 2>&1; then
        echo "sparkplug venv: $python not found; install Python 3 (3.9 or newer)" >&2
        exit 1
    fi
    if ! "$python" -m venv ${venv_args[@]+"${venv_args[@]}"} "$venv" >&2; then
        echo "sparkplug venv: '$python -m venv $venv' failed (on Debian: apt-get install python3-venv)" >&2
        exit 1
    fi
    created="created $venv, "
fi

if ! "$venv/bin/python" -m pip install -q --disable-pip-version-check \
        "pysparkplug==$PYSPARKPLUG_VERSION" >&2; then
    echo "sparkplug venv: pip install pysparkplug==$PYSPARKPLUG_VERSION into $venv failed (is PyPI reachable?)" >&2
    exit 1
fi

if ! have_pysparkplug; then
    echo "sparkplug venv: pysparkplug $PYSPARKPLUG_VERSION installed into $venv but does not import" >&2
    "$venv/bin/python" -c 'import pysparkplug; print(pysparkplug.__version__)' >&2 || true
    exit 1
fi

echo "sparkplug venv: ${created}installed pysparkplug $PYSPARKPLUG_VERSION in $venv ($((SECONDS - start))s)"
