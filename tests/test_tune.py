"""benchmark/tune.py: the Optuna search over a script's flags, resumable, shared by workers, its winner re-checked.

The fast tests run the tuner in-process with the runs replaced by a known function of the values and the seed
(`seed_score`), so what is tested is the search's bookkeeping: pruning, the fresh seeds' disjointness, the report and
its verdict, and every refusal before a trial. The slow ones run real tiny runs of sa2c_continuous_discrete.py in
real processes, their runs through the fork server (tests/fork_server.py): a search killed with SIGKILL and
resumed, and two tune.py processes sharing one study.
"""

import glob
import json
import math
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
import types

import fork_server
import pytest
from conftest import ROOT

sys.path.insert(0, os.path.join(ROOT, "benchmark"))
import tune  # noqa: E402

optuna = pytest.importorskip("optuna")
TINY = ["--num-envs", "2", "--num-steps", "8", "--total-timesteps", "96", "--log-every", "2", "--eval-episodes",
        "1", "--eval-every", "0"]  # fmt: skip


def refused(capsys, *argv):
    with pytest.raises(SystemExit) as e:
        tune.main(list(argv))
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and err.startswith("tune.py: error: "), err
    return err


def test_bad_input_is_one_line_before_any_trial(tmp_path, capsys):
    base = ["--script", "sa2c_continuous_discrete", "--env-ids", "InvertedPendulum-v4", "--study-dir"]
    study = str(tmp_path / "s")
    assert "has no flag --betta" in refused(capsys, *base, study, "--space", "betta=0:1")
    assert "the range is empty" in refused(capsys, *base, study, "--space", "beta=2:1")
    assert "a log range must lie above 0" in refused(capsys, *base, study, "--space", "beta=log:0:10")
    assert "two numbers" in refused(capsys, *base, study, "--space", "beta=a:b")
    assert "never logs it" in refused(capsys, *base, study, "--tag", "charts/no_such_thing")
    assert "the tuner sets it" in refused(capsys, *base, study, "--", "--seed", "3")
    assert "the tuner sets --seed for every run" in refused(capsys, *base, study, "--space", "seed=int:1:9")
    assert "need each one's ENV=LO:HI" in refused(capsys, *base[:3], "A-v1", "B-v1", "--study-dir", study)
    assert "has no environment" in refused(capsys, "--script", "sppo_rlhf_imdb", "--space", "beta=0:1")
    assert "not a preset" in refused(capsys, "--preset", "nope")
    assert "holds no study" in refused(capsys, "--study-dir", study, "--summary")
    assert not os.path.exists(study)  # nothing was created


def fake(calls):
    """A stand-in for the runs: the score peaks at beta = 1 and grows with the seed a little, recorded per call."""

    def seed_score(args, targets, values, seed, stop):
        calls.append((values["beta"], seed))
        return -abs(math.log(values["beta"])) + 0.01 * (seed % 7)

    return seed_score


def search(tmp_path, *more):
    # --no-seed-batch: seed by seed, through the stand-in seed_score (and the pruner can stop a trial between seeds)
    return ["--script", "sa2c_continuous_discrete", "--env-ids", "InvertedPendulum-v4", "--space", "beta=log:0.01:100",
            "--study-dir", str(tmp_path / "study"), "--no-seed-batch", *more]  # fmt: skip


@pytest.mark.slow  # a 10-trial study with its report, importances and figure: seconds
def test_pruning_happens_and_the_fresh_seeds_are_not_the_searchs(tmp_path, monkeypatch, capsys):
    calls = []
    monkeypatch.setattr(tune, "seed_score", fake(calls))
    argv = search(tmp_path, "--n-trials", "10", "--seeds", "3", "--recheck-top", "3", "--recheck-seeds", "4")
    assert tune.main(argv) == 0
    study = optuna.load_study(study_name="study", storage=f"sqlite:///{tmp_path}/study/study.db")
    states = [t.state.name for t in study.trials]
    assert states.count("COMPLETE") + states.count("PRUNED") == 10 and states.count("PRUNED") >= 1
    pruned = [t for t in study.trials if t.state.name == "PRUNED"]
    assert all(len(t.intermediate_values) < 3 for t in pruned)  # stopped before its last seed
    search_seeds = {s for b, s in calls if s < tune.RECHECK_SEED0}
    fresh = [(b, s) for b, s in calls if s >= tune.RECHECK_SEED0]
    assert search_seeds == {1, 2, 3} and {s for _, s in fresh} == {1001, 1002, 1003, 1004}
    assert len(fresh) == 3 * 4 and not search_seeds & {s for _, s in fresh}
    report = (tmp_path / "study" / "tune.md").read_text()
    assert "re-run on 4 fresh seeds (1001-1004)" in report and "P(this > next)" in report
    assert "## Reproduce the best trial" in report and "--beta" in report and "## Importances" in report
    assert (tmp_path / "study" / "objective.png").stat().st_size > 10_000
    # the same command again: nothing more runs, the report is rebuilt from the cached scores
    calls.clear()
    assert tune.main(argv) == 0 and all(s >= tune.RECHECK_SEED0 for _, s in calls)
    out = capsys.readouterr().out
    assert "10 of 10 trials done" in out
    tune.main(["--study-dir", str(tmp_path / "study"), "--summary"])
    assert "re-check: done" in capsys.readouterr().out


@pytest.mark.slow  # a study, its report and figure first: seconds
def test_a_study_of_another_setting_is_refused(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(tune, "seed_score", fake([]))
    assert tune.main(search(tmp_path, "--n-trials", "1", "--seeds", "1", "--recheck-top", "0")) == 0
    other = search(tmp_path, "--n-trials", "1", "--seeds", "1", "--recheck-top", "0")
    other[other.index("beta=log:0.01:100")] = "beta=log:0.1:10"
    assert "holds a study of another setting (space differ)" in refused(capsys, *other)


def test_the_reproduce_command_names_the_script_from_the_repository_root(tmp_path, monkeypatch):
    # tune.py started elsewhere (here a temporary folder): the report's command is still the one a user types at the
    # repository root, not a path relative to where tune.py ran
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("PYTHON", "/some/other/venv/bin/python")  # the runs' interpreter is not the reader's
    args = tune.Args(script="sppo_continuous_discrete", env_ids=["Hopper-v4"], study_dir=str(tmp_path / "s"),
                     fixed=["--alpha", "0.5"])  # fmt: skip
    best = types.SimpleNamespace(params={"beta": 1.5})  # what reproduce() reads of a trial
    command = tune.reproduce(args, [tune.Param("beta", "log", 0.1, 20)], best)
    assert command == "python sppo_continuous_discrete.py --env-id Hopper-v4 --seed 1 --beta 1.5 --alpha 0.5"


def row(trial, fresh_mean, p):
    return {"trial": trial, "fresh": (fresh_mean, 0, 0), "p_vs_next": p}


def test_the_verdict_says_when_the_winner_does_not_hold_up():
    assert "does not hold up" in tune.verdict([row(3, 1.0, (0.2, 0.0, 0.5)), row(5, 2.0, None)])
    assert "cannot be told from the runner-up" in tune.verdict([row(3, 2.0, (0.6, 0.4, 0.8)), row(5, 1.0, None)])
    assert "holds up" in tune.verdict([row(3, 2.0, (0.9, 0.7, 1.0)), row(5, 1.0, None)])
    assert "favour the runner-up" in tune.verdict([row(3, 2.0, (0.3, 0.1, 0.45)), row(5, 1.0, None)])


def test_slurm_submits_an_array_of_workers_on_a_journal(tmp_path, monkeypatch, capsys):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "sbatch").write_text(f'#!/bin/sh\ncp "$1" {tmp_path}/submitted\necho Submitted batch job 7\n')
    (bin_dir / "sbatch").chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}:{os.environ['PATH']}")
    argv = search(
        tmp_path, "--slurm", "--workers", "3", "--slurm-args", "partition=cpu", "--", "--total-timesteps", "96"
    )
    assert tune.main(argv) == 0
    script = (tmp_path / "submitted").read_text()
    assert "#SBATCH --array=0-2" in script and "#SBATCH --partition=cpu" in script and "scontrol requeue" in script
    worker = next(line for line in script.splitlines() if "--worker" in line)
    # the workers' options, then `--` and the runs' flags: --storage must not become a run flag
    assert worker.index(f"--storage journal:{tmp_path}/study/journal.log") < worker.index(" -- --total-timesteps 96")
    assert subprocess.run(["bash", "-n", str(tmp_path / "submitted")]).returncode == 0
    sqlite = search(tmp_path, "--slurm", "--storage", f"sqlite:///{tmp_path}/x.db")
    assert "SQLite is not safe on a shared filesystem" in refused(capsys, *sqlite)


def trials(study_dir):
    """(number, state, value of the one flag) per trial, read from the study's SQLite file ([] while Optuna is still
    creating its tables)."""
    try:
        with sqlite3.connect(os.path.join(study_dir, "study.db")) as db:
            rows = db.execute("select trial_id, number, state from trials").fetchall()
            params = dict(db.execute("select trial_id, param_value from trial_params").fetchall())
    except sqlite3.OperationalError:
        return []
    return [(number, state, params.get(tid)) for tid, number, state in rows]


def tuner(study_dir, *more, python=fork_server.PYTHON, **kw):
    """A tune.py process, whose runs go through the fork server (PYTHON=tests/fork_python, read as run.sh reads it;
    never a PYTHON of the caller's; `python` another such front). A run whose client is killed is killed by the
    server too."""
    argv = [sys.executable, os.path.join(ROOT, "benchmark", "tune.py"), "--script", "sa2c_continuous_discrete",
            "--env-ids", "InvertedPendulum-v4", "--space", "beta=log:0.1:10", "--study-dir", study_dir,
            "--recheck-top", "0", "--heartbeat", "1", *more, "--", *TINY]  # fmt: skip
    env = fork_server.environment(dict(os.environ, PYTHON=python))
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, **kw)


def second_trial_running(study):
    """A trial is complete (both its seeds' runs logged), and a third run's log has an update line: the second
    trial's first run is under way, and the trial stays running until its second seed's run ends too."""
    if not os.path.exists(os.path.join(study, "study.db")) or "COMPLETE" not in [t[1] for t in trials(study)]:
        return False
    logs = glob.glob(os.path.join(study, "logs", "*.log"))
    return len(logs) > 2 and "\nupdate " in open(max(logs, key=os.path.getmtime)).read()


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_search_killed_with_sigkill_resumes_with_no_trial_counted_twice(tmp_path):
    study = str(tmp_path / "study")
    p = tuner(study, "--n-trials", "2", "--seeds", "2", start_new_session=True)
    deadline = time.time() + 300
    while not second_trial_running(study):  # its first run has logged an update: kill the search mid-trial
        assert time.time() < deadline and p.poll() is None, trials(study) if os.path.exists(study) else "no study"
        time.sleep(0.05)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    killed = [t for t in trials(study) if t[1] == "RUNNING"]
    assert len(killed) == 1, trials(study)
    # the retry reuses the killed run's directory: the server killed that run milliseconds after its client, and a
    # new tuner takes seconds to import before its first run
    out = tuner(study, "--n-trials", "2", "--seeds", "2").communicate(timeout=400)[0]
    assert f"trial {killed[0][0]} lost its worker" in out, out
    final = trials(study)
    complete = [t for t in final if t[1] == "COMPLETE"]
    assert len(complete) == 2, final
    assert [t[1] for t in final].count("FAIL") == 1 and not [t for t in final if t[1] == "RUNNING"]
    assert len({t[2] for t in complete}) == 2  # two distinct values: the retried one counted once
    assert killed[0][2] in {t[2] for t in complete}  # the killed trial's values were retried


def workers(study_dir) -> set:
    """The `host:pid` of every worker that has claimed a trial of the study (set as it asks, under its claim lock)."""
    try:
        with sqlite3.connect(os.path.join(study_dir, "study.db")) as db:
            rows = db.execute("select value_json from trial_user_attributes where key = 'worker'").fetchall()
    except sqlite3.OperationalError:  # no tables yet, or a writer holds the file this moment
        return set()
    return {json.loads(v) for (v,) in rows}


def wait_for(what, state, procs, timeout=300):
    """Poll until `state()` holds; a tuner that exits first, or the timeout, fails the test with what it waited for."""
    deadline = time.time() + timeout
    while not state():
        assert time.time() < deadline and all(p.poll() is None for p in procs), f"never: {what}"
        time.sleep(0.05)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_two_tuners_share_one_study(tmp_path):
    # Every run waits at a gate until the second tuner has claimed a trial, so the first cannot finish the search
    # before the second joins. Started a fixed few seconds apart, a first tuner on a fresh 2-core machine took all 4
    # trials while the second was still importing (`assert 1 == 2`, 2 runs of 2).
    study, gate = str(tmp_path / "study"), tmp_path / "open"
    front = tmp_path / "gated_python"
    front.write_text(f'#!/usr/bin/env bash\nuntil [ -e {gate} ]; do sleep 0.05; done\nexec {fork_server.PYTHON} "$@"\n')
    front.chmod(0o755)
    first = tuner(study, "--n-trials", "4", "--seeds", "1", python=str(front))
    procs = [first]
    try:
        host = socket.gethostname()
        # the first holds trial 0, its run at the gate: the study exists, and the second joins it
        wait_for("the first tuner claims a trial", lambda: f"{host}:{first.pid}" in workers(study), procs)
        second = tuner(study, "--n-trials", "4", "--seeds", "1", python=str(front))
        procs.append(second)
        wait_for("the second tuner claims a trial", lambda: f"{host}:{second.pid}" in workers(study), procs)
        gate.touch()
        outs = [p.communicate(timeout=500)[0] for p in procs]
    finally:
        for p in procs:  # a failed wait: no tuner is left waiting at the gate
            if p.poll() is None:
                p.kill()
                p.wait()
    assert first.returncode == 0 and second.returncode == 0, outs
    final = trials(study)
    assert [t[1] for t in final].count("COMPLETE") == 4, final
    assert workers(study) == {f"{host}:{first.pid}", f"{host}:{second.pid}"}  # both took trials


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_trials_seeds_run_as_one_batch_and_score_as_seed_by_seed(tmp_path):
    """--seed-batch (the default for a script with --num-seeds): a trial's seeds, and a re-check's fresh seeds, run
    as one process each, and the study is the one seed-by-seed runs give, score for score."""
    values = {}
    for how in ("--seed-batch", "--no-seed-batch"):
        study = str(tmp_path / how)
        p = tuner(study, "--n-trials", "2", "--seeds", "2", "--pruner", "none", "--recheck-top", "1",
                  "--recheck-seeds", "2", how)  # fmt: skip
        out = p.communicate(timeout=500)[0]
        assert p.returncode == 0, out
        values[how] = [(t[1], t[2]) for t in trials(study)]
        logs = " ".join(open(f).read() for f in glob.glob(os.path.join(study, "logs", "*.log")))
        folders = [os.path.basename(d).rsplit("__", 1)[1] for d in glob.glob(os.path.join(study, "runs", "*"))]
        batches = sorted(f for f in folders if "-" in f)  # s1-2: a batch's own folder
        if how == "--seed-batch":
            assert logs.count("--num-seeds 2") == 3, logs  # 2 trials, 1 re-check: a process each
            assert batches == ["s1-2", "s1-2", "s1001-1002"], batches
        else:
            assert "--num-seeds" not in logs and not batches
        scores = sorted(glob.glob(os.path.join(study, "runs", "*__s*", "tune_score.json")))
        values[how + " scores"] = [(os.path.basename(os.path.dirname(f)), json.load(open(f))["score"]) for f in scores]
        assert len(scores) == 6  # each seed's own run folder, named alike both ways
    assert values["--seed-batch"] == values["--no-seed-batch"]
    assert values["--seed-batch scores"] == values["--no-seed-batch scores"]
