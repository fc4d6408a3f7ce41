"""sppo_continuous_discrete.py and sa2c_continuous_discrete.py on real MuJoCo and Box2D envs: end-to-end runs in
both action modes, where the reward noise goes, checkpoint -> resume -> evaluation, determinism, the NaN guard,
SIGTERM, and every bad input's one-line error."""

import os

import numpy as np
import pytest
import script_runs
import torch
from conftest import ROOT
from script_runs import only_run, refused, scalars

import sa2c_continuous_discrete as sa2c
import sppo_continuous_discrete as sppo
from symrl_utils.run import from_data, load_checkpoint

pytestmark = pytest.mark.slow  # end-to-end: runs a script (seconds each); the quick loop is -m "not slow"

MODULES = {"sppo_continuous_discrete": sppo, "sa2c_continuous_discrete": sa2c}
# small geometries: SPPO 1 env x 128 steps, 2 minibatches, 2 epochs; SA2C 2 envs x 8 steps, scalars every 4 updates
GEOMETRY = {
    "sppo_continuous_discrete": ["--num-steps", "128", "--num-minibatches", "2", "--update-epochs", "2"],
    "sa2c_continuous_discrete": ["--num-envs", "2", "--num-steps", "8", "--log-every", "4"],
}
COMMON_TAGS = {
    "charts/episodic_return",
    "charts/episodic_length",
    "charts/SPS",
    "charts/learning_rate",
    "charts/adv_sign_change_rate",
    "losses/policy_loss",
    "losses/actor_loss",
    "losses/value_loss",
    "losses/entropy",
    "losses/explained_variance",
    "eval/episodic_return",
    "eval/episodic_return_std",
}


def run(script, *argv, check=True, plain=False):
    """The script in a process of its own (tests/script_runs.py)."""
    return script_runs.run(os.path.join(ROOT, f"{script}.py"), *argv, check=check, plain=plain)


CASES = [
    (s, e, a)
    for s in MODULES
    for e in ("InvertedDoublePendulum", "LunarLanderContinuous")
    for a in ("discrete", "gaussian")
]


@pytest.mark.parametrize("script,env_id,actions", CASES, ids=["-".join(c) for c in CASES])
def test_end_to_end_both_scripts_mujoco_and_box2d_both_action_modes(script, env_id, actions, tmp_path):
    steps = "512"  # random LunarLander games end within 256 steps per env
    beta = ["--beta", "0"] if actions == "gaussian" else []
    p = run(
        script,
        "--env-id",
        env_id,
        "--actions",
        actions,
        *beta,
        *GEOMETRY[script],
        "--total-timesteps",
        steps,
        "--eval-episodes",
        "2",
        "--run-dir",
        str(tmp_path),
        "--save-model",
        "--reward-noise-std",
        "0.05",
    )
    assert "eval at step" in p.stdout
    logged = scalars(only_run(tmp_path))
    expected = COMMON_TAGS | ({"losses/reverse_loss"} if actions == "discrete" else {"charts/action_std"})
    assert expected <= set(logged), expected - set(logged)
    assert ("losses/reverse_loss" in logged) == (actions == "discrete")  # a Gaussian has no probabilities
    if script.startswith("sppo"):
        assert {"losses/approx_kl", "losses/clipfrac"} <= set(logged)
    (final_eval,) = logged["eval/episodic_return"]  # eval_every 25k: only the final one
    assert final_eval[0] == int(steps)

    # the saved model (weights + normalisation statistics) evaluates exactly as the run's final evaluation did
    module = MODULES[script]
    model_path = os.path.join(only_run(tmp_path), "model.pt")
    # portable: torch's default reader (weights_only=True) takes it; the normaliser's numpy arrays come back by from_data
    saved = from_data(torch.load(model_path))
    assert saved["kind"] == "model" and "optimizer" not in saved
    args, _ = module.parse_args(["--env-id", env_id, "--actions", actions, *beta])
    envs = module.make_env(args.env_id)()
    agent = module.Agent(
        envs.observation_space.shape[0], envs.action_space.shape[0], 11 if actions == "discrete" else None
    )
    agent.load_state_dict(saved["model"])
    normalizer = module.Normalizer(1, envs.observation_space.shape[0], 1, args)
    normalizer.load_state_dict(saved["normalizer"])
    policy = module.Policy(agent, normalizer, envs.action_space, agent.bins, "cpu")
    (returns,) = module.evaluate(policy, args.env_id, 2, [1_000_000 + 1000 * saved["args"]["seed"]])
    assert np.mean(returns) == pytest.approx(final_eval[1], rel=1e-6)
    # and so does --eval-only on the model file (which cannot be resumed: it has no optimizer)
    p = run(script, "--resume", model_path, "--eval-only", "--eval-episodes", "2")
    assert f"(step {int(steps)}, deterministic actions): mean return {final_eval[1]:.1f}" in p.stdout, p.stdout
    refused = run(script, "--resume", model_path, check=False)
    assert refused.returncode == 2 and "is a saved model (weights only)" in refused.stderr


@pytest.mark.parametrize("script", MODULES)
def test_reward_noise_after_normalisation_statistics_and_logged_returns_clean(script, tmp_path, monkeypatch):
    """Same seed, sigma = 0 vs sigma = 0.3: the first rollout is the same trajectory (noise does not touch the
    actions), so the buffers differ by exactly the noise, and everything computed from clean rewards agrees."""
    module = MODULES[script]
    seen = []
    real_gae = module.gae
    monkeypatch.setattr(module, "gae", lambda rewards, *a: (seen.append(rewards.clone()), real_gae(rewards, *a))[1])
    geometry = (
        ["--num-envs", "1", "--num-steps", "400", "--num-minibatches", "1"]
        if script.startswith("sppo")
        else ["--num-envs", "1", "--num-steps", "400"]
    )
    out = {}
    for sigma in ("0", "0.3"):
        seen.clear()
        args, _ = module.parse_args(
            [
                "--env-id",
                "InvertedDoublePendulum",
                *geometry,
                "--total-timesteps",
                "400",
                "--eval-episodes",
                "1",
                "--reward-noise-std",
                sigma,
                "--run-dir",
                str(tmp_path / sigma),
            ]
        )
        run_dir = module.main(args)
        ckpt = load_checkpoint(os.path.join(run_dir, "checkpoint.pt"))
        out[sigma] = (seen[0].squeeze(1).numpy().astype(np.float64), ckpt["normalizer"], scalars(run_dir))
    clean, noisy = out["0"][0], out["0.3"][0]
    noise = noisy - clean
    assert abs(noise.mean()) < 0.06 and 0.26 < noise.std() < 0.34  # N(0, 0.3^2) on the buffer's reward
    # the clean buffer holds *normalised* rewards (clipped to 10): IDP pays ~9 per step raw, far above these
    assert np.abs(clean).max() <= 10.0 and np.median(clean) < 2.0
    # statistics from clean rewards and observations only: identical with and without noise
    for part in ("obs_rms", "ret_rms"):
        for k, v in out["0"][1][part].items():
            np.testing.assert_array_equal(v, out["0.3"][1][part][k])
    # logged episodic returns are the raw, noise-free ones: identical, and ~9 per step
    returns0, returns1 = out["0"][2]["charts/episodic_return"], out["0.3"][2]["charts/episodic_return"]
    lengths = [v for _, v in out["0"][2]["charts/episodic_length"]]
    assert returns0 == returns1 and len(returns0) >= 3
    assert all(8.0 * n < r <= 9.4 * n for (_, r), n in zip(returns0, lengths))


@pytest.mark.parametrize("script", MODULES)
def test_checkpoint_resume_and_evaluation_give_the_same_score(script, tmp_path):
    module = MODULES[script]
    geometry = (
        ["--num-steps", "256", "--num-minibatches", "4", "--update-epochs", "2"]
        if script.startswith("sppo")
        else ["--num-envs", "2", "--num-steps", "16", "--log-every", "4"]
    )
    flags = [
        "--env-id",
        "InvertedDoublePendulum",
        *geometry,
        "--total-timesteps",
        "1024",
        "--eval-every",
        "512",
        "--eval-episodes",
        "3",
        "--run-dir",
        str(tmp_path),
    ]
    p = run(script, *flags, "--stop-after-updates", str(512 // (256 if script.startswith("sppo") else 32)))
    assert "stopped after" in p.stdout
    run_dir = only_run(tmp_path)
    (at_stop,) = scalars(run_dir)["eval/episodic_return"]
    assert at_stop[0] == 512

    # the checkpoint's policy, evaluated by a new process, scores exactly what the run logged before the stop
    args, checkpoint = module.parse_args(["--resume", run_dir, "--eval-only"])
    returns = module.main(args, checkpoint)
    assert np.mean(returns) == pytest.approx(at_stop[1], rel=1e-6)
    p = run(script, "--resume", run_dir, "--eval-only")
    assert f"mean return {at_stop[1]:.1f}" in p.stdout

    # and training resumes: no gap, no duplicate, the final evaluation at the end
    p = run(script, "--resume", run_dir, "--stop-after-updates", "1000")
    assert "resuming" in p.stdout
    logged = scalars(run_dir)
    assert [s for s, _ in logged["eval/episodic_return"]] == [512, 1024]
    steps = [s for s, _ in logged["losses/value_loss"]]
    assert steps == sorted(set(steps)) and steps[-1] == 1024


@pytest.mark.parametrize("script", MODULES)
def test_same_seed_same_losses(script, tmp_path):
    flags = ["--env-id", "Hopper", *GEOMETRY[script], "--total-timesteps", "256", "--eval-episodes", "1"]
    run(script, *flags, "--run-dir", str(tmp_path / "a"), plain=True)  # a fresh interpreter (its own hash seed)
    run(script, *flags, "--run-dir", str(tmp_path / "b"))  # a child of the fork server
    a, b = scalars(only_run(tmp_path / "a")), scalars(only_run(tmp_path / "b"))
    for tag in (
        "losses/policy_loss",
        "losses/reverse_loss",
        "losses/value_loss",
        "losses/entropy",
        "eval/episodic_return",
    ):
        assert a[tag] == b[tag], tag


# Each arm's first updates, as the code before the speed-ups (commit 985792d) logged them on an x86-64 (AVX-512) CPU with
# one torch thread: the optimisations changed no bit of what the scripts learn there. Another thread count or CPU
# may round differently in the last bits (about 1e-5 of the reverse loss over an update for 2 threads vs 1). The first
# update's values come before any step and hold to 1e-5; the second's follow one update, which carries last-bit
# differences forward: on an AMD EPYC, dsppo's second reverse loss moves by 3e-5 relative, its policy loss (a
# near-cancellation of terms of order 1e-2) by 6e-8 absolute. A change to the algorithm moves them by far more.
FIRST_UPDATES = {
    "dsppo": {
        "policy_loss": [-0.00642954092, -0.00236782199],
        "reverse_loss": [1.0529716, -2.2955296],
        "value_loss": [3.27304506, 0.830397189],
        "entropy": [7.19355106, 7.19322205],
        "actor_loss": [21.0562172, -45.9117775],
        "approx_kl": [0.000179572031, 5.32909762e-05],
        "explained_variance": [-0.0758271217, 0.0994423628],
    },
    "gaussian_ppo": {
        "policy_loss": [-0.00140671129, -0.00154020672],
        "value_loss": [4.38724518, 0.310539931],
        "entropy": [4.25602913, 4.25455666],
        "actor_loss": [-0.00140671129, -0.00154020672],
        "approx_kl": [0.000146828825, 8.61109002e-05],
        "explained_variance": [-0.113181949, -2.93665791],
    },
    "dsa2c": {
        "policy_loss": [30.953764, 8.06482029, 6.18410969],
        "reverse_loss": [4.2993927, 1.12027562, 0.85874784],
        "value_loss": [43.4417496, 2.60413623, 0.923412383],
        "entropy": [7.19365501, 7.19364452, 7.19365454],
        "actor_loss": [16.3367615, 4.25646544, 3.26380444],
        "explained_variance": [-0.0742017552, -0.22985746, 0.217923105],
    },
    "gaussian_a2c": {
        "policy_loss": [18.7207527, 2.58375549, 6.02568436],
        "value_loss": [46.2622261, 0.63767302, 2.28942323],
        "entropy": [4.25681543, 4.25676775, 4.25692558],
        "actor_loss": [18.7207527, 2.58375549, 6.02568436],
        "explained_variance": [-0.0851826519, -0.991023302, 0.192783341],
    },
}
ARMS = {
    "dsppo": ("sppo_continuous_discrete", []),
    "dsa2c": ("sa2c_continuous_discrete", []),
    "gaussian_ppo": ("sppo_continuous_discrete", ["--actions", "gaussian", "--alpha", "1", "--beta", "0"]),
    "gaussian_a2c": ("sa2c_continuous_discrete", ["--actions", "gaussian", "--alpha", "1", "--beta", "0"]),
}


@pytest.mark.parametrize("arm", FIRST_UPDATES)
def test_first_updates_match_the_values_recorded_before_the_speedups(arm, tmp_path):
    script, flags = ARMS[arm]
    geometry = (
        ["--num-steps", "256", "--num-minibatches", "4", "--update-epochs", "2", "--total-timesteps", "512"]
        if script.startswith("sppo")
        else ["--num-envs", "2", "--num-steps", "8", "--log-every", "1", "--total-timesteps", "48"]
    )
    args, _ = MODULES[script].parse_args(
        ["--env-id", "Hopper", *geometry, *flags, "--eval-episodes", "1", "--run-dir", str(tmp_path)]
    )
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        logged = scalars(MODULES[script].main(args))
    finally:
        torch.set_num_threads(threads)
    for name, expected in FIRST_UPDATES[arm].items():
        got = [v for _, v in logged[f"losses/{name}"]]
        assert got[0] == pytest.approx(expected[0], rel=1e-5, abs=1e-9), name
        assert got[1:] == pytest.approx(expected[1:], rel=1e-4, abs=1e-7), name


@pytest.mark.parametrize("script", MODULES)
def test_non_finite_loss_saves_a_checkpoint_and_stops(script, tmp_path, monkeypatch, capsys):
    module = MODULES[script]
    name = "sppo_loss" if script.startswith("sppo") else "sa2c_loss"
    real_loss, calls = getattr(module, name), {"n": 0}
    per_update = 4 if script.startswith("sppo") else 1

    def poisoned(*a, **kw):
        loss, stats = real_loss(*a, **kw)
        calls["n"] += 1
        return (loss * float("nan") if calls["n"] > per_update else loss), stats

    monkeypatch.setattr(module, name, poisoned)
    args, _ = module.parse_args(
        [
            "--env-id",
            "InvertedDoublePendulum",
            *GEOMETRY[script],
            "--total-timesteps",
            "512",
            "--run-dir",
            str(tmp_path),
            "--checkpoint-every",
            "0",
        ]
    )
    with pytest.raises(SystemExit) as exit_info:
        module.main(args)
    assert exit_info.value.code == 3
    assert "non-finite loss" in capsys.readouterr().err
    ckpt = load_checkpoint(os.path.join(only_run(tmp_path), "checkpoint.pt"))
    assert ckpt["iteration"] == 1 and all(torch.isfinite(v).all() for v in ckpt["model"].values())


@pytest.mark.parametrize("script", MODULES)
def test_sigterm_saves_a_checkpoint(script, tmp_path):
    # at the second progress line: update 1's state is complete by then
    flags = ["--env-id", "InvertedDoublePendulum", *GEOMETRY[script], "--total-timesteps", "100000"]
    argv = [*flags, "--run-dir", str(tmp_path), "--checkpoint-every", "0"]
    proc, err = script_runs.interrupted(os.path.join(ROOT, f"{script}.py"), *argv, plain=True)
    assert proc.returncode == 130 and "interrupted; saved the state after update" in err, err
    assert load_checkpoint(os.path.join(only_run(tmp_path), "checkpoint.pt"))["iteration"] >= 1


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    (d / "garbage.pt").write_text("not a checkpoint")
    for script in MODULES:
        run(
            script,
            "--env-id",
            "InvertedDoublePendulum",
            *GEOMETRY[script],
            "--total-timesteps",
            "256",
            "--eval-episodes",
            "1",
            "--run-dir",
            str(d / script),
        )
    return d


BAD = [
    (["--env-id", "Hoper"], "--env-id", "did you mean Hopper"),
    (["--env-id", "CartPole-v1"], "--env-id", "not a bounded Box"),
    (["--bins", "1"], "--bins", ">= 2"),
    (["--reward-noise-std", "-0.1"], "--reward-noise-std", ">= 0"),
    (["--actions", "gaussian"], "--beta", "must be 0 with --actions gaussian"),
    (["--actions", "beta"], "--actions", "beta"),
    (["--eval-only"], "--eval-only", "needs --resume"),
    (["--eval-every", "-1"], "--eval-every", ">= 0"),
    (["--eval-episodes", "0"], "--eval-episodes", ">= 1"),
    (["--alpha", "0"], "--alpha", "> 0"),
    (["--beta", "-1"], "--beta", ">= 0"),
    (["--z", "0.5"], "--z", "< 0"),
    (["--gamma", "0"], "--gamma", "in (0, 1]"),
    (["--clip-obs", "0"], "--clip-obs", "> 0"),
    (["--total-timesteps", "4"], "--total-timesteps", "less than one batch"),
    (["--resume", "/nonexistent"], "--resume", "no checkpoint"),
    (["--resume", "{d}/garbage.pt"], "--resume", "cannot read"),
    (["--resume", "{other}"], "--resume", "checkpoint, not a"),
    (["--resume", "{run}", "--bins", "7"], "--bins", "checkpoint was trained with 11"),
]
SPPO_BAD = [
    (["--num-minibatches", "3"], "--num-minibatches", "does not divide"),
    (["--clip-coef", "0"], "--clip-coef", "> 0"),
]
SA2C_BAD = [
    (["--optimizer", "sgd"], "--optimizer", "sgd"),
    (["--log-every", "0"], "--log-every", ">= 1"),
    (["--rmsprop-decay", "1"], "--rmsprop-decay", "in [0, 1)"),
    (["--num-minibatches", "4"], "--num-minibatches", "Unrecognized"),
]
BAD_CASES = [("sppo_continuous_discrete", *b) for b in BAD + SPPO_BAD] + [
    ("sa2c_continuous_discrete", *b) for b in BAD + SA2C_BAD
]


@pytest.mark.parametrize("script,argv,flag,message", BAD_CASES, ids=[f"{c[0][:4]} {' '.join(c[1])}" for c in BAD_CASES])
def test_bad_input_one_line_error_exit_2(script, argv, flag, message, trained, capsys):
    # in-process (parse_args is all that runs before any work); test_bad_input_from_the_command_line runs one as a process
    other = "sa2c_continuous_discrete" if script.startswith("sppo") else "sppo_continuous_discrete"
    argv = [a.format(d=trained, run=only_run(trained / script), other=only_run(trained / other)) for a in argv]
    line, out = refused(MODULES[script].parse_args, argv, capsys)
    assert line.startswith(f"{script}.py: error: {flag}") and message in line, line
    assert out == ""  # nothing started


def test_bad_input_from_the_command_line():
    p = run("sppo_continuous_discrete", "--actions", "gaussian", check=False)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.strip() == (
        "sppo_continuous_discrete.py: error: --beta: must be 0 with --actions gaussian: the "
        "reverse loss needs action probabilities, a Gaussian has densities (got 20.0)"
    )
