"""Symmetric PPO on MuJoCo and Box2D with discretised actions (DSPPO), and the DPPO / Gaussian PPO baselines.

Paper: "Symmetric Reinforcement Learning Loss for Robust Learning on Diverse Tasks and Model Scales".
Single-file, CleanRL-style; reads top to bottom: Args -> env, normalisation -> network -> loss -> main().

  python sppo_continuous_discrete.py --env-id Hopper                                  # DSPPO, 11 bins, beta 20
  python sppo_continuous_discrete.py --env-id Hopper --beta 50 --reward-noise-std 0.05
  python sppo_continuous_discrete.py --env-id Hopper --alpha 1 --beta 0               # DPPO
  python sppo_continuous_discrete.py --env-id Hopper --alpha 1 --beta 0 --actions gaussian   # Gaussian PPO
"""

import contextlib
import difflib
import fcntl
import hashlib
import importlib.util
import io
import math
import os
import random
import re
import signal
import socket
import sys
import threading
import time
import warnings
from collections import deque
from dataclasses import asdict, dataclass, fields
from typing import Literal

if sys.platform.startswith("linux") and "DISPLAY" not in os.environ:  # headless: MuJoCo renders (--capture-video)
    os.environ.setdefault("MUJOCO_GL", "egl")  # through EGL, unless told otherwise

import cv2
import gymnasium as gym
import mujoco
import numpy as np
import torch
import torch.nn as nn
import tyro
from torch.utils.tensorboard import SummaryWriter

SCRIPT = "sppo_continuous_discrete"
CHECKPOINT_VERSION = 1
# the paper's environments: short name -> the id it used (-v5 MuJoCo ids and other full ids are accepted too)
PAPER_ENVS = {
    "Ant": "Ant-v4",
    "HalfCheetah": "HalfCheetah-v4",
    "Hopper": "Hopper-v4",
    "HumanoidStandup": "HumanoidStandup-v4",
    "InvertedDoublePendulum": "InvertedDoublePendulum-v4",
    "Swimmer": "Swimmer-v4",
    "Walker2d": "Walker2d-v4",
    "BipedalWalker": "BipedalWalker-v3",
    "LunarLanderContinuous": "LunarLanderContinuous-v3",
}


@dataclass
class Args:
    exp_name: str = SCRIPT
    """the name of this experiment (part of the run directory's name)"""
    seed: int = 1
    """seed of the experiment (torch, numpy, python, the environments and the reward noise)"""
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
    print(f"{SCRIPT}.py: error: {flag}: {message}", file=sys.stderr)
    sys.exit(2)


def resolve_env_id(name: str) -> str:
    """`Hopper`/`hopper` -> Hopper-v4 (the paper's ids); a registered id with a bounded Box action space passes."""
    short = {k.lower(): v for k, v in PAPER_ENVS.items()}
    env_id = short.get(name.replace("_", "").replace("-", "").lower(), name)
    if env_id not in gym.registry:
        close = difflib.get_close_matches(name, list(PAPER_ENVS) + list(PAPER_ENVS.values()), n=3)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise ValueError(f"unknown environment {name!r}{hint}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            env = gym.make(env_id)
        except Exception as e:  # e.g. MuJoCo or Box2D not installed
            raise ValueError(f"cannot make {env_id!r}: {type(e).__name__}: {e}") from None
    space = env.action_space
    env.close()
    if not isinstance(space, gym.spaces.Box) or not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
        raise ValueError(f"{env_id!r} has action space {space}, not a bounded Box")
    return env_id


def cloned(state):
    """A copy of a state dict whose tensors and arrays are cloned: what copy.deepcopy gives, at a fraction of its cost."""
    if isinstance(state, dict):
        return {k: cloned(v) for k, v in state.items()}
    if isinstance(state, list):
        return [cloned(v) for v in state]
    return state.clone() if torch.is_tensor(state) else state.copy() if isinstance(state, np.ndarray) else state


def find_checkpoint(path: str) -> str:
    return os.path.join(path, "checkpoint.pt") if os.path.isdir(path) else path


def tyro_cli(argv, default):
    """tyro's parser, with its boxed multi-line parse errors condensed to our one-line form."""
    if "-h" in argv or "--help" in argv:
        return tyro.cli(Args, args=argv, default=default, description=__doc__)
    captured = io.StringIO()
    try:
        with contextlib.redirect_stdout(captured), contextlib.redirect_stderr(captured):
            return tyro.cli(Args, args=argv, default=default, description=__doc__)
    except SystemExit:
        lines = [line.strip(" │|") for line in captured.getvalue().splitlines()]
        lines = [line for line in lines[1:] if line.strip("─-╭╮╰╯+ ")]  # drop the title and the rules
        message = lines[0] if lines else "cannot parse the arguments"
        flag = re.search(r"--[\w-]+", message)
        flag = flag.group(0) if flag else "arguments"
        fail(flag, message.removeprefix(f"Error parsing {flag}: "))


def parse_args(argv=None):
    """Parse the CLI; with `--resume`, the checkpoint's arguments are the defaults and must not be contradicted.

    Returns (args, checkpoint or None). Every input error exits with code 2 before training starts.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    checkpoint, default = None, Args()
    for i, token in enumerate(argv):
        if token == "--resume" or token.startswith("--resume="):
            path = token.split("=", 1)[1] if "=" in token else (argv[i + 1] if i + 1 < len(argv) else "")
            path = find_checkpoint(path)
            if not os.path.isfile(path):
                fail("--resume", f"no checkpoint at {path!r}")
            try:
                checkpoint = load_checkpoint(path)
            except Exception as e:
                fail(
                    "--resume",
                    f"cannot read checkpoint {path!r}: {e if isinstance(e, ValueError) else type(e).__name__}",
                )
            if not isinstance(checkpoint, dict) or "args" not in checkpoint:
                fail("--resume", f"cannot read checkpoint {path!r} (not a checkpoint of these scripts)")
            if checkpoint.get("script") != SCRIPT or checkpoint.get("version") != CHECKPOINT_VERSION:
                fail(
                    "--resume",
                    f"{path!r} is a {checkpoint.get('script')} checkpoint, not a {SCRIPT} v{CHECKPOINT_VERSION} one",
                )
            if checkpoint.pop("unchecked", False) and checkpoint.get("kind") != "model":
                print(
                    f"note: {path!r} predates checkpoint checksums: loaded without verifying its bytes", file=sys.stderr
                )
            checkpoint["path"] = path
            checkpoint["args"] = args_from_checkpoint(checkpoint["args"], path)
            default = Args(**checkpoint["args"])
    args = tyro_cli(argv, default)
    check_flags(args)
    if args.track and importlib.util.find_spec("wandb") is None:
        fail("--track", "needs wandb, which is not installed: pip install -r requirements-track.txt")
    try:  # makes the environment once, to check that it exists and has a bounded Box action space
        args.env_id = resolve_env_id(args.env_id)
    except ValueError as e:
        fail("--env-id", str(e))
    if checkpoint is not None:
        for f in fields(Args):
            new, old = getattr(args, f.name), checkpoint["args"][f.name]
            if f.name not in RESUME_MAY_CHANGE and new != old:
                fail(f"--{f.name.replace('_', '-')}", f"is {new!r} but the checkpoint was trained with {old!r}")
    if checkpoint is not None and checkpoint.get("kind") == "model" and not args.eval_only:
        fail(
            "--resume",
            f"{checkpoint['path']!r} is a saved model (weights only): evaluate it with --eval-only, or resume "
            "training from the run's checkpoint.pt",
        )
    if args.eval_only and checkpoint is None:
        fail("--eval-only", "needs --resume CHECKPOINT: the policy to evaluate")
    if not args.alpha > 0:
        fail("--alpha", f"must be > 0 (got {args.alpha})")
    if not args.beta >= 0:
        fail("--beta", f"must be >= 0 (got {args.beta})")
    if args.actions == "gaussian" and args.beta != 0:
        fail(
            "--beta",
            f"must be 0 with --actions gaussian: the reverse loss needs action probabilities, a Gaussian "
            f"has densities (got {args.beta})",
        )
    if not args.z < 0:
        fail("--z", f"must be < 0: it stands for log 0 (got {args.z})")
    if args.bins < 2:
        fail("--bins", f"must be >= 2: the two bounds of each dimension (got {args.bins})")
    if not args.reward_noise_std >= 0:
        fail("--reward-noise-std", f"must be >= 0 (got {args.reward_noise_std})")
    for name in ("num_envs", "num_steps", "num_minibatches", "update_epochs", "total_timesteps", "eval_episodes"):
        if getattr(args, name) < 1:
            fail(f"--{name.replace('_', '-')}", f"must be >= 1 (got {getattr(args, name)})")
    for name, ok, rule in (
        ("learning_rate", 0 < args.learning_rate <= 1, "in (0, 1]"),
        ("gamma", 0 < args.gamma <= 1, "in (0, 1]"),
        ("gae_lambda", 0 <= args.gae_lambda <= 1, "in [0, 1]"),
        ("clip_coef", args.clip_coef > 0, "> 0"),
        ("ent_coef", args.ent_coef >= 0, ">= 0"),
        ("vf_coef", args.vf_coef >= 0, ">= 0"),
        ("max_grad_norm", args.max_grad_norm > 0, "> 0"),
        ("clip_obs", args.clip_obs > 0, "> 0"),
        ("clip_reward", args.clip_reward > 0, "> 0"),
        ("eval_every", args.eval_every >= 0, ">= 0"),
    ):
        if not ok:
            fail(f"--{name.replace('_', '-')}", f"must be {rule} (got {getattr(args, name)})")
    batch_size = args.num_envs * args.num_steps
    if batch_size % args.num_minibatches:
        fail(
            "--num-minibatches",
            f"{args.num_minibatches} does not divide the batch of {args.num_envs} envs x {args.num_steps} steps = {batch_size}",
        )
    if args.total_timesteps < batch_size:
        fail("--total-timesteps", f"{args.total_timesteps} is less than one batch ({batch_size} steps)")
    if args.checkpoint_every < 0:
        fail("--checkpoint-every", f"must be >= 0 (got {args.checkpoint_every})")
    if args.stop_after_updates is not None and args.stop_after_updates < 1:
        fail("--stop-after-updates", f"must be >= 1 (got {args.stop_after_updates})")
    return args, checkpoint


# ------------------------------------------------------------------------------------------------
# Run directory and checkpoints: one writer per run directory, checkpoints that carry their own checksum, a
# failed write as one line (never a traceback, never a damaged checkpoint), SIGINT/SIGTERM as a request to stop
# at the next update boundary. The same text in all six scripts; tests/test_faults.py holds the copies equal.
# ------------------------------------------------------------------------------------------------
CHECKPOINT_HEADER = b"symmetric-rl checkpoint sha256 "  # + the payload's hex digest + b"\n", then torch.save's bytes
EXIT_NON_FINITE, EXIT_IO_ERROR, EXIT_INTERRUPTED = 3, 74, 130  # 74: sysexits.h EX_IOERR; 130: resumable


class WriteError(Exception):
    """A write into the run directory failed; the message is the one line the user sees."""


def check_flags(args):
    """Before any work: every float flag is a finite number, every name that becomes a path is a plain name."""
    for f in fields(args):
        value = getattr(args, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            fail(f"--{f.name.replace('_', '-')}", f"must be a finite number (got {value})")
    for name in ("exp_name", "run_name"):
        value = getattr(args, name)
        if (value or name == "exp_name") and (not value.strip() or "/" in value or ".." in value or "\0" in value):
            fail(
                f"--{name.replace('_', '-')}",
                f"{value!r} must be a plain name (no path separator, no '..'): it names a folder",
            )


def args_from_checkpoint(saved: dict, path: str) -> dict:
    """The checkpoint's Args for this revision of the script: a field it has and this revision lacks is refused
    (named); a field this revision added since takes its default, with a one-line note where it shapes training."""
    known = {f.name for f in fields(Args)}
    unknown = sorted(set(saved) - known)
    if unknown:
        fail(
            "--resume",
            f"{path!r} was written by another revision of {SCRIPT}.py: its Args have "
            f"{', '.join(unknown)}, which this revision does not; resume it with the revision that wrote it",
        )
    added = [f for f in fields(Args) if f.name not in saved and f.name not in RESUME_MAY_CHANGE]
    if added and int(os.environ.get("RANK", "0")) == 0:
        print(
            f"note: {path!r} predates "
            + ", ".join(f"--{f.name.replace('_', '-')}" for f in added)
            + "; resuming with the default "
            + ", ".join(repr(f.default) for f in added),
            file=sys.stderr,
        )
    defaults = Args()
    return {f.name: saved[f.name] if f.name in saved else getattr(defaults, f.name) for f in fields(Args)}


def lock_run_dir(path: str, flag: str):
    """Create the run directory if needed and take its writer lock: an OS lock (flock) on `path/.lock`, which the
    OS drops when the holder dies, however it dies, so a stale lock never blocks a resume. Returns the lock's fd."""
    try:
        os.makedirs(path, exist_ok=True)
        fd = os.open(os.path.join(path, ".lock"), os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        fail(flag, f"cannot use {path!r} as a run directory: {e.strerror}")
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
        fail(flag, f"{path!r} is in use by {holder}: one writer per run directory")
    except OSError as e:  # a filesystem without locks (some network mounts): go on, unprotected, and say so
        print(f"warning: cannot lock {path!r} ({e.strerror}): nothing stops a second writer", file=sys.stderr)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
    for name in os.listdir(path):  # a writer killed mid-checkpoint left its temporary file; nobody else can be writing
        if name.startswith("checkpoint.pt.tmp"):
            os.remove(os.path.join(path, name))
    return fd


def start_fresh(path: str):
    """A new run in `path` (under its lock): refuse a directory that holds a run; clear the event files of an attempt
    killed before its first checkpoint (the same job, rerun, would otherwise show twice in tensorboard)."""
    if os.path.exists(os.path.join(path, "checkpoint.pt")):
        fail(
            "--run-name",
            f"{path!r} already holds a run: continue it with --resume {path}, or choose another --run-name",
        )
    stale = [name for name in os.listdir(path) if name.startswith("events.out.tfevents.")]
    for name in stale:
        os.remove(os.path.join(path, name))
    if stale:
        print(
            f"note: {path!r} held the logs of an attempt that stopped before its first checkpoint: starting over",
            file=sys.stderr,
        )


def save_checkpoint(state: dict, path: str):
    """Write `state` to `path` atomically and durably, under a checksum. Raises WriteError (the partial temporary
    file removed, the previous checkpoint untouched) when the disk says no."""
    buffer = io.BytesIO()
    torch.save(state, buffer)
    payload = buffer.getbuffer()
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            f.write(CHECKPOINT_HEADER + hashlib.sha256(payload).hexdigest().encode() + b"\n")
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())  # on disk before it replaces the last good one
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise WriteError(
            f"cannot write checkpoint {path!r}: {e.strerror or e}; the previous checkpoint is unchanged"
        ) from None
    with contextlib.suppress(OSError):  # the rename itself on disk (some filesystems refuse a directory fsync)
        fd = os.open(os.path.dirname(os.path.abspath(path)), os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def load_checkpoint(path: str) -> dict:
    """Read a checkpoint and verify its checksum. Raises ValueError(why) for damaged or foreign bytes. A checkpoint
    from before checksums (torch.save's zip alone) loads, with `unchecked` set for the caller to say so."""
    with open(path, "rb") as f:
        data = f.read()
    if data.startswith(b"PK\x03\x04"):
        payload, unchecked = data, True
    else:
        header, _, payload = data.partition(b"\n")
        if not header.startswith(CHECKPOINT_HEADER):
            raise ValueError("not a checkpoint of these scripts, or its header is damaged")
        if hashlib.sha256(payload).hexdigest().encode() != header[len(CHECKPOINT_HEADER) :]:
            raise ValueError("its bytes are damaged: the checksum does not match")
        unchecked = False
    checkpoint = torch.load(io.BytesIO(payload), map_location="cpu", weights_only=False)  # our own file (RNG states)
    if isinstance(checkpoint, dict) and unchecked:
        checkpoint["unchecked"] = True
    return checkpoint


class StopRequest:
    """SIGINT/SIGTERM (Ctrl-C, a cluster's preemption or time limit) as a request: the training loop looks at it at
    each update boundary, writes a checkpoint and exits 130. The handler only records the signal, so no signal can
    interrupt a checkpoint write; a second one says what is happening (SIGKILL still abandons the run, and then the
    last checkpoint on disk is intact)."""

    def __init__(self):
        self.signals = []

    def __enter__(self):
        self.handlers = {sig: signal.signal(sig, self.handle) for sig in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc):
        for sig, handler in self.handlers.items():
            signal.signal(sig, handler)

    def __bool__(self):
        return bool(self.signals)

    def handle(self, signum, frame):
        what = (
            "stopping at the end of this update, with a checkpoint"
            if not self.signals
            else "already stopping: the checkpoint is written at the end of this update"
        )
        os.write(2, f"\n{signal.Signals(signum).name}: {what}\n".encode())  # os.write: safe inside a print
        self.signals.append(signum)


def quiet_writer_thread():
    """tensorboard's writer thread hands an I/O error to the main thread, which reports it in one line, and also
    prints it as a traceback of its own: keep that one off the terminal. Idempotent: runs after the first in one
    process (the tests, an evaluation after training) keep the one hook."""
    if getattr(threading.excepthook, "quiet_writer_thread", False):
        return
    default = threading.excepthook

    def hook(hook_args):
        if not (issubclass(hook_args.exc_type, OSError) and type(hook_args.thread).__name__ == "_AsyncWriterThread"):
            default(hook_args)

    hook.quiet_writer_thread = True
    threading.excepthook = hook


def first_non_finite(module, optimizer):
    """The first trainable weight or optimizer-state tensor holding inf or nan (None if there is none). The fast path
    is one sum per tensor and one host sync; only a non-finite sum (or an overflowing one) is looked at closely."""
    named = [(name, p) for name, p in module.named_parameters() if p.requires_grad]
    names = {id(p): name for name, p in named}
    named = [(f"weight {name}", p) for name, p in named] + [
        (f"optimizer state {key} of {names.get(id(p), '?')}", v)
        for p, state in optimizer.state.items()
        for key, v in state.items()
        if torch.is_tensor(v) and v.is_floating_point()
    ]
    with torch.no_grad():
        if bool(torch.isfinite(torch.stack([t.detach().sum(dtype=torch.float32) for _, t in named]).sum())):
            return None
        return next((name for name, t in named if not bool(torch.isfinite(t).all())), None)


# ------------------------------------------------------------------------------------------------
# Environment. The env itself is gymnasium's (its 1000-step TimeLimit truncates, and is bootstrapped);
# RecordEpisodeStatistics sees the raw reward. Action discretisation, normalisation and reward noise
# happen in main(), where they are visible, so the logged return stays the raw, noise-free one.
# ------------------------------------------------------------------------------------------------
class DropInfo(gym.Wrapper):
    """Steps without the env's info dict (MuJoCo's positions and reward terms): nothing here reads it, and the
    vector env would stack every key of it into arrays at every step."""

    def step(self, action):
        obs, reward, terminated, truncated, _ = self.env.step(action)
        return obs, reward, terminated, truncated, {}


def mujoco_warning(message):
    """mujoco 4 writes its warnings to MUJOCO_LOG.TXT in the current directory. The one the paper's -v4 models raise
    (their `settotalmass` attribute is deprecated) is gymnasium's to fix, not the user's: dropped. Any other goes to
    Python's warnings, on stderr. Nothing is written outside the run directory."""
    if "settotalmass" not in message:
        warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)


mujoco.set_mju_user_warning(mujoco_warning)


def make_env(env_id, render=False):
    def thunk():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the paper's -v4 MuJoCo ids are deprecated in gymnasium 1.x
            env = gym.make(env_id, render_mode="rgb_array" if render else None)  # (render: --capture-video's env)
        return gym.wrappers.RecordEpisodeStatistics(DropInfo(env))

    return thunk


def bin_values(low, high, bins):
    """(d, bins) table: for each action dimension, `bins` evenly spaced values from low to high inclusive."""
    return np.linspace(low, high, bins, axis=-1).astype(np.asarray(low).dtype)


class RunningMeanStd:
    """Running mean and variance over batches (Chan et al.'s parallel update), as in SB3's VecNormalize."""

    def __init__(self, shape=()):
        self.mean, self.var, self.count = np.zeros(shape, np.float64), np.ones(shape, np.float64), 1e-4

    def update(self, x):
        # x.mean(0) and x.var(0) as numpy computes them (the same bits), sharing the sum: numpy's own mean and var
        # cost more than the arithmetic on a few envs' observations. New arrays, never in place: a snapshot shares them.
        n = x.shape[0]
        batch_mean = x.sum(axis=0) / n
        centred = x - batch_mean
        batch_var = (centred * centred).sum(axis=0) / n
        delta, total = batch_mean - self.mean, self.count + n
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.mean, self.var, self.count = self.mean + delta * n / total, m2 / total, total


class Normalizer:
    """VecNormalize's semantics: obs <- clip((obs - mean) / sqrt(var + 1e-8)); reward <- clip(r / sqrt(var_R + 1e-8))
    with var_R the running variance of the discounted return R <- gamma R + r (reset at episode ends). Statistics
    are updated only from the training envs' clean rewards and observations; evaluation uses them frozen."""

    def __init__(self, obs_shape, num_envs, args):
        self.obs_rms, self.ret_rms = RunningMeanStd(obs_shape), RunningMeanStd()
        self.returns = np.zeros(num_envs)
        self.gamma, self.norm_obs, self.norm_reward = args.gamma, args.norm_obs, args.norm_reward
        self.clip_obs, self.clip_reward = args.clip_obs, args.clip_reward

    def obs(self, obs, update=False):
        if not self.norm_obs:
            return obs.astype(np.float32)
        if update:
            self.obs_rms.update(obs)
        return (
            ((obs - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + 1e-8))
            .clip(-self.clip_obs, self.clip_obs)
            .astype(np.float32)
        )

    def reward(self, reward, dones):
        """Update the return statistics with this step's clean rewards, then scale them."""
        self.returns = self.returns * self.gamma + reward
        self.ret_rms.update(self.returns)
        self.returns[dones] = 0.0
        if not self.norm_reward:
            return reward
        return (reward / np.sqrt(self.ret_rms.var + 1e-8)).clip(-self.clip_reward, self.clip_reward)

    def state_dict(self):
        return {
            "obs_rms": vars(self.obs_rms).copy(),
            "ret_rms": vars(self.ret_rms).copy(),
            "returns": self.returns.copy(),
        }

    def load_state_dict(self, state):
        vars(self.obs_rms).update(state["obs_rms"])
        vars(self.ret_rms).update(state["ret_rms"])
        self.returns = state["returns"].copy()


# ------------------------------------------------------------------------------------------------
# Network: SB3's MlpPolicy (separate [64, 64] tanh actor and critic, orthogonal init). The discrete actor
# has one linear head of d x bins logits: d independent categoricals. The Gaussian one has a
# state-independent log-std (initialised at 0).
# ------------------------------------------------------------------------------------------------
def layer_init(layer, std=np.sqrt(2), bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


def mlp(n_in, n_out, out_std):
    return nn.Sequential(
        layer_init(nn.Linear(n_in, 64)),
        nn.Tanh(),
        layer_init(nn.Linear(64, 64)),
        nn.Tanh(),
        layer_init(nn.Linear(64, n_out), std=out_std),
    )


class Agent(nn.Module):
    def __init__(self, obs_dim, action_dim, bins=None):
        super().__init__()
        self.action_dim, self.bins = action_dim, bins
        self.critic = mlp(obs_dim, 1, 1.0)
        self.actor = mlp(obs_dim, action_dim * bins if bins else action_dim, 0.01)
        if not bins:
            self.log_std = nn.Parameter(torch.zeros(action_dim))

    def get_value(self, x):
        return self.critic(x).squeeze(-1)

    # torch.distributions' Categorical and Normal written out, formula for formula and in their order (the same bits,
    # random draws and gradients, tested): their bookkeeping costs as much as the forward pass of a 64x64 MLP.
    def logits(self, x):
        """Categorical's normalised logits, (N, d, bins): the log-probability of each bin of each dimension."""
        out = self.actor(x)
        logits = out.view(*out.shape[:-1], self.action_dim, self.bins)
        return logits - logits.logsumexp(-1, keepdim=True)

    def act(self, x, deterministic=False, log_prob=True):
        """(action, joint log-prob or None): bin indices (N, d) or real actions; argmax per dimension / the mean if
        deterministic. `log_prob=False` skips the log-prob (A2C's rollout and the evaluation do not use it)."""
        if self.bins:
            logits = self.logits(x)
            probs = logits.softmax(-1)
            # torch.multinomial's draw of one sample, without its argument checks: argmax p / E with E ~ Exp(1)
            action = probs.argmax(-1) if deterministic else (probs / torch.empty_like(probs).exponential_()).argmax(-1)
            return action, logits.gather(-1, action.unsqueeze(-1)).squeeze(-1).sum(-1) if log_prob else None
        mean = self.actor(x)
        std = self.log_std.exp().expand_as(mean)
        action = mean if deterministic else torch.normal(mean, std)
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
        action = action.cpu().numpy()
        if self.table is not None:
            return self.table[self.dims, action]
        return np.clip(action, self.space.low, self.space.high)  # SB3 clips, and stores the unclipped one


@torch.no_grad()
def evaluate(policy, env_id, episodes, seed, sample=False, recorder=None):
    """Raw returns of the deterministic policy (argmax per dimension / the Gaussian mean; sampled with `sample`), one
    fresh env, episode i seeded `seed + i`: the same episodes at every evaluation. Normalisation statistics are
    frozen; no noise. With a `recorder`, the first episode is filmed."""
    env = make_env(env_id, render=recorder is not None)()
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        done, total = False, 0.0
        while not done:
            if recorder is not None and i == 0:
                recorder.frame(env.render())
            x = torch.as_tensor(policy.normalizer.obs(obs[None]), device=policy.device)
            action, _ = policy.agent.act(x, deterministic=not sample, log_prob=False)
            obs, reward, terminated, truncated, _ = env.step(policy.to_env(action)[0])
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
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

    Returns (loss, stats): stats holds gradient-free minibatch means and the advantage sign-change counts.
    """
    entropy = entropy.mean()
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
    with torch.no_grad() if beta == 0 else contextlib.nullcontext():  # beta = 0: only logged, so no graph
        other_prob = 1.0 - logprobs.exp()
        reverse_loss = (mask * (-advantages * z * other_prob) / old_logprobs.exp()).mean()

    if clip_vloss:
        v_clipped = old_values + torch.clamp(values - old_values, -clip_coef, clip_coef)
        v_loss = torch.max((values - returns) ** 2, (v_clipped - returns) ** 2).mean()
    else:
        v_loss = ((values - returns) ** 2).mean()  # SB3's F.mse_loss (CleanRL halves it)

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
            "old_approx_kl": (-logratio).mean(),
            "approx_kl": ((ratio - 1) - logratio).mean(),
            "clipfrac": ((ratio - 1.0).abs() > clip_coef).float().mean(),
            "sign_changes": sign_changes,
            "nonzero_advantages": nonzero.sum(),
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


def bootstrap_truncated(reward, terminations, truncations, final_obs, value_fn, gamma):
    """A time limit is not a real end: r_T += gamma * V(s_T) where an episode was truncated, not terminated.

    (SB3 does this; CleanRL treats truncation as termination.) Terminated episodes get no bootstrap.
    """
    trunc = np.flatnonzero(truncations & ~terminations)
    if len(trunc):
        reward = reward.copy()
        reward[trunc] += gamma * value_fn(np.stack(final_obs[trunc]))
    return reward


class VideoRecorder:
    """`--capture-video`: the first environment's episodes as MP4 files (OpenCV's mp4v; nothing to install) in
    `<run>/videos/episode-<n>.mp4`, at CleanRL's schedule (gymnasium's capped cubic one: episodes 0, 1, 8, 27, ...,
    729, then every 1000th). It only watches: the training transitions are the same with and without it."""

    def __init__(self, folder: str, fps: float, episode: int = 0):
        self.folder, self.fps, self.episode, self.video = folder, fps, episode, None

    def recording(self) -> bool:
        e = self.episode
        return self.video is not None or (round(e ** (1 / 3)) ** 3 == e if e < 1000 else e % 1000 == 0)

    def frame(self, image):
        """One frame of the current episode: HxW grey or HxWx3 RGB, uint8."""
        image = np.ascontiguousarray(image)
        if self.video is None:
            os.makedirs(self.folder, exist_ok=True)
            path = os.path.join(self.folder, f"episode-{self.episode}.mp4")
            self.video = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), self.fps, image.shape[1::-1])
        self.video.write(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR if image.ndim == 2 else cv2.COLOR_RGB2BGR))

    def end_episode(self):
        self.close()
        self.episode += 1

    def close(self):
        if self.video is not None:
            self.video.release()
            self.video = None


def evaluate_checkpoint(args: Args, checkpoint: dict):
    """`--eval-only`: the policy of a checkpoint.pt or a model.pt, evaluated as the run's evaluations are; the result
    printed and logged (`eval/episodic_return` at its step, in `<run dir>/eval`). Reads the file only: no lock, no
    training."""
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    torch.manual_seed(args.seed)  # --eval-sample: the same draws every time
    env = make_env(args.env_id)()
    space, bins = env.action_space, args.bins if args.actions == "discrete" else None
    agent = Agent(env.observation_space.shape[0], space.shape[0], bins).to(device)
    agent.load_state_dict(checkpoint["model"])
    normalizer = Normalizer(env.observation_space.shape, 1, args)
    normalizer.load_state_dict(checkpoint["normalizer"])
    env.close()
    folder = os.path.join(os.path.dirname(os.path.abspath(checkpoint["path"])), "eval")
    recorder = (
        VideoRecorder(
            os.path.join(folder, "videos", f"step-{checkpoint['global_step']}"), env.metadata.get("render_fps", 30)
        )
        if args.capture_video
        else None
    )
    returns = evaluate(
        Policy(agent, normalizer, space, bins, device),
        args.env_id,
        args.eval_episodes,
        1_000_000 + 1000 * args.seed,
        sample=args.eval_sample,
        recorder=recorder,
    )
    if recorder is not None:
        recorder.close()
    step, how = checkpoint["global_step"], "sampled actions" if args.eval_sample else "deterministic actions"
    writer = SummaryWriter(folder)
    writer.add_scalar("eval/episodic_return", np.mean(returns), step)
    writer.add_scalar("eval/episodic_return_std", np.std(returns), step)
    writer.close()
    print(
        f"eval of {checkpoint['path']} (step {step}, {how}): mean return {np.mean(returns):.1f} +- "
        f"{np.std(returns):.1f} over {len(returns)} episodes"
    )
    return returns


def start_tracking(args: Args, run_path: str, wandb_id: str | None) -> str:
    """`--track`: CleanRL's Weights & Biases run: the tensorboard scalars mirrored, the Args as its config, the code
    saved, named like the run directory, kept in `<run>/wandb`. A resume continues the same W&B run (its id is in
    the checkpoint). The event files are not copied into the W&B run (save=False), so tensorboard sees them once."""
    import wandb

    wandb.tensorboard.patch(root_logdir=run_path, save=False)  # before the SummaryWriter exists
    run = wandb.init(
        project=args.wandb_project_name,
        entity=args.wandb_entity,
        config=vars(args),
        dir=run_path,
        name=os.path.basename(run_path),
        id=wandb_id,
        resume="allow",
        save_code=True,
    )
    return run.id


def main(args: Args, checkpoint: dict | None = None):
    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    num_iterations = args.total_timesteps // batch_size
    bins = args.bins if args.actions == "discrete" else None

    if args.eval_only:
        return evaluate_checkpoint(args, checkpoint)
    if checkpoint is None:
        run_name = args.run_name or f"{args.env_id.replace('/', '_')}__{args.exp_name}__{args.seed}__{int(time.time())}"
        run_path = os.path.join(args.run_dir, run_name)
    else:
        run_path = os.path.dirname(os.path.abspath(checkpoint["path"]))
    lock = lock_run_dir(run_path, "--resume" if checkpoint else "--run-dir")  # before any work; held until we exit
    ckpt_path = os.path.join(run_path, "checkpoint.pt")
    if checkpoint is None:
        start_fresh(run_path)

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    # SAME_STEP autoreset: the step that ends an episode returns the reset observation and puts the last
    # one in info["final_obs"], so a truncated episode can be bootstrapped from V(final_obs) in place.
    # copy=False: the returned observations are normalised into a new array at once, so no copy of them is needed.
    envs = gym.vector.SyncVectorEnv(
        [make_env(args.env_id, render=args.capture_video and i == 0) for i in range(args.num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
        copy=False,
    )
    space = envs.single_action_space
    obs_dim, action_dim = envs.single_observation_space.shape[0], space.shape[0]
    agent = Agent(obs_dim, action_dim, bins).to(device)
    optimizer = torch.optim.Adam(
        agent.parameters(), lr=args.learning_rate, eps=1e-5, foreach=True
    )  # same bits, fewer ops
    normalizer = Normalizer(envs.single_observation_space.shape, args.num_envs, args)
    policy = Policy(agent, normalizer, space, bins, device)
    noise_rng = np.random.default_rng(args.seed)
    eval_seed = 1_000_000 + 1000 * args.seed  # apart from the training envs' seeds

    @torch.no_grad()
    def value_fn(x):
        return agent.get_value(torch.as_tensor(normalizer.obs(x), device=device)).cpu().numpy()

    start_iteration, global_step = 1, 0
    next_eval = args.eval_every or None
    recent_returns = deque(maxlen=10)
    if checkpoint is not None:
        agent.load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        normalizer.load_state_dict(checkpoint["normalizer"])
        random.setstate(checkpoint["rng"]["python"])
        np.random.set_state(checkpoint["rng"]["numpy"])
        torch.set_rng_state(checkpoint["rng"]["torch"])
        noise_rng.bit_generator.state = checkpoint["rng"]["noise"]
        start_iteration, global_step = checkpoint["iteration"] + 1, checkpoint["global_step"]
        next_eval = checkpoint["next_eval"]
        recent_returns.extend(checkpoint["recent_returns"])
        print(f"resuming {run_path} at update {start_iteration}, step {global_step}")
    # MuJoCo and Box2D states cannot be saved and restored exactly, so a resumed run starts new episodes (from
    # seeds that depend on the step); the episode in flight at the checkpoint is dropped. What learns (model,
    # optimiser, normalisation statistics, RNGs, step counters) continues exactly.
    next_obs, _ = envs.reset(seed=args.seed + global_step)
    normalizer.returns[:] = 0.0
    next_obs = normalizer.obs(next_obs, update=True)
    next_done = np.zeros(args.num_envs, dtype=bool)

    wandb_id = start_tracking(args, run_path, checkpoint and checkpoint.get("wandb_id")) if args.track else None
    # purge_step hides any events a crashed process wrote after the checkpoint: no duplicated steps
    writer = SummaryWriter(run_path, purge_step=global_step + 1 if checkpoint is not None else None)
    if checkpoint is None:
        table = {
            **vars(args),
            "batch_size": batch_size,
            "minibatch_size": minibatch_size,
            "num_iterations": num_iterations,
        }
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in table.items()))
    recorder = (
        VideoRecorder(
            os.path.join(run_path, "videos"),
            envs.envs[0].metadata.get("render_fps", 30),
            checkpoint.get("video_episode", 0) if checkpoint else 0,
        )
        if args.capture_video
        else None
    )
    if recorder is not None and recorder.recording():
        recorder.frame(envs.envs[0].render())
    print(
        f"{run_path}: {num_iterations} updates x {batch_size} steps = {num_iterations * batch_size} steps, "
        f"minibatch {minibatch_size}, {args.env_id}, {args.actions} actions{f' ({bins} bins)' if bins else ''}, {device}"
    )

    def run_evaluation():
        returns = evaluate(policy, args.env_id, args.eval_episodes, eval_seed)
        writer.add_scalar("eval/episodic_return", np.mean(returns), global_step)
        writer.add_scalar("eval/episodic_return_std", np.std(returns), global_step)
        print(
            f"eval at step {global_step}: mean return {np.mean(returns):.1f} +- {np.std(returns):.1f} "
            f"over {len(returns)} episodes",
            flush=True,
        )

    args_dict = asdict(args)

    def snapshot(iteration):
        """The full learning state at an update boundary: what a resume continues from."""
        return {
            "script": SCRIPT,
            "version": CHECKPOINT_VERSION,
            "args": args_dict,
            "wandb_id": wandb_id,
            "video_episode": recorder.episode if recorder is not None else 0,
            "iteration": iteration,
            "global_step": global_step,
            "next_eval": next_eval,
            "model": cloned(agent.state_dict()),
            "optimizer": cloned(optimizer.state_dict()),
            "normalizer": cloned(normalizer.state_dict()),
            "rng": {
                "python": random.getstate(),
                "numpy": np.random.get_state(),
                "torch": torch.get_rng_state(),
                "noise": noise_rng.bit_generator.state,
            },
            "recent_returns": list(recent_returns),
        }

    def save(state):
        save_checkpoint(state, ckpt_path)
        saved.append(state["iteration"])

    saved = [checkpoint["iteration"]] if checkpoint is not None else []  # the updates on disk, the last one last

    def diverged(what):
        """Non-finite numbers: stop, with the state before this update (finite weights) as the checkpoint."""
        save(state)
        print(
            f"{SCRIPT}.py: non-finite {what} at update {iteration}, step {global_step}; saved the state before this "
            f"update to {ckpt_path}; stopping",
            file=sys.stderr,
        )
        sys.exit(EXIT_NON_FINITE)

    # rollout storage in numpy (a numpy row write costs a fraction of a torch one), seen as tensors without a copy
    obs = np.zeros((args.num_steps, args.num_envs, obs_dim), np.float32)
    actions = np.zeros((args.num_steps, args.num_envs, action_dim), np.int64 if bins else np.float32)
    logprobs, rewards, dones, values = (np.zeros((args.num_steps, args.num_envs), np.float32) for _ in range(4))

    # Ctrl-C or SIGTERM (a cluster's time limit or preemption): finish the update, checkpoint, exit 130
    start_time, start_step = time.time(), global_step
    state = snapshot(start_iteration - 1)
    iteration = start_iteration - 1
    quiet_writer_thread()
    try:
        with StopRequest() as stop:
            for iteration in range(start_iteration, num_iterations + 1):
                frac = 1.0 - (iteration - 1.0) / num_iterations
                lr = frac * args.learning_rate if args.anneal_lr else args.learning_rate
                optimizer.param_groups[0]["lr"] = lr

                with (
                    torch.inference_mode()
                ):  # the rollout's forward passes are data, not graph: no autograd bookkeeping
                    for step in range(args.num_steps):
                        global_step += args.num_envs
                        obs[step], dones[step] = next_obs, next_done
                        x = torch.from_numpy(next_obs).to(device)
                        action, logprob = agent.act(x)
                        values[step] = agent.get_value(x).cpu().numpy()
                        actions[step], logprobs[step] = action.cpu().numpy(), logprob.cpu().numpy()

                        raw_obs, raw_reward, terminations, truncations, infos = envs.step(policy.to_env(action))
                        next_done = np.logical_or(terminations, truncations)
                        # VecNormalize order: statistics from the clean reward and the new observation, then N(0, sigma^2)
                        # noise on top of the normalised reward (the paper's placement)
                        reward = normalizer.reward(raw_reward, next_done)
                        if args.reward_noise_std > 0:
                            reward = reward + noise_rng.normal(0.0, args.reward_noise_std, size=reward.shape)
                        next_obs = normalizer.obs(raw_obs, update=True)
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

                b_obs, b_actions = (
                    torch.from_numpy(obs).reshape(-1, obs_dim),
                    torch.from_numpy(actions).reshape(-1, action_dim),
                )
                b_logprobs, b_advantages = torch.from_numpy(logprobs).reshape(-1), advantages.reshape(-1)
                b_returns, b_values = returns.reshape(-1), torch.from_numpy(values).reshape(-1)

                sums, n_minibatches = {}, 0
                b_inds = np.arange(batch_size)
                for epoch in range(args.update_epochs):
                    np.random.shuffle(b_inds)
                    for start in range(0, batch_size, minibatch_size):
                        mb = torch.as_tensor(b_inds[start : start + minibatch_size])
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
                        what = (
                            None
                            if torch.isfinite(loss)
                            else first_non_finite(agent, optimizer) or f"loss ({loss.item()})"
                        )
                        if what is None:
                            loss.backward()
                            grad_norm = nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                            what = None if torch.isfinite(grad_norm) else f"gradient norm ({grad_norm.item()})"
                        if what is not None:  # checked before the step: the weights are still finite
                            diverged(f"{what} in epoch {epoch + 1}")
                        optimizer.step()
                        for k, v in stats.items():  # summed on the device: no host sync per minibatch
                            sums[k] = sums.get(k, 0.0) + v
                        n_minibatches += 1
                # a finite loss and gradient can still step to inf (a huge learning rate): the weights are checked too
                if (bad := first_non_finite(agent, optimizer)) is not None:
                    diverged(f"{bad} after the update's last step")
                sums = {k: float(v) for k, v in sums.items()}
                if not bins:
                    sums.pop("reverse_loss")  # a Gaussian has densities, not probabilities: no reverse loss

                y_pred, y_true = b_values.numpy(), b_returns.numpy()
                var_y = np.var(y_true)
                explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y
                sign_change_rate = 100.0 * sums.pop("sign_changes") / max(sums.pop("nonzero_advantages"), 1)
                sps = int((global_step - start_step) / (time.time() - start_time))

                writer.add_scalar("charts/learning_rate", lr, global_step)
                for k, v in sums.items():
                    writer.add_scalar(f"losses/{k}", v / n_minibatches, global_step)
                writer.add_scalar("losses/explained_variance", explained_var, global_step)
                writer.add_scalar("charts/adv_sign_change_rate", sign_change_rate, global_step)
                writer.add_scalar("charts/SPS", sps, global_step)
                if not bins:
                    writer.add_scalar("charts/action_std", agent.log_std.exp().mean().item(), global_step)
                mean10 = f"{np.mean(recent_returns):.1f}" if recent_returns else "n/a"
                print(
                    f"update {iteration}/{num_iterations}  step {global_step}  SPS {sps}  return(last 10) {mean10}  "
                    f"actor {sums['actor_loss'] / n_minibatches:.4f}  value {sums['value_loss'] / n_minibatches:.4f}  "
                    f"sign-change {sign_change_rate:.1f}%",
                    flush=True,
                )
                if iteration == num_iterations or (next_eval is not None and global_step >= next_eval):
                    run_evaluation()
                    next_eval = next_eval and (global_step // args.eval_every + 1) * args.eval_every
                writer.flush()

                state = snapshot(iteration)
                if args.checkpoint_every and iteration % args.checkpoint_every == 0:
                    save(state)
                if stop:
                    if saved[-1:] != [iteration]:
                        save(state)
                    print(f"\ninterrupted; saved the state after update {iteration} to {ckpt_path}", file=sys.stderr)
                    sys.exit(EXIT_INTERRUPTED)
                if (
                    args.stop_after_updates
                    and iteration - start_iteration + 1 >= args.stop_after_updates
                    and iteration < num_iterations
                ):
                    save(state)
                    print(f"stopped after {args.stop_after_updates} updates; continue with --resume {ckpt_path}")
                    break
            if iteration == num_iterations:
                save(state)
                if args.save_model:
                    model_path = os.path.join(run_path, "model.pt")  # portable: torch.load(model_path)["model"]
                    torch.save(
                        {
                            "script": SCRIPT,
                            "version": CHECKPOINT_VERSION,
                            "kind": "model",
                            "args": asdict(args),
                            "global_step": global_step,
                            "model": agent.state_dict(),
                            "normalizer": normalizer.state_dict(),
                        },
                        model_path,
                    )
                    print(f"model saved to {model_path}")
            writer.close()
    except (
        WriteError,
        OSError,
    ) as e:  # a full disk, a failing or read-only mount: one line; the last checkpoint stands
        why = e if isinstance(e, WriteError) else f"cannot write to {run_path!r}: {e.strerror or e}"
        print(f"{SCRIPT}.py: error: {why}", file=sys.stderr)
        sys.exit(EXIT_IO_ERROR)
    finally:
        if recorder is not None:
            recorder.close()
        envs.close()
        with contextlib.suppress(OSError):
            writer.close()
        if args.track:
            import wandb

            wandb.finish()
        os.close(lock)
    return run_path


if __name__ == "__main__":
    main(*parse_args())
