"""Symmetric PPO (SPPO) on Atari: PPO's clipped surrogate plus the reverse RL loss.

Paper: "Symmetric Reinforcement Learning Loss for Robust Learning on Diverse Tasks and Model Scales".
Single-file, CleanRL-style; reads top to bottom: Args -> env wrappers -> network -> loss -> main().

  python sppo_atari.py --env-id Alien --beta 10 --bsc 0.1     # SPPO under BSC(0.1) reward noise
  python sppo_atari.py --env-id Alien --alpha 1 --beta 0      # plain PPO, through the same code
"""

import copy
import difflib
import functools
import os
import random
import sys
import time
from collections import deque
from dataclasses import asdict, dataclass
from typing import Literal

import ale_py
import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
from ale_py.registration import rom_id_to_name
from torch.distributions.categorical import Categorical

from symrl_utils import cli
from symrl_utils.atari import (
    AleVectorEnv,
    EpisodeScore,
    EpisodicLife,
    FireReset,
    FrameStack,
    GreyResize,
    MaxAndSkip,
    NoopReset,
    get_env_state,
    set_env_state,
)
from symrl_utils.media import VideoRecorder, log_evaluation, open_writer, save_model, start_evaluation, start_tracking
from symrl_utils.run import RunDir, first_non_finite

gym.register_envs(ale_py)
SCRIPT = "sppo_atari"
CHECKPOINT_VERSION = 1


@dataclass
class Args:
    exp_name: str = SCRIPT
    """the name of this experiment (part of the run directory's name)"""
    seed: int = 1
    """seed of the experiment (torch, numpy, python, the environments and the reward noise)"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """if toggled, use CUDA when it is available (the CPU otherwise)"""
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
    """this run's directory under `--run-dir` (default: CleanRL's `{env}__{exp_name}__{seed}__{unix time}`); a fixed name lets a rerun find it"""
    checkpoint_every: int = 50
    """write a resumable checkpoint every this many updates (and always at the end); 0 disables the periodic ones"""
    resume: str | None = None
    """checkpoint file (or run directory holding `checkpoint.pt`) to continue; the run goes on in that run directory"""
    stop_after_updates: int | None = None
    """stop cleanly, with a checkpoint, after this many updates in this process (time-limited cluster jobs)"""
    save_model: bool = False
    """if toggled, save the final agent to `model.pt` in the run directory (weights and Args, no optimizer: `--eval-only --resume` evaluates it)"""
    eval_only: bool = False
    """with `--resume`: evaluate that checkpoint's agent (full games, raw score, no reward noise), print, and stop"""
    eval_episodes: int = 10
    """games of an `--eval-only` evaluation, one per environment, played in parallel"""
    eval_sample: bool = False
    """if toggled, an evaluation samples the policy's actions instead of taking the most probable one"""
    env_backend: Literal["ale-vector", "gymnasium"] = "ale-vector"
    """`ale-vector`: ale-py's C++ vector env, threaded (fast); `gymnasium`: Python wrappers, SB3's step for step (the reference; docs/usage.md)"""
    env_threads: int = 0
    """threads of the `ale-vector` backend's pool (0: one per available core)"""
    bf16: bool = False
    """if toggled, run the network's forward passes under bfloat16 autocast (faster; not fp32-exact, so opt-in)"""

    # Algorithm-specific arguments: the paper's PPO Atari hyperparameters (rl-zoo3 `atari:` block)
    env_id: str = "Breakout"
    """Atari game: a short name (`Alien` = AlienNoFrameskip-v4) or a full id (`ALE/Alien-v5`, `AlienNoFrameskip-v4`)"""
    total_timesteps: int = 10_000_000
    """total environment steps (agent steps, i.e. 4 emulator frames each) of the experiment"""
    learning_rate: float = 2.5e-4
    """the learning rate of the optimizer (Adam, eps 1e-5)"""
    num_envs: int = 8
    """the number of parallel game environments"""
    num_steps: int = 128
    """the number of steps to run in each environment per policy rollout"""
    anneal_lr: bool = True
    """if toggled, the learning rate decays linearly to 0 over the run"""
    anneal_clip: bool = True
    """if toggled, the clip coefficient decays linearly to 0 over the run (rl-zoo3's `lin_0.1`)"""
    gamma: float = 0.99
    """the discount factor gamma"""
    gae_lambda: float = 0.95
    """the lambda for the general advantage estimation"""
    num_minibatches: int = 4
    """the number of mini-batches per epoch (8 envs x 128 steps / 4 = the paper's minibatch of 256)"""
    update_epochs: int = 4
    """the K epochs to update the policy"""
    norm_adv: bool = True
    """if toggled, standardise advantages per minibatch (as the paper's PPO and SPPO do)"""
    clip_coef: float = 0.1
    """the surrogate clipping coefficient epsilon"""
    clip_vloss: bool = False
    """if toggled, use a clipped value loss (off in the paper's runs: SB3's clip_range_vf=None)"""
    ent_coef: float = 0.01
    """coefficient of the entropy bonus"""
    vf_coef: float = 0.5
    """coefficient of the value loss"""
    max_grad_norm: float = 0.5
    """the maximum norm for the global gradient clipping"""

    # Symmetric RL loss
    alpha: float = 0.5
    """weight of the PPO clipped-surrogate actor loss (alpha > 0)"""
    beta: float = 1.0
    """weight of the reverse RL loss (beta >= 0; the paper uses 1.0 clean and 10.0 under BSC(0.1))"""
    z: float = -1.0
    """the constant Z < 0 standing for log 0 in the reverse loss; only beta * Z matters"""
    bsc: float = 0.0
    """crossover probability p of the binary symmetric channel applied to the clipped reward"""


# Flags that may differ between a run and its `--resume`: bookkeeping only. (`--cuda` too, though a resume on
# another device continues from the same state with that device's random streams, so not bit for bit.)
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
    "env_threads",
    "eval_only",
    "eval_episodes",
    "eval_sample",
}


def fail(flag: str, message: str):
    """One line on stderr, exit code 2 (as argparse does), before any work is started."""
    cli.fail(SCRIPT, flag, message)


def resolve_env_id(name: str) -> str:
    """`Alien`/`alien`/`ms_pacman` -> `<Game>NoFrameskip-v4`; registered ALE ids pass through."""
    spec = gym.registry.get(name)
    if spec is not None and spec.entry_point == "ale_py.env:AtariEnv":
        return name
    games = {rom.replace("_", ""): rom_id_to_name(rom) for rom in ale_py.roms.get_all_rom_ids()}
    game = games.get(name.replace("_", "").replace("-", "").lower())
    if game is not None and f"{game}NoFrameskip-v4" in gym.registry:
        return f"{game}NoFrameskip-v4"
    close = difflib.get_close_matches(name, sorted(games.values()), n=3)
    hint = f" (did you mean {', '.join(close)}?)" if close else ""
    raise ValueError(f"unknown Atari game {name!r}{hint}")


def parse_args(argv=None):
    """Parse the CLI; with `--resume`, the checkpoint's arguments are the defaults and must not be contradicted.

    Returns (args, checkpoint or None). Every input error exits with code 2 before an environment is made.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    checkpoint, default = cli.read_resume(SCRIPT, CHECKPOINT_VERSION, argv), Args()
    if checkpoint is not None:  # checkpoints from before the ale-vector backend were made with the Python wrappers
        saved = {"env_backend": "gymnasium", **checkpoint["args"]}
        checkpoint["args"] = cli.args_from_checkpoint(SCRIPT, Args, RESUME_MAY_CHANGE, saved, checkpoint["path"])
        default = Args(**checkpoint["args"])
    args = cli.tyro_cli(SCRIPT, Args, argv, default, __doc__)
    cli.check_flags(SCRIPT, args)
    try:
        args.env_id = resolve_env_id(args.env_id)
    except ValueError as e:
        fail("--env-id", str(e))
    cli.check_resume(SCRIPT, args, checkpoint, RESUME_MAY_CHANGE, "the agent")
    cli.check_ranges(
        SCRIPT,
        args,
        alpha="must be > 0",
        beta="must be >= 0",
        z="must be < 0: it stands for log 0",
        bsc="is a probability, must be in [0, 1]",
        eval_episodes="must be >= 1",
        num_envs="must be >= 1",
        num_steps="must be >= 1",
        num_minibatches="must be >= 1",
        update_epochs="must be >= 1",
        total_timesteps="must be >= 1",
        learning_rate="must be in (0, 1]",
        gamma="must be in (0, 1]",
        gae_lambda="must be in [0, 1]",
        clip_coef="must be > 0",
        ent_coef="must be >= 0",
        vf_coef="must be >= 0",
        max_grad_norm="must be > 0",
    )
    batch_size = args.num_envs * args.num_steps
    if batch_size % args.num_minibatches:
        fail(
            "--num-minibatches",
            f"{args.num_minibatches} does not divide the batch of {args.num_envs} envs x {args.num_steps} steps = {batch_size}",
        )
    if args.total_timesteps < batch_size:
        fail("--total-timesteps", f"{args.total_timesteps} is less than one batch ({batch_size} steps)")
    cli.check_ranges(
        SCRIPT, args, checkpoint_every="must be >= 0", env_threads="must be >= 0", stop_after_updates="must be >= 1"
    )
    return args, checkpoint


# ------------------------------------------------------------------------------------------------
# Environment: the SB3 AtariWrapper pipeline the paper used, its wrappers written out (in symrl_utils/atari.py)
# so that every wrapper's state can be checkpointed. Inner to outer: raw score -> no-op starts -> skip 4 +
# max-pool -> episodic life -> FIRE on reset -> 84x84 grey -> 4-frame stack. Reward clipping and BSC noise
# happen in main(), where they are visible, so the logged score stays the raw one. Frames come grey from the
# ALE (its palette's luminance, max-pooled in grey, as gymnasium's AtariPreprocessing does); SB3 max-pools RGB
# and converts with OpenCV's weights, which gives slightly different pixel values.
# ------------------------------------------------------------------------------------------------
def make_env(env_id, noop_max=30):
    def thunk():
        # frameskip=1: MaxAndSkip does the skipping. A v5 id keeps its sticky actions (0.25); v4 has none.
        env = gym.make(env_id, obs_type="grayscale", frameskip=1)
        env = EpisodeScore(env)
        if noop_max:  # (0: none, as the backend equivalence test pins them)
            env = NoopReset(env, noop_max=noop_max)
        env = MaxAndSkip(env, skip=4)
        env = EpisodicLife(env)
        if "FIRE" in env.unwrapped.get_action_meanings():
            env = FireReset(env)
        env = GreyResize(env, 84)
        return FrameStack(env, 4)

    return thunk


def make_vector_env(env_id, num_envs, backend="ale-vector", threads=0):
    """The training environments: SAME_STEP autoreset (the step that ends an episode returns the reset
    observation and puts the last one in infos["final_obs"], so a truncation is bootstrapped in place)."""
    if backend == "ale-vector":
        return AleVectorEnv(env_id, num_envs, threads)
    return gym.vector.SyncVectorEnv(
        [make_env(env_id) for _ in range(num_envs)], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP
    )


# ------------------------------------------------------------------------------------------------
# Network: the Nature CNN shared by actor and critic, orthogonal init (as SB3 and CleanRL).
# ------------------------------------------------------------------------------------------------
def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    def __init__(self, num_actions):
        super().__init__()
        self.network = nn.Sequential(
            layer_init(nn.Conv2d(4, 32, 8, stride=4)),
            nn.ReLU(),
            layer_init(nn.Conv2d(32, 64, 4, stride=2)),
            nn.ReLU(),
            layer_init(nn.Conv2d(64, 64, 3, stride=1)),
            nn.ReLU(),
            nn.Flatten(),
            layer_init(nn.Linear(64 * 7 * 7, 512)),
            nn.ReLU(),
        )
        self.actor = layer_init(nn.Linear(512, num_actions), std=0.01)
        self.critic = layer_init(nn.Linear(512, 1), std=1)

    def hidden(self, x):
        # channels-last (NHWC) inputs for the convolutions, which main() also stores them in: faster on CPU (oneDNN)
        # and GPU (cuDNN); the same fp32 function up to rounding
        return self.network((x.float() / 255.0).contiguous(memory_format=torch.channels_last))

    def get_value(self, x):
        return self.critic(self.hidden(x)).squeeze(-1)

    def get_logits_and_value(self, x):
        hidden = self.hidden(x)
        return self.actor(hidden), self.critic(hidden).squeeze(-1)


# ------------------------------------------------------------------------------------------------
# The loss
# ------------------------------------------------------------------------------------------------
def sppo_loss(
    logits,
    actions,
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

    `1 - pi(a)` is the probability of all the other actions (sum_{j != a} pi_j), the reverse cross
    entropy's "log 0 = Z" term weighted by the advantage. m is 1 (no gradient) exactly where the
    clipped-min objective passes a gradient: r inside [1-eps, 1+eps], or the unclipped term the smaller.
    A is standardised per minibatch (mean, std + 1e-8) when `norm_adv`.

    No case split on the sign of A. The paper's Eq. for L_rppo reads "-sum_{j!=i} pi_j A Z / pi_old if
    A > 0, +sum_{j!=i} pi_j A Z / pi_old if A < 0"; taken literally its A < 0 branch would *raise* pi(a)
    for a bad action, contradicting the paper's own Appendix B (for A < 0 the reverse gradient is aligned
    with PPO's and lowers pi(a)) and the authors' code. The single formula above matches both.

    Gradient w.r.t. the logits (i = sampled action, any sign of A, masked-in samples):
        dL_rppo/dz_y = -A Z pi_i (pi_i - 1) / pi_old   (y = i),     -A Z pi_y pi_i / pi_old   (y != i)
    With Z = -1 this is exactly the gradient of the clipped surrogate, -A grad(pi(a)) / pi_old, sample by
    sample, and 0 where PPO's is 0. So SPPO(alpha, beta) takes the steps of PPO with the actor term scaled
    by alpha + beta * (-Z); what differs is the balance against the value and entropy terms and the global
    gradient-norm clip. (The "scaled PPO" control arm, alpha' = alpha + beta * (-Z), beta' = 0, tests that.)

    Returns (loss, stats): stats holds gradient-free minibatch means and the advantage sign-change counts.
    """
    dist = Categorical(logits=logits, validate_args=False)  # non-finite logits reach the NaN guard as a NaN loss
    logprobs = dist.log_prob(actions)
    entropy = dist.entropy().mean()

    raw = advantages
    if norm_adv and advantages.numel() > 1:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    # Fig. 2's confusion: samples whose advantage sign flips under normalisation (exact zeros ignored)
    nonzero = raw != 0
    sign_changes = (nonzero & (torch.sign(raw) != torch.sign(advantages))).sum()

    logratio = logprobs - old_logprobs
    ratio = logratio.exp()
    surrogate = -advantages * ratio
    surrogate_clipped = -advantages * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef)
    pg_loss = torch.max(surrogate, surrogate_clipped).mean()

    with torch.no_grad():
        mask = ((ratio >= 1 - clip_coef) & (ratio <= 1 + clip_coef)) | (surrogate >= surrogate_clipped)
    other_prob = 1.0 - logprobs.exp()
    reverse_loss = (mask * (-advantages * z * other_prob) / old_logprobs.exp()).mean()

    if clip_vloss:
        v_clipped = old_values + torch.clamp(values - old_values, -clip_coef, clip_coef)
        v_loss = torch.max((values - returns) ** 2, (v_clipped - returns) ** 2).mean()
    else:
        v_loss = ((values - returns) ** 2).mean()  # SB3's F.mse_loss (CleanRL halves it)

    actor_loss = alpha * pg_loss + (beta * reverse_loss if beta != 0 else 0.0)  # beta = 0: plain PPO's graph
    loss = actor_loss + vf_coef * v_loss - ent_coef * entropy

    stats = {
        "policy_loss": pg_loss,
        "reverse_loss": reverse_loss,
        "actor_loss": actor_loss,
        "value_loss": v_loss,
        "entropy": entropy,
        "old_approx_kl": (-logratio).mean(),
        "approx_kl": ((ratio - 1) - logratio).mean(),
        "clipfrac": ((ratio - 1.0).abs() > clip_coef).float().mean(),
        "sign_changes": sign_changes,
        "nonzero_advantages": nonzero.sum(),
    }
    return loss, {k: v.detach() for k, v in stats.items()}


def gae(rewards, values, dones, next_value, next_done, gamma, gae_lambda):
    """GAE(lambda). dones[t] = 1 if obs[t] starts a new episode (the step before it ended one)."""
    advantages = torch.zeros_like(rewards)
    lastgaelam = 0
    for t in reversed(range(rewards.shape[0])):
        if t == rewards.shape[0] - 1:
            nextnonterminal, nextvalues = 1.0 - next_done, next_value
        else:
            nextnonterminal, nextvalues = 1.0 - dones[t + 1], values[t + 1]
        delta = rewards[t] + gamma * nextvalues * nextnonterminal - values[t]
        advantages[t] = lastgaelam = delta + gamma * gae_lambda * nextnonterminal * lastgaelam
    return advantages, advantages + values


def bootstrap_truncated(reward, terminations, truncations, final_obs, value_fn, gamma):
    """A time limit is not a real end: r_T += gamma * V(s_T) where an episode was truncated, not terminated.

    (SB3 does this; CleanRL treats truncation as termination.) Terminated episodes get no bootstrap.
    """
    trunc = np.flatnonzero(truncations & ~terminations)
    if len(trunc):
        reward = reward.copy()
        reward[trunc] += gamma * value_fn(np.stack(final_obs[trunc]))
    return reward


def bsc(rewards, p, rng):
    """Binary symmetric channel on clipped rewards: r <- 1 - r with probability p, per env per step.

    Flips 0 <-> 1 as the paper describes; the authors' code applies the same formula to -1 (-> 2).
    Returns (noisy rewards, flip mask).
    """
    flips = rng.random(rewards.shape) < p
    return np.where(flips, 1.0 - rewards, rewards), flips


@torch.inference_mode()
def evaluate(agent, env_id, episodes, seed, backend, device, sample=False, recorder=None):
    """Full-game raw scores of `episodes` games: all lives, no reward noise, the training preprocessing and its
    108k-frame cap. One game per environment, played in parallel from seeds seed, seed + 1, ...: each env's first
    game counts, so short games are not favoured. Actions: the policy's most probable, or sampled (`sample`).
    With a `recorder`, the first environment's game is filmed."""
    envs = make_vector_env(env_id, episodes, backend)
    obs, _ = envs.reset(seed=seed)
    scores = np.full(episodes, np.nan)
    while np.isnan(scores).any():
        if recorder is not None and np.isnan(scores[0]):
            recorder.frame(obs[0, -1])
        logits = agent.get_logits_and_value(torch.as_tensor(obs, device=device))[0].float()
        action = Categorical(logits=logits).sample() if sample else logits.argmax(-1)
        obs, _, _, _, infos = envs.step(action.cpu().numpy())
        if "final_info" in infos and "_episode" in infos["final_info"]:  # a lost life alone ends no game
            first = infos["final_info"]["_episode"] & np.isnan(scores)
            scores[first] = infos["final_info"]["episode"]["r"][first]
    envs.close()
    return scores.tolist()


def evaluate_checkpoint(args: Args, checkpoint: dict):
    """`--eval-only`: the checkpoint's agent, evaluated; the result printed and logged (`eval/episodic_return` at the
    checkpoint's step, in `<run dir>/eval`). Reads the run directory's checkpoint only: no lock, no training."""
    device, recorder = start_evaluation(args, checkpoint, fps=15)  # (seeds torch: --eval-sample draws the same)
    num_actions = gym.make(args.env_id).action_space.n
    agent = Agent(num_actions).to(device, memory_format=torch.channels_last)
    agent.load_state_dict(checkpoint["model"])
    agent.eval()
    returns = evaluate(
        agent,
        args.env_id,
        args.eval_episodes,
        1_000_000 + 1000 * args.seed,
        args.env_backend,
        device,
        sample=args.eval_sample,
        recorder=recorder,
    )
    how = "sampled actions" if args.eval_sample else "most probable actions"
    log_evaluation(checkpoint, returns, how, "full games", recorder)
    return returns


# ------------------------------------------------------------------------------------------------
# Training: the state a checkpoint holds and its restore, then main(): rollout -> GAE -> PPO epochs
# ------------------------------------------------------------------------------------------------
def autocast(args: Args, device):
    """--bf16: bfloat16 forward passes; otherwise a no-op."""
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=args.bf16)


@torch.inference_mode()
def predict_value(agent, args: Args, device, x):
    """V(x) for a batch of observations from the environments, as numpy (the truncation bootstrap's value_fn)."""
    with autocast(args, device):
        return agent.get_value(torch.as_tensor(x, device=device)).float().cpu().numpy()


def checkpoint_state(args, iteration, global_step, agent, optimizer, noise_rng, envs, next_obs, next_done, recent):
    """The learning state at an update boundary: what a resume continues from (RunDir.save adds the run's
    bookkeeping). The weights and the optimizer are the live tensors (saved at once, no copy per update); everything
    the rollout advances is copied."""
    return {
        "iteration": iteration,
        "global_step": global_step,
        "model": agent.state_dict(),
        "optimizer": optimizer.state_dict(),
        "rng": {
            "python": random.getstate(),
            "numpy": np.random.get_state(),
            "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if args.cuda and torch.cuda.is_available() else None,
            "noise": noise_rng.bit_generator.state,
        },
        "envs": [get_env_state(env) for env in envs.envs] if args.env_backend == "gymnasium" else None,
        "next_obs": next_obs.copy(),
        "next_done": next_done.copy(),
        "recent_returns": list(recent),
    }


def restore(checkpoint: dict, args: Args, agent, optimizer, noise_rng, envs, device):
    """Continue exactly where `checkpoint_state` left off. -> (next_obs, next_done), the environments' position."""
    agent.load_state_dict(checkpoint["model"])
    optimizer.load_state_dict(checkpoint["optimizer"])
    random.setstate(checkpoint["rng"]["python"])
    np.random.set_state(checkpoint["rng"]["numpy"])
    torch.set_rng_state(checkpoint["rng"]["torch"])
    if device.type == "cuda" and checkpoint["rng"]["cuda"] is not None:
        torch.cuda.set_rng_state_all(checkpoint["rng"]["cuda"])
    noise_rng.bit_generator.state = checkpoint["rng"]["noise"]
    if args.env_backend == "gymnasium":
        for env, state in zip(envs.envs, checkpoint["envs"]):
            set_env_state(env, state)
        return checkpoint["next_obs"], checkpoint["next_done"]
    # the C++ emulators' state cannot be saved: new games, seeded by the update the run is at
    next_obs, _ = envs.reset(seed=args.seed + args.num_envs * checkpoint["iteration"])
    return next_obs, np.ones(args.num_envs, dtype=bool)


def log_update(writer, iteration, num_iterations, global_step, lr, clip_coef, sums, n, explained_var, flip_rate, sps,
               recent):  # fmt: skip
    """The losses (each the mean over `n` minibatches of its sum in `sums`) and the charts at `global_step`, and one
    progress line."""
    sums = {k: float(v) for k, v in sums.items()}  # the one host sync of the update's statistics
    sign_change_rate = 100.0 * sums.pop("sign_changes") / max(sums.pop("nonzero_advantages"), 1)
    writer.add_scalar("charts/learning_rate", lr, global_step)
    writer.add_scalar("charts/clip_coef", clip_coef, global_step)
    for k, v in sums.items():
        writer.add_scalar(f"losses/{k}", v / n, global_step)
    writer.add_scalar("losses/explained_variance", explained_var, global_step)
    writer.add_scalar("charts/adv_sign_change_rate", sign_change_rate, global_step)
    writer.add_scalar("charts/bsc_flip_rate", flip_rate, global_step)
    writer.add_scalar("charts/SPS", sps, global_step)
    writer.flush()
    mean10 = f"{np.mean(recent):.1f}" if recent else "n/a"
    print(
        f"update {iteration}/{num_iterations}  step {global_step}  SPS {sps}  return(last 10) {mean10}  "
        f"actor {sums['actor_loss'] / n:.4f}  reverse {sums['reverse_loss'] / n:.4f}  "
        f"value {sums['value_loss'] / n:.4f}  sign-change {sign_change_rate:.1f}%",
        flush=True,
    )


def main(args: Args, checkpoint: dict | None = None):
    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    num_iterations = args.total_timesteps // batch_size

    if args.eval_only:
        return evaluate_checkpoint(args, checkpoint)
    # the run directory and its lock before any work (a new one, or the resumed run's); held until we exit
    run = RunDir.open(SCRIPT, CHECKPOINT_VERSION, args, checkpoint, args.env_id)

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    envs = make_vector_env(args.env_id, args.num_envs, args.env_backend, args.env_threads)
    assert isinstance(envs.single_action_space, gym.spaces.Discrete), "only discrete action space is supported"
    agent = Agent(envs.single_action_space.n).to(device, memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    noise_rng = np.random.default_rng(args.seed)
    value_fn = functools.partial(predict_value, agent, args, device)

    next_obs, _ = envs.reset(seed=args.seed)
    next_done = np.zeros(args.num_envs, dtype=bool)
    start_iteration, global_step = 1, 0
    recent_returns = deque(maxlen=10)
    if checkpoint is not None:
        next_obs, next_done = restore(checkpoint, args, agent, optimizer, noise_rng, envs, device)
        start_iteration, global_step = checkpoint["iteration"] + 1, checkpoint["global_step"]
        recent_returns.extend(checkpoint["recent_returns"])
        print(f"resuming {run.path} at update {start_iteration}, step {global_step}")

    if args.track:
        run.wandb_id = start_tracking(args, run.path, checkpoint and checkpoint.get("wandb_id"))
    resumed_at = checkpoint["global_step"] if checkpoint is not None else None
    writer = open_writer(
        run.path, args, resumed_at, batch_size=batch_size, minibatch_size=minibatch_size, num_iterations=num_iterations
    )
    recorder = (
        VideoRecorder(os.path.join(run.path, "videos"), 15, checkpoint.get("video_episode", 0) if checkpoint else 0)
        if args.capture_video
        else None
    )  # 15 fps: 60 Hz emulation, 4 frames per step; the agent's 84x84 grey frames
    if recorder is not None and recorder.recording():
        recorder.frame(next_obs[0, -1])
    run.recorder = recorder
    print(
        f"{run.path}: {num_iterations} updates x {batch_size} steps = {num_iterations * batch_size} steps, "
        f"minibatch {minibatch_size}, {args.env_id}, {device}"
    )

    # the rollout lives on the device: one host->device copy of the observations per step, none per minibatch
    obs = torch.zeros(
        (args.num_steps, args.num_envs) + envs.single_observation_space.shape, dtype=torch.uint8, device=device
    )
    actions = torch.zeros((args.num_steps, args.num_envs), dtype=torch.long, device=device)
    logprobs = torch.zeros((args.num_steps, args.num_envs), device=device)
    rewards = torch.zeros((args.num_steps, args.num_envs), device=device)
    dones = torch.zeros((args.num_steps, args.num_envs), device=device)
    values = torch.zeros((args.num_steps, args.num_envs), device=device)

    # Ctrl-C or SIGTERM (a cluster's time limit or preemption): finish the update, checkpoint, exit 130. A flag, not
    # an exception: the state to save is then the live one at an update boundary, with nothing copied per update.
    start_time, start_step = time.time(), global_step
    iteration = start_iteration - 1
    state = checkpoint_state(
        args, iteration, global_step, agent, optimizer, noise_rng, envs, next_obs, next_done, recent_returns
    )
    with run.guard(writer, recorder, envs, track=args.track) as stop:
        for iteration in range(start_iteration, num_iterations + 1):
            # what the NaN guard saves: the state after the last update; the weights change in this one, so copy them
            before = {**state, "model": copy.deepcopy(state["model"]), "optimizer": copy.deepcopy(state["optimizer"])}
            frac = 1.0 - (iteration - 1.0) / num_iterations
            lr = frac * args.learning_rate if args.anneal_lr else args.learning_rate
            clip_coef = frac * args.clip_coef if args.anneal_clip else args.clip_coef
            optimizer.param_groups[0]["lr"] = lr

            flips = 0
            for step in range(args.num_steps):
                global_step += args.num_envs
                obs[step] = torch.as_tensor(next_obs)
                dones[step] = torch.as_tensor(next_done)
                with torch.inference_mode(), autocast(args, device):
                    logits, value = agent.get_logits_and_value(obs[step])
                    dist = Categorical(logits=logits.float())
                    action = dist.sample()
                    logprobs[step], values[step], actions[step] = dist.log_prob(action), value.float(), action

                next_obs, raw_reward, terminations, truncations, infos = envs.step(action.cpu().numpy())
                reward, flipped = bsc(np.sign(raw_reward), args.bsc, noise_rng)  # clip to {-1,0,1}, then BSC(p)
                flips += int(flipped.sum())
                next_done = np.logical_or(terminations, truncations)
                if "final_info" in infos:
                    reward = bootstrap_truncated(
                        reward, terminations, truncations, infos["final_obs"], value_fn, args.gamma
                    )
                    episode = infos["final_info"].get("episode")
                    for i in np.flatnonzero(infos["final_info"].get("_episode", [])):
                        recent_returns.append(float(episode["r"][i]))
                        writer.add_scalar("charts/episodic_return", episode["r"][i], global_step)
                        writer.add_scalar("charts/episodic_length", episode["l"][i], global_step)
                if recorder is not None:  # the first env's frames, while one of its episodes is recorded
                    if "final_info" in infos and infos["final_info"].get("_episode", [False])[0]:
                        recorder.end_episode()
                    if recorder.recording():
                        recorder.frame(next_obs[0, -1])
                rewards[step] = torch.as_tensor(reward)

            next_value = torch.as_tensor(value_fn(next_obs), device=device)
            advantages, returns = gae(
                rewards,
                values,
                dones,
                next_value,
                torch.as_tensor(next_done, dtype=torch.float32, device=device),
                args.gamma,
                args.gae_lambda,
            )

            b_obs = obs.reshape((-1,) + envs.single_observation_space.shape)
            b_actions, b_logprobs = actions.reshape(-1), logprobs.reshape(-1)
            b_advantages, b_returns, b_values = advantages.reshape(-1), returns.reshape(-1), values.reshape(-1)

            sums, n_minibatches = {}, 0
            b_inds = np.arange(batch_size)
            for epoch in range(args.update_epochs):
                np.random.shuffle(b_inds)
                for start in range(0, batch_size, minibatch_size):
                    mb = torch.as_tensor(b_inds[start : start + minibatch_size])
                    mb = mb.to(device)
                    with autocast(args, device):
                        logits, newvalue = agent.get_logits_and_value(b_obs[mb])
                    loss, stats = sppo_loss(
                        logits.float(),
                        b_actions[mb],
                        b_logprobs[mb],
                        b_advantages[mb],
                        newvalue.float(),
                        b_returns[mb],
                        b_values[mb],
                        alpha=args.alpha,
                        beta=args.beta,
                        z=args.z,
                        clip_coef=clip_coef,
                        ent_coef=args.ent_coef,
                        vf_coef=args.vf_coef,
                        norm_adv=args.norm_adv,
                        clip_vloss=args.clip_vloss,
                    )
                    optimizer.zero_grad()
                    # the NaN guard: a non-finite loss or gradient norm stops the run here, before the step
                    run.checked_backward(
                        loss, agent, optimizer, args.max_grad_norm, before, global_step, f"in epoch {epoch + 1}"
                    )
                    optimizer.step()
                    for k, v in stats.items():  # summed on the device: no host sync per minibatch
                        sums[k] = sums.get(k, 0.0) + v
                    n_minibatches += 1
            # a finite loss and gradient can still step to inf (a huge learning rate): the weights are checked too
            if (bad := first_non_finite(agent, optimizer)) is not None:
                run.diverged(f"{bad} after the update's last step", before, global_step)

            y_pred, y_true = b_values.cpu().numpy(), b_returns.cpu().numpy()
            var_y = np.var(y_true)
            explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y
            sps = int((global_step - start_step) / (time.time() - start_time))
            log_update(writer, iteration, num_iterations, global_step, lr, clip_coef, sums, n_minibatches,
                       explained_var, flips / batch_size, sps, recent_returns)  # fmt: skip

            state = checkpoint_state(
                args, iteration, global_step, agent, optimizer, noise_rng, envs, next_obs, next_done, recent_returns
            )
            # saved when done, every --checkpoint-every updates, on Ctrl-C / SIGTERM (exit 130), at --stop-after-updates
            if run.end_update(iteration, num_iterations, stop, state):
                break
        if iteration == num_iterations and args.save_model:
            save_model(run.path, SCRIPT, CHECKPOINT_VERSION, asdict(args), global_step, model=agent.state_dict())
    return run.path


if __name__ == "__main__":
    main(*parse_args())
