"""benchmark/authors_arm.py: the authors' code on the replicated cell (docs/replication.md, "The authors' arm").

The fast tests check the job list, the command, and the readers of their progress.txt and Monitor files on files made
here. The slow one runs their code, in the side venv the script builds, twice for a short budget: evaluating every
4,000 steps and once at the end must leave training (their Monitor files) unchanged. It skips, saying why, where that
venv has not been built (CI has no copy of their repository): build it with `--build-only`.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "benchmark"))
import authors_arm  # noqa: E402
import replication  # noqa: E402

SCRIPT = os.path.join(ROOT, "benchmark", "authors_arm.py")
PPO = os.path.join("docs", "results", "replication_ppo")  # the SPPO cell: its [authors] table


def test_the_jobs_run_seed_by_seed_with_both_arms_per_seed():
    jobs = authors_arm.jobs()
    assert len(jobs) == 60
    assert [s for _, _, s in jobs[:4]] == [10000, 10000, 10001, 10001]
    assert [a for _, a, _ in jobs[:2]] == ["DA2C_authors", "DSA2C_authors"]
    assert jobs[-1] == ("DSA2C_authors__LunarLanderContinuous__n0.05__s10029", "DSA2C_authors", 10029)


def test_the_command_is_their_script_evaluating_once_at_the_end():
    argv = authors_arm.command("PY", "DSA2C_authors", 10000, "/logs")
    # run_continuous_srl.sh with algo=sa2c and the noise on; --eval-freq the budget (theirs: 5000), -conf ra2c.yml
    assert " ".join(argv) == (
        "PY train.py --algo sa2c --env LunarLanderContinuous-v2 -conf hyperparams/ra2c.yml --eval-freq 2000000 "
        "--eval-episodes 10 --n-eval-envs 1 --seed 10000 -f /logs --hyperparams advantage_type:normal "
        "robust_type:rce robust_alpha:0.5 robust_beta:5.0 bins:11 rce_Z:-1 decay_term:0 noisy_type:normal "
        "noisy_value:0.05 normalize_advantage:False"
    )
    assert "robust_alpha:1.0" in authors_arm.command("PY", "DA2C_authors", 1, "/l")
    assert authors_arm.command("PY", "DA2C_authors", 1, "/l", steps=8000)[-13:-11] == ["-n", "8000"]


def test_the_sppo_cell_runs_their_script_with_algo_sppo_on_swimmer():
    """docs/replication_ppo.md's authors' arm, from its cell's spec: run_continuous_srl.sh with algo=sppo,
    env=Swimmer-v4, the noise on (so normalize_advantage=True, as the script sets it for sppo), each arm's
    robust_alpha and robust_beta, no -conf (their train.py reads hyperparams/sppo.yml), evaluating once at 2M."""
    t = authors_arm.theirs(PPO)
    jobs = authors_arm.jobs(t=t)
    assert len(jobs) == 60 and [a for _, a, _ in jobs[:2]] == ["DPPO_authors", "DSPPO_authors"]
    assert jobs[-1] == ("DSPPO_authors__Swimmer__n0.05__s10029", "DSPPO_authors", 10029)
    assert " ".join(authors_arm.command("PY", "DSPPO_authors", 10000, "/logs", t=t)) == (
        "PY train.py --algo sppo --env Swimmer-v4 --eval-freq 2000000 --eval-episodes 10 --n-eval-envs 1 "
        "--seed 10000 -f /logs --hyperparams advantage_type:normal robust_type:rce robust_alpha:0.5 "
        "robust_beta:50.0 bins:11 rce_Z:-1 decay_term:0 noisy_type:normal noisy_value:0.05 normalize_advantage:True"
    )
    assert "robust_alpha:1.0 robust_beta:0.0" in " ".join(authors_arm.command("PY", "DPPO_authors", 1, "/l", t=t))
    # its side venv is the A2C cell's pins plus MuJoCo, so it is another venv; the A2C cell's is the one it ran in
    assert t.packages[0] == "mujoco==2.3.7" and authors_arm.venv_dir("C", t) != authors_arm.venv_dir("C")
    assert authors_arm.venv_dir("C").endswith("venv-authors-838c3b0d24")


@pytest.mark.parametrize("cell", [os.path.join("docs", "results", "replication"), PPO])
def test_a_finished_runs_result_is_what_the_report_keeps(cell, tmp_path):
    """What the runner writes for a finished job passes the report's check of the same cell's spec (the two read one
    table), and a job of another setting does not."""
    t = authors_arm.theirs(cell)
    spec = replication.read_cell(os.path.join(ROOT, cell))
    arm = list(t.arms)[1]
    write_run(str(tmp_path / "logs"), [[(1.0, 1000)] * 12], [(5.0, 1.0, t.steps)])
    data = authors_arm.result(str(tmp_path), arm, 10003, t=t)
    assert replication.check_authors(data, spec) is None
    data["args"]["normalize_advantage"] = "False" if t.algo == "sppo" else "True"
    assert "normalize_advantage is" in replication.check_authors(data, spec)


def write_run(folder, monitors, progress_rows):
    os.makedirs(folder, exist_ok=True)
    for i, episodes in enumerate(monitors):
        with open(os.path.join(folder, f"{i}.monitor.csv"), "w") as f:
            f.write('#{"t_start": 0.0, "env_id": "LunarLanderContinuous-v2"}\nr,l,t\n')
            for r, length in episodes:
                f.write(f"{r},{length},1.0\n")
    with open(os.path.join(folder, "progress.txt"), "w") as f:
        f.write("AverageEpRet\tStdEpRet\tTotalEnvInteracts\tTimeMinute\tEntropy\n")
        for ret, std, step in progress_rows:
            f.write(f"{ret}\t{std}\t{step}\t1\t0.5\n")


def test_monitor_episodes_are_ordered_by_the_vector_step_they_ended_at(tmp_path):
    # env 0 ends episodes at vector steps 5 and 12, env 1 at 3 and 12: the order is 3 (env 1), 5, 12 (env 0), 12
    write_run(tmp_path, [[(1.0, 5), (2.0, 7)], [(10.0, 3), (20.0, 9)]], [(0, 0, 24)])
    steps, returns, lengths = authors_arm.read_monitors(str(tmp_path))
    assert returns.tolist() == [10.0, 1.0, 2.0, 20.0]
    assert steps.tolist() == [6, 10, 24, 24]  # vector step x 2 envs
    assert lengths.tolist() == [3, 5, 7, 9]


def test_a_finished_run_gives_both_scores_and_an_unfinished_one_none(tmp_path):
    # 4 envs, 5 episodes each of length 10: 20 episodes; returns 0..19 in the order they end
    monitors = [[(float(4 * k + i), 10) for k in range(5)] for i in range(4)]
    folder = tmp_path / "logs" / "LunarLanderContinuous-v2" / "deep" / "s10000"
    write_run(str(folder), monitors, [(-50.0, 3.0, 100), (123.5, 7.25, 200)])
    data = authors_arm.result(str(tmp_path), "DSA2C_authors", 10000, steps=200)
    assert data["final_eval"] == 123.5 and data["final_eval_std"] == 7.25 and data["final_eval_step"] == 200
    assert data["last10"] == np.mean(np.arange(10, 20))
    assert data["episodes"] == 20 and data["eval"] == {"step": [100, 200], "return": [-50.0, 123.5]}
    assert data["args"]["alpha"] == "0.5" and data["args"]["beta"] == "5.0" and data["args"]["n_timesteps"] == "200"
    assert data["authors"]["commit"].startswith("9274694")
    with pytest.raises(ValueError, match="not 400"):
        authors_arm.result(str(tmp_path), "DSA2C_authors", 10000, steps=400)


def run_script(*argv, **kw):
    return subprocess.run([sys.executable, SCRIPT, *argv], capture_output=True, text=True, cwd=ROOT, **kw)


def in_process(capsys, *argv):
    """authors_arm.main(argv) in this process (no process per case: each would only add its imports), as
    run_script's (returncode, stdout, stderr)."""
    try:
        code = authors_arm.main(list(argv))
    except SystemExit as e:  # argparse's refusals
        code = e.code
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(argv, code, out, err)


def test_a_bad_authors_dir_is_one_line_with_exit_2(tmp_path, capsys):
    for bad, says in ((tmp_path / "missing", "is not a directory"), (tmp_path, "is not a git repository")):
        out = in_process(capsys, "--authors-dir", str(bad), "--cache-dir", str(tmp_path / "cache"), "--build-only")
        assert out.returncode == 2, out.stderr
        assert out.stderr.count("\n") == 1 and says in out.stderr, out.stderr
    out = in_process(capsys, "--cache-dir", str(tmp_path / "cache"), "--build-only")
    assert out.returncode == 2 and "pass --authors-dir" in out.stderr and out.stderr.count("\n") == 1
    out = in_process(capsys, "--seeds", "9-3", "--dry-run")
    assert out.returncode == 2 and "empty range" in out.stderr


def test_a_sweep_whose_jobs_all_have_results_runs_and_builds_nothing(tmp_path, capsys):
    results = tmp_path / "results"
    results.mkdir()
    for name, _, _ in authors_arm.jobs((10000, 10001)):
        (results / f"{name}.json").write_text(json.dumps({"method": name}))
    argv = ("--seeds", "10000-10001", "--results", str(results), "--cache-dir", str(tmp_path / "cache"))
    out = in_process(capsys, *argv)
    assert out.returncode == 0, out.stderr
    assert "4 of 4 jobs have a result" in out.stdout and not (tmp_path / "cache").exists()


def test_dry_run_lists_every_command_in_order():
    out = run_script("--dry-run")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == 60 and lines[0].startswith("DA2C_authors__LunarLanderContinuous__n0.05__s10000: (cd ")
    assert all("--eval-freq 2000000" in line for line in lines)


CACHE = os.path.expanduser(os.environ.get("SYMRL_AUTHORS_CACHE", "~/.cache/symmetric_rl/authors"))
# the cell, its arm (DSA2C; DPPO), and fewer training episodes than 8,000 steps surely finish (Swimmer's are 1,000)
CELLS = {"a2c": (os.path.join("docs", "results", "replication"), 1, 20), "sppo": (PPO, 0, 7)}


@pytest.mark.slow
@pytest.mark.parametrize("cell", list(CELLS))
def test_evaluating_once_at_the_end_leaves_their_training_unchanged(cell, tmp_path):
    """Their evaluation is deterministic and draws from no training generator: the Monitor files (every training
    episode's return and length) of a run evaluating every 4,000 steps and of one evaluating once are identical, and
    the callback fires at each multiple of the frequency, once at the end (the A2C cell's 4 envs, the SPPO cell's 1)."""
    folder, k, episodes = CELLS[cell]
    t = authors_arm.theirs(folder)
    if not os.path.exists(os.path.join(authors_arm.venv_dir(CACHE, t), ".complete")):
        pytest.skip(
            f"the authors' side venv is not built (python benchmark/authors_arm.py --cell {folder} "
            "--authors-dir PATH --build-only)"
        )
    code, steps, runs, arm = authors_arm.code_dir(CACHE, t.commit), 8_000, {}, list(t.arms)[k]
    for freq in (4000, steps):
        argv = authors_arm.command(
            authors_arm.python_of(CACHE, t), arm, 10000, str(tmp_path / str(freq)), steps=steps, eval_freq=freq, t=t
        )
        p = subprocess.run(argv, cwd=code, capture_output=True, text=True, env=authors_arm.side_env(), timeout=600)
        assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
        progress = authors_arm.find_one(str(tmp_path / str(freq)), "progress.txt")
        rows = authors_arm.read_progress(progress)
        runs[freq] = authors_arm.read_monitors(os.path.dirname(progress)), [int(r["TotalEnvInteracts"]) for r in rows]
    assert runs[4000][1] == [4000, 8000] and runs[steps][1] == [8000]  # their callback fires once, at the end
    (s1, r1, l1), (s2, r2, l2) = runs[4000][0], runs[steps][0]
    assert (
        len(r1) > episodes and s1.tolist() == s2.tolist() and l1.tolist() == l2.tolist() and r1.tolist() == r2.tolist()
    )
