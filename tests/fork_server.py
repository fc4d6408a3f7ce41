"""A fork server for the scripts the tests start: `command()` is a stand-in for `[sys.executable]` in front of a
script, which runs it as a process of its own whose interpreter has torch, gymnasium and transformers imported.

Why: a script's first seconds go to `import torch` (and transformers); the suite starts hundreds of them, and
those imports were most of its time. Here one server per test process imports them once and forks a child per
command (`python tests/fork_server.py SOCKET MODULE ...` is the server; `tests/fork_client.py` the command's
process). The child is a real process: its own pid, the caller's stdin/stdout/stderr (passed over the socket),
working directory, environment and argv, and the exit code comes back to the client, which exits with it (or dies
of the same signal). SIGTERM and SIGINT sent to the client are forwarded to the child, so a test that stops a run
with a signal works through it too. SIGKILL cannot be forwarded: the server kills a child whose client has gone, a
moment (milliseconds) after the client's death, not with it. So a test that kills a run and at once starts another
on its run directory waits for the first one's lock to drop, as it must for a large plain process too.

What a child shares with its siblings is what the server imported before the fork: those modules' import-time
state (e.g. huggingface_hub's offline flag, read from the environment the server started with: the suite's,
see conftest.py) and Python's hash seed. A test of determinism across processes keeps one plain process."""

import atexit
import contextlib
import functools
import json
import os
import runpy
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import traceback

CLIENT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fork_client.py")
# `python` for benchmark/run.sh: PYTHON=PYTHON in an environment() runs its jobs through the server, local ones and a
# Slurm array's (a task that Slurm kills takes its script with it: see wait_or_kill)
PYTHON = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fork_python")
# What the server imports once, before it forks a process per command.
PRELOAD = [
    "numpy",
    "torch",
    "gymnasium",
    "ale_py",
    "cv2",
    "tyro",
    "torch.utils.tensorboard",
    "tensorboard.backend.event_processing.event_accumulator",
    "transformers",
    "peft",
    "accelerate",
    "matplotlib.pyplot",
    "scipy.stats",
]
# transformers imports its classes on first use: these are the ones the RLHF scripts use
TRANSFORMERS_CLASSES = ["AutoModelForCausalLM", "AutoModelForSequenceClassification", "AutoTokenizer", "AutoConfig"]


def run_script(request: dict, fds: list):
    """In the forked child: become `python argv...` (a script, or `-c PROGRAM`) with the caller's fds, cwd and
    environment; never returns."""
    for k, fd in enumerate(fds):  # the received fds are above 2: the server's own 0-2 are open (see serve)
        os.dup2(fd, k)
        os.close(fd)
    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update(request["env"])
    argv = request["argv"]
    code = 0
    try:
        if argv[0] == "-c":  # python -c PROGRAM ARGS...
            sys.argv, sys.path[0] = ["-c", *argv[2:]], ""
            exec(compile(argv[1], "<string>", "exec"), {"__name__": "__main__"})
        else:
            sys.argv, sys.path[0] = argv, os.path.dirname(os.path.abspath(argv[0]))
            runpy.run_path(argv[0], run_name="__main__")
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if not isinstance(e.code, int | None):
            print(e.code, file=sys.stderr)
    except BaseException:
        traceback.print_exc()
        code = 1
    try:
        atexit._run_exitfuncs()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


def wait_or_kill(conn: socket.socket, pid: int):
    """In the reporter: return when the child has exited, or SIGKILL it when its client has gone first (the client
    sends nothing after its request, so its end of the socket reads empty only once it is closed, at its death): a
    client killed with SIGKILL takes its script with it, as a plain process would be, a moment later."""
    try:
        pidfd = os.pidfd_open(pid)
    except OSError:  # no pidfd (Linux before 5.3): the caller only waits, and a killed client's child runs on
        return
    while True:
        ready, _, _ = select.select([conn, pidfd], [], [])
        if pidfd in ready:
            break
        try:
            gone = not conn.recv(1)
        except OSError:
            gone = True
        if gone:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
            break
    os.close(pidfd)


def serve(path: str, preload: list):
    """Import `preload`, then per connection fork a reporter, which forks the command's process, sends the client
    its pid, waits for it and sends its exit code and CPU seconds. The server itself never waits: it can start
    commands while others run (a test may run two at once)."""
    for name in preload:
        try:
            module = __import__(name, fromlist=["_"])
            if name == "transformers":
                for cls in TRANSFORMERS_CLASSES:
                    getattr(module, cls)
        except Exception:
            pass
    sock = socket.socket(socket.AF_UNIX)
    sock.bind(path)
    sock.listen(16)
    signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # the reporters are reaped by the OS
    print("ready", flush=True)
    os.dup2(os.open(os.devnull, os.O_WRONLY), 1)  # nobody reads the pipe after "ready"
    while True:
        conn, _ = sock.accept()
        msg, fds, _, _ = socket.recv_fds(conn, 1 << 20, 3)
        if os.fork() == 0:  # the reporter
            sock.close()
            signal.signal(signal.SIGCHLD, signal.SIG_DFL)
            pid = os.fork()
            if pid == 0:
                conn.close()
                run_script(json.loads(msg), fds)
            for fd in fds:
                os.close(fd)
            with contextlib.suppress(OSError):  # a client that is gone (killed) is not told
                conn.sendall(struct.pack("i", pid))
            wait_or_kill(conn, pid)
            _, status, usage = os.wait4(pid, 0)
            with contextlib.suppress(OSError):
                conn.sendall(struct.pack("id", os.waitstatus_to_exitcode(status), usage.ru_utime + usage.ru_stime))
            os._exit(0)
        conn.close()
        for fd in fds:
            os.close(fd)


@functools.cache
def server_socket() -> str:
    """This test process's server (started on first use, stopped at its exit); returns its socket's path."""
    base = tempfile.mkdtemp(prefix="fork_server_")
    path = os.path.join(base, "server.sock")
    server = subprocess.Popen(
        [sys.executable, os.path.abspath(__file__), path, *PRELOAD],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert server.stdout.readline().strip() == "ready"

    def stop():
        server.kill()
        server.wait()
        os.remove(path)
        os.rmdir(base)

    atexit.register(stop)
    return path


def command() -> list:
    """What stands for `[sys.executable]` before a script: `[*command(), script, *flags]` runs through the server.
    The server's socket travels in the environment (FORK_SERVER_SOCKET), so pass `env=environment(...)`."""
    return [sys.executable, CLIENT]


def environment(env: dict | None = None) -> dict:
    """`env` (default: this process's environment) with the server's socket, for a command through the server."""
    return {
        **(os.environ if env is None else env),
        "FORK_SERVER_SOCKET": server_socket(),
        "FORK_PYTHON_REAL": sys.executable,
    }


def run_sh_environment(argv, env: dict) -> dict:
    """`env` for `bash benchmark/run.sh argv`, with PYTHON=PYTHON so that its jobs (local, or a Slurm array's tasks)
    run through the server. A dry run, a summary or help starts no job (and no server is started for them): those
    get `env` as it is."""
    if any(flag in argv for flag in ("--dry-run", "--summary", "--help", "-h")):
        return env
    return environment(dict(env, PYTHON=PYTHON))


if __name__ == "__main__":
    serve(sys.argv[1], sys.argv[2:])
