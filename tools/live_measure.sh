#!/usr/bin/env bash
# The live view's cost: a `--sim` run with --live and N WebSocket viewers beside the same
# run without --live, for S seconds each, at once; prints each process's CPU (user + system,
# % of one core) and its peak and final resident memory, and the viewers' latency.
#
#   tools/live_measure.sh [SECONDS=600] [VIEWERS=4]
# PUMPBENCH_BIN: the binary (default target/debug/pumpbench).
set -euo pipefail
cd "$(dirname "$0")/.."
secs="${1:-600}"
viewers="${2:-4}"
bin="${PUMPBENCH_BIN:-target/debug/pumpbench}"
work="$(mktemp -d)"
tck="$(getconf CLK_TCK)"

cpu_s() { awk -v t="$tck" '{print ($14 + $15) / t}' "/proc/$1/stat"; }
rss_kb() { awk '/VmRSS/ {print $2}' "/proc/$1/status"; }
hwm_kb() { awk '/VmHWM/ {print $2}' "/proc/$1/status"; }

common=(run --sim --pump III --p0-kpa 50 --freq-hz 5 --duration "$((secs + 30))" --quiet --overwrite)
"$bin" "${common[@]}" --output "$work/base.mcap" 2>"$work/base.err" >/dev/null &
base=$!
"$bin" "${common[@]}" --output "$work/live.mcap" --live 127.0.0.1:0 2>"$work/live.err" >/dev/null &
live=$!
url=""
for _ in $(seq 1 300); do
  url="$(sed -n 's/^live view: http:\/\/\([^/]*\)\/.*/\1/p' "$work/live.err" | head -1)"
  [ -n "$url" ] && break
  sleep 0.1
done
[ -n "$url" ] || { cat "$work/live.err" >&2; exit 1; }
sleep 3
b0="$(cpu_s "$base")"; l0="$(cpu_s "$live")"
node --experimental-websocket --no-warnings tools/live_viewers.mjs --url "ws://$url/ws" \
  --viewers "$viewers" --seconds "$secs" >"$work/viewers.json" &
vpid=$!
peak_b=0; peak_l=0
while kill -0 "$vpid" 2>/dev/null; do
  rb="$(rss_kb "$base")"; rl="$(rss_kb "$live")"
  echo "$(date +%s) base_rss_kb=$rb live_rss_kb=$rl" >>"$work/rss.log"
  sleep 10
done
b1="$(cpu_s "$base")"; l1="$(cpu_s "$live")"
hb="$(hwm_kb "$base")"; hl="$(hwm_kb "$live")"
rb="$(rss_kb "$base")"; rl="$(rss_kb "$live")"
first_l="$(head -1 "$work/rss.log" | sed 's/.*live_rss_kb=//')"
wait "$base" || true
wait "$live" || true
awk -v b0="$b0" -v b1="$b1" -v l0="$l0" -v l1="$l1" -v s="$secs" \
  -v hb="$hb" -v hl="$hl" -v rb="$rb" -v rl="$rl" -v fl="$first_l" -v n="$viewers" 'BEGIN {
  printf "run without --live: CPU %.1f %% of a core, RSS %.1f MiB at the end, peak %.1f MiB\n", 100*(b1-b0)/s, rb/1024, hb/1024;
  printf "run with --live and %d viewers: CPU %.1f %% of a core, RSS %.1f MiB after 3 s of viewing, %.1f MiB at the end, peak %.1f MiB\n", n, 100*(l1-l0)/s, fl/1024, rl/1024, hl/1024;
  printf "the live view costs: %.1f %% of a core, %.1f MiB\n", 100*((l1-l0)-(b1-b0))/s, (rl-rb)/1024;
}'
echo "viewers: $(cat "$work/viewers.json")"
echo "(RSS every 10 s: $work/rss.log)"
