"""sppo_atari.py on a real ALE game: env-id resolution, episodic-life/score semantics, an end-to-end run
(tags, checkpoint -> resume with no gap or duplicate, determinism), the NaN guard, and bad inputs."""

import functools
import os
import shutil

import numpy as np
import pytest
import script_runs
import torch
from conftest import ROOT
from script_runs import events, only_run, refused, scalars

import sppo_atari
from symrl_utils.run import load_checkpoint, to_data

pytestmark = pytest.mark.slow  # end-to-end: runs a script (seconds each); the quick loop is -m "not slow"

SCRIPT = os.path.join(ROOT, "sppo_atari.py")
# 4 updates of 4 envs x 64 steps: long enough for random Breakout games to end (episodic_return is logged)
GEOMETRY = (
    "--env-id Breakout --num-envs 4 --num-steps 64 --num-minibatches 2 --update-epochs 2 --checkpoint-every 1 --no-cuda"
).split()
TINY = [*GEOMETRY, "--total-timesteps", "1024"]
TAGS = {
    "charts/episodic_return",
    "charts/episodic_length",
    "charts/SPS",
    "charts/learning_rate",
    "charts/clip_coef",
    "charts/adv_sign_change_rate",
    "charts/bsc_flip_rate",
    "losses/policy_loss",
    "losses/reverse_loss",
    "losses/actor_loss",
    "losses/value_loss",
    "losses/entropy",
    "losses/approx_kl",
    "losses/old_approx_kl",
    "losses/clipfrac",
    "losses/explained_variance",
}


run = functools.partial(script_runs.run, SCRIPT)  # the script in a process of its own (tests/script_runs.py)


def test_env_id_resolution():
    r = sppo_atari.resolve_env_id
    assert r("Alien") == "AlienNoFrameskip-v4"
    assert r("alien") == "AlienNoFrameskip-v4"
    assert r("MsPacman") == r("ms_pacman") == "MsPacmanNoFrameskip-v4"
    assert r("ALE/Alien-v5") == "ALE/Alien-v5"
    assert r("AlienNoFrameskip-v4") == "AlienNoFrameskip-v4"
    with pytest.raises(ValueError, match="did you mean Alien"):
        r("Alient")
    with pytest.raises(ValueError, match="unknown Atari game"):
        r("CartPole-v1")


def test_episodic_life_and_raw_score_on_breakout():
    env = sppo_atari.make_env("BreakoutNoFrameskip-v4")()
    ale = env.unwrapped.ale
    obs, _ = env.reset(seed=3)
    assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
    assert env.observation_space.contains(obs)
    rng = np.random.default_rng(0)
    raw_sum, life_ends, frames_at_life_end = 0.0, 0, []
    for _ in range(20_000):
        obs, reward, terminated, truncated, info = env.step(int(rng.integers(4)))
        raw_sum += reward
        if terminated or truncated:
            if "episode" in info:
                break
            # a lost life: a training-episode end, but the game goes on (lives down, frame counter not reset)
            life_ends += 1
            frames_at_life_end.append(ale.getEpisodeFrameNumber())
            env.reset()
            assert ale.getEpisodeFrameNumber() > frames_at_life_end[-1] and not ale.game_over()
    else:
        pytest.fail("no game over in 20k steps")
    assert ale.game_over() and ale.lives() == 0
    assert life_ends == 4  # Breakout: 5 lives, 4 life-loss ends, then the game over
    assert info["episode"]["r"] == raw_sum > 0  # the full-game score: raw, unclipped (bricks are worth 1/4/7)
    assert info["episode"]["l"] >= 4 * len(frames_at_life_end)
    env.reset()  # only now does the game restart
    assert ale.lives() == 5 and ale.getEpisodeFrameNumber() < 200
    env.close()


def test_end_to_end_tags_resume_and_determinism(tmp_path):
    # the Python-wrapper backend: its emulators' state is checkpointed, so a resume is exact
    noisy = ["--beta", "10", "--bsc", "0.1", "--env-backend", "gymnasium"]
    full = run(*TINY, "--run-dir", str(tmp_path / "full"), *noisy)
    assert full.stdout.count("update ") == 4 and "update 4/4" in full.stdout
    full_scalars, acc = scalars(only_run(tmp_path / "full")), events(only_run(tmp_path / "full"))
    assert TAGS <= set(full_scalars), TAGS - set(full_scalars)
    assert "hyperparameters/text_summary" in acc.Tags()["tensors"]
    steps = [s for s, _ in full_scalars["losses/value_loss"]]
    assert steps == [256, 512, 768, 1024]
    flip_rates = [v for _, v in full_scalars["charts/bsc_flip_rate"]]
    assert 0.04 < np.mean(flip_rates) < 0.16

    # the same run in two processes: stop after 2 updates with a checkpoint, then resume
    part = run(*TINY, "--run-dir", str(tmp_path / "part"), *noisy, "--stop-after-updates", "2")
    assert "update 2/4" in part.stdout and "update 3/4" not in part.stdout
    run_dir = only_run(tmp_path / "part")
    ckpt = load_checkpoint(os.path.join(run_dir, "checkpoint.pt"))
    assert ckpt["iteration"] == 2 and ckpt["global_step"] == 512
    shutil.copy(os.path.join(run_dir, "checkpoint.pt"), os.path.join(run_dir, "at2.pt"))
    resumed = run("--resume", run_dir)  # no other flags: the checkpoint's arguments are the defaults
    assert "resuming" in resumed.stdout and "update 3/4" in resumed.stdout and "update 2/4" not in resumed.stdout

    part_scalars = scalars(run_dir)
    for tag in (
        "losses/value_loss",
        "losses/policy_loss",
        "losses/reverse_loss",
        "charts/adv_sign_change_rate",
        "charts/bsc_flip_rate",
        "losses/entropy",
    ):
        got_steps = [s for s, _ in part_scalars[tag]]
        assert got_steps == steps, (tag, got_steps)  # no gap, no duplicate
        # the environments, noise and RNGs continue exactly: the resumed run is the uninterrupted one
        np.testing.assert_allclose([v for _, v in part_scalars[tag]], [v for _, v in full_scalars[tag]], rtol=1e-5)
    assert part_scalars["charts/episodic_return"] == full_scalars["charts/episodic_return"]

    # a crash after the checkpoint at update 2 left events for updates 3-4; resuming from it again must
    # not duplicate them (purge_step) and must reproduce them
    # (a checkpoint from before the backends existed has no env_backend: it is the Python wrappers')
    old = load_checkpoint(os.path.join(run_dir, "at2.pt"))
    for key in ("env_backend", "env_threads", "bf16"):
        del old["args"][key]
    torch.save(to_data(old), os.path.join(run_dir, "at2.pt"))  # as plain data, as the scripts write it
    run("--resume", os.path.join(run_dir, "at2.pt"))
    again = scalars(run_dir)
    assert [s for s, _ in again["losses/value_loss"]] == steps
    np.testing.assert_allclose(
        [v for _, v in again["losses/value_loss"]], [v for _, v in full_scalars["losses/value_loss"]], rtol=1e-5
    )


def test_ale_vector_resume_restarts_the_games_and_keeps_counters_and_logs(tmp_path):
    # 6 updates, stopped after 2: the games restarted by the resume last long enough to end (a random game ~175 steps)
    six = [*GEOMETRY, "--total-timesteps", "1536", "--run-dir", str(tmp_path)]
    run(*six, "--stop-after-updates", "2")  # the default backend: ale-vector
    run_dir = only_run(tmp_path)
    ckpt = load_checkpoint(os.path.join(run_dir, "checkpoint.pt"))
    assert ckpt["args"]["env_backend"] == "ale-vector" and ckpt["envs"] is None and ckpt["iteration"] == 2
    before = scalars(run_dir)
    resumed = run(
        "--resume", run_dir, "--env-threads", "1", "--stop-after-updates", "100"
    )  # bookkeeping flags: may change
    assert "resuming" in resumed.stdout and "update 3/6" in resumed.stdout and "update 6/6" in resumed.stdout
    after = scalars(run_dir)
    for tag in ("losses/value_loss", "losses/reverse_loss", "charts/SPS", "charts/adv_sign_change_rate"):
        assert [s for s, _ in after[tag]] == [256 * i for i in range(1, 7)], tag  # no gap, no duplicate
        assert after[tag][:2] == before[tag][:2]  # the first process's logs kept
    returns = after["charts/episodic_return"]
    assert [s for s, _ in returns] == sorted(s for s, _ in returns) and returns[-1][0] > 512  # games after the resume
    assert load_checkpoint(os.path.join(run_dir, "checkpoint.pt"))["global_step"] == 1536


def test_bf16_is_an_opt_in_that_trains(tmp_path):
    p = run(*GEOMETRY, "--total-timesteps", "256", "--bf16", "--run-dir", str(tmp_path))
    losses = scalars(only_run(tmp_path))
    assert all(np.isfinite(v) for tag in ("losses/value_loss", "losses/policy_loss") for _, v in losses[tag]), p.stdout


def test_same_seed_same_first_update_and_plain_ppo_path(tmp_path):
    args = [*GEOMETRY, "--total-timesteps", "256", "--alpha", "1", "--beta", "0"]
    run(*args, "--run-dir", str(tmp_path / "a"), plain=True)  # a fresh interpreter (its own hash seed)
    run(*args, "--run-dir", str(tmp_path / "b"))  # a child of the fork server
    a, b = scalars(only_run(tmp_path / "a")), scalars(only_run(tmp_path / "b"))
    for tag in ("losses/policy_loss", "losses/value_loss", "losses/entropy", "losses/approx_kl"):
        assert a[tag] == b[tag]
    # plain PPO: the actor loss is the clipped surrogate alone
    assert a["losses/actor_loss"] == a["losses/policy_loss"]


@pytest.mark.parametrize("poison", ["loss", "gradient norm"])
def test_non_finite_loss_or_gradient_saves_a_checkpoint_and_stops(poison, tmp_path, monkeypatch, capsys):
    real_loss, calls = sppo_atari.sppo_loss, {"n": 0}

    def poisoned(*a, **kw):
        loss, stats = real_loss(*a, **kw)
        calls["n"] += 1
        if calls["n"] > 4:  # update 1 has 2 epochs x 2 minibatches; poison update 2
            # sqrt(0) is a finite 0 with an infinite derivative: a finite loss, a NaN gradient
            loss = loss * float("nan") if poison == "loss" else loss + torch.sqrt(loss * 0)
        return loss, stats

    monkeypatch.setattr(sppo_atari, "sppo_loss", poisoned)
    args, _ = sppo_atari.parse_args(
        [*GEOMETRY, "--total-timesteps", "1024", "--run-dir", str(tmp_path), "--checkpoint-every", "0"]
    )
    with pytest.raises(SystemExit) as exit_info:
        sppo_atari.main(args)
    assert exit_info.value.code == 3
    err = capsys.readouterr().err
    assert f"non-finite {poison}" in err and "update 2" in err
    ckpt = load_checkpoint(os.path.join(only_run(tmp_path), "checkpoint.pt"))
    assert ckpt["iteration"] == 1 and ckpt["global_step"] == 256
    assert all(torch.isfinite(v).all() for v in ckpt["model"].values())


@pytest.fixture(scope="module")
def foreign_checkpoints(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    torch.save({"script": "sa2c_atari", "version": 1, "args": {}}, d / "other.pt")
    (d / "garbage.pt").write_text("not a checkpoint")
    run(*GEOMETRY, "--total-timesteps", "256", "--run-dir", str(d / "runs"))
    return d


BAD = [
    (["--env-id", "Alient"], "--env-id", "unknown Atari game"),
    (["--num-envs", "abc"], "--num-envs", "invalid literal"),
    (["--bogus", "1"], "--bogus", "Unrecognized options"),
    (["--gamma", "2"], "--gamma", "in (0, 1]"),
    (["--learning-rate", "-1"], "--learning-rate", "in (0, 1]"),
    (["--alpha", "0"], "--alpha", "> 0"),
    (["--alpha", "-1"], "--alpha", "> 0"),
    (["--beta", "-0.5"], "--beta", ">= 0"),
    (["--z", "0"], "--z", "< 0"),
    (["--z", "1"], "--z", "< 0"),
    (["--bsc", "1.5"], "--bsc", "[0, 1]"),
    (["--bsc", "-0.1"], "--bsc", "[0, 1]"),
    (["--num-envs", "3", "--num-steps", "5", "--num-minibatches", "4"], "--num-minibatches", "does not divide"),
    (["--resume", "/nonexistent/checkpoint.pt"], "--resume", "no checkpoint"),
    (["--resume", "{d}/garbage.pt"], "--resume", "cannot read"),
    (["--resume", "{d}/other.pt"], "--resume", "sa2c_atari checkpoint"),
    (["--resume", "{run}", "--beta", "5"], "--beta", "checkpoint was trained with 1.0"),
    (["--resume", "{run}", "--env-id", "Pong"], "--env-id", "checkpoint was trained with"),
    (["--resume", "{run}", "--env-backend", "gymnasium"], "--env-backend", "checkpoint was trained with 'ale-vector'"),
    (["--env-backend", "envpool"], "--env-backend", "envpool"),
    (["--env-threads", "-1"], "--env-threads", ">= 0"),
    (["--eval-only"], "--eval-only", "needs --resume"),
    (["--resume", "{run}", "--eval-only", "--eval-episodes", "0"], "--eval-episodes", ">= 1"),
]


@pytest.mark.parametrize("argv,flag,message", BAD, ids=[" ".join(b[0]) for b in BAD])
def test_bad_input_one_line_error_exit_2(argv, flag, message, foreign_checkpoints, capfd):
    # in-process; test_bad_input_from_the_command_line below runs one as a process
    d = foreign_checkpoints
    line, out = refused(sppo_atari.parse_args, [a.format(d=d, run=only_run(d / "runs")) for a in argv], capfd)
    assert line.startswith("sppo_atari.py: error: " + flag) and message in line, line
    assert "A.L.E" not in out + line  # refused before any environment was made (its banner would be a second line)


def test_bad_input_from_the_command_line():
    p = run("--gamma", "2", check=False)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.strip() == "sppo_atari.py: error: --gamma: must be in (0, 1] (got 2.0)"


def test_sigterm_saves_a_checkpoint_and_the_run_resumes_without_duplicates(tmp_path):
    # a cluster's time limit arrives mid-run, at the second progress line (update 2/4)
    proc, err = script_runs.interrupted(SCRIPT, *TINY, "--run-dir", str(tmp_path), "--checkpoint-every", "0")
    assert proc.returncode == 130, err
    assert "interrupted; saved the state after update" in err
    run_dir = only_run(tmp_path)
    done = load_checkpoint(os.path.join(run_dir, "checkpoint.pt"))["iteration"]
    assert 1 <= done < 4
    run("--resume", run_dir)
    steps = [s for s, _ in scalars(run_dir)["losses/value_loss"]]
    assert steps == [256, 512, 768, 1024]


def test_eval_only_plays_full_games_logs_them_and_never_trains(foreign_checkpoints):
    run_dir = only_run(foreign_checkpoints / "runs")
    ckpt = os.path.join(run_dir, "checkpoint.pt")
    before = open(ckpt, "rb").read(), sorted(os.listdir(run_dir))
    argv = ["--resume", run_dir, "--eval-only", "--eval-episodes", "3", "--eval-sample"]
    first, second = run(*argv), run(*argv)
    line = [x for x in first.stdout.splitlines() if x.startswith("eval of ")]
    assert line and "(step 256, sampled actions)" in line[0] and "over 3 full games" in line[0], first.stdout
    assert line[0] in second.stdout  # seeded: the same games again
    assert (open(ckpt, "rb").read(), sorted(os.listdir(run_dir))) == (before[0], sorted(before[1] + ["eval"]))
    evals = scalars(os.path.join(run_dir, "eval"))["eval/episodic_return"]
    assert [s for s, _ in evals] == [256, 256] and evals[0][1] == evals[1][1]
    assert "update " not in first.stdout  # no training


def test_eval_only_on_the_gymnasium_backend_plays_through_lost_lives(tmp_path):
    # the Python wrappers end a training episode at each lost life with no `episode` entry: evaluate plays on
    run(*GEOMETRY, "--env-backend", "gymnasium", "--total-timesteps", "256", "--run-dir", str(tmp_path))
    p = run("--resume", only_run(tmp_path), "--eval-only", "--eval-episodes", "2")
    assert "(step 256, most probable actions)" in p.stdout and "over 2 full games" in p.stdout, p.stdout


def test_save_model_then_evaluate_it_with_a_video(tmp_path):
    run(*GEOMETRY, "--total-timesteps", "256", "--run-dir", str(tmp_path), "--run-name", "r", "--save-model")
    model = str(tmp_path / "r" / "model.pt")
    saved = torch.load(model)  # portable: torch's default reader (weights_only=True) takes it
    assert saved["kind"] == "model" and "optimizer" not in saved and saved["global_step"] == 256
    p = run("--resume", model, "--eval-only", "--eval-episodes", "2", "--eval-sample", "--capture-video")
    assert "eval of " in p.stdout and "(step 256, sampled actions)" in p.stdout and "over 2 full games" in p.stdout
    import cv2

    ok, frame = cv2.VideoCapture(str(tmp_path / "r" / "eval" / "videos" / "step-256" / "episode-0.mp4")).read()
    assert ok and frame.shape == (84, 84, 3)
    refused = run("--resume", model, check=False)
    assert refused.returncode == 2 and "is a saved model (weights only)" in refused.stderr
