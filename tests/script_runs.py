"""What the end-to-end test files share: a script started as a user starts it (through the fork server, or as a plain
process), a run's tensorboard scalars, and the one run a `--run-dir` holds."""

import glob
import os
import signal
import subprocess
import sys

import fork_server
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def command(script, argv, plain=False, launcher=None, env=None):
    """The command line and environment that start `script argv...` with one thread: through the fork server
    (tests/fork_server.py: no import time) unless `plain`; after `launcher` (e.g. `two_processes()`) if one is given."""
    env = dict(os.environ if env is None else env, OMP_NUM_THREADS="1")
    if plain:
        return [*(launcher or [sys.executable]), script, *argv], env
    return [*(launcher or fork_server.command()), script, *argv], fork_server.environment(env)


def two_processes(port, plain=False):
    """`accelerate launch` of two processes on this machine (gloo on the CPU), before a script and its flags. Unless
    `plain`, the launcher and both workers run through the fork server (`--no_python`, with tests/fork_python as the
    program): the real launcher and torchrun, and two processes of their own, that do not each import torch and
    transformers (a launch of tests/rlhf_ddp_check.py: 20 s plain, 2.5 s so, on a busy 2-core machine; the same
    weights, bit for bit). Pass the environment of `command()` (`run()` does)."""
    flags = "--multi_gpu --num_processes 2 --num_machines 1 --mixed_precision no --dynamo_backend no".split()
    flags += ["--main_process_port", str(port)]
    if plain:
        return [sys.executable, "-m", "accelerate.commands.launch", *flags]
    launch = "from accelerate.commands.launch import main; main()"  # as `-m` would: sys.path[0] stays ""
    return [*fork_server.command(), "-c", launch, *flags, "--no_python", fork_server.PYTHON]


def run(script, *argv, check=True, plain=False, launcher=None, env=None, timeout=300):
    """The script in a process of its own (`command`). `check`: a non-zero exit is an AssertionError carrying the
    output's tail."""
    cmd, env = command(script, argv, plain, launcher, env)
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
    if check and p.returncode != 0:
        raise AssertionError(f"exit {p.returncode}\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
    return p


def interrupted(script, *argv, lines=2, plain=False, env=None, timeout=120):
    """The script started (`command`), then SIGTERM once it has printed its `lines`-th progress line ("update k/N"),
    as a cluster's time limit arrives mid-run. Returns the process, ended, and its stderr."""
    cmd, env = command(script, argv, plain, env=env)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    seen = 0
    for line in proc.stdout:
        seen += line.startswith("update ")
        if seen == lines:
            proc.send_signal(signal.SIGTERM)
            break
    _, err = proc.communicate(timeout=timeout)
    return proc, err


def refused(parse_args, argv, capfd):
    """`parse_args(argv)` in this process (all that runs before any work, so a process per bad input would only add
    imports) must exit 2 with one line on stderr. Returns that line and the standard output."""
    with pytest.raises(SystemExit) as exit_info:
        parse_args(argv)
    out, err = capfd.readouterr()
    assert exit_info.value.code == 2, err[-2000:]
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0], out


def events(run_dir):
    """The run's tensorboard events, every scalar and tensor kept (the hyperparameter table is a tensor)."""
    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0, "tensors": 0})
    acc.Reload()
    return acc


def scalars(run_dir):
    """{tag: [(step, value), ...]} of every scalar the run logged."""
    acc = events(run_dir)
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def only_run(parent):
    """The one run directory a `--run-dir` parent holds (and that there is exactly one)."""
    (path,) = glob.glob(os.path.join(parent, "*"))
    return path
