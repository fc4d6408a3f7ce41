"""Seed batches (`--num-seeds`, symrl_utils/seeds.py). First each kernel a batch runs: seed k's slice of a batch of S
seeds must be bit for bit its batch of one, on this machine (a kernel for which that fails is named, with its
shapes: no tolerance). Then whole runs of both scripts: seed k of a batch is `--seed k` alone in every tensorboard
scalar and every final weight, also through SIGTERM and --resume, and through SIGKILL and --resume. Then the
batch's refusals and its non-finite guard."""

import glob
import math
import os
import signal
import subprocess

import numpy as np
import pytest
import script_runs
import torch
import torch.nn as nn
from conftest import ROOT
from script_runs import refused, scalars

import sa2c_continuous_discrete as sa2c
import sppo_continuous_discrete as sppo
from symrl_utils import seeds as seedlib
from symrl_utils.run import load_checkpoint, seed_slice
from symrl_utils.seeds import SeedLinear, Streams

SEEDS = [1, 2, 3]


def generators(seeds):
    return [torch.Generator().manual_seed(s) for s in seeds]


def same(a, b, kernel):
    """torch.equal, or the failure names the kernel and the shapes where a batch's seed differs from its batch of
    one: such a platform cannot run exact seed batches, and the test says why instead of loosening."""
    assert a.shape == b.shape and torch.equal(a, b), (
        f"{kernel}: a seed's slice of the batch differs from its batch of one on this platform "
        f"(max |diff| {float((a - b).abs().max()):.3g}, shape {tuple(b.shape)})"
    )


# ---------------------------------------------------------------------------------------------------------------
# The kernels, seed by seed
# ---------------------------------------------------------------------------------------------------------------
# the scripts' layer shapes: MuJoCo/Box2D observations (8, 11, 17) into 64, the 64x64 hidden layer, and the heads
# (the value's one output, a Gaussian's d means, 11 bins x d logits); B: one env, 4 envs, a 64-sample minibatch
SHAPES = [(8, 64), (11, 64), (17, 64), (64, 64), (64, 1), (64, 2), (64, 6), (64, 22), (64, 66)]


@pytest.mark.parametrize("n_in,n_out", SHAPES, ids=[f"{i}to{o}" for i, o in SHAPES])
def test_seed_linear_forward_and_gradients_are_each_seeds_batch_of_one(n_in, n_out):
    for S in (2, 7, 30):
        seeds = list(range(100, 100 + S))
        for B in (1, 4, 64):
            batch = SeedLinear(n_in, n_out, generators(seeds), std=0.01 if n_out > 1 else 1.0)
            x = torch.randn(S, B, n_in, generator=torch.Generator().manual_seed(B), requires_grad=True)
            up = torch.randn(S, B, n_out, generator=torch.Generator().manual_seed(B + 1))
            y = batch(x)
            (y * up).sum().backward()
            for k in (0, S // 2, S - 1):
                one = SeedLinear(n_in, n_out, generators(seeds[k : k + 1]), std=0.01 if n_out > 1 else 1.0)
                same(one.weight, batch.weight[k : k + 1], f"SeedLinear({n_in}, {n_out}) initialisation")
                xk = x[k : k + 1].detach().clone().requires_grad_()
                yk = one(xk)
                (yk * up[k : k + 1]).sum().backward()
                where = f"SeedLinear({n_in}, {n_out}), S={S}, B={B}, seed {k}"
                same(yk, y[k : k + 1], f"{where}: forward (baddbmm, or addmm for one output)")
                same(one.weight.grad, batch.weight.grad[k : k + 1], f"{where}: weight gradient")
                same(one.bias.grad, batch.bias.grad[k : k + 1], f"{where}: bias gradient")
                if n_in == 64:  # a hidden layer's: backpropagated. An observation's is never computed (and with
                    # B = 1, 11 or 17 inputs, bmm's transposed product rounds it differently for S > 1 here)
                    same(xk.grad, x.grad[k : k + 1], f"{where}: input gradient")


@pytest.mark.parametrize("seed", [1, 7, 10029])
def test_seed_linear_initialises_as_manual_seed_then_nn_linear_and_layer_init(seed):
    """A single run before seed batches: torch.manual_seed(seed), then nn.Linear + CleanRL's layer_init, layer by
    layer. Each seed's generator gives the same weights and ends where the global generator ended."""
    torch.manual_seed(seed)
    reference = []
    for n_in, n_out, std in [(17, 64, math.sqrt(2)), (64, 64, math.sqrt(2)), (64, 1, 1.0), (64, 66, 0.01)]:
        layer = nn.Linear(n_in, n_out)
        nn.init.orthogonal_(layer.weight, std)
        nn.init.constant_(layer.bias, 0.0)
        reference.append((n_in, n_out, std, layer))
    after = torch.rand(8)
    (g,) = generators([seed])
    for n_in, n_out, std, layer in reference:
        stacked = SeedLinear(n_in, n_out, [g], std=std)
        same(stacked.weight[0], layer.weight.detach(), f"SeedLinear({n_in}, {n_out}) initialisation")
        same(stacked.bias[0], layer.bias.detach(), f"SeedLinear({n_in}, {n_out}) bias")
    same(torch.rand(8, generator=g), after, "the generator after initialisation")


def stacked_grads(S, seed=0):
    """Gradients shaped as an actor's and a critic's stacked parameters."""
    g = torch.Generator().manual_seed(seed)
    shapes = [(64, 17), (64,), (64, 64), (64,), (66, 64), (66,), (1, 64), (1,), (1, 6)]
    return [torch.randn(S, *s, generator=g) * 3 for s in shapes]


def test_the_gradient_norm_clip_is_each_seeds_own_and_torchs():
    S = 6
    params = [nn.Parameter(torch.zeros_like(g)) for g in stacked_grads(S)]
    for p, g in zip(params, stacked_grads(S)):
        p.grad = g.clone()
    norms = seedlib.clip_grad_norm(params, 0.5)
    for k in range(S):
        alone = [nn.Parameter(torch.zeros_like(p[k : k + 1])) for p in params]
        for p, g in zip(alone, stacked_grads(S)):
            p.grad = g[k : k + 1].clone()
        norm = seedlib.clip_grad_norm(alone, 0.5)
        same(norm, norms[k : k + 1], f"clip_grad_norm (vector_norm over each seed's slices), seed {k}")
        for p, a in zip(params, alone):
            same(a.grad, p.grad[k : k + 1], f"clip_grad_norm's scaled gradient, seed {k}")
        # and the clip is torch's, a seed at a time (its norm may round differently in the last bit)
        reference = [nn.Parameter(torch.zeros_like(g[k])) for g in stacked_grads(S)]
        for p, g in zip(reference, stacked_grads(S)):
            p.grad = g[k].clone()
        total = torch.nn.utils.clip_grad_norm_(reference, 0.5)
        torch.testing.assert_close(norm[0], total)
        for p, a in zip(reference, alone):
            torch.testing.assert_close(a.grad[0], p.grad)
    assert bool((norms > 0.5).all())  # every seed was clipped: the test covers the scaling


@pytest.mark.parametrize(
    "make",
    [
        lambda ps: torch.optim.Adam(ps, lr=3e-4, eps=1e-5, foreach=True),
        lambda ps: torch.optim.RMSprop(ps, lr=7e-4, alpha=0.99, eps=1e-5, foreach=True),
        lambda ps: sa2c.RMSpropTF(ps, lr=7e-4),
    ],
    ids=["adam", "torch-rmsprop", "rmsprop-tf"],
)
def test_an_optimizer_on_stacked_parameters_steps_each_seed_as_alone(make):
    S = 5
    init = stacked_grads(S, seed=9)
    params = [nn.Parameter(p.clone()) for p in init]
    singles = [[nn.Parameter(p[k : k + 1].clone()) for p in init] for k in range(S)]
    optimizer, alone = make(params), [make(ps) for ps in singles]
    for step in range(4):
        for p, g in zip(params, stacked_grads(S, seed=step)):
            p.grad = g.clone()
        optimizer.step()
        for k, (ps, opt) in enumerate(zip(singles, alone)):
            for p, g in zip(ps, stacked_grads(S, seed=step)):
                p.grad = g[k : k + 1].clone()
            opt.step()
    for k, ps in enumerate(singles):
        for p, q in zip(ps, params):
            same(p, q[k : k + 1], f"{type(optimizer).__name__} step, seed {k}")


def loss_inputs(S, M, seed=0):
    g = torch.Generator().manual_seed(seed)
    logprob, old = -torch.rand(S, M, generator=g) * 5, -torch.rand(S, M, generator=g) * 5
    return dict(
        newlogprob=old + 0.1 * torch.randn(S, M, generator=g),
        entropy=torch.rand(S, M, generator=g) * 7,
        oldlogprob=old,
        advantages=torch.randn(S, M, generator=g) * 2,
        newvalue=torch.randn(S, M, generator=g),
        returns=torch.randn(S, M, generator=g),
        oldvalue=torch.randn(S, M, generator=g),
    ), logprob


@pytest.mark.parametrize("norm_adv", [True, False])
@pytest.mark.parametrize("clip_vloss", [True, False])
def test_the_sppo_loss_of_a_batch_is_each_seeds_loss(norm_adv, clip_vloss):
    """The loss functions are per seed: their means and the advantage's std reduce the last axis only."""
    S, M = 4, 64
    inputs, _ = loss_inputs(S, M)
    kw = dict(alpha=0.5, beta=50.0, z=-1.0, clip_coef=0.2, ent_coef=0.01, vf_coef=0.5, norm_adv=norm_adv)
    loss, stats = sppo.sppo_loss(*inputs.values(), clip_vloss=clip_vloss, **kw)
    assert loss.shape == (S,)
    for k in range(S):
        one, one_stats = sppo.sppo_loss(*(v[k : k + 1] for v in inputs.values()), clip_vloss=clip_vloss, **kw)
        same(one, loss[k : k + 1], f"sppo_loss, seed {k}")
        for key in stats:
            same(one_stats[key], stats[key][k : k + 1], f"sppo_loss's {key}, seed {k}")


@pytest.mark.parametrize("norm_adv", [True, False])
def test_the_sa2c_loss_of_a_batch_is_each_seeds_loss(norm_adv):
    S, M = 4, 32
    inputs, _ = loss_inputs(S, M, seed=1)
    args = (inputs["newlogprob"], inputs["entropy"], inputs["advantages"], inputs["newvalue"], inputs["returns"])
    kw = dict(alpha=1.0, beta=0.5, z=-1.0, ent_coef=0.0, vf_coef=0.5, norm_adv=norm_adv)
    loss, stats = sa2c.sa2c_loss(*args, **kw)
    assert loss.shape == (S,)
    for k in range(S):
        one, one_stats = sa2c.sa2c_loss(*(v[k : k + 1] for v in args), **kw)
        same(one, loss[k : k + 1], f"sa2c_loss, seed {k}")
        for key in stats:
            same(one_stats[key], stats[key][k : k + 1], f"sa2c_loss's {key}, seed {k}")


def test_each_seeds_streams_are_its_single_runs_global_ones():
    streams = Streams([5, 6])
    torch.manual_seed(6)
    np.random.seed(6)
    same(torch.rand(4, generator=streams.torch[1]), torch.rand(4), "the torch stream")
    order, reference = np.arange(64), np.arange(64)
    streams.numpy[1].shuffle(order)
    np.random.shuffle(reference)
    assert (order == reference).all()
    assert streams.noise[1].normal(0, 1) == np.random.default_rng(6).normal(0, 1)
    # plain data, and a round trip continues every stream where it was
    saved = streams.state()
    ahead = (torch.rand(3, generator=streams.torch[0]), streams.numpy[0].rand(), streams.noise[0].random())
    streams.load(saved)
    again = (torch.rand(3, generator=streams.torch[0]), streams.numpy[0].rand(), streams.noise[0].random())
    same(again[0], ahead[0], "a reloaded torch stream")
    assert again[1:] == ahead[1:]


def test_the_action_noise_of_a_batch_is_each_seeds_own_draw():
    """Streams.exponential_like (the categorical draw's Exp(1) noise): seed k's slice of a batch's draw is what its
    batch of one draws, and that is one exponential_ fill from its generator, as a single run drew it."""
    seeds, shape = [3, 4, 5], (2, 6, 11)
    batch = Streams(seeds).exponential_like(torch.zeros(len(seeds), *shape))
    for k, seed in enumerate(seeds):
        alone = Streams([seed]).exponential_like(torch.zeros(1, *shape))
        same(alone, batch[k : k + 1], "exponential_like")
        same(alone[0], torch.empty(shape).exponential_(generator=torch.Generator().manual_seed(seed)), "one fill")


def test_a_seed_slice_is_a_batch_of_one():
    state = {
        "model": {"w": torch.arange(6.0).view(3, 2)},
        "optimizer": {"state": {0: {"step": torch.tensor(4.0), "exp_avg": torch.ones(3, 2)}}, "param_groups": [{}]},
        "recent": [[1.0], [2.0], [3.0]],
        "iteration": 7,
        "obs_rms": {"mean": np.zeros((3, 1, 2))},
    }
    one = seed_slice(state, 2)
    same(one["model"]["w"], torch.tensor([[4.0, 5.0]]), "seed_slice")
    assert one["optimizer"]["state"][0]["step"].dim() == 0 and one["optimizer"]["param_groups"] == [{}]
    assert one["recent"] == [[3.0]] and one["iteration"] == 7 and one["obs_rms"]["mean"].shape == (1, 1, 2)


def test_a_non_finite_weight_names_its_seed():
    agent = sppo.Agent(11, 3, 11, Streams([4, 5, 6]))
    optimizer = torch.optim.Adam(agent.parameters())
    assert seedlib.non_finite_seed(agent, optimizer, [4, 5, 6]) is None
    with torch.no_grad():
        agent.actor[2].weight[1, 3, 7] = float("nan")
    assert seedlib.non_finite_seed(agent, optimizer, [4, 5, 6]) == "weight actor.2.weight of seed 5"


# ---------------------------------------------------------------------------------------------------------------
# One-line refusals, before any work
# ---------------------------------------------------------------------------------------------------------------
MODULES = {"sppo_continuous_discrete": sppo, "sa2c_continuous_discrete": sa2c}


@pytest.mark.parametrize("script", MODULES)
@pytest.mark.parametrize(
    "flags,message",
    [
        (["--num-seeds", "0"], "--num-seeds: must be >= 1"),
        (["--num-seeds", "3", "--capture-video"], "--capture-video: records one seed's run"),
        (["--num-seeds", "3", "--track"], "--track: starts one W&B run a process"),
        (["--num-seeds", "3", "--run-name", "mine"], "needs '{seed}' with --num-seeds 3"),
    ],
    ids=["zero", "video", "track", "run-name"],
)
def test_a_batch_that_cannot_run_is_one_line(script, flags, message, capfd):
    line, _ = refused(MODULES[script].parse_args, ["--env-id", "Hopper", *flags], capfd)
    assert message in line, line


@pytest.mark.parametrize("script", MODULES)
def test_a_batch_that_will_not_fit_in_memory_is_one_line(script, monkeypatch, capfd):
    monkeypatch.setattr(seedlib, "available_memory", lambda: 512 << 20)
    MODULES[script].parse_args(["--env-id", "Hopper", "--num-seeds", "4"])  # 4 seeds fit in 512 MiB
    capfd.readouterr()
    line, _ = refused(MODULES[script].parse_args, ["--env-id", "Hopper", "--num-seeds", "300"], capfd)
    assert "300 seeds need about" in line and "GiB are available: run fewer seeds a process" in line, line


# ---------------------------------------------------------------------------------------------------------------
# Whole runs: seed k of a batch is --seed k alone
# ---------------------------------------------------------------------------------------------------------------
# >= 20 updates each, with reward noise (each seed's own stream) and two evaluations
CELLS = {
    "dsppo-hopper": (
        "sppo_continuous_discrete",
        ["--env-id", "Hopper", "--num-steps", "64", "--num-minibatches", "2", "--update-epochs", "2"]
        + ["--total-timesteps", "1280", "--eval-every", "640", "--eval-episodes", "2", "--reward-noise-std", "0.05"],
    ),
    "dsa2c-lunar": (
        "sa2c_continuous_discrete",
        ["--env-id", "LunarLanderContinuous", "--num-envs", "4", "--num-steps", "8", "--total-timesteps", "640"]
        + ["--eval-every", "320", "--eval-episodes", "2", "--reward-noise-std", "0.05", "--log-every", "1"],
    ),
    "gaussian-ppo-hopper": (
        "sppo_continuous_discrete",
        ["--env-id", "Hopper", "--num-steps", "64", "--num-minibatches", "2", "--update-epochs", "2"]
        + ["--total-timesteps", "1280", "--eval-every", "640", "--eval-episodes", "2", "--reward-noise-std", "0.05"]
        + ["--actions", "gaussian", "--alpha", "1", "--beta", "0"],
    ),
    "gaussian-a2c-lunar": (
        "sa2c_continuous_discrete",
        ["--env-id", "LunarLanderContinuous", "--num-envs", "4", "--num-steps", "8", "--total-timesteps", "640"]
        + ["--eval-every", "320", "--eval-episodes", "2", "--reward-noise-std", "0.05", "--log-every", "1"]
        + ["--actions", "gaussian", "--alpha", "1", "--beta", "0"],
    ),
}


def run(script, *argv, **kw):
    return script_runs.run(os.path.join(ROOT, f"{script}.py"), *argv, **kw)


def seed_dir(parent, seed):
    """The run directory of seed `seed` under `parent`, named as its single run's: <task>__<exp>__<seed>__<time>."""
    (path,) = [p for p in glob.glob(os.path.join(parent, "*")) if os.path.basename(p).split("__")[2] == str(seed)]
    return path


def singles(script, flags, parent, stop_at=None):
    """Each seed of SEEDS alone, as a user runs it; `stop_at`: stopped after that update, then resumed."""
    for seed in SEEDS:
        argv = [*flags, "--seed", str(seed), "--run-dir", str(parent)]
        if stop_at is None:
            run(script, *argv)
        else:
            run(script, *argv, "--stop-after-updates", str(stop_at[seed]))
            run(script, "--resume", seed_dir(parent, seed), "--stop-after-updates", "1000")  # (a resume keeps it)


def assert_seeds_are_their_single_runs(batch_parent, single_parent):
    for seed in SEEDS:
        batch, single = seed_dir(batch_parent, seed), seed_dir(single_parent, seed)
        assert os.path.basename(batch).split("__")[:3] == os.path.basename(single).split("__")[:3]
        a, b = scalars(batch), scalars(single)
        assert sorted(a) == sorted(b)
        assert "eval/episodic_return" in a and len(a["losses/value_loss"]) >= 20
        for tag in a:
            if tag != "charts/SPS":  # the one scalar of the clock
                assert a[tag] == b[tag], f"seed {seed}: {tag}"
        # the final weights, optimizer state and normaliser: the seed's own final checkpoint, a single run's
        mine, theirs = (load_checkpoint(os.path.join(d, "checkpoint.pt")) for d in (batch, single))
        assert mine["args"]["seed"] == seed and mine["args"]["num_seeds"] == 1
        for part in ("model", "optimizer", "normalizer", "iteration", "global_step", "next_eval", "recent_returns"):
            assert part in theirs, part
            assert_equal_data(mine[part], theirs[part], f"seed {seed}: {part}")
        for stream in ("torch", "numpy", "noise"):  # python's `random` is seeded (CleanRL's habit), never drawn from
            assert_equal_data(mine["rng"][stream], theirs["rng"][stream], f"seed {seed}: its {stream} stream")


def assert_equal_data(a, b, where):
    if isinstance(a, dict):
        assert sorted(a, key=str) == sorted(b, key=str), where
        for key in a:
            assert_equal_data(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_equal_data(x, y, f"{where}[{i}]")
    elif torch.is_tensor(a):
        assert torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        assert np.array_equal(a, b), where
    else:
        assert a == b, where


@pytest.mark.slow
@pytest.mark.parametrize("cell", CELLS)
def test_seed_k_of_a_batch_is_its_single_run(cell, tmp_path):
    script, flags = CELLS[cell]
    p = run(script, *flags, "--seed", str(SEEDS[0]), "--num-seeds", str(len(SEEDS)), "--run-dir", str(tmp_path / "b"))
    assert f"x {len(SEEDS)} seeds (1-3)" in p.stdout
    singles(script, flags, tmp_path / "s")
    assert_seeds_are_their_single_runs(tmp_path / "b", tmp_path / "s")
    # the batch's own directory holds its lock and its checkpoint, every seed at once
    (own,) = glob.glob(str(tmp_path / "b" / "*__1-3__*"))
    checkpoint = load_checkpoint(os.path.join(own, "checkpoint.pt"))
    assert checkpoint["seed_dirs"] == [os.path.basename(seed_dir(tmp_path / "b", s)) for s in SEEDS]
    assert checkpoint["model"]["critic.0.weight"].shape[0] == len(SEEDS)


@pytest.mark.slow
def test_a_batch_stopped_by_sigterm_resumes_every_seed_as_its_single_run(tmp_path):
    script, flags = CELLS["dsppo-hopper"]
    argv = [*flags, "--seed", "1", "--num-seeds", "3", "--run-dir", str(tmp_path / "b")]
    proc, err = script_runs.interrupted(os.path.join(ROOT, f"{script}.py"), *argv, lines=3)
    assert proc.returncode == 130, err
    (own,) = glob.glob(str(tmp_path / "b" / "*__1-3__*"))
    stopped = load_checkpoint(os.path.join(own, "checkpoint.pt"))["iteration"]  # one checkpoint, every seed
    assert 3 <= stopped < 20
    assert not glob.glob(str(tmp_path / "b" / "*__[123]__*" / "checkpoint.pt"))  # a seed's own only when done
    p = run(script, "--resume", own)
    assert "resuming" in p.stdout
    singles(script, flags, tmp_path / "s", stop_at={s: stopped for s in SEEDS})
    assert_seeds_are_their_single_runs(tmp_path / "b", tmp_path / "s")


@pytest.mark.slow
def test_a_batch_killed_with_sigkill_resumes_every_seed_as_its_single_run(tmp_path):
    """SIGKILL: no handler runs. The batch resumes from its last checkpoint (--checkpoint-every 1), its events after
    that checkpoint hidden by the resume's purge_step, and every seed goes on as its single run stopped there."""
    script, flags = CELLS["dsa2c-lunar"]
    argv = [*flags, "--seed", "1", "--num-seeds", "3", "--checkpoint-every", "1", "--run-dir", str(tmp_path / "b")]
    cmd, env = script_runs.command(os.path.join(ROOT, f"{script}.py"), argv, plain=True)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)  # fmt: skip
    for line in proc.stdout:
        if line.startswith("update 5/"):
            os.killpg(proc.pid, signal.SIGKILL)
            break
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    (own,) = glob.glob(str(tmp_path / "b" / "*__1-3__*"))
    killed = load_checkpoint(os.path.join(own, "checkpoint.pt"))["iteration"]
    assert 4 <= killed < 20
    run(script, "--resume", own)
    singles(script, flags, tmp_path / "s", stop_at={s: killed for s in SEEDS})
    assert_seeds_are_their_single_runs(tmp_path / "b", tmp_path / "s")


@pytest.mark.slow
def test_a_finished_seed_of_a_batch_is_an_ordinary_run(tmp_path):
    """--eval-only --resume on one seed's directory evaluates that seed's final policy, as it would a single run."""
    script, flags = CELLS["dsppo-hopper"]
    run(script, *flags, "--seed", "1", "--num-seeds", "2", "--run-dir", str(tmp_path))
    final = scalars(seed_dir(tmp_path, 2))["eval/episodic_return"][-1][1]
    p = run(script, "--resume", seed_dir(tmp_path, 2), "--eval-only", "--eval-episodes", "2")
    assert f"mean return {final:.1f}" in p.stdout
