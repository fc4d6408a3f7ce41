"""`python tests/fork_client.py SCRIPT ARGS...`: SCRIPT run by the fork server (tests/fork_server.py) as a process
of its own, with this process's stdin/stdout/stderr, working directory and environment; this process exits with
its exit code, or dies of the signal that ended it. SIGTERM and SIGINT sent here are forwarded to it. With
FORK_CLIENT_CPU set, it prints the child's CPU seconds on stderr.
Only the standard library is imported: this process starts in milliseconds."""

import json
import os
import signal
import socket
import struct
import sys

child, pending = None, []


def forward(signum, _frame):
    if child is None:
        pending.append(signum)  # sent once the server has said the child's pid
    else:
        os.kill(child, signum)


def receive(s, size: int) -> bytes:
    data = b""
    while len(data) < size:
        chunk = s.recv(size - len(data))
        if not chunk:
            sys.exit("fork_client.py: the fork server closed the connection")
        data += chunk
    return data


for signum in (signal.SIGTERM, signal.SIGINT):
    signal.signal(signum, forward)
s = socket.socket(socket.AF_UNIX)
s.connect(os.environ["FORK_SERVER_SOCKET"])
request = {"argv": sys.argv[1:], "cwd": os.getcwd(), "env": dict(os.environ)}
socket.send_fds(s, [json.dumps(request).encode()], [0, 1, 2])
(child,) = struct.unpack("i", receive(s, struct.calcsize("i")))
for signum in pending:
    os.kill(child, signum)
code, cpu = struct.unpack("id", receive(s, struct.calcsize("id")))
if os.environ.get("FORK_CLIENT_CPU"):  # the docs check's timing lines
    print(f"  (cpu {cpu:.1f} s)", file=sys.stderr)
if code < 0:  # killed by a signal: die of the same one, as the caller would have seen of a plain process
    signal.signal(-code, signal.SIG_DFL)
    os.kill(os.getpid(), -code)
sys.exit(code)
