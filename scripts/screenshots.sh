#!/usr/bin/env bash
# Screenshots of the wizard for the README, taken in a real window under Xvfb.
# Installs nothing itself; sessions go to a scratch data directory. Needs (Debian/Ubuntu):
#   apt-get install -y xvfb imagemagick xdotool
# Usage: scripts/screenshots.sh   (from the repo root; writes docs/screenshots/*.png)
# EMCAL_DEMO=sweep opens sweep V running on the simulated rig in real time;
# EMCAL_DEMO=results runs the whole calibration quickly and shows the results.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release
BIN="${CARGO_TARGET_DIR:-target}/release/emcal"
OUT=docs/screenshots
mkdir -p "$OUT"
export DISPLAY=:91
export XDG_DATA_HOME
XDG_DATA_HOME=$(mktemp -d)
Xvfb :91 -screen 0 1280x800x24 >/dev/null 2>&1 &
XVFB=$!
trap 'kill $XVFB 2>/dev/null || true' EXIT
sleep 2

shot() { # demo, seconds to wait, file
    EMCAL_DEMO="$1" "$BIN" >/dev/null 2>&1 &
    local app=$!
    sleep "$2"
    import -window root "$OUT/$3"
    kill "$app" 2>/dev/null || true
    wait "$app" 2>/dev/null || true
}

shot sweep 14 sweep.png
shot results 20 results.png
echo "wrote $OUT/sweep.png and $OUT/results.png"
