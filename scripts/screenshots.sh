#!/usr/bin/env bash
# Screenshots of the wizard for the README, taken in a real window under Xvfb,
# and a page of the HTML report printed by headless Chromium.
# Installs nothing itself; sessions go to a scratch data directory. Needs (Debian/Ubuntu):
#   apt-get install -y xvfb imagemagick xdotool libgl1-mesa-dri chromium poppler-utils
# Usage: scripts/screenshots.sh   (from the repo root; writes docs/screenshots/*.png)
# EMCAL_DEMO=sweep opens sweep V running on the simulated rig in real time;
# EMCAL_DEMO=results runs the whole calibration quickly and shows the results;
# EMCAL_DEMO=rig records the rig step's 20 s of turns in real time (the gauges
# part filled at 12 s) and shows its result (34 s);
# EMCAL_DEMO=distortion does the same as results, scrolled to the distortion picture.
# BIN=path/to/emcal skips the release build.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${BIN:-}" ]; then
    cargo build --release
    BIN="${CARGO_TARGET_DIR:-target}/release/emcal"
fi
OUT=docs/screenshots
mkdir -p "$OUT"
export DISPLAY=:91
export XDG_DATA_HOME
XDG_DATA_HOME=$(mktemp -d)
Xvfb :91 -screen 0 1280x800x24 >/dev/null 2>&1 &
XVFB=$!
trap 'kill $XVFB 2>/dev/null || true' EXIT
sleep 2

shot() { # demo, seconds to wait, file[, pointer x, pointer y]
    EMCAL_DEMO="$1" "$BIN" >/dev/null 2>&1 &
    local app=$!
    sleep "$2"
    if [ $# -ge 5 ]; then
        xdotool mousemove "$4" "$5"
        sleep 1
    fi
    import -window root "$OUT/$3"
    kill "$app" 2>/dev/null || true
    wait "$app" 2>/dev/null || true
}

shot sweep 14 sweep.png
shot results 20 results.png
shot rig 12 rig.png
shot rig 34 rig_result.png
shot distortion "${DISTORTION_WAIT_S:-20}" distortion.png 400 430
echo "wrote $OUT/sweep.png, $OUT/results.png, $OUT/rig.png, $OUT/rig_result.png and $OUT/distortion.png"

# the distortion page of report.html, printed to PDF as a person would print it
RUN=$(mktemp -d)
"$BIN" run --headless --sim --seed 1 --out "$RUN/run" >/dev/null 2>&1
chromium --headless --no-sandbox --disable-gpu --no-pdf-header-footer \
    --print-to-pdf="$RUN/report.pdf" "file://$RUN/run/report.html" >/dev/null 2>&1
PAGE=$(pdftotext -layout "$RUN/report.pdf" - | awk -F'\f' '{ if (NF > 1) p += NF - 1 } /Distortion picture/ { print p + 1; exit }')
pdftoppm -r 90 -f "$PAGE" -l "$PAGE" -png -singlefile "$RUN/report.pdf" "$OUT/report_page"
rm -rf "$RUN"
echo "wrote $OUT/report_page.png (page $PAGE of report.html)"

