"""benchmark/run.sh: preset job lists, a tiny real sweep into a report, a failing job, skip on rerun, resume after
a kill, and the Slurm path against a real single-node Slurm (skipped, saying why, where there is none)."""

import fcntl
import glob
import json
import os
import signal
import subprocess
import sys
import time

import fork_server
import pytest
import script_runs
from conftest import ROOT

pytestmark = pytest.mark.slow  # end-to-end: runs a script (seconds each); the quick loop is -m "not slow"

RUN = os.path.join(ROOT, "benchmark", "run.sh")
TINY = [
    "--",
    "--num-steps",
    "64",
    "--num-minibatches",
    "2",
    "--update-epochs",
    "1",
    "--total-timesteps",
    "128",
    "--eval-episodes",
    "1",
]


def sh(*argv, check=None, timeout=600):
    env = dict(os.environ, PYTHON=sys.executable)
    env = fork_server.run_sh_environment(argv, env)  # local jobs through the fork server: no import time each
    p = subprocess.run(["bash", RUN, *argv], capture_output=True, text=True, env=env, timeout=timeout, cwd=ROOT)
    if check is not None:
        assert p.returncode == check, p.stdout + p.stderr
    return p


def test_dry_run_job_lists_of_the_presets():
    p = sh("--preset", "atari_ppo", "--dry-run", check=0)
    lines = p.stdout.strip().splitlines()
    assert lines[-1] == "660 jobs -> sweeps/atari_ppo"  # 22 games x 5 seeds x 6 arms
    assert (
        "PPO_authors__Alien__n0.1__s3: python sppo_atari.py --exp-name PPO_authors --env-id Alien --seed 3 "
        "--bsc 0.1 --alpha 1 --beta 0 --no-norm-adv" in lines
    )  # the authors' Atari PPO baseline
    attribution = sh("--preset", "attribution", "--dry-run", check=0).stdout.splitlines()
    assert attribution[-1] == "2500 jobs -> sweeps/attribution"  # 22 x 5 x 2 x 4 + 9 x 30 x 2 x 3
    for arm in (
        "PPO_authors__Qbert__n0__s5: python sppo_atari.py --exp-name PPO_authors --env-id Qbert --seed 5 --bsc 0 "
        "--alpha 1 --beta 0 --no-norm-adv",
        "PPO_scaled__Qbert__n0.1__s5: python sppo_atari.py --exp-name PPO_scaled --env-id Qbert --seed 5 --bsc 0.1 "
        "--alpha 10.5 --beta 0",
        "SPPO__Qbert__n0.1__s5: python sppo_atari.py --exp-name SPPO --env-id Qbert --seed 5 --bsc 0.1 --alpha 0.5 "
        "--beta 10.0",
        "DPPO_scaled__Swimmer__n0.05__s30: python sppo_continuous_discrete.py --exp-name DPPO_scaled --env-id "
        "Swimmer --seed 30 --reward-noise-std 0.05 --alpha 50.5 --beta 0 --total-timesteps 2000000",
    ):
        assert arm in attribution, arm
    assert (
        "SPPO__Alien__n0.1__s3: python sppo_atari.py --exp-name SPPO --env-id Alien --seed 3 --bsc 0.1 "
        "--alpha 0.5 --beta 10.0" in lines
    )
    assert (
        "PPO__WizardOfWor__n0__s5: python sppo_atari.py --exp-name PPO --env-id WizardOfWor --seed 5 --bsc 0 "
        "--alpha 1 --beta 0" in lines
    )
    cont = sh("--preset", "continuous_ppo", "--dry-run", check=0).stdout
    assert (
        "DSPPO__Hopper__n0.05__s30: python sppo_continuous_discrete.py --exp-name DSPPO --env-id Hopper --seed 30 "
        "--reward-noise-std 0.05 --alpha 0.5 --beta 50 --total-timesteps 2000000" in cont
    )
    assert (
        "--env-id InvertedDoublePendulum --seed 1 --reward-noise-std 0 --actions gaussian --alpha 1 --beta 0 "
        "--total-timesteps 1000000" in cont
    )
    assert "1620 jobs" in cont
    arm = sh("--preset", "control_arm", "--dry-run", check=0).stdout
    assert (
        "PPO_scaled__Alien__n0__s1: python sppo_atari.py --exp-name PPO_scaled --env-id Alien --seed 1 --bsc 0 "
        "--alpha 1.5 --beta 0" in arm
    )
    smoke = sh("--preset", "cpu_smoke", "--dry-run", "--", "--cuda", check=0).stdout  # pass-through flags
    assert smoke.count(" --cuda\n") == 8
    assert "no preset nope" in sh("--preset", "nope", check=2).stderr
    assert (
        "--methods takes NAME=ALPHA:BETA"
        in sh("--script", "sppo_atari", "--envs", "Pong", "--methods", "x", "--dry-run", check=2).stderr
    )


def test_tiny_sweep_failure_rerun_and_report(tmp_path):
    sweep = str(tmp_path / "sweep")
    args = [
        "--script",
        "sppo_continuous_discrete",
        "--envs",
        "InvertedDoublePendulum",
        "--seeds",
        "1 2",
        "--methods",
        "DPPO=1:0 DSPPO=0.5:20 BROKEN=1:-1",
        "--sweep-dir",
        sweep,
        "--workers",
        "2",
        *TINY,
    ]
    p = sh(*args, check=1)  # a failed job: non-zero
    assert "6 jobs: 4 done (0 resumed), 0 skipped (already complete), 2 failed" in p.stdout
    assert "-- failed: BROKEN__InvertedDoublePendulum__n0__s1 (failed (exit 2))" in p.stdout
    assert "--beta: must be >= 0" in p.stdout  # its log's tail
    assert len(glob.glob(os.path.join(sweep, "jobs", "DSPPO__*", "DONE"))) == 2
    assert os.path.getsize(os.path.join(sweep, "logs", "DPPO__InvertedDoublePendulum__n0__s1.log")) > 0

    again = sh(*args, check=1)  # completed jobs are skipped
    assert "0 done (0 resumed), 4 skipped (already complete), 2 failed" in again.stdout

    p = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmark", "report.py"), sweep, "--no-plots"],
        capture_output=True,
        text=True,
        check=True,
    )
    report = open(os.path.join(sweep, "report", "report.md")).read()
    assert "| InvertedDoublePendulum-v4 | " in report and "(2) |" in report and "| last evaluation |" in report
    assert "DSPPO beats DPPO on" in report
    assert report.count("BROKEN__") == 2 and "no event file" in report  # the failed jobs are named


def wait_unlocked(path, deadline):
    """Wait until run.sh's job lock at `path` (held by the job's process too) is free: the process has exited."""
    fd = os.open(path, os.O_RDWR)
    try:
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return
            except BlockingIOError:
                assert time.time() < deadline, f"{path} is still locked"
                time.sleep(0.2)
    finally:
        os.close(fd)


def test_a_killed_job_resumes_from_its_checkpoint(tmp_path):
    sweep = str(tmp_path / "sweep")
    args = [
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
        "6400",
        "--checkpoint-every",
        "1",
        "--eval-every",
        "0",
        "--eval-episodes",
        "1",
    ]
    proc = subprocess.Popen(
        ["bash", RUN, *args],
        cwd=ROOT,
        env=fork_server.run_sh_environment(args, dict(os.environ, PYTHON=sys.executable)),  # the job forked
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    deadline = time.time() + 120
    while not glob.glob(os.path.join(sweep, "jobs", "*", "checkpoint.pt")):
        assert time.time() < deadline and proc.poll() is None, "no checkpoint appeared"
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGTERM)  # preemption of the whole sweep
    proc.communicate(timeout=60)
    (job,) = glob.glob(os.path.join(sweep, "jobs", "*"))
    wait_unlocked(os.path.join(job, ".job.lock"), deadline)  # the job finishes its update, saves and exits
    assert not glob.glob(os.path.join(sweep, "jobs", "*", "DONE"))
    p = sh(*args, check=0)
    assert "1 done (1 resumed)" in p.stdout
    log = open(glob.glob(os.path.join(sweep, "logs", "*.log"))[0]).read()
    assert "interrupted; saved the state" in log and "resuming" in log and "update 100/100" in log


def test_slurm_array_runs_the_jobs(tmp_path):
    setup = subprocess.run(
        ["bash", os.path.join(ROOT, "tests", "slurm_single_node.sh")], capture_output=True, text=True
    )
    if setup.returncode != 0:
        pytest.skip(f"no single-node Slurm here: {setup.stdout.strip() or setup.stderr.strip()}")
    sweep = str(tmp_path / "sweep")
    args = [
        "--script",
        "sppo_continuous_discrete",
        "--envs",
        "InvertedDoublePendulum",
        "--methods",
        "DPPO=1:0 DSPPO=0.5:20",
        "--sweep-dir",
        sweep,
        "--slurm",
        "--max-parallel",
        "2",
        "--cpus",
        "1",
        "--time",
        "00:10:00",
        *TINY,
    ]
    p = sh(*args, check=0)
    assert "submitted array job" in p.stdout
    script = open(os.path.join(sweep, "sbatch.sh")).read()
    assert "#SBATCH --array=1-2%2" in script and "#SBATCH --time=00:10:00" in script
    deadline = time.time() + 240
    while sh("--summary", sweep).returncode != 0:
        assert time.time() < deadline, (
            sh("--summary", sweep).stdout + subprocess.run(["squeue"], capture_output=True, text=True).stdout
        )
        time.sleep(2)
    assert "2 done" in sh("--summary", sweep).stdout
    assert len(glob.glob(os.path.join(sweep, "jobs", "*", "events.out.tfevents.*"))) == 2
    assert len(glob.glob(os.path.join(sweep, "logs", "slurm_*.out"))) == 2
    # resubmitting the same sweep: every task finds its job complete
    sh(*args, check=0)
    deadline = time.time() + 120
    while sh("--summary", sweep).returncode != 0 and time.time() < deadline:
        time.sleep(2)
    assert "2 skipped" in sh("--summary", sweep).stdout


# ---- Slurm: the sbatch options, requeue, the summary -------------------------------------------------------------
def fake_sbatch(tmp_path):
    """A PATH with an `sbatch` that accepts the array and prints a job id, as `sbatch --parsable` does."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "sbatch").write_text("#!/bin/sh\necho 4242\n")
    (bin_dir / "sbatch").chmod(0o755)
    return dict(os.environ, PYTHON=sys.executable, PATH=f"{bin_dir}:{os.environ['PATH']}")


def test_slurm_options_become_sbatch_lines(tmp_path):
    env = fake_sbatch(tmp_path)
    sweep = str(tmp_path / "sweep")
    argv = ["--preset", "rlhf_imdb", "--sweep-dir", sweep, "--slurm", "--time", "04:00:00", "--mem", "32G",
            "--grace", "300", "--max-requeues", "3", "--sbatch-arg", "--account=rl", "--sbatch-arg", "--qos=long"]  # fmt: skip
    p = subprocess.run(["bash", RUN, *argv], capture_output=True, text=True, env=env, cwd=ROOT)
    assert p.returncode == 0 and "submitted array job 4242" in p.stdout, p.stderr
    script = open(os.path.join(sweep, "sbatch.sh")).read()
    for line in ("#SBATCH --gres=gpu:1", "#SBATCH --mem=32G", "#SBATCH --signal=B:TERM@300", "#SBATCH --requeue",
                 "#SBATCH --open-mode=append", "#SBATCH --account=rl", "#SBATCH --qos=long", "SYMRL_MAX_REQUEUES=3"):  # fmt: skip
        assert line in script, line  # the RLHF preset asks for its GPU by itself
    p = subprocess.run(["bash", RUN, *argv, "--gpus", "2"], capture_output=True, text=True, env=env, cwd=ROOT)
    assert "#SBATCH --gres=gpu:2" in open(os.path.join(sweep, "sbatch.sh")).read()
    p = subprocess.run(["bash", RUN, "--preset", "cpu_smoke", "--sweep-dir", sweep, "--slurm"], capture_output=True,
                       text=True, env=env, cwd=ROOT)  # fmt: skip
    script = open(os.path.join(sweep, "sbatch.sh")).read()
    assert "gres" not in script and "--requeue" not in script and "--signal" not in script  # safe defaults


def test_slurm_options_are_refused_without_slurm_or_with_bad_values():
    for argv, message in (
        (["--gpus", "1"], "--gpus needs --slurm"),
        (["--max-requeues", "2"], "--max-requeues needs --slurm"),
        (["--sbatch-arg", "--qos=x"], "--sbatch-arg needs --slurm"),
        (["--slurm", "--grace", "soon"], "--grace must be a positive number of seconds"),
        (["--slurm", "--mem", "lots"], "--mem takes sbatch's form"),
        (["--slurm", "--max-requeues", "-1"], "--max-requeues must be a non-negative integer"),
    ):
        p = sh("--preset", "cpu_smoke", *argv)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and lines[0].startswith(f"run.sh: error: {message}"), p.stderr


def test_summary_states_each_job_and_failed_lists_what_needs_a_person(tmp_path):
    sweep = tmp_path / "sweep"
    for d in ("logs", "status", "jobs", "requeues"):
        (sweep / d).mkdir(parents=True)
    names = [f"{x}__E__n0__s1" for x in "ABCDEFGH"]
    (sweep / "jobs.tsv").write_text("".join(f"{n}\tsppo_atari\n" for n in names))
    status = {"A": "done", "B": "failed (exit 2)", "C": "stopped (exit 130; resumable)", "D": "requeued (2 of 3)",
              "E": "running", "G": "skipped"}  # fmt: skip
    for n in names:
        if n[0] in status:
            (sweep / "status" / n).write_text(status[n[0]] + "\n")
    # H finished in an earlier invocation that this one has not reached yet: no status, its DONE file and checkpoint
    (sweep / "jobs" / "H__E__n0__s1").mkdir()
    (sweep / "jobs" / "H__E__n0__s1" / "DONE").write_text("")
    (sweep / "jobs" / "H__E__n0__s1" / "checkpoint.pt").write_text("")
    (sweep / "requeues" / "C__E__n0__s1").write_text("3\n")
    (sweep / "requeues" / "D__E__n0__s1").write_text("2\n")
    (sweep / "logs" / "B__E__n0__s1.log").write_text(
        "# header\nsppo_atari.py: error: --beta: must be >= 0 (got -1.0)\n"
    )
    (sweep / "logs" / "C__E__n0__s1.log").write_text(
        "update 300/2441  step 1\nupdate 310/2441  step 2\n\ninterrupted; saved the state after update 310 to x\n"
    )
    (sweep / "logs" / "E__E__n0__s1.log").write_text("# header\nupdate 1/976  step 2048\nupdate 2/976  step 4096\n")
    before = {p: p.stat().st_mtime_ns for p in sweep.rglob("*")}
    p = sh("--summary", str(sweep))
    assert p.returncode == 1
    lines = p.stdout.splitlines()
    assert "A__E__n0__s1: done" in lines
    assert "B__E__n0__s1: failed (exit 2): sppo_atari.py: error: --beta: must be >= 0 (got -1.0)" in lines
    assert "C__E__n0__s1: stopped at update 310 of 2441 (exit 130; resumable), requeued 3x" in lines
    assert "D__E__n0__s1: requeued, waiting to resume, requeued 2x" in lines
    assert "E__E__n0__s1: running, update 2 of 976" in lines and "F__E__n0__s1: pending" in lines
    assert "G__E__n0__s1: done (already complete)" in lines and "H__E__n0__s1: done (already complete)" in lines
    assert lines[-1].endswith("8 jobs: 1 done (0 resumed), 2 skipped (already complete), 1 failed, 4 pending or "
                              "stopped (1 stopped, 2 running or requeued); 5 requeues")  # fmt: skip
    failed = sh("--summary", str(sweep), "--failed").stdout.splitlines()
    assert [line.split(":")[0] for line in failed[:-1]] == ["B__E__n0__s1", "C__E__n0__s1"]
    assert {p: p.stat().st_mtime_ns for p in sweep.rglob("*")} == before  # read only


def start_slurm():
    setup = subprocess.run(
        ["bash", os.path.join(ROOT, "tests", "slurm_single_node.sh")], capture_output=True, text=True
    )
    if setup.returncode != 0:
        pytest.skip(f"no single-node Slurm here: {setup.stdout.strip() or setup.stderr.strip()}")


def wait_for_sweep(sweep, seconds, signal_after_updates=None):
    """Poll the summary until every job is done, standing in for the clock where Slurm's is slow:
    - with `signal_after_updates=N`, a running task that has logged N updates since it started gets the grace
      signal from `scancel --batch --signal=TERM`: what `--signal=B:TERM@grace` sends, at a time the test chooses
      (Slurm's own timer fires up to 60 s early, which on a loaded machine can land in a slice's start-up);
    - a requeued task waits Slurm's requeue delay (BeginTime, about 2 min) before it may start again: the test moves
      that start to now once it has waited 5 s (sooner, slurmd may still be cleaning up the task's last run)."""
    deadline, waiting_since, signalled = time.time() + seconds, {}, set()
    names = [line.split("\t")[0] for line in open(os.path.join(sweep, "jobs.tsv")).read().splitlines()]
    while sh("--summary", sweep).returncode != 0:
        queue = subprocess.run(["squeue", "-h", "-o", "%i %t %r %K"], capture_output=True, text=True).stdout
        for job_id, state, reason, task in (line.split() for line in queue.splitlines() if line.strip()):
            if state == "PD" and reason == "BeginTime":
                if time.time() - waiting_since.setdefault(job_id, time.time()) > 5:
                    subprocess.run(["scontrol", "update", f"jobid={job_id}", "StartTime=now"], capture_output=True)
                    waiting_since.pop(job_id)
            elif state == "R" and signal_after_updates:
                log_path = os.path.join(sweep, "logs", f"{names[int(task) - 1]}.log")
                log = open(log_path).read() if os.path.exists(log_path) else ""
                starts = log.count("\n# ") + log.startswith("# ")
                slice_ = log.rsplit("\n# ", 1)[-1]
                if (job_id, starts) not in signalled and slice_.count("\nupdate ") >= signal_after_updates:
                    subprocess.run(["scancel", "--batch", "--signal=TERM", job_id], capture_output=True)
                    signalled.add((job_id, starts))
        assert time.time() < deadline, sh("--summary", sweep).stdout + queue
        time.sleep(1)


def scalars(run_dir):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    tags = [t for t in acc.Tags()["scalars"] if t != "charts/SPS"]  # wall-clock speed differs by nature
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in tags}


def test_slurm_array_finishes_through_grace_signals_and_requeues_exactly(tmp_path):
    """An array that asks for a grace signal and requeues, for runs longer than a slice: each slice checkpoints on
    the signal and requeues itself until the run is done, and the tensorboard view equals an uninterrupted run's.
    The grace signal is delivered by the test (see wait_for_sweep), 10 updates into each slice: a run of 30 updates
    is three slices, so a resumed slice is itself stopped and requeued."""
    start_slurm()
    sweep = str(tmp_path / "sweep")
    flags = ["--env-backend", "gymnasium", "--num-envs", "2", "--num-steps", "32", "--num-minibatches", "2",
             "--update-epochs", "1", "--total-timesteps", "1920", "--env-threads", "1"]  # fmt: skip
    argv = ["--script", "sppo_atari", "--envs", "Breakout", "--seeds", "1 2", "--methods", "PPO=1:0", "--sweep-dir",
            sweep, "--slurm", "--time", "00:10:00", "--grace", "60", "--max-requeues", "20", "--", *flags]  # fmt: skip
    p = sh(*argv, check=0)
    assert "submitted array job" in p.stdout
    assert "#SBATCH --signal=B:TERM@60" in open(os.path.join(sweep, "sbatch.sh")).read()
    wait_for_sweep(sweep, 600, signal_after_updates=10)
    summary = sh("--summary", sweep).stdout
    assert "2 done (2 resumed)" in summary, summary  # both were stopped and resumed at least once
    requeues = sum(int(open(f).read()) for f in glob.glob(os.path.join(sweep, "requeues", "*")))
    assert requeues >= 4 and f"; {requeues} requeues" in summary  # 30 updates a run, a signal 10 into each slice
    log = open(os.path.join(sweep, "logs", "PPO__Breakout__n0__s1.log")).read()
    assert "SIGTERM: stopping at the end of this update" in log and "requeue 2 of 20" in log
    plain = tmp_path / "plain"  # one uninterrupted run
    script_runs.run(os.path.join(ROOT, "sppo_atari.py"), "--exp-name", "PPO", "--env-id", "Breakout", "--seed", "1",
                    "--bsc", "0", "--alpha", "1", "--beta", "0", *flags, "--run-dir", str(plain), "--run-name", "x",
                    timeout=600)  # fmt: skip
    assert scalars(os.path.join(sweep, "jobs", "PPO__Breakout__n0__s1")) == scalars(str(plain / "x"))


def test_slurm_a_job_with_a_bad_flag_fails_once_and_is_not_requeued(tmp_path):
    start_slurm()
    sweep = str(tmp_path / "sweep")
    argv = ["--script", "sppo_continuous_discrete", "--envs", "InvertedDoublePendulum", "--methods", "BAD=1:-1",
            "--sweep-dir", sweep, "--slurm", "--time", "00:05:00", "--grace", "30", "--max-requeues", "3", *TINY]  # fmt: skip
    sh(*argv, check=0)
    deadline = time.time() + 300
    while " 1 failed," not in sh("--summary", sweep).stdout:
        assert time.time() < deadline, sh("--summary", sweep).stdout
        time.sleep(2)
    time.sleep(5)  # a requeue, had there been one, would show by now
    failed = sh("--summary", sweep, "--failed").stdout
    assert "BAD__InvertedDoublePendulum__n0__s1: failed (exit 2): " in failed and "--beta: must be >= 0" in failed
    assert not glob.glob(os.path.join(sweep, "requeues", "*"))
    log = open(os.path.join(sweep, "logs", "BAD__InvertedDoublePendulum__n0__s1.log")).read()
    assert log.count("# ") == 1  # started once


def test_the_documented_cluster_commands_submit(tmp_path):
    """Every `run.sh ... --slurm` command in docs/sweeps.md and docs/rlhf.md parses and writes its array (a stand-in
    sbatch: nothing is submitted), so the cluster docs cannot drift from the flags."""
    env = fake_sbatch(tmp_path)
    commands = []
    for page in ("docs/sweeps.md", "docs/rlhf.md"):
        text = open(os.path.join(ROOT, page)).read().replace("\\\n", " ")
        commands += [
            line.split("#")[0].split() for line in text.splitlines() if line.startswith("bash benchmark/run.sh")
        ]
    commands = [c for c in commands if "--slurm" in c]
    assert len(commands) >= 5, commands
    for i, argv in enumerate(commands):
        rest = argv[2:]
        cut = rest.index("--") if "--" in rest else len(rest)
        rest[cut:cut] = ["--sweep-dir", str(tmp_path / f"s{i}")]
        p = subprocess.run(["bash", RUN, *rest], capture_output=True, text=True, env=env, cwd=ROOT)
        assert p.returncode == 0 and "submitted array job 4242" in p.stdout, (argv, p.stderr)


# ---- --seed-batch: one cell's seeds as processes of --num-seeds ------------------------------------------------------
SEED_BATCH_TINY = ["--", "--num-envs", "2", "--num-steps", "8", "--total-timesteps", "64", "--eval-episodes", "1"]


def seed_batch_sweep(sweep, seeds, *more, methods="A2C=1:0 SA2C=1:0.5"):
    return ["--script", "sa2c_continuous_discrete", "--envs", "InvertedDoublePendulum", "--seeds", seeds,
            "--methods", methods, "--sweep-dir", sweep, *more, *SEED_BATCH_TINY]  # fmt: skip


def test_seed_batch_plans_each_cells_consecutive_seeds_round_robin(tmp_path):
    p = sh(*seed_batch_sweep(str(tmp_path / "s"), "1 2 3 4 5 7", "--seed-batch", "2", "--dry-run"), check=0)
    processes = [line for line in p.stdout.splitlines() if line.startswith("process ")]
    cell = "__InvertedDoublePendulum__n0__s"
    assert processes == [
        f"process 1: 2 seeds, --num-seeds 2: A2C{cell}1 .. A2C{cell}2",
        f"process 2: 2 seeds, --num-seeds 2: SA2C{cell}1 .. SA2C{cell}2",
        f"process 3: 2 seeds, --num-seeds 2: A2C{cell}3 .. A2C{cell}4",
        f"process 4: 2 seeds, --num-seeds 2: SA2C{cell}3 .. SA2C{cell}4",
        f"process 5: A2C{cell}5",  # seed 6 is not in the sweep: 5 and 7 are not consecutive
        f"process 6: SA2C{cell}5",
        f"process 7: A2C{cell}7",
        f"process 8: SA2C{cell}7",
    ], p.stdout
    assert p.stdout.strip().splitlines()[-1].startswith("12 jobs in 8 processes (--seed-batch 2)")
    # a script without --num-seeds runs one seed a process
    atari = sh("--script", "sppo_atari", "--envs", "Pong", "--seeds", "1 2", "--seed-batch", "2", "--dry-run", check=0)
    assert "process 1: PPO" not in atari.stdout and "process 2: a1_b0__Pong__n0__s2" in atari.stdout
    assert "--seed-batch must be a positive integer (got 0)" in sh("--seed-batch", "0", "--preset", "x", check=2).stderr


def test_seed_batch_sweep_never_reruns_a_finished_seed_and_writes_every_seeds_result(tmp_path):
    sweep, results = str(tmp_path / "sweep"), str(tmp_path / "results")
    # seed 2 of A2C finished first, alone
    sh(*seed_batch_sweep(sweep, "2", "--results", results, methods="A2C=1:0"), check=0)
    first = os.path.join(sweep, "jobs", "A2C__InvertedDoublePendulum__n0__s2")
    events = glob.glob(os.path.join(first, "events.out.tfevents.*"))
    assert len(events) == 1 and os.path.exists(os.path.join(results, "A2C__InvertedDoublePendulum__n0__s2.json"))
    p = sh(*seed_batch_sweep(sweep, "1 2 3 4", "--seed-batch", "3", "--workers", "2", "--results", results), check=0)
    assert "8 jobs in 5 processes (--seed-batch 3)" in p.stdout  # A2C 1, 2 (skipped), 3-4; SA2C 1-3, 4
    assert "8 jobs: 7 done (0 resumed), 1 skipped (already complete), 0 failed" in p.stdout, p.stdout
    assert glob.glob(os.path.join(first, "events.out.tfevents.*")) == events  # never rerun
    jobs = sorted(os.path.basename(d) for d in glob.glob(os.path.join(sweep, "jobs", "*")))
    # A2C: seed 1 alone (2 was done), 3-4 a batch; SA2C: 1-3 a batch, 4 alone
    assert "A2C__InvertedDoublePendulum__n0__s3-4" in jobs and "SA2C__InvertedDoublePendulum__n0__s1-3" in jobs, jobs
    assert "A2C__InvertedDoublePendulum__n0__s1-2" not in jobs
    for method in ("A2C", "SA2C"):
        for seed in (1, 2, 3, 4):
            name = f"{method}__InvertedDoublePendulum__n0__s{seed}"
            assert os.path.exists(os.path.join(results, f"{name}.json")), name
            assert os.path.exists(os.path.join(sweep, "jobs", name, "DONE")), name
            assert glob.glob(os.path.join(sweep, "jobs", name, "events.out.tfevents.*")), name
    # the report reads the batch's seeds as runs of their own, and not the batch's directories
    out = subprocess.run([sys.executable, os.path.join(ROOT, "benchmark", "report.py"), sweep, "--no-plots"],
                         capture_output=True, text=True, check=True)  # fmt: skip
    report = open(os.path.join(sweep, "report", "report.md")).read()
    assert "no event file" not in report + out.stderr and "(4) |" in report, report
    # run again: everything is skipped, nothing is rerun
    again = sh(*seed_batch_sweep(sweep, "1 2 3 4", "--seed-batch", "3", "--results", results), check=0)
    assert "8 jobs: 0 done (0 resumed), 8 skipped (already complete), 0 failed" in again.stdout, again.stdout


def test_seed_batch_slurm_array_has_one_task_a_batch(tmp_path):
    env = fake_sbatch(tmp_path)
    sweep = str(tmp_path / "sweep")
    argv = seed_batch_sweep(sweep, " ".join(map(str, range(1, 31))), "--seed-batch", "15", "--slurm")
    p = subprocess.run(["bash", RUN, *argv], capture_output=True, text=True, env=env, cwd=ROOT)
    assert p.returncode == 0 and "submitted array job 4242 (4 tasks for 60 jobs)" in p.stdout, p.stdout + p.stderr
    script = open(os.path.join(sweep, "sbatch.sh")).read()
    assert "#SBATCH --array=1-4" in script and "--run-batch" in script
    assert open(os.path.join(sweep, "batches.tsv")).read().splitlines()[0] == " ".join(
        str(2 * s - 1) for s in range(1, 16)
    )  # A2C's seeds 1-15: jobs 1, 3, ..., 29 (the --script list alternates the methods seed by seed)


def test_a_stopped_seed_batch_resumes_every_seed_from_its_one_checkpoint(tmp_path):
    sweep = str(tmp_path / "sweep")
    results = tmp_path / "results"
    args = seed_batch_sweep(sweep, "1 2 3", "--seed-batch", "3", "--results", str(results), methods="A2C=1:0")
    args = args[: -len(SEED_BATCH_TINY)]
    args += ["--", "--num-envs", "2", "--num-steps", "8", "--total-timesteps", "4800", "--eval-episodes", "1",
             "--checkpoint-every", "1", "--eval-every", "0"]  # fmt: skip
    proc = subprocess.Popen(["bash", RUN, *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True,
                            env=fork_server.run_sh_environment(args, dict(os.environ, PYTHON=sys.executable)))  # fmt: skip
    batch = os.path.join(sweep, "jobs", "A2C__InvertedDoublePendulum__n0__s1-3")
    deadline = time.time() + 120
    while not os.path.exists(os.path.join(batch, "checkpoint.pt")):
        assert time.time() < deadline and proc.poll() is None, "no checkpoint appeared"
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGTERM)  # preemption of the whole sweep
    proc.communicate(timeout=120)
    # the batch finishes its update, saves every seed and exits, dropping its seeds' locks
    wait_unlocked(os.path.join(sweep, "jobs", "A2C__InvertedDoublePendulum__n0__s3", ".job.lock"), deadline)
    summary = sh("--summary", sweep, check=1).stdout
    assert summary.count("stopped at update") == 3, summary  # each seed's state, from the batch's log
    # resumed with another --seed-batch: the stopped batch keeps its seeds and resumes, none of them starts again
    args[args.index("--seed-batch") + 1] = "2"
    p = sh(*args, check=0)
    assert "3 jobs in 1 process (--seed-batch 2)" in p.stdout and "3 jobs: 3 done (3 resumed)" in p.stdout, p.stdout
    assert not os.path.exists(os.path.join(sweep, "jobs", "A2C__InvertedDoublePendulum__n0__s1-2"))
    log = open(os.path.join(sweep, "logs", "A2C__InvertedDoublePendulum__n0__s1-3.log")).read()
    assert "interrupted; saved the state" in log and "resuming" in log and "update 300/300" in log
    # each seed's result file says where its run resumed: the batch's one step, within the run
    resumed = [json.loads((results / f"A2C__InvertedDoublePendulum__n0__s{s}.json").read_text())["resumed_at"]
               for s in (1, 2, 3)]  # fmt: skip
    assert resumed[0] == resumed[1] == resumed[2] and len(resumed[0]) == 1 and 0 < resumed[0][0] < 4800, resumed


def test_seed_batch_plan_keeps_a_started_batch_whatever_the_batch_size(tmp_path):
    sys.path.insert(0, os.path.join(ROOT, "benchmark"))
    import seed_batches

    jobs = [[f"A__E__n0__s{s}", "sppo_continuous_discrete", "--seed", str(s)] for s in range(1, 9)]
    started = [[2, 3, 4]]  # seeds 2-4, stopped part-way
    assert seed_batches.plan(jobs, 2, held=started) == [[2, 3, 4], [1], [5, 6], [7, 8]]
    assert seed_batches.plan(jobs, 1, held=started) == [[2, 3, 4], [1], [5], [6], [7], [8]]

    def batch(name, seeds, mtime, checkpoint=True):
        folder = tmp_path / "jobs" / name
        folder.mkdir(parents=True)
        (folder / "seed_batch.tsv").write_text("".join(f"{s}\tA__E__n0__s{s}\n" for s in seeds))
        if checkpoint:
            (folder / "checkpoint.pt").write_text("")
            os.utime(folder / "checkpoint.pt", (mtime, mtime))

    batch("A__E__n0__s1-4", [1, 2, 3, 4], 100)  # older, its seeds started again since in 3-6: left out
    batch("A__E__n0__s3-6", [3, 4, 5, 6], 200)
    batch("A__E__n0__s7-8", [7, 8], 300, checkpoint=False)  # killed before its first checkpoint: planned anew
    found = seed_batches.started_batches(str(tmp_path / "jobs"), jobs, lambda name: False)
    assert found == [[3, 4, 5, 6]]
    # a finished seed (a result file) in the newer batch: neither is resumed, the older one's seeds were started again
    assert seed_batches.started_batches(str(tmp_path / "jobs"), jobs, lambda name: name.endswith("s5")) == []
