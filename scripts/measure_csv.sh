#!/usr/bin/env bash
# Whole-process throughput of `emcal correct` on a generated 1 M-row pose CSV
# (issue 13): release build, a degree-4 model fitted on a simulated session,
# RUNS runs timed with /usr/bin/time (wall time, peak RSS); prints each run
# and min / median. Usage: scripts/measure_csv.sh [ROWS] [RUNS]
# (EMCAL_BIN=path measures that binary instead of building one.)
set -euo pipefail
rows=${1:-1000000}
runs=${2:-5}
cd "$(dirname "$0")/.."
if [ -z "${EMCAL_BIN:-}" ]; then
  cargo build --release --quiet --no-default-features --bin emcal
fi
bin=${EMCAL_BIN:-${CARGO_TARGET_DIR:-target}/release/emcal}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
"$bin" simulate --pattern C --seed 1 --out "$work/s" >/dev/null 2>&1
"$bin" fit --setup "$work/s/setup.json" --recording "$work/s/V.csv" --recording "$work/s/W.csv" \
  --latency-ms 28 --out "$work/model.json" >/dev/null 2>&1
python3 - "$work/in.csv" "$rows" <<'PY'
import math, random, sys
random.seed(13)
path, n = sys.argv[1], int(sys.argv[2])
with open(path, "w") as f:
    f.write("t,valid,x,y,z,qw,qx,qy,qz\n")
    for i in range(n):
        a = random.uniform(0, 2 * math.pi)
        h = random.uniform(0, 0.7)
        f.write("%r,1,%r,%r,%r,%r,%r,%r,%r\n" % (
            1.7e9 + 0.025 * i, random.uniform(-100, 100), random.uniform(-100, 100),
            random.uniform(-10, 10), math.cos(h), math.sin(h) * math.cos(a),
            math.sin(h) * math.sin(a), 0.0))
PY
echo "input: $rows rows, $(du -m "$work/in.csv" | cut -f1) MB; $(nproc) cores; load $(cut -d' ' -f1-3 /proc/loadavg)"
times=()
for r in $(seq "$runs"); do
  /usr/bin/time -f "%e %M" -o "$work/t" "$bin" correct --model "$work/model.json" --in "$work/in.csv" \
    --out "$work/out.csv" 2>/dev/null
  read -r wall kib <"$work/t"
  echo "run $r: ${wall} s, $(python3 -c "print(f'{$rows/$wall/1e6:.2f}')") M poses/s, peak RSS ${kib} KiB"
  times+=("$wall")
done
printf '%s\n' "${times[@]}" | sort -n | python3 -c "
import sys; t=[float(x) for x in sys.stdin]; n=$rows
print(f'min {min(t):.3f} s ({n/min(t)/1e6:.2f} M poses/s), median {sorted(t)[len(t)//2]:.3f} s ({n/sorted(t)[len(t)//2]/1e6:.2f} M poses/s), max {max(t):.3f} s')"
# reading a recording: `emcal latency` would add the estimate, so the
# recording read is measured by `cargo bench --bench csv_io` instead.
