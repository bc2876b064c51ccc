#!/usr/bin/env bash
# Whole-process throughput of `emcal correct` on a generated pose CSV
# (issue 13): release build, a model fitted on a simulated session, a
# warm-up and RUNS timed runs: each run, the median and the spread, CPU
# time per row, peak RSS, the load before and after.
#
# Usage: scripts/measure_csv.sh [ROWS] [RUNS]
#   MODEL=poly    polynomial model (pattern C, default field, --no-splines; default)
#   MODEL=spline  spline model (pattern E, harder field, straight sweeps)
#   CALLGRIND=1   also count instructions per row with valgrind's callgrind
#                 (repeatable on a loaded machine, unlike wall time): the
#                 difference between runs on ROWS/10 and ROWS/5 rows, per row
#   DIGITS=tracker  numbers as trackers print them (t in ms, positions to
#                 0.01 mm, quaternions to 4 decimals, as NDI's BX/TX replies)
#                 instead of Python's shortest round-trip (17 digits)
#   EMCAL_BIN=path  measure that binary instead of building one
#   COMPARE=path    also that binary (e.g. an older build), runs alternating
#   OVERWRITE=1   each run replaces the previous run's output (the kernel
#                 then frees the old 150 MB file inside the timed run);
#                 by default the output is removed (and the disk synced)
#                 before each run, untimed: a new file, as for a new session
set -euo pipefail
rows=${1:-1000000}
runs=${2:-5}
model_kind=${MODEL:-poly}
cd "$(dirname "$0")/.."
if [ -z "${EMCAL_BIN:-}" ]; then
  cargo build --release --quiet --no-default-features --bin emcal
fi
bin=${EMCAL_BIN:-${CARGO_TARGET_DIR:-target}/release/emcal}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
case "$model_kind" in
  poly)
    "$bin" simulate --pattern C --seed 1 --out "$work/s" >/dev/null 2>&1
    fit_flags=(--no-splines) ;;
  spline)
    "$bin" simulate --pattern E --field harder --style straight --seed 1 --out "$work/s" >/dev/null 2>&1
    fit_flags=() ;;
  *) echo "MODEL must be poly or spline" >&2; exit 2 ;;
esac
"$bin" fit --setup "$work/s/setup.json" --recording "$work/s/V.csv" --recording "$work/s/W.csv" \
  --latency-ms 28 "${fit_flags[@]}" --out "$work/model.json" >/dev/null 2>&1
family=$(python3 -c "
import json, sys
m = json.load(open(sys.argv[1]))['model']
print('; '.join(k + ' ' + json.dumps(m[k]['family']) for k in ('position', 'orientation')))" "$work/model.json")
# rows like a tracker's: 40 Hz timestamps, positions in the volume, unit
# quaternions, all with Python's shortest round-trip digits (or DIGITS)
gen() {
python3 - "$1" "$2" "${DIGITS:-shortest}" <<'PY'
import math, random, sys
random.seed(13)
path, n, digits = sys.argv[1], int(sys.argv[2]), sys.argv[3]
row = ("%.3f,1,%.2f,%.2f,%.2f,%.4f,%.4f,%.4f,%.4f\n" if digits == "tracker"
       else "%r,1,%r,%r,%r,%r,%r,%r,%r\n")
with open(path, "w") as f:
    f.write("t,valid,x,y,z,qw,qx,qy,qz\n")
    for i in range(n):
        a = random.uniform(0, 2 * math.pi)
        h = random.uniform(0, 0.7)
        f.write(row % (
            1.7e9 + 0.025 * i, random.uniform(-100, 100), random.uniform(-100, 100),
            200 + random.uniform(-10, 10), math.cos(h), math.sin(h) * math.cos(a),
            math.sin(h) * math.sin(a), 0.0))
PY
}
gen "$work/in.csv" "$rows"
echo "model: $family"
echo "input: $rows rows, $(du -m "$work/in.csv" | cut -f1) MB; $(nproc) cores; load $(cut -d' ' -f1-3 /proc/loadavg)"
# timed runs; with COMPARE=other-binary the two alternate run by run, so
# both see the same load on a shared machine
bins=("$bin")
if [ -n "${COMPARE:-}" ]; then bins+=("$COMPARE"); fi
: >"$work/times"
for r in $(seq 0 "$runs"); do
  for b in "${bins[@]}"; do
    if [ -z "${OVERWRITE:-}" ]; then rm -f "$work/out.csv"; sync; fi
    # (wall time to the microsecond; time(1)'s is in hundredths)
    t0=$(date +%s%N)
    /usr/bin/time -f "%U %S %M" -o "$work/t" "$b" correct --model "$work/model.json" --in "$work/in.csv" \
      --out "$work/out.csv" 2>/dev/null
    t1=$(date +%s%N)
    # run 0 is a warm-up (page cache, CPU frequency)
    if [ "$r" -gt 0 ]; then echo "$b $(( (t1 - t0) / 1000 ))e-6 $(cat "$work/t")" >>"$work/times"; fi
  done
done
python3 - "$work/times" "$rows" <<'PY'
import sys
n = int(sys.argv[2])
runs = {}
for line in open(sys.argv[1]):
    b, wall, user, sys_, kib = line.split()
    runs.setdefault(b, []).append((float(wall), float(user) + float(sys_), int(kib)))
med = {}
for b, rs in runs.items():
    walls = sorted(r[0] for r in rs)
    cpus = sorted(r[1] for r in rs)
    m = walls[len(walls) // 2]
    med[b] = m
    print(f"{b}:")
    print("  runs: " + ", ".join(f"{w:.3f} s" for w, _, _ in rs))
    print(f"  median {m:.3f} s = {n / m / 1e6:.2f} M poses/s (min {walls[0]:.3f} s = {n / walls[0] / 1e6:.2f}, "
          f"max {walls[-1]:.3f} s = {n / walls[-1] / 1e6:.2f}); CPU (user + system) median "
          f"{cpus[len(cpus) // 2]:.3f} s = {cpus[len(cpus) // 2] / n * 1e9:.0f} ns/row; peak RSS {max(r[2] for r in rs)} KiB")
if len(med) == 2:
    a, b = list(med)
    print(f"median wall time {b} / {a}: {med[b] / med[a]:.2f}")
PY
echo "load after: $(cut -d' ' -f1-3 /proc/loadavg)"
if [ -n "${CALLGRIND:-}" ]; then
  small=$((rows / 10)); large=$((rows / 5))
  declare -A ir
  for n in "$small" "$large"; do
    gen "$work/c$n.csv" "$n"
    valgrind --tool=callgrind --callgrind-out-file="$work/cg.$n" "$bin" correct --model "$work/model.json" \
      --in "$work/c$n.csv" --out "$work/c$n.out.csv" >/dev/null 2>&1
    ir[$n]=$(callgrind_annotate "$work/cg.$n" 2>/dev/null | awk '/PROGRAM TOTALS/ {gsub(",", "", $1); print $1}')
  done
  python3 -c "
s, l, a, b = $small, $large, ${ir[$small]}, ${ir[$large]}
print(f'callgrind: {(b - a) / (l - s):.0f} instructions per row (all threads; {s} -> {l} rows: {a:,} -> {b:,})')"
  if [ -n "${CALLGRIND_KEEP:-}" ]; then cp "$work/cg.$large" "$CALLGRIND_KEEP"; fi
fi
