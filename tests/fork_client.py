"""`python tests/fork_client.py SCRIPT ARGS...`: SCRIPT run by the fork server (tests/fork_server.py) as a process
of its own, with this process's stdin/stdout/stderr, working directory and environment; this process exits with
its exit code, or dies of the signal that ended it. SIGTERM and SIGINT sent here are forwarded to it. With
FORK_CLIENT_CPU set, it prints the child's CPU seconds on stderr.
Only the standard library is imported: this process starts in milliseconds.

The signals arrive through a wakeup fd, read in the same select() as the server's answer: a Python-level handler
alone could miss one that lands just before a blocking recv() (it would run only once the recv returns, which is
when the child has exited, and the child would never get it)."""

import contextlib
import json
import os
import select
import signal
import socket
import struct
import sys

wake_r, wake_w = os.pipe()
os.set_blocking(wake_w, False)
signal.set_wakeup_fd(wake_w)  # the C-level handler writes each signal's number here
for signum in (signal.SIGTERM, signal.SIGINT):
    signal.signal(signum, lambda *_: None)  # a Python handler must be set for the wakeup fd to be written

s = socket.socket(socket.AF_UNIX)
s.connect(os.environ["FORK_SERVER_SOCKET"])
request = {"argv": sys.argv[1:], "cwd": os.getcwd(), "env": dict(os.environ)}
socket.send_fds(s, [json.dumps(request).encode()], [0, 1, 2])

PID, STATUS = struct.calcsize("i"), struct.calcsize("id")
child, pending, answer = None, [], b""
while len(answer) < PID + STATUS:
    ready, _, _ = select.select([s, wake_r], [], [])
    if wake_r in ready:
        pending += os.read(wake_r, 64)  # signal numbers, one byte each
    if s in ready:
        chunk = s.recv(PID + STATUS - len(answer))
        if not chunk:
            sys.exit("fork_client.py: the fork server closed the connection")
        answer += chunk
    if child is None and len(answer) >= PID:
        (child,) = struct.unpack("i", answer[:PID])
    if child is not None:
        for signum in pending:  # sent once the server has said the child's pid
            if signum in (signal.SIGTERM, signal.SIGINT):
                with contextlib.suppress(ProcessLookupError):  # it has just ended
                    os.kill(child, signum)
        pending = []
code, cpu = struct.unpack("id", answer[PID:])
if os.environ.get("FORK_CLIENT_CPU"):  # the docs check's timing lines
    print(f"  (cpu {cpu:.1f} s)", file=sys.stderr)
if code < 0:  # killed by a signal: die of the same one, as the caller would have seen of a plain process
    signal.signal(-code, signal.SIG_DFL)
    os.kill(os.getpid(), -code)
sys.exit(code)
