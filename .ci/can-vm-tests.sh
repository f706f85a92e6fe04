#!/usr/bin/env bash
# SocketCAN integration tests (tests/can_vm.rs) in a throw-away qemu VM with vcan0 and
# vcan1, using the shared harness can-vm/run-in-vm.sh (this kernel has no AF_CAN).
#
#   .ci/can-vm-tests.sh [extra args for the test binary, e.g. --nocapture]
#
# Finds the harness in $CANVM_HARNESS, else ../shared/can-vm/run-in-vm.sh relative to
# the repository root (CI: a copy of shared/ beside the clone), else /work/shared.
# Exit code: the tests' own; 124 timeout, 125 VM failure (see can-vm/README.md); 2 when
# the harness or the test binary cannot be found.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"
export CARGO_TERM_COLOR=never

harness=${CANVM_HARNESS:-}
if [ -z "$harness" ]; then
  for c in "$root/../shared/can-vm/run-in-vm.sh" /work/shared/can-vm/run-in-vm.sh; do
    if [ -f "$c" ]; then harness=$c; break; fi
  done
fi
if [ -z "$harness" ] || [ ! -f "$harness" ]; then
  echo "can-vm-tests: harness not found: looked for \$CANVM_HARNESS, $root/../shared/can-vm/run-in-vm.sh" >&2
  echo "can-vm-tests: and /work/shared/can-vm/run-in-vm.sh; CI must provide shared/ beside the repository" >&2
  exit 2
fi
harness=$(cd "$(dirname "$harness")" && pwd)/$(basename "$harness")

echo "== building tests/can_vm.rs" >&2
# --workspace: the same features as the README's `cargo test --workspace`, so nothing is rebuilt.
json=$(cargo test --workspace --test can_vm --no-run --message-format=json-render-diagnostics)
bin=$(printf '%s\n' "$json" |
  grep -E '"reason":"compiler-artifact"' |
  grep -E '"profile":\{[^}]*"test":true' |
  grep -E '"name":"can_vm"' |
  sed -n 's/.*"executable":"\([^"]*\)".*/\1/p' | tail -n 1)
if [ -z "$bin" ] || [ ! -x "$bin" ]; then
  echo "can-vm-tests: could not find the can_vm test executable in cargo's output" >&2
  exit 2
fi
echo "== running $bin in the CAN VM ($harness)" >&2

# The VM mounts CANVM_SHARE at the same path and uses it as cwd; the binary itself is
# copied into the initramfs. run-in-vm.sh passes only RUST_* and CARGO_* variables into
# the guest, so the interface names also go in as CARGO_PUMPBENCH_VCAN[2] (the tests
# accept both spellings).
export CANVM_IFACES=${CANVM_IFACES:-"vcan0 vcan1 vcan2 vcan3"}
export PUMPBENCH_VCAN=${PUMPBENCH_VCAN:-vcan0}
export PUMPBENCH_VCAN2=${PUMPBENCH_VCAN2:-vcan1}
export CARGO_PUMPBENCH_VCAN=$PUMPBENCH_VCAN CARGO_PUMPBENCH_VCAN2=$PUMPBENCH_VCAN2
export CANVM_SHARE=${CANVM_SHARE:-$root}

log=$(mktemp) && trap 'rm -f "$log"' EXIT
rc=0
# The tests are #[ignore]d outside the VM (no vcan here): run them with --include-ignored.
bash "$harness" "$bin" --include-ignored "$@" | tee "$log" || rc=${PIPESTATUS[0]}
if [ "$rc" = 0 ] && grep -q 'skipped: ' "$log"; then
  echo "can-vm-tests: tests reported 'skipped' inside the VM: the vcan settings did not arrive" >&2
  rc=1
fi
exit "$rc"
