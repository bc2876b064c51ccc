#!/usr/bin/env bash
# CPU use of the wizard window on static and live screens, measured as a user
# would run it: the release app in a real X window under Xvfb, rendered in
# software (no GPU: Mesa's llvmpipe through OpenGL, the default renderer;
# EMCAL_RENDERER=wgpu measures wgpu on Vulkan, Mesa's lavapipe), its own
# utime+stime read from /proc/<pid>/stat over a fixed wall-clock span.
# Prints percent of one core.
# Needs (Debian/Ubuntu): apt-get install -y xvfb libgl1-mesa-dri (and mesa-vulkan-drivers
# for EMCAL_RENDERER=wgpu)
# Usage: scripts/cpu.sh [seconds=20] [runs=3]   (from the repo root)
# Screens: set-up idle (simulated rig streaming), sweep V running (real time),
# results idle (EMCAL_DEMO=results), each after a warm-up.
set -euo pipefail
cd "$(dirname "$0")/.."
SPAN="${1:-20}"
RUNS="${2:-3}"
cargo build --release --quiet
BIN="${CARGO_TARGET_DIR:-target}/release/emcal"
export DISPLAY=:91
Xvfb :91 -screen 0 1280x800x24 >/dev/null 2>&1 &
XVFB=$!
APP=
cleanup() {
    [ -n "$APP" ] && kill "$APP" 2>/dev/null || true
    kill "$XVFB" 2>/dev/null || true
}
trap cleanup EXIT
sleep 2
TCK=$(getconf CLK_TCK)
# sessions of this measurement go to a scratch data directory
export XDG_DATA_HOME
XDG_DATA_HOME=$(mktemp -d)

ticks() { # utime + stime of a pid, in clock ticks
    awk '{print $14 + $15}' "/proc/$1/stat"
}

measure() { # label, demo (empty = none), warm-up seconds
    local label="$1" demo="$2" warm="$3" out=()
    for _ in $(seq "$RUNS"); do
        EMCAL_DEMO="$demo" "$BIN" >/dev/null 2>&1 &
        APP=$!
        sleep "$warm"
        local t0 c0 t1 c1
        t0=$(date +%s.%N)
        c0=$(ticks "$APP")
        sleep "$SPAN"
        c1=$(ticks "$APP")
        t1=$(date +%s.%N)
        out+=("$(awk -v c="$((c1 - c0))" -v k="$TCK" -v a="$t0" -v b="$t1" \
            'BEGIN { printf "%.1f", 100 * c / k / (b - a) }')")
        kill "$APP" 2>/dev/null || true
        wait "$APP" 2>/dev/null || true
        APP=
    done
    echo "$label: ${out[*]} % of one core (${SPAN} s each)"
}

measure "set-up, idle" "" 6
measure "sweep V running" sweep 8
measure "results, idle" results 12
