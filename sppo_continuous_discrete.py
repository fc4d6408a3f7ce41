"""Symmetric PPO on MuJoCo and Box2D with discretised actions (DSPPO), and the DPPO / Gaussian PPO baselines.

Paper: "Symmetric Reinforcement Learning Loss for Robust Learning on Diverse Tasks and Model Scales".
Single-file, CleanRL-style; reads top to bottom: Args -> env, normalisation -> network -> loss -> main().

  python sppo_continuous_discrete.py --env-id Hopper                                  # DSPPO, 11 bins, beta 20
  python sppo_continuous_discrete.py --env-id Hopper --beta 50 --reward-noise-std 0.05
  python sppo_continuous_discrete.py --env-id Hopper --alpha 1 --beta 0               # DPPO
  python sppo_continuous_discrete.py --env-id Hopper --alpha 1 --beta 0 --actions gaussian   # Gaussian PPO
  python sppo_continuous_discrete.py --env-id Swimmer --seed 1 --num-seeds 15   # seeds 1-15 in one process

Every tensor carries a leading seed axis (S = `--num-seeds`, 1 by default): a single run is a batch of one seed,
and seed k of a batch is bit for bit `--seed k` alone (symrl_utils/seeds.py says why).
"""

import contextlib
import functools
import math
import os
import random
import sys
import time
import warnings
from collections import deque
from dataclasses import dataclass
from typing import Literal

if sys.platform.startswith("linux") and "DISPLAY" not in os.environ:  # headless: MuJoCo renders (--capture-video)
    os.environ.setdefault("MUJOCO_GL", "egl")  # through EGL, unless told otherwise

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn

from symrl_utils import cli
from symrl_utils.continuous import DropInfo, Normalizer, resolve_env_id
from symrl_utils.media import VideoRecorder, log_evaluation, open_writer, save_model, start_evaluation, start_tracking
from symrl_utils.run import RunDir, cloned, seed_slice
from symrl_utils.seeds import SeedLinear, Streams, check_batch, non_finite_seed

SCRIPT = "sppo_continuous_discrete"
CHECKPOINT_VERSION = 2  # 2: every tensor with a leading seed axis (--num-seeds)


@dataclass
class Args:
    exp_name: str = SCRIPT
    """the name of this experiment (part of the run directory's name)"""
    seed: int = 1
    """seed of the experiment (torch, numpy, python, the environments and the reward noise)"""
    num_seeds: int = 1
    """train seeds `seed` .. `seed + num_seeds - 1` in one process, each bit for bit its single run, in its own run directory"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = False
    """if toggled, use CUDA when it is available (a 64x64 MLP is faster on the CPU)"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases (`pip install -r requirements-track.txt`)"""
    wandb_project_name: str = "symmetric-rl"
    """the wandb's project name"""
    wandb_entity: str | None = None
    """the entity (team) of wandb's project"""
    capture_video: bool = False
    """whether to capture videos of the agent performances (the first environment's episodes, in `<run>/videos`)"""
    run_dir: str = "runs"
    """parent folder of the run directories (tensorboard events, checkpoints, saved models)"""
    run_name: str = ""
    """this run's directory under `--run-dir` (default: CleanRL's `{task}__{exp_name}__{seed}__{unix time}`); a fixed name lets a rerun find it"""
    checkpoint_every: int = 10
    """write a resumable checkpoint every this many updates (and always at the end); 0 disables the periodic ones"""
    resume: str | None = None
    """checkpoint file (or run directory holding `checkpoint.pt`) to continue; the run goes on in that run directory"""
    stop_after_updates: int | None = None
    """stop cleanly, with a checkpoint, after this many updates in this process (time-limited cluster jobs)"""
    save_model: bool = False
    """if toggled, save the final agent to `model.pt` in the run directory (weights and Args, no optimizer: `--eval-only --resume` evaluates it)"""

    # Algorithm-specific arguments: SB3's PPO defaults with VecNormalize, as in the paper (rl-zoo3 MuJoCo blocks)
    env_id: str = "Hopper"
    """a short name of the paper's (`Hopper` = Hopper-v4, `BipedalWalker`, `LunarLanderContinuous`) or a full id"""
    total_timesteps: int = 2_000_000
    """total environment steps of the experiment"""
    actions: Literal["discrete", "gaussian"] = "discrete"
    """`discrete`: `--bins` values per action dimension, one categorical each; `gaussian`: the Gaussian baseline"""
    bins: int = 11
    """number of evenly spaced values per action dimension, from low to high inclusive (`--actions discrete`)"""
    learning_rate: float = 3e-4
    """the learning rate of the optimizer (Adam, eps 1e-5)"""
    num_envs: int = 1
    """the number of parallel environments"""
    num_steps: int = 2048
    """the number of steps to run in each environment per policy rollout"""
    anneal_lr: bool = False
    """if toggled, the learning rate decays linearly to 0 over the run"""
    gamma: float = 0.99
    """the discount factor gamma (also the reward normaliser's)"""
    gae_lambda: float = 0.95
    """the lambda for the general advantage estimation"""
    num_minibatches: int = 32
    """the number of mini-batches per epoch (2048 steps / 32 = the paper's minibatch of 64)"""
    update_epochs: int = 10
    """the K epochs to update the policy"""
    norm_adv: bool = True
    """if toggled, standardise advantages per minibatch (as the paper's PPO and SPPO do)"""
    clip_coef: float = 0.2
    """the surrogate clipping coefficient epsilon"""
    clip_vloss: bool = False
    """if toggled, use a clipped value loss (off in the paper's runs: SB3's clip_range_vf=None)"""
    ent_coef: float = 0.0
    """coefficient of the entropy bonus"""
    vf_coef: float = 0.5
    """coefficient of the value loss"""
    max_grad_norm: float = 0.5
    """the maximum norm for the global gradient clipping"""
    norm_obs: bool = True
    """if toggled, normalise observations by their running mean and variance (VecNormalize), clipped to +-clip_obs"""
    norm_reward: bool = True
    """if toggled, scale rewards by the running std of the discounted return (VecNormalize), clipped to +-clip_reward"""
    clip_obs: float = 10.0
    """the bound of the normalised observations"""
    clip_reward: float = 10.0
    """the bound of the normalised rewards"""
    reward_noise_std: float = 0.0
    """sigma of N(0, sigma^2) noise added to the (normalised) training reward; the paper's noisy setting is 0.05"""
    eval_every: int = 25_000
    """evaluate the deterministic policy every this many steps (and at the end); 0 only at the end"""
    eval_episodes: int = 10
    """episodes per evaluation (fixed seeds, frozen normalisation statistics, no noise)"""
    eval_only: bool = False
    """with `--resume` (a checkpoint.pt or a model.pt): evaluate that policy (as its run's evaluations do), print the result, and stop"""
    eval_sample: bool = False
    """if toggled, an evaluation samples the policy's actions instead of taking the most probable bin (the Gaussian's mean)"""

    # Symmetric RL loss
    alpha: float = 0.5
    """weight of the PPO clipped-surrogate actor loss (alpha > 0)"""
    beta: float = 20.0
    """weight of the reverse RL loss on the joint action probability (beta >= 0; 0 with `--actions gaussian`)"""
    z: float = -1.0
    """the constant Z < 0 standing for log 0 in the reverse loss; only beta * Z matters"""


# Flags that may differ between a run and its `--resume`: bookkeeping only.
RESUME_MAY_CHANGE = {
    "resume",
    "cuda",
    "checkpoint_every",
    "stop_after_updates",
    "save_model",
    "run_dir",
    "run_name",
    "track",
    "wandb_project_name",
    "wandb_entity",
    "capture_video",
    "eval_only",
    "eval_sample",
    "eval_episodes",
}


def fail(flag: str, message: str):
    """One line on stderr, exit code 2 (as argparse does), before any work is started."""
    cli.fail(SCRIPT, flag, message)


def parse_args(argv=None):
    """Parse the CLI; with `--resume`, the checkpoint's arguments are the defaults and must not be contradicted.

    Returns (args, checkpoint or None). Every input error exits with code 2 before training starts.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    checkpoint, default = cli.read_resume(SCRIPT, CHECKPOINT_VERSION, argv), Args()
    if checkpoint is not None:
        checkpoint["args"] = cli.args_from_checkpoint(
            SCRIPT, Args, RESUME_MAY_CHANGE, checkpoint["args"], checkpoint["path"]
        )
        default = Args(**checkpoint["args"])
    args = cli.tyro_cli(SCRIPT, Args, argv, default, __doc__)
    cli.check_flags(SCRIPT, args)
    try:  # makes the environment once, to check that it exists and has a bounded Box action space
        args.env_id = resolve_env_id(args.env_id)
    except ValueError as e:
        fail("--env-id", str(e))
    cli.check_resume(SCRIPT, args, checkpoint, RESUME_MAY_CHANGE, "the policy")
    check_batch(SCRIPT, args, args.num_envs * args.num_steps)
    cli.check_ranges(SCRIPT, args, alpha="must be > 0", beta="must be >= 0")
    if args.actions == "gaussian" and args.beta != 0:
        fail(
            "--beta",
            f"must be 0 with --actions gaussian: the reverse loss needs action probabilities, a Gaussian "
            f"has densities (got {args.beta})",
        )
    cli.check_ranges(
        SCRIPT,
        args,
        z="must be < 0: it stands for log 0",
        bins="must be >= 2: the two bounds of each dimension",
        reward_noise_std="must be >= 0",
        num_envs="must be >= 1",
        num_steps="must be >= 1",
        num_minibatches="must be >= 1",
        update_epochs="must be >= 1",
        total_timesteps="must be >= 1",
        eval_episodes="must be >= 1",
        learning_rate="must be in (0, 1]",
        gamma="must be in (0, 1]",
        gae_lambda="must be in [0, 1]",
        clip_coef="must be > 0",
        ent_coef="must be >= 0",
        vf_coef="must be >= 0",
        max_grad_norm="must be > 0",
        clip_obs="must be > 0",
        clip_reward="must be > 0",
        eval_every="must be >= 0",
    )
    batch_size = args.num_envs * args.num_steps
    if batch_size % args.num_minibatches:
        fail(
            "--num-minibatches",
            f"{args.num_minibatches} does not divide the batch of {args.num_envs} envs x {args.num_steps} steps = {batch_size}",
        )
    if args.total_timesteps < batch_size:
        fail("--total-timesteps", f"{args.total_timesteps} is less than one batch ({batch_size} steps)")
    cli.check_ranges(SCRIPT, args, checkpoint_every="must be >= 0", stop_after_updates="must be >= 1")
    return args, checkpoint


# ------------------------------------------------------------------------------------------------
# Environment. The env itself is gymnasium's (its 1000-step TimeLimit truncates, and is bootstrapped);
# RecordEpisodeStatistics sees the raw reward. Action discretisation, normalisation (VecNormalize's, in
# symrl_utils/continuous.py) and reward noise happen in main(), where they are visible, so the logged return
# stays the raw, noise-free one.
# ------------------------------------------------------------------------------------------------
def make_env(env_id, render=False):
    def thunk():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the paper's -v4 MuJoCo ids are deprecated in gymnasium 1.x
            env = gym.make(env_id, render_mode="rgb_array" if render else None)  # (render: --capture-video's env)
        return gym.wrappers.RecordEpisodeStatistics(DropInfo(env))

    return thunk


def make_vector_env(args):
    """The training envs, `num_envs` a seed, seed by seed; the first one rendering for --capture-video. SAME_STEP autoreset: the step that ends an
    episode returns the reset observation and puts the last one in info["final_obs"], so a truncated episode can be
    bootstrapped from V(final_obs) in place. copy=False: the returned observations are normalised into a new array at
    once, so no copy of them is needed."""
    return gym.vector.SyncVectorEnv(
        [make_env(args.env_id, render=args.capture_video and i == 0) for i in range(args.num_seeds * args.num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
        copy=False,
    )


def bin_values(low, high, bins):
    """(d, bins) table: for each action dimension, `bins` evenly spaced values from low to high inclusive."""
    return np.linspace(low, high, bins, axis=-1).astype(np.asarray(low).dtype)


# ------------------------------------------------------------------------------------------------
# Network: SB3's MlpPolicy (separate [64, 64] tanh actor and critic, orthogonal init). The discrete actor
# has one linear head of d x bins logits: d independent categoricals. The Gaussian one has a
# state-independent log-std (initialised at 0). One network per seed, stacked: inputs (S, B, obs_dim).
# ------------------------------------------------------------------------------------------------
def mlp(n_in, n_out, out_std, generators):
    return nn.Sequential(
        SeedLinear(n_in, 64, generators),
        nn.Tanh(),
        SeedLinear(64, 64, generators),
        nn.Tanh(),
        SeedLinear(64, n_out, generators, std=out_std),
    )


class Agent(nn.Module):
    def __init__(self, obs_dim, action_dim, bins=None, streams=None):
        super().__init__()
        streams = streams or Streams.from_global()  # one seed, drawing from torch's global generator
        self.action_dim, self.bins, self.streams = action_dim, bins, streams
        self.critic = mlp(obs_dim, 1, 1.0, streams.torch)
        self.actor = mlp(obs_dim, action_dim * bins if bins else action_dim, 0.01, streams.torch)
        if not bins:
            self.log_std = nn.Parameter(torch.zeros(len(streams.torch), 1, action_dim))

    def get_value(self, x):
        return self.critic(x).squeeze(-1)

    # torch.distributions' Categorical and Normal written out, formula for formula and in their order (the same bits,
    # random draws and gradients, tested): their bookkeeping costs as much as the forward pass of a 64x64 MLP.
    def logits(self, x):
        """Categorical's normalised logits, (S, B, d, bins): the log-probability of each bin of each dimension."""
        out = self.actor(x)
        logits = out.view(*out.shape[:-1], self.action_dim, self.bins)
        return logits - logits.logsumexp(-1, keepdim=True)

    def act(self, x, deterministic=False, log_prob=True):
        """(action, joint log-prob or None): bin indices (S, B, d) or real actions, each seed's drawn from its own
        generator; argmax per dimension / the mean if deterministic. `log_prob=False` skips the log-prob (A2C's
        rollout and the evaluation do not use it)."""
        if self.bins:
            logits = self.logits(x)
            probs = logits.softmax(-1)
            # torch.multinomial's draw of one sample, without its argument checks: argmax p / E with E ~ Exp(1)
            action = probs.argmax(-1) if deterministic else (probs / self.streams.exponential_like(probs)).argmax(-1)
            return action, logits.gather(-1, action.unsqueeze(-1)).squeeze(-1).sum(-1) if log_prob else None
        mean = self.actor(x)
        std = self.log_std.exp().expand_as(mean)
        action = mean if deterministic else self.streams.normal(mean, std)
        return action, normal_log_prob(action, mean, std).sum(-1) if log_prob else None

    def evaluate(self, x, action):
        """Joint log-prob and entropy (sums over the independent dimensions), and the value."""
        if self.bins:
            logits = self.logits(x)
            log_prob = logits.gather(-1, action.unsqueeze(-1)).squeeze(-1)
            entropy = -(logits.clamp(min=torch.finfo(logits.dtype).min) * logits.softmax(-1)).sum(-1)
        else:
            mean = self.actor(x)
            std = self.log_std.exp().expand_as(mean)
            log_prob = normal_log_prob(action, mean, std)
            entropy = 0.5 + 0.5 * math.log(2 * math.pi) + torch.log(std)
        return log_prob.sum(-1), entropy.sum(-1), self.get_value(x)


def normal_log_prob(value, mean, std):
    var, log_std = std**2, std.log()
    return -((value - mean) ** 2) / (2 * var) - log_std - math.log(math.sqrt(2 * math.pi))


class Policy:
    """The agent as the environment sees it: raw observation in, env action out (bins -> values, or clipped)."""

    def __init__(self, agent, normalizer, space, bins, device):
        self.agent, self.normalizer, self.space, self.device = agent, normalizer, space, device
        self.table = bin_values(space.low, space.high, bins) if bins else None
        self.dims = np.arange(len(space.low))

    def to_env(self, action):
        """(S, B, d) actions -> the (S * B, d) env actions, seed by seed."""
        action = action.cpu().numpy().reshape(-1, len(self.dims))
        if self.table is not None:
            return self.table[self.dims, action]
        return np.clip(action, self.space.low, self.space.high)  # SB3 clips, and stores the unclipped one


@torch.no_grad()
def evaluate(policy, env_id, episodes, seeds, sample=False, recorder=None):
    """Each seed's raw returns of its deterministic policy (argmax per dimension / the Gaussian mean; sampled with
    `sample`): one fresh env a seed, its episode i seeded `seeds[k] + i`, the same episodes at every evaluation.
    Normalisation statistics are frozen; no noise. The seeds play in lockstep, one forward pass for all (a seed's
    slice is computed as it is alone); a seed whose episodes are done waits. With a `recorder`, the first seed's
    first episode is filmed."""
    envs = [make_env(env_id, render=recorder is not None and k == 0)() for k in range(len(seeds))]
    obs = np.stack([env.reset(seed=seed)[0] for env, seed in zip(envs, seeds)])
    returns, totals, playing = [[] for _ in seeds], np.zeros(len(seeds)), set(range(len(seeds)))
    while playing:
        if recorder is not None and 0 in playing and not returns[0]:
            recorder.frame(envs[0].render())
        x = torch.as_tensor(policy.normalizer.obs(obs[:, None]), device=policy.device)
        action, _ = policy.agent.act(x, deterministic=not sample, log_prob=False)
        for k, a in enumerate(policy.to_env(action)):
            if k not in playing:
                continue
            obs[k], reward, terminated, truncated, _ = envs[k].step(a)
            totals[k] += float(reward)
            if terminated or truncated:
                returns[k].append(totals[k])
                totals[k] = 0.0
                if len(returns[k]) == episodes:
                    playing.remove(k)
                else:
                    obs[k] = envs[k].reset(seed=seeds[k] + len(returns[k]))[0]
    for env in envs:
        env.close()
    return returns


# ------------------------------------------------------------------------------------------------
# The loss
# ------------------------------------------------------------------------------------------------
def sppo_loss(
    logprobs,
    entropy,
    old_logprobs,
    advantages,
    values,
    returns,
    old_values,
    *,
    alpha,
    beta,
    z,
    clip_coef,
    ent_coef,
    vf_coef,
    norm_adv=True,
    clip_vloss=False,
):
    """Symmetric PPO loss on one minibatch:  alpha * L_clip + beta * L_rppo + vf_coef * L_V - ent_coef * H.

    L_clip = mean( max(-A r, -A clip(r, 1-eps, 1+eps)) ),  r = pi(a)/pi_old(a)         (PPO)
    L_rppo = mean( m * (-A * Z * (1 - pi(a))) / pi_old(a) )                            (reverse PPO)

    Here a = (a_1..a_d) is the whole action and pi(a) = prod_d pi_d(a_d) its *joint* probability: `logprobs`
    are sums over the independent dimensions (as is `entropy`). The ratio, the clip and the reverse loss are
    all on the joint probability, as in the authors' code. `1 - pi(a)` is the probability of every other
    joint action. m is 1 (no gradient) exactly where the clipped-min objective passes a gradient.
    A is standardised per minibatch (mean, std + 1e-8) when `norm_adv`.

    No case split on the sign of A. The paper's Eq. for L_rppo reads "-sum_{j!=i} pi_j A Z / pi_old if
    A > 0, +sum_{j!=i} pi_j A Z / pi_old if A < 0"; taken literally its A < 0 branch would *raise* pi(a)
    for a bad action, contradicting the paper's own Appendix B and the authors' code. The single formula
    above matches both.

    With Z = -1 the gradient of L_rppo is that of the clipped surrogate, -A grad(pi(a)) / pi_old, sample by
    sample: SPPO(alpha, beta) takes PPO's steps with the actor term scaled by alpha + beta * (-Z) (which with
    the paper's beta = 20 mostly changes the balance against the value loss and the gradient-norm clip).

    Every input is (M,) for one seed's minibatch, or (S, M) for S seeds' at once: each mean is over the last axis,
    so each seed's loss is computed as if alone.

    Returns (loss, stats): stats holds gradient-free minibatch means and the advantage sign-change counts.
    """
    entropy = entropy.mean(-1)
    raw = advantages
    if norm_adv and advantages.shape[-1] > 1:
        advantages = (advantages - advantages.mean(-1, keepdim=True)) / (advantages.std(-1, keepdim=True) + 1e-8)
    # Fig. 2's confusion: samples whose advantage sign flips under normalisation (exact zeros ignored)
    nonzero = raw != 0
    sign_changes = (nonzero & (torch.sign(raw) != torch.sign(advantages))).sum(-1)

    logratio = logprobs - old_logprobs
    ratio = logratio.exp()
    surrogate = -advantages * ratio
    surrogate_clipped = -advantages * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)
    pg_loss = torch.max(surrogate, surrogate_clipped).mean(-1)

    with torch.no_grad():
        mask = ((ratio >= 1 - clip_coef) & (ratio <= 1 + clip_coef)) | (surrogate >= surrogate_clipped)
    with torch.no_grad() if beta == 0 else contextlib.nullcontext():  # beta = 0: only logged, so no graph
        other_prob = 1.0 - logprobs.exp()
        reverse_loss = (mask * (-advantages * z * other_prob) / old_logprobs.exp()).mean(-1)

    if clip_vloss:
        v_clipped = old_values + torch.clamp(values - old_values, -clip_coef, clip_coef)
        v_loss = torch.max((values - returns) ** 2, (v_clipped - returns) ** 2).mean(-1)
    else:
        v_loss = ((values - returns) ** 2).mean(-1)  # SB3's F.mse_loss (CleanRL halves it)

    actor_loss = alpha * pg_loss + (beta * reverse_loss if beta != 0 else 0.0)  # beta = 0: plain PPO's graph
    loss = actor_loss + vf_coef * v_loss
    if ent_coef != 0:  # 0 (the default): the entropy's graph is left out of the backward pass too
        loss = loss - ent_coef * entropy

    with torch.no_grad():
        stats = {
            "policy_loss": pg_loss,
            "reverse_loss": reverse_loss,
            "actor_loss": actor_loss,
            "value_loss": v_loss,
            "entropy": entropy,
            "old_approx_kl": (-logratio).mean(-1),
            "approx_kl": ((ratio - 1) - logratio).mean(-1),
            "clipfrac": ((ratio - 1.0).abs() > clip_coef).float().mean(-1),
            "sign_changes": sign_changes,
            "nonzero_advantages": nonzero.sum(-1),
        }
    return loss, {k: v.detach() for k, v in stats.items()}


def gae(rewards, values, dones, next_value, next_done, gamma, gae_lambda):
    """GAE(lambda). dones[t] = 1 if obs[t] starts a new episode (the step before it ended one).

    Tensors in and out; the recursion runs in numpy, whose float32 arithmetic is torch's (the same bits) at a
    tenth of the cost per step on a few envs.
    """
    rewards_, values_, dones_ = rewards.numpy(), values.numpy(), dones.numpy()
    advantages = np.zeros_like(rewards_)
    lastgaelam = 0
    for t in reversed(range(rewards_.shape[0])):
        if t == rewards_.shape[0] - 1:
            nextnonterminal, nextvalues = 1.0 - next_done.numpy(), next_value.numpy()
        else:
            nextnonterminal, nextvalues = 1.0 - dones_[t + 1], values_[t + 1]
        delta = rewards_[t] + gamma * nextvalues * nextnonterminal - values_[t]
        advantages[t] = lastgaelam = delta + gamma * gae_lambda * nextnonterminal * lastgaelam
    advantages = torch.from_numpy(advantages)
    return advantages, advantages + values


def bootstrap_truncated(reward, terminations, truncations, raw_obs, final_obs, value_fn, gamma):
    """A time limit is not a real end: r_T += gamma * V(s_T) where an episode was truncated, not terminated.

    (SB3 does this; CleanRL treats truncation as termination.) Terminated episodes get no bootstrap. Arrays are
    (S, E): V is computed for every env, s_T in place of the new episode's first observation where truncated.
    """
    trunc = truncations & ~terminations
    if trunc.any():
        last = raw_obs.copy()
        last[trunc] = np.stack(final_obs.reshape(trunc.shape)[trunc])
        reward = reward.copy()
        reward[trunc] += gamma * value_fn(last)[trunc]
    return reward


def evaluate_checkpoint(args: Args, checkpoint: dict):
    """`--eval-only`: the policy of a checkpoint.pt or a model.pt, evaluated as the run's evaluations are; the result
    printed and logged (`eval/episodic_return` at its step, in `<run dir>/eval`). Reads the file only: no lock, no
    training."""
    env = make_env(args.env_id)()
    device, recorder = start_evaluation(args, checkpoint, env.metadata.get("render_fps", 30))
    space, bins = env.action_space, args.bins if args.actions == "discrete" else None
    obs_dim = env.observation_space.shape[0]
    agent = Agent(obs_dim, space.shape[0], bins, Streams([args.seed])).to(device)  # samples from --seed's stream
    agent.load_state_dict(checkpoint["model"])
    normalizer = Normalizer(1, obs_dim, 1, args)
    normalizer.load_state_dict(checkpoint["normalizer"])
    env.close()
    (returns,) = evaluate(
        Policy(agent, normalizer, space, bins, device),
        args.env_id,
        args.eval_episodes,
        [1_000_000 + 1000 * args.seed],
        sample=args.eval_sample,
        recorder=recorder,
    )
    how = "sampled actions" if args.eval_sample else "deterministic actions"
    log_evaluation(checkpoint, returns, how, "episodes", recorder)
    return returns


# ------------------------------------------------------------------------------------------------
# Training: the state a checkpoint holds and its restore, then main(): rollout -> GAE -> PPO epochs
# ------------------------------------------------------------------------------------------------
@torch.no_grad()
def predict_value(agent, normalizer, device, x):
    """V(x) for a batch of raw observations from the environments, as numpy (the truncation bootstrap's value_fn)."""
    return agent.get_value(torch.as_tensor(normalizer.obs(x), device=device)).cpu().numpy()


def evaluate_and_log(policy, args: Args, seeds, writers, global_step: int):
    """The run's periodic evaluation of every seed (`evaluate`): `eval/episodic_return` and its std at
    `global_step` in each seed's log, one line."""
    returns = evaluate(policy, args.env_id, args.eval_episodes, [1_000_000 + 1000 * s for s in seeds])  # apart from
    for writer, r in zip(writers, returns):  # the training envs' seeds
        writer.add_scalar("eval/episodic_return", np.mean(r), global_step)
        writer.add_scalar("eval/episodic_return_std", np.std(r), global_step)
    means = [np.mean(r) for r in returns]
    print(f"eval at step {global_step}: mean return {cli.spread(means)} over {args.eval_episodes} episodes", flush=True)


def checkpoint_state(iteration, global_step, next_eval, agent, optimizer, normalizer, streams, recent, **more):
    """The full learning state at an update boundary: what a resume continues from (RunDir.save adds the run's
    bookkeeping), `more` (an algorithm's own state) last. A copy (`cloned`): it is also what the NaN guard saves if
    the next update diverges. Every tensor and array has the seed axis; every list has one entry a seed."""
    return {
        "iteration": iteration,
        "global_step": global_step,
        "next_eval": next_eval,
        "model": cloned(agent.state_dict()),
        "optimizer": cloned(optimizer.state_dict()),
        "normalizer": cloned(normalizer.state_dict()),
        "rng": {"python": random.getstate(), **streams.state()},
        "recent_returns": [list(r) for r in recent],
        **cloned(more),
    }


def restore(checkpoint: dict, agent, optimizer, normalizer, streams):
    """Continue the learning state `checkpoint_state` saved (the environments start new episodes: see main)."""
    agent.load_state_dict(checkpoint["model"])
    optimizer.load_state_dict(checkpoint["optimizer"])
    normalizer.load_state_dict(checkpoint["normalizer"])
    random.setstate(checkpoint["rng"]["python"])
    streams.load(checkpoint["rng"])


def reset_envs(envs, normalizer, seeds, global_step: int):
    """New episodes in every env, their first observations normalised (updating the statistics) -> (next_obs,
    next_done), (S, E, ...). Seed k's envs are seeded as its single run's. MuJoCo and Box2D states cannot be saved
    and restored exactly, so a resumed run starts new episodes too (from seeds that depend on the step); the episode
    in flight at the checkpoint is dropped. What learns (model, optimiser, normalisation statistics, RNGs, step
    counters) continues exactly."""
    num_envs = envs.num_envs // len(seeds)
    next_obs, _ = envs.reset(seed=[s + global_step + i for s in seeds for i in range(num_envs)])
    normalizer.returns[:] = 0.0
    next_obs = next_obs.reshape(len(seeds), num_envs, -1)
    return normalizer.obs(next_obs, update=True), np.zeros((len(seeds), num_envs), dtype=bool)


def log_update(writer, agent, k, global_step, lr, sums, n, explained_var, sps):
    """Seed k's losses (each the mean over `n` steps of its sum in `sums`) and charts at `global_step`; returns its
    (actor loss, value loss, sign-change rate) for the progress line."""
    sums = {key: float(v[k]) for key, v in sums.items()}
    if not agent.bins:
        sums.pop("reverse_loss")  # a Gaussian has densities, not probabilities: no reverse loss
    sign_change_rate = 100.0 * sums.pop("sign_changes") / max(sums.pop("nonzero_advantages"), 1)
    writer.add_scalar("charts/learning_rate", lr, global_step)
    for key, v in sums.items():
        writer.add_scalar(f"losses/{key}", v / n, global_step)
    writer.add_scalar("losses/explained_variance", explained_var, global_step)
    writer.add_scalar("charts/adv_sign_change_rate", sign_change_rate, global_step)
    writer.add_scalar("charts/SPS", sps, global_step)
    if not agent.bins:
        writer.add_scalar("charts/action_std", agent.log_std[k].exp().mean().item(), global_step)
    return sums["actor_loss"] / n, sums["value_loss"] / n, sign_change_rate


def main(args: Args, checkpoint: dict | None = None):
    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    num_iterations = args.total_timesteps // batch_size
    bins = args.bins if args.actions == "discrete" else None
    seeds = list(range(args.seed, args.seed + args.num_seeds))
    S, E = len(seeds), args.num_envs

    if args.eval_only:
        return evaluate_checkpoint(args, checkpoint)
    # the run directory and its lock before any work (a new one, or the resumed run's); held until we exit. A batch:
    # its own directory (lock, checkpoint) and each seed's, named as its single run's (events, model, result)
    run = RunDir.open(SCRIPT, CHECKPOINT_VERSION, args, checkpoint, args.env_id)

    random.seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    envs = make_vector_env(args)
    space = envs.single_action_space
    obs_dim, action_dim = envs.single_observation_space.shape[0], space.shape[0]
    streams = Streams(seeds)  # each seed's torch, numpy and reward-noise streams, seeded as its single run's
    agent = Agent(obs_dim, action_dim, bins, streams).to(device)
    # foreach: the same bits, fewer ops
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5, foreach=True)
    normalizer = Normalizer(S, obs_dim, E, args)
    policy = Policy(agent, normalizer, space, bins, device)
    value_fn = functools.partial(predict_value, agent, normalizer, device)

    start_iteration, global_step = 1, 0
    next_eval = args.eval_every or None
    recent = [deque(maxlen=10) for _ in seeds]
    if checkpoint is not None:
        restore(checkpoint, agent, optimizer, normalizer, streams)
        start_iteration, global_step = checkpoint["iteration"] + 1, checkpoint["global_step"]
        next_eval = checkpoint["next_eval"]
        for r, saved in zip(recent, checkpoint["recent_returns"]):
            r.extend(saved)
        print(f"resuming {run.path} at update {start_iteration}, step {global_step}")
    next_obs, next_done = reset_envs(envs, normalizer, seeds, global_step)  # a resume too: new episodes

    if args.track:
        run.wandb_id = start_tracking(args, run.path, checkpoint and checkpoint.get("wandb_id"))
    resumed_at = checkpoint["global_step"] if checkpoint is not None else None
    sizes = dict(batch_size=batch_size, minibatch_size=minibatch_size, num_iterations=num_iterations)
    writers = [open_writer(path, run.seed_args(k), resumed_at, **sizes) for k, path in enumerate(run.seed_paths)]
    video_episode = checkpoint.get("video_episode", 0) if checkpoint else 0
    fps = envs.envs[0].metadata.get("render_fps", 30)
    recorder = VideoRecorder(os.path.join(run.path, "videos"), fps, video_episode) if args.capture_video else None
    if recorder is not None and recorder.recording():
        recorder.frame(envs.envs[0].render())
    run.recorder = recorder
    print(
        f"{run.path}: {num_iterations} updates x {batch_size} steps = {num_iterations * batch_size} steps"
        f"{f' x {S} seeds ({seeds[0]}-{seeds[-1]})' if S > 1 else ''}, minibatch {minibatch_size}, {args.env_id}, "
        f"{args.actions} actions{f' ({bins} bins)' if bins else ''}, {device}"
    )

    # rollout storage in numpy (a numpy row write costs a fraction of a torch one), seen as tensors without a copy
    obs = np.zeros((args.num_steps, S, E, obs_dim), np.float32)
    actions = np.zeros((args.num_steps, S, E, action_dim), np.int64 if bins else np.float32)
    logprobs, rewards, dones, values = (np.zeros((args.num_steps, S, E), np.float32) for _ in range(4))

    # Ctrl-C or SIGTERM (a cluster's time limit or preemption): finish the update, checkpoint, exit 130
    start_time, start_step = time.time(), global_step
    state = checkpoint_state(start_iteration - 1, global_step, next_eval, agent, optimizer, normalizer, streams, recent)
    iteration = start_iteration - 1
    with run.guard(writers, recorder, envs, track=args.track) as stop:
        for iteration in range(start_iteration, num_iterations + 1):
            frac = 1.0 - (iteration - 1.0) / num_iterations
            lr = frac * args.learning_rate if args.anneal_lr else args.learning_rate
            optimizer.param_groups[0]["lr"] = lr

            with torch.inference_mode():  # the rollout's forward passes are data, not graph: no autograd bookkeeping
                for step in range(args.num_steps):
                    global_step += E
                    obs[step], dones[step] = next_obs, next_done
                    x = torch.from_numpy(next_obs).to(device)
                    action, logprob = agent.act(x)
                    values[step] = agent.get_value(x).cpu().numpy()
                    actions[step], logprobs[step] = action.cpu().numpy(), logprob.cpu().numpy()

                    raw_obs, raw_reward, terminations, truncations, infos = envs.step(policy.to_env(action))
                    raw_obs, raw_reward = raw_obs.reshape(S, E, obs_dim), raw_reward.reshape(S, E)
                    terminations, truncations = terminations.reshape(S, E), truncations.reshape(S, E)
                    next_done = np.logical_or(terminations, truncations)
                    # VecNormalize order: statistics from the clean reward and the new observation, then N(0, sigma^2)
                    # noise on top of the normalised reward (the paper's placement), each seed's from its own stream
                    reward = normalizer.reward(raw_reward, next_done)
                    if args.reward_noise_std > 0:
                        reward = reward + np.stack(
                            [g.normal(0.0, args.reward_noise_std, size=E) for g in streams.noise]
                        )
                    next_obs = normalizer.obs(raw_obs, update=True)
                    if "final_info" in infos:
                        reward = bootstrap_truncated(
                            reward, terminations, truncations, raw_obs, infos["final_obs"], value_fn, args.gamma
                        )
                        episode = infos["final_info"].get("episode")
                        for i in np.flatnonzero(infos["final_info"].get("_episode", [])):
                            recent[i // E].append(float(episode["r"][i]))
                            writers[i // E].add_scalar("charts/episodic_return", episode["r"][i], global_step)
                            writers[i // E].add_scalar("charts/episodic_length", episode["l"][i], global_step)
                    if recorder is not None:  # the first env's frames, while one of its episodes is recorded
                        if "final_info" in infos and infos["final_info"].get("_episode", [False])[0]:
                            recorder.end_episode()
                        if recorder.recording():
                            recorder.frame(envs.envs[0].render())
                    rewards[step] = reward
                next_value = agent.get_value(torch.from_numpy(next_obs).to(device)).cpu()
            advantages, returns = gae(
                torch.from_numpy(rewards),
                torch.from_numpy(values),
                torch.from_numpy(dones),
                next_value,
                torch.from_numpy(next_done.astype(np.float32)),
                args.gamma,
                args.gae_lambda,
            )

            # each seed's batch, (S, steps x envs, ...) in its single run's order
            def per_seed(x, *shape):
                return x.transpose(0, 1).reshape(S, batch_size, *shape)

            b_obs, b_actions = per_seed(torch.from_numpy(obs), obs_dim), per_seed(torch.from_numpy(actions), action_dim)
            b_logprobs, b_advantages = per_seed(torch.from_numpy(logprobs)), per_seed(advantages)
            b_returns, b_values = per_seed(returns), per_seed(torch.from_numpy(values))

            sums, n = {}, 0
            b_inds, rows = np.tile(np.arange(batch_size), (S, 1)), torch.arange(S).unsqueeze(1)
            for epoch in range(args.update_epochs):
                for k, rng in enumerate(streams.numpy):
                    rng.shuffle(b_inds[k])
                for start in range(0, batch_size, minibatch_size):
                    mb = rows, torch.as_tensor(b_inds[:, start : start + minibatch_size])
                    newlogprob, entropy, newvalue = agent.evaluate(b_obs[mb].to(device), b_actions[mb].to(device))
                    loss, stats = sppo_loss(
                        newlogprob,
                        entropy,
                        b_logprobs[mb].to(device),
                        b_advantages[mb].to(device),
                        newvalue,
                        b_returns[mb].to(device),
                        b_values[mb].to(device),
                        alpha=args.alpha,
                        beta=args.beta,
                        z=args.z,
                        clip_coef=args.clip_coef,
                        ent_coef=args.ent_coef,
                        vf_coef=args.vf_coef,
                        norm_adv=args.norm_adv,
                        clip_vloss=args.clip_vloss,
                    )
                    optimizer.zero_grad()
                    # the NaN guard: a non-finite loss or gradient norm stops the run here, before the step
                    run.checked_backward(
                        loss, agent, optimizer, args.max_grad_norm, state, global_step, f"in epoch {epoch + 1}"
                    )
                    optimizer.step()
                    for key, v in stats.items():  # summed on the device: no host sync per minibatch
                        sums[key] = sums.get(key, 0.0) + v
                    n += 1
            # a finite loss and gradient can still step to inf (a huge learning rate): the weights are checked too
            if (bad := non_finite_seed(agent, optimizer, seeds)) is not None:
                run.diverged(f"{bad} after the update's last step", state, global_step)

            sps = int((global_step - start_step) / (time.time() - start_time))
            logged = []
            for k, writer in enumerate(writers):
                y_pred, y_true = b_values[k].numpy(), b_returns[k].numpy()
                var_y = np.var(y_true)
                explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y
                logged.append(log_update(writer, agent, k, global_step, lr, sums, n, explained_var, sps))
            actor, value, sign_change = zip(*logged)
            mean10 = cli.spread([np.mean(r) for r in recent if r]) if any(recent) else "n/a"
            print(
                f"update {iteration}/{num_iterations}  step {global_step}  SPS {sps}{f' x {S} seeds' if S > 1 else ''}  "
                f"return(last 10) {mean10}  actor {cli.spread(actor, '.4f')}  value {cli.spread(value, '.4f')}  "
                f"sign-change {cli.spread(sign_change)}%",
                flush=True,
            )
            if iteration == num_iterations or (next_eval is not None and global_step >= next_eval):
                evaluate_and_log(policy, args, seeds, writers, global_step)
                next_eval = next_eval and (global_step // args.eval_every + 1) * args.eval_every
            for writer in writers:
                writer.flush()

            state = checkpoint_state(iteration, global_step, next_eval, agent, optimizer, normalizer, streams, recent)
            # saved when done, every --checkpoint-every updates, on Ctrl-C / SIGTERM (exit 130), at --stop-after-updates
            if run.end_update(iteration, num_iterations, stop, state):
                break
        if iteration == num_iterations and args.save_model:
            saved = {"model": agent.state_dict(), "normalizer": normalizer.state_dict()}  # what evaluating needs
            for k, path in enumerate(run.seed_paths):  # each seed's own model.pt, a batch of one
                save_model(
                    path, SCRIPT, CHECKPOINT_VERSION, vars(run.seed_args(k)), global_step, **seed_slice(saved, k)
                )
    return run.path if S == 1 else run.seed_paths


if __name__ == "__main__":
    main(*parse_args())
