#!/usr/bin/env python3
"""The Nucleo firmware's edge latency from its code path (computed, not measured).

Reads `llvm-objdump -d --no-show-raw-insn` of the release image on stdin and prints
  1. the instructions of DefaultHandler (TIM5's compare interrupt) up to and including its
     first store (the GPIOB set/reset write), and
  2. for every section with interrupts masked (`cpsid i` up to the `msr primask` that
     restores it, in code order), an upper bound on the instructions it executes: every instruction in
     the span plus the whole bodies of the functions it calls; "straight" when no branch in
     it goes backwards (each instruction then runs at most once).
Usage: llvm-objdump -d --no-show-raw-insn ELF | tools/fw_masked_sections.py
(firmware/README.md, "Figures", quotes the result.)
"""
import re
import sys

funcs, ins, cur = {}, [], None
for line in sys.stdin:
    m = re.match(r"^([0-9a-f]+) <(.*)>:$", line.strip())
    if m:
        cur = m.group(2)
        funcs.setdefault(cur, [])
        continue
    m = re.match(r"\s*([0-9a-f]+):\s+(\S+)\s*(.*)", line)
    if m and cur:
        t = (int(m.group(1), 16), m.group(2), m.group(3), cur)
        ins.append(t)
        funcs[cur].append(t)


def is_branch(op):
    return op.startswith("b") and not op.startswith(("bl", "bic", "bfi", "bfc"))


def backward(a, op, arg):
    m = re.search(r"0x([0-9a-f]+)", arg)
    return (is_branch(op) or op.startswith("cb")) and m and int(m.group(1), 16) <= a


def callee(arg):
    m = re.search(r"<(.*?)(\+0x[0-9a-f]+)?>", arg)
    return m.group(1) if m else None


def body_bound(name, seen=()):
    n, back = 0, False
    for a, op, arg, _ in funcs.get(name, []):
        n += 1
        back |= bool(backward(a, op, arg))
        if op == "bl" and callee(arg) not in seen:
            k, b = body_bound(callee(arg), seen + (name,))
            n, back = n + k, back or b
    return n, back


# cortex-m-rt aliases DefaultHandler to the unused exceptions; objdump labels the address
# with one of the names.
ALIASES = ["DefaultHandler", "UsageFault", "NonMaskableInt", "MemoryManagement", "BusFault",
           "SVCall", "DebugMonitor", "PendSV", "SysTick"]
handler = next((funcs[n] for n in ALIASES if n in funcs), [])
upto = next((i for i, t in enumerate(handler) if t[1].startswith("str")), None)
if upto is None:
    sys.exit("fw_masked_sections: no DefaultHandler with a store")
print(f"DefaultHandler: {upto + 1} instructions to its first store (the GPIO write):")
for a, op, arg, _ in handler[: upto + 1]:
    print(f"  {a:08x}  {op} {arg}")
for i, (a, op, arg, f) in enumerate(ins):
    if op != "cpsid":
        continue
    # The section ends at the `msr primask` that restores this `cpsid`'s level (nested
    # sections, such as the unit clock's read inside, open and close within it).
    end, depth = None, 1
    for j in range(i + 1, len(ins)):
        if ins[j][3] != f:
            break
        if ins[j][1] == "cpsid":
            depth += 1
        elif ins[j][1] == "msr" and "primask" in ins[j][2]:
            depth -= 1
            if depth == 0:
                end = j
                break
    if end is None:
        continue
    n, back = end - i, False
    for a2, op2, arg2, _ in ins[i:end]:
        back |= bool(backward(a2, op2, arg2))
        if op2 == "bl":
            k, b = body_bound(callee(arg2))
            n, back = n + k, back or b
    name = re.sub(r"17h[0-9a-f]{16}E$", "", f)
    print(f"masked at {a:08x} in {name}: <= {n} instructions, "
          f"{'backward branch (a loop: check it)' if back else 'straight'}")
