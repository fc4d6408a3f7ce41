"""A script's run in the test's own process: `main(*parse_args(argv))`, with what `python script.py argv` would
give back (exit code, stdout, stderr), for the end-to-end tests that need no process of their own.

Why: a subprocess spends seconds importing torch (and transformers) before its first line, and the RLHF tests
start dozens of them. A test of a signal, a kill, a launcher or the command line itself still starts a real process.
What differs is the exit: a refusal's `sys.exit` leaves the run's files open here, so `call` closes every
descriptor the run opened on a `.lock`, as the OS does at a process's exit (a later run in the same folder would
otherwise find the lock held, by this process)."""

import contextlib
import io
import os
import subprocess
import traceback

CHILD_ENV = {"HF_HUB_OFFLINE": "1", "TOKENIZERS_PARALLELISM": "false"}  # what the subprocess tests set


def open_locks() -> set:
    """The descriptors of this process that are open on a run directory's `.lock`."""
    fds = set()
    for name in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):  # the listing's own descriptor is closed by now
            if os.readlink(f"/proc/self/fd/{name}").endswith("/.lock"):
                fds.add(int(name))
    return fds


@contextlib.contextmanager
def environment(env: dict):
    """os.environ with `env` set (a None value unsets), restored afterwards."""
    saved = dict(os.environ)
    try:
        for name, value in env.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)


def call(module, *argv, check=True, env=None) -> subprocess.CompletedProcess:
    """`module.main(*module.parse_args(argv))` here, offline and with the judge's key unset (as the subprocess tests
    run), as a CompletedProcess: the exit code is SystemExit's (0 when main returns, 1 with the traceback on stderr
    when it raises); stdout and stderr are what it printed. `env` sets more variables for the call. With `check`, a
    non-zero exit is an AssertionError that shows the call's output."""
    out, err, code = io.StringIO(), io.StringIO(), 0
    before = open_locks()
    with environment({**CHILD_ENV, "OPENAI_API_KEY": None, **(env or {})}):
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                module.main(*module.parse_args(list(argv)))
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
            except Exception:
                traceback.print_exc()
                code = 1
            finally:
                for fd in open_locks() - before:
                    os.close(fd)
    if check and code != 0:
        raise AssertionError(f"exit {code}\n{out.getvalue()[-3000:]}\n{err.getvalue()[-3000:]}")
    return subprocess.CompletedProcess(list(argv), code, out.getvalue(), err.getvalue())
