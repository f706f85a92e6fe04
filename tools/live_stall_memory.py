#!/usr/bin/env python3
"""Memory of the live server with viewers that never read.

    tools/live_stall_memory.py PUMPBENCH [VIEWERS] [WINDOW_S]

Starts `PUMPBENCH run --sim --sim-clock virtual` (an hour, as fast as the CPU allows) with
`--live --live-rate-hz 100 --live-window-s WINDOW_S` (default 600 s: 60,000 rows in the
window), waits until the window is full, then opens VIEWERS (default 32) WebSocket
viewers that upgrade and never read a byte (each with a 4 KiB receive buffer), and prints
the process's resident memory (VmRSS) before, 3 s after they connected, and 15 s after
(past the 10 s write deadline), with the difference per stalled viewer. Nothing is
asserted: the figures go into docs/LIVE.md.
"""
import os
import re
import socket
import subprocess
import sys
import tempfile
import time


def rss_kib(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def state(host, port, addr):
    s = socket.create_connection((host, int(port)))
    s.sendall(f"GET /api/state HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n".encode())
    body = b""
    while True:
        b = s.recv(1 << 20)
        if not b:
            break
        body += b
    s.close()
    return body


def established(port):
    """Connections to the server that it has not closed (ss: ESTAB on its port)."""
    r = subprocess.run(["ss", "-tn", "state", "established", f"( sport = :{port} )"],
                       capture_output=True, text=True).stdout
    return max(0, len(r.strip().splitlines()) - 1)


def main():
    binary = sys.argv[1]
    n = int(sys.argv[2]) if len(sys.argv) > 2 else 32
    window_s = sys.argv[3] if len(sys.argv) > 3 else "600"
    out = os.path.join(tempfile.mkdtemp(), "stall.mcap")
    p = subprocess.Popen(
        [binary, "run", "--sim", "--sim-clock", "virtual", "--duration", "3600", "--quiet",
         "--output", out, "--overwrite", "--live", "127.0.0.1:0", "--live-rate-hz", "100",
         "--live-window-s", window_s],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        addr = None
        while addr is None:
            line = p.stderr.readline()
            if not line:
                sys.exit("pumpbench ended before printing its URL")
            m = re.match(r"live view: http://([^/]+)/", line)
            if m:
                addr = m.group(1)
        host, port = addr.rsplit(":", 1)
        # The window fills on the virtual clock (about a simulated minute a second).
        deadline = time.time() + 120
        while time.time() < deadline:
            s = socket.create_connection((host, int(port)))
            s.sendall(f"GET /api/state HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n".encode())
            body = b""
            while True:
                b = s.recv(1 << 20)
                if not b:
                    break
                body += b
            s.close()
            if len(body) > 0.95 * float(window_s) * 100 * 150:
                break
            time.sleep(1)
        snapshot_mb = len(body) / 1e6
        before = rss_kib(p.pid)
        held = []
        for _ in range(n):
            s = socket.socket()
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            s.connect((host, int(port)))
            s.sendall((f"GET /ws HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                       "Sec-WebSocket-Version: 13\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n").encode())
            held.append(s)
        trace = []
        for _ in range(3):
            time.sleep(1)
            trace.append(established(port))
        during = rss_kib(p.pid)
        v_during = trace[-1]
        for _ in range(12):
            time.sleep(1)
            trace.append(established(port))
        after = rss_kib(p.pid)
        v_after = trace[-1]
        print(f"snapshot (/api/state): {snapshot_mb:.1f} MB; {n} stalled viewers "
              f"(still open: {v_during} after 3 s, {v_after} after 15 s)")
        print(f"VmRSS before {before / 1024:.1f} MiB, 3 s after they connected {during / 1024:.1f} MiB, "
              f"15 s after {after / 1024:.1f} MiB")
        print(f"per stalled viewer: {(during - before) / n / 1024:.2f} MiB while connected, "
              f"{(after - before) / n / 1024:.2f} MiB 15 s later")
        print("connections the server holds, second by second:", trace)
        for s in held:
            s.close()
    finally:
        p.terminate()
        p.wait(timeout=30)


if __name__ == "__main__":
    main()
