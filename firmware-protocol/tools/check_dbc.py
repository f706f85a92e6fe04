#!/usr/bin/env python3
"""Check pumpbench.dbc with cantools against frames produced by the Rust encoder.

Usage:
    cargo run -q -p firmware-protocol --example dump_can_frames > frames.jsonl
    python3 firmware-protocol/tools/check_dbc.py frames.jsonl

Each input line is {"id": int, "data_hex": str, "signals": {name: int}}.
For every frame the DBC must have the message, with a length equal to the
frame's DLC, and cantools' decoded signal set and values must equal the
expected ones. Every message of the DBC must be exercised at least once.
Exits non-zero on any mismatch; prints "N passed, M failed".
"""
import json
import pathlib
import sys

import cantools

DBC = pathlib.Path(__file__).resolve().parent.parent / "pumpbench.dbc"


def main() -> int:
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    db = cantools.database.load_file(str(DBC), strict=True)
    passed = failed = 0
    seen = set()
    with open(sys.argv[1], encoding="utf-8") as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            rec = json.loads(line)
            frame_id, data = rec["id"], bytes.fromhex(rec["data_hex"])
            problems = []
            try:
                msg = db.get_message_by_frame_id(frame_id)
            except KeyError:
                problems.append(f"id {frame_id:#05x} not in DBC")
            else:
                seen.add(frame_id)
                if msg.length != len(data):
                    problems.append(f"{msg.name}: DBC length {msg.length} != DLC {len(data)}")
                else:
                    decoded = msg.decode(data, decode_choices=False, scaling=False)
                    if set(decoded) != set(rec["signals"]):
                        problems.append(
                            f"{msg.name}: signals {sorted(decoded)} != {sorted(rec['signals'])}"
                        )
                    for name, want in rec["signals"].items():
                        got = decoded.get(name)
                        if got != want:
                            problems.append(f"{msg.name}.{name}: decoded {got} != {want}")
            if problems:
                failed += 1
                for p in problems:
                    print(f"line {lineno}: {p}", file=sys.stderr)
            else:
                passed += 1
    missing = sorted(m.name for m in db.messages if m.frame_id not in seen)
    if missing:
        failed += 1
        print(f"DBC messages never exercised: {missing}", file=sys.stderr)
    print(f"check_dbc: {len(db.messages)} DBC messages, {passed} frames checked")
    print(f"{passed} passed, {failed} failed")
    return 1 if failed or passed == 0 else 0


if __name__ == "__main__":
    sys.exit(main())
