#!/usr/bin/env bash
# The memory and time of reading a long recording back as one run (docs/BENCHMARKS.md
# §"A day, measured"): records a virtual-clock run at 10 kHz x 5 channels, then runs
# `replay`, `export` of one topic, `plot --trend` and `fit` (E, eta) on it, each under
# /usr/bin/time -v, and prints peak resident memory, wall time and CPU of each.
#
#   tools/day_bench.sh DIR DURATION [SPLIT]     e.g.  tools/day_bench.sh /tmp/day 24h 1h
#
# DIR gets the recording (about 260 MB per hour of recording) and each command's
# *.time/*.out/*.err. SPLIT: --split-every's value (none: one file). PUMPBENCH: the binary
# (default target/release/pumpbench, then target/debug/pumpbench).
set -euo pipefail
dir=${1:?usage: tools/day_bench.sh DIR DURATION [SPLIT]}
duration=${2:?usage: tools/day_bench.sh DIR DURATION [SPLIT]}
split=${3:-}
root=$(cd "$(dirname "$0")/.." && pwd)
b=${PUMPBENCH:-}
if [ -z "$b" ]; then
  for c in "$root/target/release/pumpbench" "$root/target/debug/pumpbench"; do
    if [ -x "$c" ]; then b=$c; break; fi
  done
fi
[ -x "${b:-}" ] || { echo "no pumpbench binary: build one or set PUMPBENCH" >&2; exit 2; }
command -v /usr/bin/time >/dev/null || { echo "needs /usr/bin/time (Debian: apt-get install time)" >&2; exit 2; }
mkdir -p "$dir"
cd "$dir"
m() {
  local name=$1; shift
  echo "== $name $(date -u +%T)"
  if ! /usr/bin/time -v -o "$name.time" "$@" > "$name.out" 2> "$name.err"; then
    echo "$name failed: see $dir/$name.err" >&2
    exit 1
  fi
  awk -F': ' '/Maximum resident/ {printf "   peak resident %.1f MB\n", $2/1024}
              /Elapsed/ {print "   wall time " $2}
              /User time/ {print "   user CPU " $2 " s"}' "$name.time"
}
if [ -n "$split" ]; then
  rec=set/
  m record "$b" run --sim --sim-clock virtual --sample-rate-hz 10000 --duration "$duration" \
    --split-every "$split" --output set/run.mcap --overwrite --quiet --json
else
  rec=run.mcap
  m record "$b" run --sim --sim-clock virtual --sample-rate-hz 10000 --duration "$duration" \
    --output run.mcap --overwrite --quiet --json
fi
m replay "$b" replay "$rec" --json
m export "$b" export "$rec" --topic /signal/delta_p --output delta_p.csv --overwrite
rm -f delta_p.csv
m plot "$b" plot --trend "$rec" --output trend.png
m fit "$b" fit "$rec" --json
echo "== done $(date -u +%T)"
