#!/usr/bin/env bash
# The live page in a real browser: a `pumpbench run --sim --live --live-control` run and
# headless Chromium (Debian's package, installed here if missing) driven over the
# DevTools protocol by tools/live_cdp.mjs (Node 20.10+, nothing from npm). Checks through
# the DOM that the plots received data and the figures changed, that a control request
# without the token is refused, that a page on another origin can neither read nor steer
# the run (nor, second, a `replay --live`), and saves a screenshot (default docs/live.png).
#
#   tools/ci_live.sh [SCREENSHOT.png]
# Environment: PUMPBENCH_BIN (default: builds and uses target/debug/pumpbench),
# LIVE_REPORT (a JSON file for the results and the measured figures).
set -euo pipefail
cd "$(dirname "$0")/.."
shot="${1:-docs/live.png}"

if ! command -v chromium >/dev/null 2>&1; then
  echo "ci_live: installing Debian's chromium"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  apt-get install -y -qq chromium >/dev/null
fi
node_major="$(node -p 'process.versions.node.split(".")[0]' 2>/dev/null || echo 0)"
if [ "$node_major" -lt 20 ]; then
  echo "ci_live: needs Node 20.10 or later (found: $(node --version 2>/dev/null || echo none))" >&2
  exit 1
fi

bin="${PUMPBENCH_BIN:-}"
if [ -z "$bin" ]; then
  cargo build --bin pumpbench
  bin=target/debug/pumpbench
fi

work="$(mktemp -d)"
profile="$(mktemp -d)"
run_pid=""
chrome_pid=""
# Chromium runs in a session of its own, so that its helper processes (zygote, renderers,
# which keep writing to the profile after the main process has gone) end with it; the
# profile is removed once they have, and a scratch folder that will not go never fails the run.
cleanup() {
  if [ -n "$chrome_pid" ]; then
    kill -- "-$chrome_pid" 2>/dev/null || kill "$chrome_pid" 2>/dev/null || true
  fi
  [ -n "$run_pid" ] && kill "$run_pid" 2>/dev/null || true
  wait 2>/dev/null || true
  if [ -n "$chrome_pid" ]; then
    for _ in $(seq 1 50); do
      kill -0 -- "-$chrome_pid" 2>/dev/null || break
      sleep 0.1
    done
    kill -KILL -- "-$chrome_pid" 2>/dev/null || true
  fi
  for _ in $(seq 1 20); do
    rm -rf "$profile" "$work" 2>/dev/null && break
    sleep 0.2
  done
  [ ! -e "$profile" ] || echo "ci_live: could not remove the scratch profile $profile" >&2
  return 0
}
trap cleanup EXIT

# The run: real clock (the page wants real time), stopped from the page at the end. It
# runs in the scratch folder with a relative output, so the page's header (and the
# screenshot) names the recording as a user's run would, not the scratch folder's path.
case "$bin" in */*) bin="$(cd "$(dirname "$bin")" && pwd)/$(basename "$bin")" ;; esac
recording=recordings-out/live.mcap
(cd "$work" && exec "$bin" run --sim --pump III --p0-kpa 50 --freq-hz 5 --duration 120 \
  --output "$recording" --overwrite --quiet \
  --live 127.0.0.1:0 --live-control) 2>"$work/run.err" &
run_pid=$!
url=""
token=""
for _ in $(seq 1 300); do
  url="$(sed -n 's/^live view: \(http[^ ]*\).*/\1/p' "$work/run.err" | head -1)"
  token="$(sed -n 's/^live control token: //p' "$work/run.err" | head -1)"
  [ -n "$url" ] && [ -n "$token" ] && break
  kill -0 "$run_pid" 2>/dev/null || { cat "$work/run.err" >&2; echo "ci_live: the run ended early" >&2; exit 1; }
  sleep 0.1
done
[ -n "$url" ] || { cat "$work/run.err" >&2; echo "ci_live: no URL printed" >&2; exit 1; }
echo "ci_live: run at $url"

setsid chromium --headless --no-sandbox --disable-gpu --disable-quic --no-first-run \
  --disable-background-networking --disable-component-update --disable-sync \
  --user-data-dir="$profile" --remote-debugging-port=0 --window-size=1400,1000 \
  about:blank 2>"$work/chromium.err" &
chrome_pid=$!
port=""
for _ in $(seq 1 300); do
  [ -s "$profile/DevToolsActivePort" ] && port="$(head -1 "$profile/DevToolsActivePort")" && break
  sleep 0.1
done
[ -n "$port" ] || { cat "$work/chromium.err" >&2; echo "ci_live: Chromium did not open its DevTools port" >&2; exit 1; }

mkdir -p "$(dirname "$shot")"
status=0
node --experimental-websocket --no-warnings tools/live_cdp.mjs --cdp-port "$port" --url "$url" \
  --token "$token" --screenshot "$shot" --title "$recording" ${LIVE_REPORT:+--report "$LIVE_REPORT"} || status=$?

# Stopped from the page: the run finishes its file and exits by itself.
for _ in $(seq 1 100); do
  kill -0 "$run_pid" 2>/dev/null || break
  sleep 0.1
done
if kill -0 "$run_pid" 2>/dev/null; then
  echo "ci_live: the run did not end after Stop" >&2
  status=1
  kill -INT "$run_pid" 2>/dev/null || true
  wait "$run_pid" 2>/dev/null || true
else
  # A run stopped from the page is an interruption: exit code 130, as after Ctrl-C.
  rc=0; wait "$run_pid" || rc=$?
  [ "$rc" = 130 ] || { echo "ci_live: the run exited with $rc, expected 130 (stopped from the page)" >&2; status=1; }
fi
run_pid=""

# The same for a replay: a page on another origin can neither read nor steer it; Ctrl-C
# ends it (within the live server's bounded shutdown).
"$bin" replay recordings/pump3-50kpa-5hz.mcap --live 127.0.0.1:0 2>"$work/replay.err" &
run_pid=$!
url=""
token=""
for _ in $(seq 1 300); do
  url="$(sed -n 's/^live view: \(http[^ ]*\).*/\1/p' "$work/replay.err" | head -1)"
  token="$(sed -n 's/^live control token: //p' "$work/replay.err" | head -1)"
  [ -n "$url" ] && [ -n "$token" ] && break
  kill -0 "$run_pid" 2>/dev/null || { cat "$work/replay.err" >&2; echo "ci_live: the replay ended early" >&2; exit 1; }
  sleep 0.1
done
echo "ci_live: replay at $url"
node --experimental-websocket --no-warnings tools/live_cdp.mjs --cdp-port "$port" --url "$url" \
  --token "$token" --mode replay || status=$?
kill -INT "$run_pid"
for _ in $(seq 1 100); do
  kill -0 "$run_pid" 2>/dev/null || break
  sleep 0.1
done
if kill -0 "$run_pid" 2>/dev/null; then
  echo "ci_live: replay --live did not end within 10 s of Ctrl-C" >&2
  status=1
else
  wait "$run_pid" || { echo "ci_live: the replay exited with $?" >&2; status=1; }
fi
run_pid=""
exit "$status"
