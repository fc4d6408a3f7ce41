"""sa2c_atari.py on a real ALE game: an end-to-end run (tags, checkpoint -> resume with no gap or duplicate,
even from mid-way through a logging window, determinism), the Adam option, the NaN guard, and bad inputs.
(The environment pipeline is the one of sppo_atari.py; tests/test_sppo_atari_run.py checks its semantics.)"""

import functools
import os
import shutil

import numpy as np
import pytest
import script_runs
import torch
from conftest import ROOT
from script_runs import events, only_run, refused, scalars

import sa2c_atari
from symrl_utils.run import load_checkpoint

pytestmark = pytest.mark.slow  # end-to-end: runs a script (seconds each); the quick loop is -m "not slow"

SCRIPT = os.path.join(ROOT, "sa2c_atari.py")
# 60 updates of 4 envs x 5 steps (300 steps per env: random Breakout games end, so episodic_return is logged),
# scalars every 10 updates
GEOMETRY = "--env-id Breakout --num-envs 4 --num-steps 5 --log-every 10 --checkpoint-every 10 --no-cuda".split()
TINY = [*GEOMETRY, "--total-timesteps", "1200"]
STEPS = [200, 400, 600, 800, 1000, 1200]
TAGS = {
    "charts/episodic_return",
    "charts/episodic_length",
    "charts/SPS",
    "charts/learning_rate",
    "charts/adv_sign_change_rate",
    "charts/bsc_flip_rate",
    "losses/policy_loss",
    "losses/reverse_loss",
    "losses/actor_loss",
    "losses/value_loss",
    "losses/entropy",
    "losses/explained_variance",
}


run = functools.partial(script_runs.run, SCRIPT)  # the script in a process of its own (tests/script_runs.py)


def test_end_to_end_tags_resume_mid_window_and_determinism(tmp_path):
    noisy = ["--bsc", "0.1", "--norm-adv", "--env-backend", "gymnasium"]  # its emulators' state is checkpointed: exact
    full = run(*TINY, "--run-dir", str(tmp_path / "full"), *noisy)
    assert full.stdout.count("update ") == 6 and "update 60/60" in full.stdout
    full_scalars, acc = scalars(only_run(tmp_path / "full")), events(only_run(tmp_path / "full"))
    assert TAGS <= set(full_scalars), TAGS - set(full_scalars)
    assert "clip_coef" not in " ".join(full_scalars) and "approx_kl" not in " ".join(full_scalars)
    assert "hyperparameters/text_summary" in acc.Tags()["tensors"]
    assert [s for s, _ in full_scalars["losses/value_loss"]] == STEPS
    assert 0.04 < np.mean([v for _, v in full_scalars["charts/bsc_flip_rate"]]) < 0.16
    assert all(v > 0 for _, v in full_scalars["charts/adv_sign_change_rate"])  # --norm-adv moves signs

    # the same run in two processes, stopped mid-way through a logging window (update 15 of 10-update windows)
    part = run(*TINY, "--run-dir", str(tmp_path / "part"), *noisy, "--stop-after-updates", "15")
    assert "update 10/60" in part.stdout and "update 20/60" not in part.stdout
    run_dir = only_run(tmp_path / "part")
    ckpt = load_checkpoint(os.path.join(run_dir, "checkpoint.pt"))
    assert ckpt["iteration"] == 15 and ckpt["global_step"] == 300 and ckpt["window"]["updates"] == 5
    assert set(ckpt["optimizer"]["state"][0]) == {"square_avg"}  # the TF-style RMSprop's state
    shutil.copy(os.path.join(run_dir, "checkpoint.pt"), os.path.join(run_dir, "at15.pt"))
    # the checkpoint's arguments are the defaults; only bookkeeping flags may change (this one would stay 15)
    resumed = run("--resume", run_dir, "--stop-after-updates", "100")
    assert "resuming" in resumed.stdout and "update 20/60" in resumed.stdout and "update 10/60" not in resumed.stdout
    assert "update 60/60" in resumed.stdout

    part_scalars = scalars(run_dir)
    for tag in (
        "losses/value_loss",
        "losses/policy_loss",
        "losses/reverse_loss",
        "charts/adv_sign_change_rate",
        "charts/bsc_flip_rate",
        "losses/entropy",
        "losses/explained_variance",
    ):
        assert [s for s, _ in part_scalars[tag]] == STEPS, tag  # no gap, no duplicate
        # the environments, noise, RNGs and the half-filled window continue exactly
        np.testing.assert_allclose([v for _, v in part_scalars[tag]], [v for _, v in full_scalars[tag]], rtol=1e-5)
    assert part_scalars["charts/episodic_return"] == full_scalars["charts/episodic_return"]

    # a crash after the checkpoint at update 15 left events after it; resuming from it again must not duplicate them
    run("--resume", os.path.join(run_dir, "at15.pt"), "--stop-after-updates", "100")
    again = scalars(run_dir)
    assert [s for s, _ in again["losses/value_loss"]] == STEPS
    np.testing.assert_allclose(
        [v for _, v in again["losses/value_loss"]], [v for _, v in full_scalars["losses/value_loss"]], rtol=1e-5
    )


def test_ale_vector_resume_restarts_the_games_and_keeps_counters_and_logs(tmp_path):
    run(*TINY, "--run-dir", str(tmp_path), "--stop-after-updates", "15")  # the default backend: ale-vector
    run_dir = only_run(tmp_path)
    ckpt = load_checkpoint(os.path.join(run_dir, "checkpoint.pt"))
    assert ckpt["args"]["env_backend"] == "ale-vector" and ckpt["envs"] is None and ckpt["window"]["updates"] == 5
    resumed = run("--resume", run_dir, "--stop-after-updates", "100")
    assert "resuming" in resumed.stdout and "update 60/60" in resumed.stdout
    after = scalars(run_dir)
    for tag in ("losses/value_loss", "losses/reverse_loss", "charts/SPS", "charts/bsc_flip_rate"):
        assert [s for s, _ in after[tag]] == STEPS, tag  # no gap, no duplicate
    returns = after["charts/episodic_return"]
    assert [s for s, _ in returns] == sorted(s for s, _ in returns) and returns[-1][0] > 300  # games after the resume


def test_same_seed_same_losses_plain_a2c_path_and_adam(tmp_path):
    args = [*GEOMETRY, "--total-timesteps", "400", "--alpha", "1", "--beta", "0"]
    run(*args, "--run-dir", str(tmp_path / "a"), plain=True)  # a fresh interpreter (its own hash seed)
    run(*args, "--run-dir", str(tmp_path / "b"))  # a child of the fork server
    a, b = scalars(only_run(tmp_path / "a")), scalars(only_run(tmp_path / "b"))
    for tag in ("losses/policy_loss", "losses/value_loss", "losses/entropy", "losses/reverse_loss"):
        assert a[tag] == b[tag]
    assert a["losses/actor_loss"] == a["losses/policy_loss"]  # plain A2C: -A log pi alone
    assert all(v == 0 for _, v in a["charts/adv_sign_change_rate"])  # raw advantages: no sign change

    run(*args, "--run-dir", str(tmp_path / "adam"), "--optimizer", "adam")
    adam = scalars(only_run(tmp_path / "adam"))
    assert adam["losses/value_loss"] != a["losses/value_loss"]  # another optimiser, other steps
    ckpt = load_checkpoint(os.path.join(only_run(tmp_path / "adam"), "checkpoint.pt"))
    assert "exp_avg" in ckpt["optimizer"]["state"][0]


@pytest.mark.parametrize("poison", ["loss", "gradient norm"])
def test_non_finite_loss_or_gradient_saves_a_checkpoint_and_stops(poison, tmp_path, monkeypatch, capsys):
    real_loss, calls = sa2c_atari.sa2c_loss, {"n": 0}

    def poisoned(*a, **kw):
        loss, stats = real_loss(*a, **kw)
        calls["n"] += 1
        if calls["n"] == 7:  # one loss per update: poison update 7
            # sqrt(0) is a finite 0 with an infinite derivative: a finite loss, a NaN gradient
            loss = loss * float("nan") if poison == "loss" else loss + torch.sqrt(loss * 0)
        return loss, stats

    monkeypatch.setattr(sa2c_atari, "sa2c_loss", poisoned)
    args, _ = sa2c_atari.parse_args(
        [*GEOMETRY, "--total-timesteps", "400", "--run-dir", str(tmp_path), "--checkpoint-every", "0"]
    )
    with pytest.raises(SystemExit) as exit_info:
        sa2c_atari.main(args)
    assert exit_info.value.code == 3
    err = capsys.readouterr().err
    assert f"non-finite {poison}" in err and "update 7" in err
    ckpt = load_checkpoint(os.path.join(only_run(tmp_path), "checkpoint.pt"))
    assert ckpt["iteration"] == 6 and ckpt["global_step"] == 120 and ckpt["window"]["updates"] == 6
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values())


@pytest.fixture(scope="module")
def foreign_checkpoints(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    torch.save({"script": "sppo_atari", "version": 1, "args": {}}, d / "other.pt")
    (d / "garbage.pt").write_text("not a checkpoint")
    run(*GEOMETRY, "--total-timesteps", "200", "--run-dir", str(d / "runs"))
    return d


BAD = [
    (["--env-id", "Alient"], "--env-id", "unknown Atari game"),
    (["--num-envs", "abc"], "--num-envs", "invalid literal"),
    (["--bogus", "1"], "--bogus", "Unrecognized options"),
    (["--optimizer", "sgd"], "--optimizer", "sgd"),
    (["--num-minibatches", "4"], "--num-minibatches", "Unrecognized options"),  # a PPO flag: not an A2C one
    (["--gamma", "2"], "--gamma", "in (0, 1]"),
    (["--learning-rate", "0"], "--learning-rate", "in (0, 1]"),
    (["--rmsprop-decay", "1"], "--rmsprop-decay", "in [0, 1)"),
    (["--optimizer-eps", "0"], "--optimizer-eps", "> 0"),
    (["--log-every", "0"], "--log-every", ">= 1"),
    (["--num-steps", "0"], "--num-steps", ">= 1"),
    (["--alpha", "0"], "--alpha", "> 0"),
    (["--beta", "-0.5"], "--beta", ">= 0"),
    (["--z", "0"], "--z", "< 0"),
    (["--bsc", "1.5"], "--bsc", "[0, 1]"),
    (["--total-timesteps", "50"], "--total-timesteps", "less than one batch (80 steps)"),
    (["--resume", "/nonexistent/checkpoint.pt"], "--resume", "no checkpoint"),
    (["--resume", "{d}/garbage.pt"], "--resume", "cannot read"),
    (["--resume", "{d}/other.pt"], "--resume", "sppo_atari checkpoint"),
    (["--resume", "{run}", "--beta", "1"], "--beta", "checkpoint was trained with 5.0"),
    (["--resume", "{run}", "--optimizer", "adam"], "--optimizer", "checkpoint was trained with 'rmsprop'"),
]


@pytest.mark.parametrize("argv,flag,message", BAD, ids=[" ".join(b[0]) for b in BAD])
def test_bad_input_one_line_error_exit_2(argv, flag, message, foreign_checkpoints, capfd):
    # in-process; test_bad_input_from_the_command_line below runs one as a process
    d = foreign_checkpoints
    line, out = refused(sa2c_atari.parse_args, [a.format(d=d, run=only_run(d / "runs")) for a in argv], capfd)
    assert line.startswith("sa2c_atari.py: error: " + flag) and message in line, line
    assert "A.L.E" not in out + line  # refused before any environment was made (its banner would be a second line)


def test_bad_input_from_the_command_line():
    p = run("--gamma", "2", check=False)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.strip() == "sa2c_atari.py: error: --gamma: must be in (0, 1] (got 2.0)"


def test_sigterm_saves_a_checkpoint_and_the_run_resumes_without_duplicates(tmp_path):
    # a cluster's time limit arrives mid-run, at the second progress line (update 20/60)
    proc, err = script_runs.interrupted(SCRIPT, *TINY, "--run-dir", str(tmp_path), "--checkpoint-every", "0")
    assert proc.returncode == 130, err
    assert "interrupted; saved the state after update" in err
    run_dir = only_run(tmp_path)
    done = load_checkpoint(os.path.join(run_dir, "checkpoint.pt"))["iteration"]
    assert 1 <= done < 60  # the last update whose state was complete
    run("--resume", run_dir)
    assert [s for s, _ in scalars(run_dir)["losses/value_loss"]] == STEPS


def test_eval_only_plays_full_games_and_never_trains(foreign_checkpoints):
    run_dir = only_run(foreign_checkpoints / "runs")
    ckpt = os.path.join(run_dir, "checkpoint.pt")
    before = open(ckpt, "rb").read()
    p = run("--resume", run_dir, "--eval-only", "--eval-episodes", "2", "--eval-sample")
    assert "(step 200, sampled actions)" in p.stdout and "over 2 full games" in p.stdout and "update " not in p.stdout
    assert open(ckpt, "rb").read() == before
    assert [s for s, _ in scalars(os.path.join(run_dir, "eval"))["eval/episodic_return"]] == [200]
