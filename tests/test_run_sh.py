"""benchmark/run.sh: preset job lists, a tiny real sweep into a report, a failing job, skip on rerun, resume after
a kill, and the Slurm path against a real single-node Slurm (skipped, saying why, where there is none)."""

import fcntl
import glob
import os
import signal
import subprocess
import sys
import time

import pytest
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
        env=dict(os.environ, PYTHON=sys.executable),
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
    fd = os.open(os.path.join(job, ".job.lock"), os.O_RDWR)  # run.sh's, held by the job too
    while True:  # the job finishes its update, saves
        try:  # and exits, dropping its lock
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            break
        except BlockingIOError:
            assert time.time() < deadline
            time.sleep(0.2)
    os.close(fd)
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
