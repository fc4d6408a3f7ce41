"""What a cluster does to a job, injected: a second writer, a stale lock after SIGKILL, a run directory that is a
file or read-only, a disk that fills during a checkpoint or a log write, non-finite flags and weights, damaged and
foreign-revision checkpoints, a second signal during the checkpoint, path-escaping names, a sweep job killed
before its first checkpoint and rerun. Each asserts the exit status, the one-line message and that nothing was lost.
Tiny runs: seconds each."""

import ast
import dataclasses
import errno
import fcntl
import glob
import os
import signal
import subprocess
import sys
import textwrap
import time
import typing

import fork_server
import pytest
import torch
from conftest import ROOT
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import sa2c_atari
import sa2c_continuous_discrete
import sppo_atari
import sppo_continuous_discrete
import sppo_rlhf_imdb
import sppo_rlhf_tldr
from symrl_utils.run import WriteError, load_checkpoint, quiet_writer_thread, save_checkpoint

sys.path.insert(0, os.path.join(ROOT, "benchmark"))
import report  # noqa: E402  (benchmark/report.py)

pytestmark = pytest.mark.slow  # end-to-end: runs a script (seconds each); the quick loop is -m "not slow"

MODULES = {
    m.SCRIPT: m
    for m in (
        sppo_atari,
        sa2c_atari,
        sppo_continuous_discrete,
        sa2c_continuous_discrete,
        sppo_rlhf_imdb,
        sppo_rlhf_tldr,
    )
}
CONTROL = ["sppo_atari", "sa2c_atari", "sppo_continuous_discrete", "sa2c_continuous_discrete"]
# a few seconds of training per control script
TINY = {
    "sppo_atari": [
        "--num-envs",
        "2",
        "--num-steps",
        "32",
        "--num-minibatches",
        "2",
        "--update-epochs",
        "1",
        "--total-timesteps",
        "256",
        "--env-threads",
        "1",
    ],
    "sa2c_atari": [
        "--num-envs",
        "2",
        "--num-steps",
        "8",
        "--total-timesteps",
        "64",
        "--env-threads",
        "1",
        "--log-every",
        "1",
    ],
    "sppo_continuous_discrete": [
        "--env-id",
        "InvertedDoublePendulum",
        "--num-steps",
        "32",
        "--num-minibatches",
        "1",
        "--update-epochs",
        "1",
        "--total-timesteps",
        "128",
        "--eval-every",
        "0",
        "--eval-episodes",
        "1",
    ],
    "sa2c_continuous_discrete": [
        "--env-id",
        "InvertedDoublePendulum",
        "--num-steps",
        "8",
        "--total-timesteps",
        "128",
        "--eval-every",
        "0",
        "--eval-episodes",
        "1",
        "--log-every",
        "1",
    ],
}
STEP = {
    "sppo_atari": 64,
    "sa2c_atari": 16,
    "sppo_continuous_discrete": 32,
    "sa2c_continuous_discrete": 32,
}  # per update
UPDATES = 4  # of each TINY run
HARNESS = [  # symrl_utils' names: no script may carry its own copy of them again
    "CHECKPOINT_HEADER",
    "EXIT_NON_FINITE",
    "WriteError",
    "write_failed",
    "check_flags",
    "args_from_checkpoint",
    "tyro_cli",
    "find_checkpoint",
    "lock_run_dir",
    "start_fresh",
    "save_checkpoint",
    "load_checkpoint",
    "StopRequest",
    "quiet_writer_thread",
    "first_non_finite",
    "VideoRecorder",
    "start_tracking",
    "start_evaluation",
    "check_ranges",
    "cloned",
    # the Atari pair's wrappers and backend (symrl_utils/atari.py), the continuous pair's env helpers (continuous.py)
    "Stateful",
    "EpisodeScore",
    "NoopReset",
    "MaxAndSkip",
    "EpisodicLife",
    "FireReset",
    "GreyResize",
    "FrameStack",
    "get_env_state",
    "set_env_state",
    "AleVectorEnv",
    "PAPER_ENVS",
    "DropInfo",
    "mujoco_warning",
    "RunningMeanStd",
    "Normalizer",
    # symrl_utils/rlhf_run.py's, the RLHF scripts' harness:
    "Dist",
    "NonFinite",
    "first_line",
    "check_processes",
    "open_run_dir",
    "kept",
    "evaluation_due",
    "checkpoint_due",
    "pausing",
    "open_logs",
    "save_run",
    "exit_if_interrupted",
    "save_model",
    "close_run",
    "start_processes",
    "stop_non_finite",
    "guard",
    # symrl_utils/rlhf_tasks.py's, the RLHF tasks' dataset readers and text metrics:
    "read_rows",
    "imdb_reviews",
    "bbc_news",
    "rouge_l",
    "outcome",
    "win_rate",
]


def cli(script, *argv, timeout=300, env=None):
    env = fork_server.environment(dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", **(env or {})))
    return subprocess.run(
        [*fork_server.command(), os.path.join(ROOT, f"{script}.py"), *argv],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def driver(script, code, *argv, timeout=300):
    """Run `script`'s main() in a child process after `code` (which sees the module as `m`) has patched it."""
    program = (
        f"import sys; sys.path.insert(0, {ROOT!r}); import {script} as m\n{textwrap.dedent(code)}\n"
        f"m.main(*m.parse_args(sys.argv[1:]))"
    )
    return subprocess.run(
        [*fork_server.command(), "-c", program, *argv],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=fork_server.environment(dict(os.environ, OMP_NUM_THREADS="1")),
    )


def one_line(p, code, *words):
    lines = p.stderr.strip().splitlines()
    assert p.returncode == code, f"exit {p.returncode}\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}"
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def steps(run_dir, tag="losses/value_loss"):
    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    return [e.step for e in acc.Scalars(tag)]


def parse_fails(module, argv, capsys):
    with pytest.raises(SystemExit) as e:
        module.parse_args(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1, err
    return err[0]


# ---- the harness is written once ---------------------------------------------------------------------------------
def test_no_script_carries_a_copy_of_the_harness():
    for name in MODULES:
        tree = ast.parse(open(os.path.join(ROOT, f"{name}.py")).read())
        defined = {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
        defined |= {t.id for n in tree.body if isinstance(n, ast.Assign) for t in n.targets if isinstance(t, ast.Name)}
        assert not defined & set(HARNESS), f"{name}.py defines {sorted(defined & set(HARNESS))}: use symrl_utils'"
        imported = {n.module for n in tree.body if isinstance(n, ast.ImportFrom)}
        assert {"symrl_utils", "symrl_utils.run"} <= imported, f"{name}.py does not import the harness"


# ---- 1. one writer per run directory -----------------------------------------------------------------------------
def hold_lock(path, text=b"pid 4242 on somewhere\n"):
    os.makedirs(path, exist_ok=True)
    fd = os.open(os.path.join(path, ".lock"), os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    os.pwrite(fd, text, 0)
    return fd


@pytest.mark.parametrize("script", MODULES)
def test_a_second_writer_is_refused_naming_the_holder(script, tmp_path):
    fd = hold_lock(str(tmp_path / "x"))
    try:
        p = cli(script, "--run-dir", str(tmp_path), "--run-name", "x", *TINY.get(script, []))
    finally:
        os.close(fd)
    one_line(p, 2, "--run-dir", "in use by pid 4242 on somewhere", "one writer per run directory")
    assert os.listdir(tmp_path / "x") == [".lock"]  # refused before any work


def test_two_resumes_of_one_run_at_once_one_is_refused(tmp_path):
    script = "sppo_continuous_discrete"
    cli(script, *TINY[script], "--run-dir", str(tmp_path), "--run-name", "r", "--stop-after-updates", "1")
    run = str(tmp_path / "r")
    # the first's checkpoints wait for the test's word (a file, 60 s at most): it holds the run until the second has
    # been refused, however long the second takes to start
    gate = tmp_path / "second_refused"
    slow = (
        "import os, time, symrl_utils.run as r; real = r.save_checkpoint; until = time.time() + 60\n"
        f"def slow(*a):\n    while not os.path.exists({str(gate)!r}) and time.time() < until: time.sleep(0.05)\n"
        "    real(*a)\nr.save_checkpoint = slow\n"
    )
    first = subprocess.Popen(
        [
            sys.executable,
            "-c",
            f"import sys; sys.path.insert(0, {ROOT!r}); import {script} as m\n{slow}"
            "m.main(*m.parse_args(sys.argv[1:]))",
            "--resume",
            run,
            "--stop-after-updates",
            "100",
            "--checkpoint-every",
            "1",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 60
    while "pid " not in open(os.path.join(run, ".lock")).read() or open(os.path.join(run, ".lock")).read().split()[
        1
    ] != str(first.pid):
        assert time.time() < deadline and first.poll() is None
        time.sleep(0.05)
    second = cli(script, "--resume", run)
    one_line(second, 2, "--resume", f"in use by pid {first.pid}")
    gate.touch()
    out, err = first.communicate(timeout=120)
    assert first.returncode == 0, err
    assert steps(run) == [32 * i for i in range(1, UPDATES + 1)]  # the tensorboard view is whole


def test_a_stale_lock_after_sigkill_never_blocks(tmp_path):
    run = str(tmp_path / "r")
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            textwrap.dedent(f"""
        import fcntl, os, sys, time
        os.makedirs({run!r}, exist_ok=True)
        fd = os.open(os.path.join({run!r}, ".lock"), os.O_RDWR | os.O_CREAT)
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.pwrite(fd, b"pid %d on here\\n" % os.getpid(), 0)
        print("locked", flush=True)
        time.sleep(600)"""),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert holder.stdout.readline().strip() == "locked"
    holder.kill()  # kill -9: no chance to clean up
    holder.wait()
    assert f"pid {holder.pid}" in open(os.path.join(run, ".lock")).read()
    script = "sppo_continuous_discrete"
    p = cli(script, *TINY[script], "--run-dir", str(tmp_path), "--run-name", "r")
    assert p.returncode == 0, p.stderr
    assert steps(run) == [32 * i for i in range(1, 5)]


# ---- 2. I/O errors are messages -----------------------------------------------------------------------------------
@pytest.mark.parametrize("script", MODULES)
def test_a_run_dir_that_is_a_file_is_one_line_before_any_work(script, tmp_path):
    (tmp_path / "file").write_text("I am a file")
    p = cli(script, "--run-dir", str(tmp_path / "file"), *TINY.get(script, []))
    one_line(p, 2, "--run-dir", "cannot use", "as a run directory", "Not a directory")


@pytest.mark.parametrize("script", MODULES)
def test_a_read_only_run_dir_is_one_line_before_any_work(script, tmp_path):
    # a read-only mount (EROFS), injected: root writes through a chmod, so a chmod alone proves nothing here
    p = driver(
        script,
        """
        import errno, os
        real = os.open
        def read_only(path, *a, **k):
            if str(path).endswith(".lock"):
                raise OSError(errno.EROFS, os.strerror(errno.EROFS), path)
            return real(path, *a, **k)
        os.open = read_only
        """,
        "--run-dir",
        str(tmp_path),
        *TINY.get(script, []),
    )
    one_line(p, 2, "--run-dir", "Read-only file system")
    if os.geteuid() != 0:  # and the real thing, where permissions bind
        os.chmod(tmp_path, 0o555)
        try:
            one_line(
                cli(script, "--run-dir", str(tmp_path), *TINY.get(script, [])), 2, "--run-dir", "Permission denied"
            )
        finally:
            os.chmod(tmp_path, 0o755)


@pytest.mark.parametrize("script", CONTROL)
def test_a_disk_that_fills_during_a_checkpoint_keeps_the_last_one(script, tmp_path):
    # the second checkpoint's write fails with ENOSPC (at the fsync, where a full or failing disk reports it)
    p = driver(
        script,
        """
        import errno, os
        real, calls = os.fsync, []
        def fsync(fd):
            calls.append(fd)
            if len(calls) == 3:  # checkpoint 1 (file, folder) went through; checkpoint 2's file does not
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return real(fd)
        m.os.fsync = fsync
        """,
        *TINY[script],
        "--run-dir",
        str(tmp_path),
        "--run-name",
        "r",
        "--checkpoint-every",
        "1",
    )
    one_line(p, 74, "error: cannot write checkpoint", "No space left on device", "previous checkpoint is unchanged")
    run = str(tmp_path / "r")
    assert sorted(os.listdir(run))[:2] == [".lock", "checkpoint.pt"] and not glob.glob(os.path.join(run, "*.tmp*"))
    assert load_checkpoint(os.path.join(run, "checkpoint.pt"))["iteration"] == 1  # intact, loads
    done = cli(script, "--resume", run)  # and the run goes on from it
    assert done.returncode == 0, done.stderr
    assert steps(run) == [STEP[script] * i for i in range(1, UPDATES + 1)]


@pytest.mark.parametrize("script", CONTROL)
def test_a_log_write_failing_mid_run_is_one_line(script, tmp_path):
    p = driver(
        script,
        """
        import errno
        import tensorboard.summary.writer.record_writer as rw
        real, calls = rw.RecordWriter.write, []
        def write(self, data):
            calls.append(1)
            if len(calls) > 40:  # in update 3 or so: after the first checkpoints
                raise OSError(errno.EIO, "Input/output error")
            return real(self, data)
        rw.RecordWriter.write = write
        """,
        *TINY[script],
        "--run-dir",
        str(tmp_path),
        "--run-name",
        "r",
        "--checkpoint-every",
        "1",
        "--total-timesteps",
        "1024" if script == "sppo_atari" else "400",
    )
    one_line(p, 74, "cannot write to", "Input/output error")
    assert load_checkpoint(str(tmp_path / "r" / "checkpoint.pt"))["iteration"] >= 1


def test_save_checkpoint_failure_removes_the_temporary_file_and_keeps_the_old(tmp_path, monkeypatch):
    path = str(tmp_path / "checkpoint.pt")
    save_checkpoint({"iteration": 1, "w": torch.ones(3)}, path)

    def full(*a):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(WriteError, match="No space left on device"):
        save_checkpoint({"iteration": 2, "w": torch.zeros(3)}, path)
    assert os.listdir(tmp_path) == ["checkpoint.pt"]
    assert load_checkpoint(path)["iteration"] == 1


# ---- 3. float flags finite and in range; the weights checked after each update --------------------------------
def float_flags(module):
    hints = typing.get_type_hints(module.Args)
    return [f.name for f in dataclasses.fields(module.Args) if hints[f.name] in (float, float | None)]


@pytest.mark.parametrize("script", MODULES)
def test_every_float_flag_must_be_finite(script, capsys):
    module = MODULES[script]
    names = float_flags(module)
    assert {"learning_rate", "alpha", "beta", "z"} <= set(names)
    for name in names:
        flag = "--" + name.replace("_", "-")
        for value in ("inf", "nan", "-inf"):
            line = parse_fails(module, [f"{flag}={value}"], capsys)
            assert line == f"{script}.py: error: {flag}: must be a finite number (got {float(value)})", line


@pytest.mark.parametrize("script", MODULES)
def test_a_learning_rate_beyond_one_is_refused(script, capsys):
    line = parse_fails(MODULES[script], ["--learning-rate", "1e308"], capsys)
    assert "--learning-rate: must be in (0, 1]" in line


@pytest.mark.parametrize("script", CONTROL)
def test_weights_that_become_non_finite_stop_the_run_with_a_finite_checkpoint(script, tmp_path):
    # a step that leaves a finite loss and gradient but an infinite weight (what a huge learning rate does)
    optimizer = "m.RMSpropTF" if "sa2c" in script else "m.torch.optim.Adam"
    p = driver(
        script,
        f"""
        import torch
        cls = {optimizer}
        real, calls = cls.step, []
        def step(self, *a, **k):
            out = real(self, *a, **k)
            calls.append(1)
            if len(calls) == {3 if script == "sppo_atari" else 2}:  # in update 2
                with torch.no_grad():
                    p = self.param_groups[0]["params"][0]
                    p[(0,) * p.dim()] = float("inf")
            return out
        cls.step = step
        """,
        *TINY[script],
        "--run-dir",
        str(tmp_path),
        "--run-name",
        "r",
        "--checkpoint-every",
        "1",
    )
    line = one_line(p, 3, "non-finite weight", "at update 2")
    run = str(tmp_path / "r")
    ckpt = load_checkpoint(os.path.join(run, "checkpoint.pt"))
    assert ckpt["iteration"] == 1 and all(torch.isfinite(v).all() for v in ckpt["model"].values()), line


def test_a_seed_of_a_batch_whose_weights_become_non_finite_is_named(tmp_path):
    # seed 2 of a batch of seeds 1-3 (--num-seeds) steps to an infinite weight: the line names it, and the batch's
    # one checkpoint is every seed's state before that update
    p = driver(
        "sppo_continuous_discrete",
        """
        import torch
        real, calls = m.torch.optim.Adam.step, []
        def step(self, *a, **k):
            out = real(self, *a, **k)
            calls.append(1)
            if len(calls) == 2:  # in update 2
                with torch.no_grad():
                    self.param_groups[0]["params"][0][1, 0, 0] = float("inf")  # seed axis first: seed 2
            return out
        m.torch.optim.Adam.step = step
        """,
        *TINY["sppo_continuous_discrete"],
        "--run-dir",
        str(tmp_path),
        "--run-name",
        "r{seed}",
        "--checkpoint-every",
        "1",
        "--num-seeds",
        "3",
    )
    line = one_line(p, 3, "non-finite weight", "of seed 2", "at update 2")
    ckpt = load_checkpoint(str(tmp_path / "r1-3" / "checkpoint.pt"))
    assert ckpt["iteration"] == 1 and all(torch.isfinite(v).all() for v in ckpt["model"].values()), line


# ---- 4. checkpoints prove their integrity --------------------------------------------------------------------------
def write_checkpoint(module, path, **change):
    args = dataclasses.asdict(module.Args())
    if hasattr(module, "resolve_env_id"):  # checkpoints hold the resolved id
        args["env_id"] = module.resolve_env_id(args["env_id"])
    state = {"script": module.SCRIPT, "version": module.CHECKPOINT_VERSION, "args": args, "processes": 1}
    for k, v in change.items():
        if v is None:
            del args[k]
        else:
            args[k] = v
    save_checkpoint(state, path)


@pytest.mark.parametrize("script", MODULES)
def test_damaged_bytes_are_refused_in_one_line(script, tmp_path, capsys):
    module = MODULES[script]
    path = str(tmp_path / "checkpoint.pt")
    write_checkpoint(module, path)
    data = bytearray(open(path, "rb").read())
    for offset in (len(data) // 2, len(data) - 30, 40):  # payload middle, payload end, the digest
        damaged = bytearray(data)
        damaged[offset] ^= 0xFF
        open(path, "wb").write(damaged)
        line = parse_fails(module, ["--resume", path], capsys)
        assert f"{script}.py: error: --resume: cannot read checkpoint" in line and "damaged" in line, line
    open(path, "wb").write(data[: len(data) // 3])  # a truncated copy
    assert "damaged" in parse_fails(module, ["--resume", path], capsys)


@pytest.mark.parametrize("script", MODULES)
def test_a_checkpoint_of_another_revision_is_refused_naming_the_fields(script, tmp_path, capsys):
    module = MODULES[script]
    path = str(tmp_path / "checkpoint.pt")
    write_checkpoint(module, path, gradient_penalty=0.5, old_flag=True)
    line = parse_fails(module, ["--resume", path], capsys)
    assert "another revision" in line and "gradient_penalty, old_flag" in line, line


@pytest.mark.parametrize("script", MODULES)
def test_a_checkpoint_that_predates_a_defaulted_field_loads_with_a_note(script, tmp_path, capsys):
    module = MODULES[script]
    path = str(tmp_path / "checkpoint.pt")
    default = module.Args().ent_coef
    write_checkpoint(module, path, ent_coef=None, run_name=None)  # run_name: bookkeeping, no note
    args, checkpoint = module.parse_args(["--resume", path])
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"note: {path!r} predates --ent-coef; resuming with the default {default!r}"], err
    assert args.ent_coef == default and checkpoint["args"]["ent_coef"] == default and args.run_name == ""


def test_a_checkpoint_from_before_checksums_loads_with_a_note(tmp_path, capsys):
    path = str(tmp_path / "checkpoint.pt")
    args = dataclasses.asdict(sppo_continuous_discrete.Args())
    args["env_id"] = sppo_continuous_discrete.resolve_env_id(args["env_id"])
    torch.save(
        {"script": "sppo_continuous_discrete", "version": sppo_continuous_discrete.CHECKPOINT_VERSION, "args": args},
        path,
    )
    sppo_continuous_discrete.parse_args(["--resume", path])
    assert "predates checkpoint checksums" in capsys.readouterr().err


# ---- 5. signals ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("script", CONTROL)
def test_a_second_signal_during_the_checkpoint_write_breaks_nothing(script, tmp_path):
    # the checkpoint write is slowed down so that the second and third signals land inside it
    program = textwrap.dedent(f"""
        import sys, time
        sys.path.insert(0, {ROOT!r})
        import {script} as m, symrl_utils.run as r
        real = r.save_checkpoint
        def slow(state, path):
            print("writing", flush=True)
            time.sleep(1.5)
            real(state, path)
        r.save_checkpoint = slow
        m.main(*m.parse_args(sys.argv[1:]))""")
    proc = subprocess.Popen(  # through the fork server: it forwards each signal to the run
        [
            *fork_server.command(),
            "-c",
            program,
            *TINY[script],
            "--total-timesteps",
            "100000",
            "--checkpoint-every",
            "0",
            "--run-dir",
            str(tmp_path),
            "--run-name",
            "r",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=fork_server.environment(dict(os.environ, OMP_NUM_THREADS="1")),
    )
    for line in proc.stdout:
        if line.startswith("update 2/"):
            proc.send_signal(signal.SIGTERM)  # a preemption
        if line.startswith("writing"):
            time.sleep(0.3)
            proc.send_signal(signal.SIGTERM)  # and again, inside the write
            proc.send_signal(signal.SIGINT)
            break
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert "already stopping" in err and "interrupted; saved the state after update" in err
    run = str(tmp_path / "r")
    done = load_checkpoint(os.path.join(run, "checkpoint.pt"))["iteration"]
    assert done >= 2 and not glob.glob(os.path.join(run, "*.tmp*"))
    assert steps(run) == [STEP[script] * i for i in range(1, done + 1)]


# ---- 6. sweeps count each job once; names that would escape the run directory ---------------------------------
@pytest.mark.parametrize("script", MODULES)
@pytest.mark.parametrize(
    "flag,value",
    [
        ("--exp-name", "../../x"),
        ("--exp-name", "a/b"),
        ("--run-name", ".."),
        ("--run-name", "up/../../x"),
        ("--exp-name", ""),
    ],
)
def test_names_that_would_escape_the_run_directory_are_refused(script, flag, value, capsys):
    line = parse_fails(MODULES[script], [flag, value], capsys)
    assert line.startswith(f"{script}.py: error: {flag}: ") and "plain name" in line, line


@pytest.mark.parametrize("script", CONTROL)
def test_a_fresh_run_into_a_directory_that_holds_a_run_is_refused(script, tmp_path):
    assert cli(script, *TINY[script], "--run-dir", str(tmp_path), "--run-name", "r").returncode == 0
    p = cli(script, *TINY[script], "--run-dir", str(tmp_path), "--run-name", "r")
    one_line(p, 2, "--run-name", "already holds a run", "--resume")


def test_a_sweep_job_killed_before_its_first_checkpoint_counts_once(tmp_path, capsys):
    sweep = str(tmp_path / "sweep")
    argv = [
        "bash",
        os.path.join(ROOT, "benchmark", "run.sh"),
        "--script",
        "sppo_continuous_discrete",
        "--envs",
        "InvertedDoublePendulum",
        "--methods",
        "DPPO=1:0",
        "--sweep-dir",
        sweep,
        "--",
        "--num-steps",
        "64",
        "--num-minibatches",
        "1",
        "--update-epochs",
        "1",
        "--total-timesteps",
        "12800",
        "--checkpoint-every",
        "0",
        "--eval-every",
        "0",
        "--eval-episodes",
        "1",
    ]
    env = fork_server.run_sh_environment(argv, dict(os.environ, PYTHON=sys.executable))  # its job through the server
    proc = subprocess.Popen(
        argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True
    )
    log = os.path.join(sweep, "logs", "DPPO__InvertedDoublePendulum__n0__s1.log")
    deadline = time.time() + 120
    while not (os.path.exists(log) and "update 3/" in open(log).read()):
        assert time.time() < deadline and proc.poll() is None, "the job did not start"
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGKILL)  # no checkpoint yet: --checkpoint-every 0
    proc.wait()
    run = os.path.join(sweep, "jobs", "DPPO__InvertedDoublePendulum__n0__s1")
    # the killed job is dead once the OS drops its lock (the server kills it when its client dies, and a large
    # process takes a moment to exit; CI once saw the rerun find the job still "running elsewhere")
    fd = os.open(os.path.join(run, ".job.lock"), os.O_RDWR)
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            assert time.time() < deadline, "the killed job never exited"
            time.sleep(0.1)
    os.close(fd)
    assert not os.path.exists(os.path.join(run, "checkpoint.pt")) and glob.glob(os.path.join(run, "events.*"))
    p = subprocess.run(argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert "1 done (0 resumed)" in p.stdout, p.stdout + p.stderr
    assert glob.glob(os.path.join(sweep, "jobs", "*")) == [run]  # the rerun reused the job's directory
    assert steps(run) == [64 * i for i in range(1, 201)]  # each update once
    # the report in this process (benchmark/report.py's main(): the command line adds only imports)
    capsys.readouterr()
    assert report.main([sweep, "--no-plots"]) == 0
    err = capsys.readouterr().err
    assert "warning" not in err, err
    assert "(1) |" in open(os.path.join(sweep, "report", "report.md")).read()
    # a copy of the run (another folder, same job) is counted once too: the newer one, the other named
    os.makedirs(os.path.join(sweep, "copies"))
    subprocess.run(["cp", "-r", run, os.path.join(sweep, "copies", "again")], check=True)
    assert report.main([sweep, "--no-plots"]) == 0
    err = capsys.readouterr().err
    md = open(os.path.join(sweep, "report", "report.md")).read()
    assert "(1) |" in md and "(2) |" not in md and "Runs left out as duplicates" in md
    assert "warning:" in err and "another run of InvertedDoublePendulum-v4 DPPO noise 0 seed 1" in err


# ---- 7. the sweep driver's --help ----------------------------------------------------------------------------------
def test_run_sh_help_lists_every_flag_one_line_each():
    run_sh = os.path.join(ROOT, "benchmark", "run.sh")
    p = subprocess.run(["bash", run_sh, "--help"], capture_output=True, text=True)
    assert p.returncode == 0 and p.stderr == ""
    lines = p.stdout.splitlines()
    assert lines[0].startswith("usage: benchmark/run.sh")
    described = [line.split()[0].rstrip(",") for line in lines[1:]]
    source = open(run_sh).read()
    parsed = set(__import__("re").findall(r"^\s+(--[a-z-]+)\)", source, flags=__import__("re").M)) | {
        "--summary",
        "--run-job",
    }
    assert parsed - {"--"} <= set(described), parsed - set(described)
    assert all(len(line.split(None, 1)) == 2 for line in lines[1:])  # a flag and its description, nothing else
    assert "needs a value" in subprocess.run(["bash", run_sh, "--preset"], capture_output=True, text=True).stderr


@pytest.mark.parametrize("script", CONTROL)
def test_a_run_writes_nothing_outside_its_run_directory(script, tmp_path):
    # (mujoco 4 would write its v4-model deprecation warning to MUJOCO_LOG.TXT in the working directory)
    scratch = tmp_path / "cwd"
    scratch.mkdir()
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.run(
        [
            *fork_server.command(),
            os.path.join(ROOT, f"{script}.py"),
            *TINY[script],
            "--run-dir",
            str(tmp_path / "runs"),
        ],
        cwd=scratch,
        capture_output=True,
        text=True,
        timeout=300,
        env=fork_server.environment(env),
    )
    assert p.returncode == 0, p.stderr
    assert os.listdir(scratch) == []


def test_quiet_writer_thread_installs_one_hook_however_often_it_is_called(monkeypatch):
    import threading

    monkeypatch.setattr(threading, "excepthook", threading.__excepthook__)
    quiet_writer_thread()
    first = threading.excepthook
    quiet_writer_thread()  # a second run in the same process
    assert threading.excepthook is first and first is not threading.__excepthook__
    assert first.__closure__[0].cell_contents is threading.__excepthook__  # it wraps the original, not itself
