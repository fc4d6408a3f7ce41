"""The fork server that the end-to-end tests start scripts through (tests/fork_server.py) behaves as a plain
`python` would for them: argv, cwd, environment, stdin/stdout/stderr, the exit code, death by a signal, and
SIGTERM forwarded to the child, which is a process of its own and dies when its client is killed."""

import os
import signal
import subprocess
import sys
import time

import fork_server
import pytest

pytestmark = pytest.mark.slow  # starts the server: torch and transformers imported once, seconds

PROGRAM = """
import os, sys
print(sys.argv[1:], os.getcwd(), os.environ.get("PROBE"), sys.stdin.read().strip(), os.getpid())
print("to stderr", file=sys.stderr)
sys.exit(int(sys.argv[1]))
"""
CAPTURE = {"capture_output": True, "text": True, "timeout": 60}


def through_server(tmp_path, *argv, **kwargs):
    script = tmp_path / "probe.py"
    script.write_text(PROGRAM)
    return subprocess.run(
        [*fork_server.command(), str(script), *argv],
        cwd=tmp_path,
        env=fork_server.environment(dict(os.environ, PROBE="yes")),
        capture_output=True,
        text=True,
        timeout=60,
        **kwargs,
    )


def test_a_child_gets_argv_cwd_env_and_stdin_and_returns_its_exit_code(tmp_path):
    p = through_server(tmp_path, "3", "--flag", input="typed\n")
    argv, cwd, probe, typed, pid = p.stdout.rsplit(" ", 4)
    assert p.returncode == 3 and p.stderr == "to stderr\n"
    assert argv == "['3', '--flag']" and cwd == str(tmp_path) and probe == "yes" and typed == "typed"
    assert int(pid) not in (os.getpid(), 0)


def test_python_c_and_a_raised_exception():
    env = fork_server.environment()
    p = subprocess.run([*fork_server.command(), "-c", "import sys; print(sys.argv)", "a"], env=env, **CAPTURE)
    assert p.returncode == 0 and p.stdout == "['-c', 'a']\n"
    p = subprocess.run([*fork_server.command(), "-c", "raise ValueError('boom')"], env=env, **CAPTURE)
    assert p.returncode == 1 and "ValueError: boom" in p.stderr


def test_sigterm_is_forwarded_and_a_signal_death_comes_back_as_that_signal():
    env = fork_server.environment()
    handled = (
        "import signal, sys, time\nsignal.signal(signal.SIGTERM, lambda *a: sys.exit(130))\n"
        "print('up', flush=True)\nwhile True:\n    time.sleep(0.05)"  # short sleeps: a signal that lands just
        # before a sleep's system call is handled when the call returns
    )
    for program, code in ((handled, 130), (handled.replace("signal.signal", "# "), -signal.SIGTERM)):
        proc = subprocess.Popen([*fork_server.command(), "-c", program], env=env, stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline() == "up\n"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == code


def test_two_commands_run_at_once():
    env = fork_server.environment()
    slow = subprocess.Popen([*fork_server.command(), "-c", "import time; time.sleep(20)"], env=env)
    try:
        fast = subprocess.run([*fork_server.command(), "-c", "print('done')"], env=env, **CAPTURE)
        assert fast.stdout == "done\n" and slow.poll() is None  # not queued behind the slow one
    finally:
        slow.send_signal(signal.SIGTERM)
        slow.wait(timeout=30)


def test_a_plain_python_reaches_the_real_interpreter_through_fork_python():
    env = fork_server.environment()
    p = subprocess.run([fork_server.PYTHON, "-c", "import sys; print(sys.executable)"], env=env, **CAPTURE)
    assert p.returncode == 0 and p.stdout.strip() == sys.executable


def test_a_child_whose_client_is_killed_is_killed_too():
    """SIGKILL cannot be forwarded: the server kills the child once its client has gone, as a plain process would be."""
    env = fork_server.environment()
    program = "import os, time\nprint(os.getpid(), flush=True)\ntime.sleep(120)"
    proc = subprocess.Popen([*fork_server.command(), "-c", program], env=env, stdout=subprocess.PIPE, text=True)
    child = int(proc.stdout.readline())
    proc.kill()
    proc.wait(timeout=30)
    deadline = time.time() + 30
    while alive(child):
        assert time.time() < deadline, "the child outlived its killed client"
        time.sleep(0.05)


def alive(pid):
    """Whether `pid` runs (a zombie, dead and not yet reaped by its reporter, does not)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False
