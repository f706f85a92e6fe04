#!/usr/bin/env bash
# Starts the reference firmware (firmware/qemu-lm3s6965) on QEMU's emulated LM3S6965
# evaluation board, with its UART0 on a pseudo-terminal, and keeps a symbolic link to that
# terminal at PATH for as long as it runs (like `pumpbench sim-unit --pty --link PATH`).
# Stop it with Ctrl-C or SIGTERM; the link is removed on exit.
#
# Usage: tools/qemu-unit.sh --link PATH [--elf FIRMWARE.elf] [--no-build]
#   --link PATH  where to keep the link to the unit's serial port (required)
#   --elf FILE   the firmware image (default: firmware/target/thumbv7m-none-eabi/release/pumpbench-fw-qemu,
#                built with `cargo build --release` in firmware/ unless --no-build)
# Needs qemu-system-arm (Debian: apt-get install qemu-system-arm) and, to build, the
# thumbv7m-none-eabi target (rustup target add thumbv7m-none-eabi).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
link=""
elf=""
build=1
while [ $# -gt 0 ]; do
  case "$1" in
    --link) link="${2:?--link needs a PATH}"; shift 2 ;;
    --elf) elf="${2:?--elf needs a FILE}"; shift 2 ;;
    --no-build) build=0; shift ;;
    -h|--help) sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
    *) echo "qemu-unit: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done
[ -n "$link" ] || { echo "qemu-unit: --link PATH is required" >&2; exit 2; }
command -v qemu-system-arm > /dev/null || { echo "qemu-unit: qemu-system-arm is missing (apt-get install qemu-system-arm)" >&2; exit 1; }
if [ -z "$elf" ]; then
  elf="$root/firmware/target/thumbv7m-none-eabi/release/pumpbench-fw-qemu"
  if [ "$build" -eq 1 ]; then
    (cd "$root/firmware" && cargo build --release --quiet -p pumpbench-fw-qemu)
  fi
fi
[ -f "$elf" ] || { echo "qemu-unit: firmware image $elf is missing" >&2; exit 1; }

log="$(mktemp "${TMPDIR:-/tmp}/qemu-unit-XXXXXX")"
qemu_pid=""
cleanup() {
  if [ -n "$qemu_pid" ]; then kill "$qemu_pid" 2>/dev/null || true; wait "$qemu_pid" 2>/dev/null || true; fi
  if [ -L "$link" ]; then rm -f "$link"; fi
  rm -f "$log"
}
trap cleanup EXIT
trap 'exit 0' INT TERM

qemu-system-arm -M lm3s6965evb -display none -monitor none -serial pty -kernel "$elf" > "$log" 2>&1 &
qemu_pid=$!
pty=""
for _ in $(seq 100); do
  pty="$(sed -n 's/.*char device redirected to \(\/dev\/pts\/[0-9]*\).*/\1/p' "$log" | head -n 1)"
  [ -n "$pty" ] && break
  kill -0 "$qemu_pid" 2>/dev/null || break
  sleep 0.05
done
if [ -z "$pty" ]; then
  echo "qemu-unit: QEMU did not open a pseudo-terminal:" >&2
  cat "$log" >&2
  exit 1
fi
# QEMU's pty backend drops what the guest sends while no one holds the terminal open and
# notices a new opener only on its 1-s poll; holding it open from here on (never reading)
# makes the first frame of every host that opens the link arrive.
exec 3<> "$pty"
sleep 1.2
ln -sfn "$pty" "$link"
echo "qemu-unit: LM3S6965 firmware on $pty, linked at $link (QEMU pid $qemu_pid)"
wait "$qemu_pid"
