"""Paired throughput: our scripts against the reference implementations a user would otherwise pick.

    python benchmark/paired_sps.py --cleanrl-dir PATH --out paired_sps.md    # every setting, 3 rounds

PATH is a checkout of vwxyzjn/cleanrl or its bare git directory; the pinned commit's files are copied into the cache.

What runs, each peer UNMODIFIED in a side virtualenv the benchmark builds under --cache-dir (never in this
environment), ours with this interpreter from the repository:
  atari-ppo          Breakout (BreakoutNoFrameskip-v4), 8 envs x 128 steps, 4 minibatches x 4 epochs:
                     sppo_atari.py (SPPO defaults, and --alpha 1 --beta 0 = PPO; each --env-backend when the script
                     has one), CleanRL ppo_atari.py, SB3 PPO (CnnPolicy, AtariWrapper + VecFrameStack(4), rl-zoo3's
                     Atari hyperparameters)
  atari-a2c          Breakout, 16 envs x 5 steps, TF-style RMSprop (eps 1e-5), logged every 20 updates:
                     sa2c_atari.py (SA2C, and A2C), SB3 A2C as rl-zoo3 runs it on Atari
  hopper-ppo         Hopper-v4, 1 env x 2048 steps, 32 minibatches x 10 epochs, observation + reward normalisation:
                     sppo_continuous_discrete.py (DSPPO, and Gaussian PPO), CleanRL ppo_continuous_action.py,
                     SB3 PPO (MlpPolicy + VecNormalize)
  halfcheetah-a2c    HalfCheetah-v4, 4 envs x 8 steps, TF-style RMSprop, logged every 100 updates:
                     sa2c_continuous_discrete.py (DSA2C, and Gaussian A2C), SB3 A2C (MlpPolicy + VecNormalize)
  atari-env-ceiling  the rollout loop with a zero-cost policy (uniform random actions), 8 and 32 envs, 1 thread and
                     every core: our vector env (sppo_atari.make_vector_env, each backend) vs CleanRL's make_env in a
                     SyncVectorEnv as CleanRL builds it

How: one invocation runs A B C ... A B C ... for --rounds rounds (machine noise then hits every implementation alike),
each run a fixed step budget. A run's SPS is the steps between its first and its last logged update divided by the
wall time between them, so start-up (imports, env creation) and the first update are not counted: tensorboard's
event times of charts/SPS for ours and CleanRL; for SB3 a KVWriter on SB3's own logger (no callback), stamped at
each dump, from the first dump that follows a training phase. Every process gets the same --threads
(OMP_NUM_THREADS, MKL_NUM_THREADS, torch threads, and our Atari envs' --env-threads) and the CPU unless --cuda.
The table gives each implementation's median SPS and, per pair, the median over rounds of the per-round ratio
ours / theirs with its min-max.

    python benchmark/paired_sps.py --only atari-ppo --dry-run            # the commands, in order, nothing run
    python benchmark/paired_sps.py --profile sppo_atari                  # where one update's time goes, in-process
"""

import argparse
import ast
import contextlib
import datetime
import functools
import glob
import hashlib
import importlib.metadata
import json
import os
import platform
import shlex
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from dataclasses import dataclass

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CLEANRL_REPO = "vwxyzjn/cleanrl"
CLEANRL_COMMIT = "fe8d8a03c41a7ef5b523e2e354bd01c363e786bb"  # 2026-04-20, "docs: fix PPO title, ..." (#549)
# the two scripts, and the package ppo_atari.py imports its Atari wrappers from (since #505 it no longer needs SB3)
CLEANRL_FILES = ("cleanrl/ppo_atari.py", "cleanrl/ppo_continuous_action.py")
CLEANRL_FILES += ("cleanrl_utils/__init__.py", "cleanrl_utils/atari_wrappers.py")
SB3_VERSION = "2.9.2"
# Exact pins, so that a rerun measures the same code. torch==2.13.0 resolves to the CPU wheel on this project's
# machines; an open range would pull a multi-GB CUDA build.
VENVS = {
    # CleanRL's own era: gymnasium 0.29 (its ResizeObservation / GrayScaleObservation / FrameStack), ale-py 0.9,
    # numpy 1.x; opencv for those wrappers, imageio for gymnasium 0.29's MuJoCo envs (CleanRL's extras pin both)
    "cleanrl": "torch==2.13.0 gymnasium==0.29.1 ale-py==0.9.1 numpy==1.26.4 mujoco==3.1.6 "
    "opencv-python-headless==4.10.0.84 imageio==2.37.0 tyro==1.0.16 tensorboard==2.21.0".split(),
    # SB3 on the same env libraries as ours (this environment's versions): the difference measured is SB3 itself;
    # imageio and packaging are what gymnasium 1.x's MuJoCo envs import (its [mujoco] extra)
    "sb3": f"torch==2.13.0 stable-baselines3=={SB3_VERSION} gymnasium==1.4.0 ale-py==0.12.1 numpy==2.4.6 mujoco==4.0.1 "
    "opencv-python-headless==5.0.0.93 imageio==2.38.2 packaging==26.2".split(),
}


# ------------------------------------------------------------------------------------------------
# The workloads: WORKLOADS below, one entry per setting, its rows in order. A command is one string, split as a shell
# would, with {geometry} (the flags the entry's implementations share, written once) and {steps} (the budget) filled
# in; SB3's config and hyperparameters are spelled key:value, as rl-zoo3's --hyperparams.
# ------------------------------------------------------------------------------------------------
@dataclass
class Run:
    setting: str
    impl: str  # the row's label
    ours: bool
    argv: list
    metric: str  # "tb": tensorboard charts/SPS under run_dir; "sb3": the driver's stamps; "ceiling": its JSON
    venv: str = None  # None: this interpreter
    cwd_is_run_dir: bool = False  # CleanRL writes runs/ under its working directory
    threads: int = None  # None: --threads (the env ceiling runs at its own counts)


@dataclass
class Context:
    """What a workload's commands are filled in with: one setting at one thread count."""

    setting: str
    geometry: object  # the workload's
    steps: int
    threads: int
    cuda: bool
    paths: dict  # paths_for()'s: the side venvs' interpreters, CleanRL's files, the drivers

    def flags(self, command):  # the budget goes into the geometry, the geometry into the command
        return shlex.split(command.format(geometry=self.geometry.format(steps=self.steps), steps=self.steps))

    def device(self):
        return ["--cuda"] if self.cuda else ["--no-cuda"]

    def cleanrl_script(self, name):
        return os.path.join(self.paths["cleanrl_root"], "cleanrl", name)


@dataclass
class Ours:
    """One of our scripts: a row per variant (its name -> the flags it adds), an Atari script's per env backend."""

    script: str
    command: str  # the script's flags
    variants: dict

    def runs(self, ctx):
        runs = []
        for name, variant in self.variants.items():
            label = f"ours: {self.script}.py" + (f" {variant}" if variant else "") + f" ({name})"
            for backend in backends(self.script):
                extra = []
                if backend is not None:
                    extra = ["--env-backend", backend]
                    if backend != "gymnasium" and "--env-threads" in help_text(self.script):  # the thread pool's size
                        extra += ["--env-threads", str(ctx.threads)]
                flags = [*ctx.flags(f"{self.command} {variant}"), *extra, *ctx.device(), "--checkpoint-every", "0"]
                argv = [sys.executable, os.path.join(ROOT, f"{self.script}.py"), *flags]
                runs.append(Run(ctx.setting, label + (f" [{backend}]" if backend else ""), True, argv, "tb"))
        return runs


@dataclass
class CleanRL:
    """A CleanRL script, unmodified, through the launcher."""

    script: str
    command: str  # the script's flags

    def runs(self, ctx):
        p, label = ctx.paths, f"CleanRL {self.script}"
        argv = [p["cleanrl_python"], p["launcher"], ctx.cleanrl_script(self.script), *ctx.flags(self.command)]
        return [Run(ctx.setting, label, False, argv + ctx.device(), "tb", venv="cleanrl", cwd_is_run_dir=True)]


@dataclass
class SB3:
    """SB3 through SB3_DRIVER."""

    # the driver's: algo, atari (AtariWrapper + CnnPolicy, else VecNormalize + MlpPolicy), env_id, n_envs,
    # log_interval, and its options linear_schedules and rmsprop_tf
    config: str
    hyperparams: str  # the algorithm's keyword arguments

    def runs(self, ctx):
        cfg = {"threads": ctx.threads, "device": "cuda" if ctx.cuda else "cpu", "seed": 1, "steps": ctx.steps}
        cfg.update(key_values(self.config), kwargs=key_values(self.hyperparams))
        argv = [ctx.paths["sb3_python"], ctx.paths["sb3_driver"], cfg]
        return [Run(ctx.setting, f"SB3 {SB3_VERSION} {cfg['algo']}", False, argv, "sb3", venv="sb3")]


def key_values(text):
    """'n_steps:128 ent_coef:0.01 env_id:Hopper-v4' -> {'n_steps': 128, 'ent_coef': 0.01, 'env_id': 'Hopper-v4'}: a
    value is a Python literal where it reads as one, else a string."""
    out = {}
    for item in text.split():
        key, value = item.split(":", 1)
        with contextlib.suppress(ValueError, SyntaxError):
            value = ast.literal_eval(value)
        out[key] = value
    return out


@dataclass
class Ceiling:
    """CEILING_DRIVER on one stack: "ours" (sppo_atari's vector env, a row per env backend) or "cleanrl" (CleanRL
    ppo_atari.py's make_env, in a SyncVectorEnv as that script builds it)."""

    stack: str

    def runs(self, ctx):
        p, cfg = ctx.paths, dict(ctx.geometry, steps=ctx.steps, threads=ctx.threads, stack=self.stack)
        if self.stack == "cleanrl":
            cfg.update(cleanrl_root=p["cleanrl_root"], script=ctx.cleanrl_script("ppo_atari.py"))
            argv = [p["cleanrl_python"], p["ceiling_driver"], cfg]
            label = "CleanRL ppo_atari.make_env + SyncVectorEnv"
            return [Run(ctx.setting, label, False, argv, "ceiling", venv="cleanrl", threads=ctx.threads)]
        runs = []
        for backend in backends("sppo_atari"):
            how = f"make_vector_env [{backend}]" if backend else "make_env + SyncVectorEnv (SAME_STEP)"
            argv = [sys.executable, p["ceiling_driver"], dict(cfg, root=ROOT, backend=backend or "gymnasium")]
            runs.append(Run(ctx.setting, "ours: sppo_atari " + how, True, argv, "ceiling", threads=ctx.threads))
        return runs


@dataclass
class Workload:
    """One setting: a table of the report."""

    title: str  # the report's heading
    steps: int  # the default budget (--steps)
    log_period: int  # steps between two logged updates: a run needs 3 (SB3 drops a first dump that precedes training)
    geometry: object  # the flags its implementations share ({steps}: the budget); the ceiling's: its driver's config
    impls: tuple  # its rows, in this order
    thread_sweep: bool = False  # each implementation at 1 thread and at every core (threads-major), not at --threads


# The default budgets are sized so that every setting, 3 rounds, takes about 20-25 min on 2 idle cores (an estimate
# from the SPS the README reports, not a measured run time), each run still logging 4-5 updates (3-4 measured
# intervals). "--alpha 1 --beta 0" makes our scripts plain PPO / A2C; SB3 runs with rl-zoo3's hyperparameters.
WORKLOADS = {
    "atari-ppo": Workload(
        "Breakout (BreakoutNoFrameskip-v4), PPO: 8 envs x 128 steps, 4 minibatches x 4 epochs",
        steps=5120,
        log_period=8 * 128,
        geometry="--num-envs 8 --num-steps 128 --num-minibatches 4 --update-epochs 4 --total-timesteps {steps}",
        impls=(
            Ours("sppo_atari", "--env-id Breakout {geometry} --seed 1", {"SPPO": "", "PPO": "--alpha 1 --beta 0"}),
            CleanRL("ppo_atari.py", "--env-id BreakoutNoFrameskip-v4 {geometry} --seed 1"),
            SB3(  # VecFrameStack(4) on the AtariWrapper; rl-zoo3's lin_2.5e-4 and lin_0.1: linear_schedules
                "algo:PPO atari:True env_id:BreakoutNoFrameskip-v4 n_envs:8 log_interval:1 linear_schedules:True",
                "n_steps:128 n_epochs:4 batch_size:256 learning_rate:2.5e-4 clip_range:0.1 ent_coef:0.01 vf_coef:0.5",
            ),
        ),
    ),
    "atari-a2c": Workload(
        "Breakout, A2C: 16 envs x 5 steps, TF-style RMSprop (eps 1e-5), logged every 20 updates",
        steps=6400,
        log_period=16 * 5 * 20,
        geometry="--num-envs 16 --num-steps 5 --total-timesteps {steps} --log-every 20",
        impls=(
            Ours("sa2c_atari", "--env-id Breakout {geometry} --seed 1", {"SA2C": "", "A2C": "--alpha 1 --beta 0"}),
            SB3(  # rmsprop_tf: SB3's RMSpropTFLike (eps 1e-5), as rl-zoo3 runs A2C on Atari
                "algo:A2C atari:True env_id:BreakoutNoFrameskip-v4 n_envs:16 log_interval:20 rmsprop_tf:True",
                "n_steps:5 ent_coef:0.01 vf_coef:0.25",
            ),
        ),
    ),
    "hopper-ppo": Workload(
        "Hopper-v4, PPO: 1 env x 2048 steps, 32 minibatches x 10 epochs, obs + reward normalisation",
        steps=10240,
        log_period=2048,
        geometry="--num-envs 1 --num-steps 2048 --num-minibatches 32 --update-epochs 10 --total-timesteps {steps}",
        impls=(
            Ours(
                "sppo_continuous_discrete",
                "--env-id Hopper {geometry} --eval-every 0 --eval-episodes 1 --seed 1",
                {"DSPPO": "", "PPO": "--actions gaussian --alpha 1 --beta 0"},
            ),
            CleanRL("ppo_continuous_action.py", "--env-id Hopper-v4 {geometry} --seed 1"),
            SB3(
                "algo:PPO atari:False env_id:Hopper-v4 n_envs:1 log_interval:1",
                "n_steps:2048 batch_size:64 n_epochs:10",
            ),
        ),
    ),
    "halfcheetah-a2c": Workload(
        "HalfCheetah-v4, A2C: 4 envs x 8 steps, TF-style RMSprop, obs + reward normalisation, logged every 100 updates",
        steps=16000,
        log_period=4 * 8 * 100,
        geometry="--num-envs 4 --num-steps 8 --total-timesteps {steps} --log-every 100",
        impls=(
            Ours(
                "sa2c_continuous_discrete",
                "--env-id HalfCheetah {geometry} --eval-every 0 --eval-episodes 1 --seed 1",
                {"DSA2C": "", "A2C": "--actions gaussian --alpha 1 --beta 0"},
            ),
            SB3("algo:A2C atari:False env_id:HalfCheetah-v4 n_envs:4 log_interval:100 rmsprop_tf:True", "n_steps:8"),
        ),
    ),
    "atari-env-ceiling": Workload(
        "Breakout rollout loop, random actions (no policy): env steps/s",
        steps=4096,
        log_period=32,  # it logs no updates: the floor of --steps, 3 x 32 env steps, is 3 steps of its 32 envs
        geometry=dict(env_id="BreakoutNoFrameskip-v4", num_envs=[8, 32]),
        impls=(Ceiling("ours"), Ceiling("cleanrl")),
        thread_sweep=True,
    ),
}
SETTINGS = tuple(WORKLOADS)
DEFAULT_STEPS = {s: w.steps for s, w in WORKLOADS.items()}

PROFILE_SCRIPTS = {  # script -> its default profile run: a few updates in the paper's geometry
    "sppo_atari": ["--total-timesteps", "4096"],
    "sa2c_atari": ["--total-timesteps", "8000"],
    "sppo_continuous_discrete": ["--total-timesteps", "8192", "--eval-every", "0", "--eval-episodes", "1"],
    "sa2c_continuous_discrete": ["--total-timesteps", "3200", "--eval-every", "0", "--eval-episodes", "1"],
}


class BenchError(Exception):
    """Bad input or a broken peer: printed as one line, exit code 2."""


# ------------------------------------------------------------------------------------------------
# Helper programs written into the cache. They run in the side venvs, so they import nothing from here.
# ------------------------------------------------------------------------------------------------
CLEANRL_LAUNCHER = """\
# Written by benchmark/paired_sps.py. Runs an unmodified CleanRL script: ale-py 0.9 registers the ALE ids with
# gymnasium 0.29 only once imported, and the scripts import cleanrl_utils from the repository's root (this folder).
import os, runpy, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import ale_py  # noqa: F401
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""

SB3_DRIVER = """\
# Written by benchmark/paired_sps.py. Trains SB3 for a fixed number of steps; at each of SB3's logger dumps it
# records (steps so far, wall clock) through a KVWriter on SB3's own logger: no callback in the training loop.
import json, sys, time
cfg = json.loads(sys.argv[1])
import torch
torch.set_num_threads(cfg["threads"])
import ale_py
import gymnasium as gym
import stable_baselines3 as sb3
from stable_baselines3.common.env_util import make_atari_env, make_vec_env
from stable_baselines3.common.logger import KVWriter, Logger
from stable_baselines3.common.sb2_compat.rmsprop_tf_like import RMSpropTFLike
from stable_baselines3.common.vec_env import VecFrameStack, VecNormalize
gym.register_envs(ale_py)

points = []
class Stamp(KVWriter):
    def write(self, key_values, key_excluded, step=0):
        points.append((key_values["time/total_timesteps"], key_values["time/iterations"], time.time()))
    def close(self):
        pass

kwargs = dict(cfg["kwargs"])
if cfg["atari"]:  # rl-zoo3: AtariWrapper (make_atari_env), then a 4-frame stack; CnnPolicy
    env, policy = VecFrameStack(make_atari_env(cfg["env_id"], n_envs=cfg["n_envs"], seed=cfg["seed"]), n_stack=4), "CnnPolicy"
else:  # the normalisation our scripts and CleanRL do, SB3's way
    env, policy = VecNormalize(make_vec_env(cfg["env_id"], n_envs=cfg["n_envs"], seed=cfg["seed"]), gamma=0.99), "MlpPolicy"
if cfg.get("linear_schedules"):  # rl-zoo3's lin_2.5e-4 and lin_0.1
    lr, clip = kwargs.pop("learning_rate"), kwargs.pop("clip_range")
    kwargs.update(learning_rate=lambda f: f * lr, clip_range=lambda f: f * clip)
if cfg.get("rmsprop_tf"):
    kwargs["policy_kwargs"] = dict(optimizer_class=RMSpropTFLike, optimizer_kwargs=dict(eps=1e-5))
model = getattr(sb3, cfg["algo"])(policy, env, seed=cfg["seed"], device=cfg["device"], verbose=0, **kwargs)
model.set_logger(Logger(None, [Stamp()]))
model.learn(cfg["steps"], log_interval=cfg["log_interval"])
with open(cfg["out"], "w") as f:
    json.dump({"points": points}, f)
"""

CEILING_DRIVER = """\
# Written by benchmark/paired_sps.py. Steps a vector env with uniform random actions (a zero-cost policy) and
# reports env steps/s for each env count, after a short warm-up.
import json, os, sys, time
cfg = json.loads(sys.argv[1])
import numpy as np
import gymnasium as gym
if cfg["stack"] == "cleanrl":  # CleanRL's make_env, in a SyncVectorEnv as its ppo_atari.py builds it
    import ale_py, runpy  # noqa: F401
    sys.path.insert(0, cfg["cleanrl_root"])
    make_env = runpy.run_path(cfg["script"], run_name="cleanrl_ppo_atari")["make_env"]
    def make(n):
        return gym.vector.SyncVectorEnv([make_env(cfg["env_id"], i, False, "ceiling") for i in range(n)])
else:
    sys.path.insert(0, cfg["root"])
    import inspect, sppo_atari
    def make(n):
        if hasattr(sppo_atari, "make_vector_env"):
            params = inspect.signature(sppo_atari.make_vector_env).parameters
            extra = {k: v for k, v in (("seed", 1), ("backend", cfg["backend"]), ("threads", cfg["threads"])) if k in params}
            return sppo_atari.make_vector_env(cfg["env_id"], n, **extra)
        return gym.vector.SyncVectorEnv([sppo_atari.make_env(cfg["env_id"]) for _ in range(n)],
                                        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
out = {}
for n in cfg["num_envs"]:
    envs = make(n)
    envs.reset(seed=1)
    rng, actions = np.random.default_rng(1), envs.single_action_space.n
    for _ in range(20):
        envs.step(rng.integers(actions, size=n))
    k = max(1, cfg["steps"] // n)
    start = time.perf_counter()
    for _ in range(k):
        envs.step(rng.integers(actions, size=n))
    out[str(n)] = k * n / (time.perf_counter() - start)
    envs.close()
with open(cfg["out"], "w") as f:
    json.dump(out, f)
"""


# ------------------------------------------------------------------------------------------------
# The plan: which runs, in which order
# ------------------------------------------------------------------------------------------------
_HELP = {}  # script -> its --help text, help_text()'s cache


def help_text(script):
    """The script's --help (cached): the benchmark passes a flag only where the script has it."""
    if script not in _HELP:
        cmd = [sys.executable, os.path.join(ROOT, f"{script}.py"), "--help"]
        p = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "COLUMNS": "200"})
        if p.returncode != 0:
            raise BenchError(f"{script}.py --help failed: {(p.stderr or p.stdout).strip().splitlines()[-1:]}")
        _HELP[script] = p.stdout
    return _HELP[script]


def backends(script):
    """Our Atari scripts' env backends, each a row; [None] (no flag passed) for a script without --env-backend (the
    MuJoCo scripts are not even asked)."""
    text = help_text(script) if script.endswith("atari") else ""
    if "--env-backend" not in text:
        return [None]
    # tyro prints the choices as {ale-vector,gymnasium}
    brace = text[text.index("--env-backend") :].split("{", 1)[1].split("}", 1)[0]
    return [b.strip() for b in brace.split(",") if b.strip()]


def plan(args, paths):
    """The runs in the order they execute: round-major, A B C ... A B C ..., settings in --only's order."""
    per_setting = {}
    for setting in args.only:
        w = WORKLOADS[setting]
        thread_counts = sorted({1, os.cpu_count() or 1}) if w.thread_sweep else [args.threads]
        contexts = [Context(setting, w.geometry, args.steps[setting], t, args.cuda, paths) for t in thread_counts]
        per_setting[setting] = [run for ctx in contexts for impl in w.impls for run in impl.runs(ctx)]
    return [(r, run) for r in range(args.rounds) for setting in args.only for run in per_setting[setting]]


def run_env(threads, cuda, venv):
    """The environment of every measured process: same threads; the CPU unless --cuda; nothing from this env's
    PYTHONPATH leaking into a side venv."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    if not cuda:
        env["CUDA_VISIBLE_DEVICES"] = ""
    if venv is not None:
        env.pop("PYTHONPATH", None)
        env["PYTHONNOUSERSITE"] = "1"
    return env


def shown(argv):
    return " ".join(shlex.quote(a if isinstance(a, str) else json.dumps(a)) for a in argv)


# ------------------------------------------------------------------------------------------------
# The side venvs and CleanRL's files
# ------------------------------------------------------------------------------------------------
def venv_dir(cache, name):
    digest = hashlib.sha1("\n".join(VENVS[name]).encode()).hexdigest()[:10]  # new pins -> a new venv
    return os.path.join(cache, f"venv-{name}-{digest}")


def venv_python(cache, name):
    return os.path.join(venv_dir(cache, name), "bin", "python")


def build_venv(cache, name):
    """Build the side venv once; a venv without its `.complete` marker (an interrupted build) is rebuilt."""
    path = venv_dir(cache, name)
    if os.path.exists(os.path.join(path, ".complete")):
        return
    for stale in glob.glob(os.path.join(cache, f"venv-{name}-*")):  # older pins' venvs: about 1 GB each
        shutil.rmtree(stale, ignore_errors=True) if os.path.isdir(stale) else os.remove(stale)
    os.makedirs(cache, exist_ok=True)
    log = path + ".build.log"
    print(f"building the {name} venv at {path} ({' '.join(VENVS[name])}); log: {log}", flush=True)
    with open(log, "w") as f:
        # the venv's own python, not this environment's: nothing installed here is seen there
        for cmd in (
            [sys.executable, "-m", "venv", path],
            [os.path.join(path, "bin", "python"), "-m", "pip", "install", "--no-input", *VENVS[name]],
        ):
            if subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=run_env(1, True, name)).returncode != 0:
                raise BenchError(f"building the {name} venv failed ({shown(cmd[:4])} ...); see {log}")
    with open(os.path.join(path, ".complete"), "w") as f:
        f.write("\n".join(VENVS[name]) + "\n")


def venv_version(cache, name, package):
    cmd = [venv_python(cache, name), "-c", f"import importlib.metadata as m; print(m.version({package!r}))"]
    p = subprocess.run(cmd, capture_output=True, text=True, env=run_env(1, False, name))
    return p.stdout.strip() or "?"


def cleanrl_root(cache, commit):
    return os.path.join(cache, f"cleanrl-{commit[:12]}")


def fetch_cleanrl(cache, source, commit):
    """Copy the pinned commit's files into the cache from a checkout or a bare git dir (or, without --cleanrl-dir
    and with no copy cached yet, download them by the commit's hash where the network allows). Returns how the
    commit was established."""
    dest = cleanrl_root(cache, commit)
    files, how = {}, commit
    if source is None:
        if all(os.path.isfile(os.path.join(dest, f)) for f in CLEANRL_FILES):
            with open(os.path.join(dest, "COMMIT")) as f:
                return f.read().strip()
        try:
            import urllib.request

            for f in CLEANRL_FILES:
                url = f"https://raw.githubusercontent.com/{CLEANRL_REPO}/{commit}/{f}"
                with urllib.request.urlopen(url, timeout=30) as reply:
                    files[f] = reply.read()
        except OSError as e:
            raise BenchError(
                f"CleanRL's scripts are not in the cache and could not be downloaded ({type(e).__name__}): "
                f"pass --cleanrl-dir PATH (a checkout of {CLEANRL_REPO} or its bare git dir holding "
                f"commit {commit[:7]})"
            ) from None
    elif not os.path.isdir(source):
        raise BenchError(f"--cleanrl-dir {source!r} is not a directory")
    else:
        git_dir = source if os.path.isfile(os.path.join(source, "HEAD")) else os.path.join(source, ".git")
        for f in CLEANRL_FILES:
            if os.path.exists(git_dir):
                p = subprocess.run(["git", "--git-dir", git_dir, "show", f"{commit}:{f}"], capture_output=True)
                if p.returncode != 0:
                    raise BenchError(
                        f"--cleanrl-dir {source!r}: no {f} at commit {commit[:7]} "
                        f"({p.stderr.decode(errors='replace').strip().splitlines()[-1:] or 'git failed'})"
                    )
                files[f] = p.stdout
            else:  # a plain copy of the files: the commit cannot be checked
                if not os.path.isfile(os.path.join(source, f)):
                    raise BenchError(f"--cleanrl-dir {source!r} has no {f} (and is not a git repository)")
                with open(os.path.join(source, f), "rb") as fh:
                    files[f] = fh.read()
                how = f"unverified (files copied from {source}, not a git repository)"
    for f, data in files.items():
        os.makedirs(os.path.dirname(os.path.join(dest, f)), exist_ok=True)
        with open(os.path.join(dest, f), "wb") as fh:
            fh.write(data)
    with open(os.path.join(dest, "COMMIT"), "w") as fh:
        fh.write(how + "\n")
    return how


def paths_for(cache, commit):
    root = cleanrl_root(cache, commit)
    return {
        "cleanrl_root": root,
        "launcher": os.path.join(root, "launch.py"),
        "cleanrl_python": venv_python(cache, "cleanrl"),
        "sb3_python": venv_python(cache, "sb3"),
        "sb3_driver": os.path.join(cache, "sb3_driver.py"),
        "ceiling_driver": os.path.join(cache, "ceiling_driver.py"),
    }


def write_helpers(paths):
    for key, text in (("launcher", CLEANRL_LAUNCHER), ("sb3_driver", SB3_DRIVER), ("ceiling_driver", CEILING_DRIVER)):
        os.makedirs(os.path.dirname(paths[key]), exist_ok=True)
        with open(paths[key], "w") as f:
            f.write(text)


# ------------------------------------------------------------------------------------------------
# Measuring one run
# ------------------------------------------------------------------------------------------------
def sps_between(points):
    """(steps, wall time) points -> steps/s between the first and the last one."""
    if len(points) < 2:
        raise BenchError(f"only {len(points)} update(s) logged: raise --steps so that a run logs at least 2")
    (s0, t0), (s1, t1) = points[0], points[-1]
    if t1 <= t0 or s1 <= s0:
        raise BenchError("logged updates without progress in steps or time")
    return (s1 - s0) / (t1 - t0)


def tb_points(run_dir):
    """(step, wall time) of every charts/SPS event under run_dir."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    files = glob.glob(os.path.join(run_dir, "**", "events.out.tfevents.*"), recursive=True)
    if len(files) != 1:
        raise BenchError(f"expected one tensorboard events file under {run_dir}, found {len(files)}")
    acc = EventAccumulator(files[0], size_guidance={"scalars": 0})
    acc.Reload()
    if "charts/SPS" not in acc.Tags()["scalars"]:
        raise BenchError(f"no charts/SPS in {files[0]}")
    return [(e.step, e.wall_time) for e in acc.Scalars("charts/SPS")]


def sb3_points(raw):
    """SB3's stamps -> (steps, time), from the first dump after a training phase: with log_interval 1 the first dump
    comes after the first rollout, before any training, so it is dropped (its warm-up is not counted)."""
    return [(s, t) for s, it, t in raw["points"] if it > 1]


def measure(run, run_dir, log, args):
    """Run one process; its SPS (a dict {num_envs: steps/s} for the ceiling)."""
    os.makedirs(run_dir, exist_ok=True)
    argv = list(run.argv)
    out = os.path.join(run_dir, "result.json")
    if run.metric in ("sb3", "ceiling"):
        argv[-1] = json.dumps({**argv[-1], "out": out})
    if run.metric == "tb" and not run.cwd_is_run_dir:
        argv += ["--run-dir", os.path.join(run_dir, "runs")]
    env = run_env(run.threads or args.threads, args.cuda, run.venv)
    with open(log, "w") as f:
        p = subprocess.run(argv, cwd=run_dir, stdout=f, stderr=subprocess.STDOUT, env=env)
    if p.returncode != 0:
        raise BenchError(f"exit code {p.returncode}; see {log}")
    if run.metric == "tb":
        return sps_between(tb_points(run_dir))
    with open(out) as f:
        raw = json.load(f)
    if run.metric == "sb3":
        return sps_between(sb3_points(raw))
    return {int(k): v for k, v in raw.items()}


# ------------------------------------------------------------------------------------------------
# The table
# ------------------------------------------------------------------------------------------------
def ratio_stats(ours, theirs):
    """Per-round ratios ours/theirs (rounds where both ran) -> (median, min, max), or None."""
    ratios = [o / t for o, t in zip(ours, theirs) if o is not None and t is not None and t > 0]
    if not ratios:
        return None
    return statistics.median(ratios), min(ratios), max(ratios)


def fmt_sps(values):
    vals = [v for v in values if v is not None]
    if not vals:
        return "failed"
    failed = f", {len(values) - len(vals)} failed" if len(vals) < len(values) else ""
    return f"{statistics.median(vals):,.0f} ({min(vals):,.0f}–{max(vals):,.0f}{failed})"


def fmt_ratio(stats):
    return "–" if stats is None else f"{stats[0]:.2f} ({stats[1]:.2f}–{stats[2]:.2f})"


def table(setting, rows, results):
    """Markdown for one setting (one condition). rows: [(impl, ours)], results: {impl: [sps per round]}."""
    theirs = [impl for impl, is_ours in rows if not is_ours]
    unit = "env steps/s" if setting == "atari-env-ceiling" else "SPS"
    head = f"| implementation | {unit}, median (min–max) | " + " | ".join(f"ours / {t}" for t in theirs) + " |"
    lines = [head, "|" + "---|" * (2 + len(theirs))]
    for impl, is_ours in rows:
        cells = [fmt_ratio(ratio_stats(results[impl], results[t])) if is_ours else "" for t in theirs]
        lines.append(f"| {impl} | {fmt_sps(results[impl])} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def report(args, results, rows, meta):
    """The whole markdown: header (machine, versions, method), then a table per setting (and per condition)."""
    out = ["## Paired throughput: ours vs CleanRL and SB3", "", *(f"- {k}: {v}" for k, v in meta.items()), ""]
    for setting in args.only:
        out += [f"### {setting}: {WORKLOADS[setting].title}", ""]
        if setting == "atari-env-ceiling":
            out += [
                f"{args.steps[setting]:,} env steps per measurement after 20 warm-up steps, {args.rounds} rounds; "
                "each process measures 8 then 32 envs, at the thread count named (not --threads).",
                "",
            ]
            for n, threads in sorted(results[setting]):
                out += [f"{n} envs, {threads} thread{'s' if threads > 1 else ''}:", ""]
                out += [table(setting, rows[setting], results[setting][n, threads]), ""]
        else:
            out += [f"{args.steps[setting]:,} steps per run, {args.rounds} rounds.", ""]
            out += [table(setting, rows[setting], results[setting][None]), ""]
    return "\n".join(out)


def git(*a):
    p = subprocess.run(["git", "-C", ROOT, *a], capture_output=True, text=True)
    return p.stdout.rstrip("\n") if p.returncode == 0 else ""


def machine_meta(args, cleanrl_how, sb3_version, load_start):
    cpu = ""
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "")
    dirty = [line[3:] for line in git("status", "--porcelain").splitlines() if line[3:].endswith(".py")]
    commit = git("rev-parse", "HEAD").strip() or "unknown"
    ours = commit + (f" + uncommitted changes to {', '.join(dirty)}" if dirty else "")
    load = f"{os.getloadavg()[0]:.2f}" if hasattr(os, "getloadavg") else "?"
    return {
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": f"{os.cpu_count()} CPUs ({cpu or platform.processor() or '?'}), {platform.system()} {platform.release()}; "
        f"1-min load average {load_start:.2f} at the start, {load} at the end",
        "threads": f"{args.threads} per process (OMP_NUM_THREADS, MKL_NUM_THREADS, torch threads, our --env-threads); "
        f"device: {'CUDA' if args.cuda else 'CPU'}",
        "ours": f"commit {ours}; Python {platform.python_version()}, {our_versions()}",
        "CleanRL": f"{CLEANRL_REPO} at {cleanrl_how}; venv: {' '.join(VENVS['cleanrl'])}",
        "SB3": f"stable-baselines3 {sb3_version}; venv: {' '.join(VENVS['sb3'])}",
        "SPS": "steps between a run's first and last logged update / wall time between them (start-up and the first "
        "update excluded): tensorboard event times of charts/SPS for ours and CleanRL; for SB3 a KVWriter on "
        "its logger stamping each dump (no callback), from the first dump after a training phase",
    }


def our_versions():
    out = []
    for pkg in ("torch", "gymnasium", "ale-py", "mujoco", "numpy"):
        with contextlib.suppress(Exception):
            out.append(f"{pkg} {importlib.metadata.version(pkg)}")
    return ", ".join(out)


def run_benchmark(args):
    cache = os.path.expanduser(args.cache_dir)
    paths = paths_for(cache, args.cleanrl_commit)
    runs = plan(args, paths)
    if args.dry_run:
        for r, run in runs:
            threads = run.threads or args.threads
            env = f"OMP_NUM_THREADS={threads} MKL_NUM_THREADS={threads}"
            env += "" if args.cuda else " CUDA_VISIBLE_DEVICES="
            print(f"[round {r + 1}] {run.setting} | {run.impl} | {env} {shown(run.argv)}")
        return 0

    needs = {run.venv for _, run in runs if run.venv}
    cleanrl_how = fetch_cleanrl(cache, args.cleanrl_dir, args.cleanrl_commit) if "cleanrl" in needs else "(not run)"
    write_helpers(paths)
    for name in sorted(needs):
        build_venv(cache, name)
    sb3_version = venv_version(cache, "sb3", "stable-baselines3") if "sb3" in needs else SB3_VERSION

    # logs and run dirs of this invocation only: its own folder, so that two invocations never share one
    os.makedirs(os.path.join(cache, "runs"), exist_ok=True)
    work = tempfile.mkdtemp(prefix=time.strftime("%Y%m%d-%H%M%S-"), dir=os.path.join(cache, "runs"))
    results = defaultdict(lambda: defaultdict(lambda: defaultdict(lambda: [None] * args.rounds)))
    rows = defaultdict(list)
    for _, run in runs:
        if (run.impl, run.ours) not in rows[run.setting]:
            rows[run.setting].append((run.impl, run.ours))
    failures = 0
    load_start = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{len(runs)} runs, {args.rounds} rounds; logs under {work}", flush=True)
    for i, (r, run) in enumerate(runs):
        tag = f"r{r + 1}_{i:03d}_{run.setting}"
        head = f"[round {r + 1}/{args.rounds}] {run.setting} | {run.impl}"
        start = time.time()
        try:
            value = measure(run, os.path.join(work, tag), os.path.join(work, tag + ".log"), args)
        except BenchError as e:
            failures += 1
            print(f"{head}: FAILED: {e}", flush=True)
            continue
        if run.metric == "ceiling":  # one value per env count, each its own table
            for n, v in value.items():
                results[run.setting][(n, run.threads)][run.impl][r] = v
            per_count = ", ".join(f"{n} envs {v:,.0f}" for n, v in value.items())
            shown_value = f"{per_count} env steps/s at {run.threads} thr"
        else:
            results[run.setting][None][run.impl][r] = value
            shown_value = f"{value:,.0f} SPS"
        print(f"{head}: {shown_value} ({time.time() - start:.0f} s)", flush=True)

    text = report(args, results, rows, machine_meta(args, cleanrl_how, sb3_version, load_start))
    print("\n" + text)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            f.write(text + "\n")
        print(f"\nwritten to {args.out}")
    return 1 if failures else 0


# ------------------------------------------------------------------------------------------------
# --seed-batches: 30 seeds as seed batches (--num-seeds) against the same 30 seeds as single runs
# ------------------------------------------------------------------------------------------------
@dataclass
class SeedBatchWorkload:
    title: str
    script: str
    flags: str  # every run's, seeds and budget aside
    steps: int  # the budget of each seed


SEED_BATCH_WORKLOADS = {
    "swimmer-dsppo-seeds": SeedBatchWorkload(
        "DSPPO on Swimmer-v4 (issue 45's cell, short), SB3's PPO geometry: 1 env x 2048 steps, 32 minibatches of 64 x "
        "10 epochs, N(0, 0.05^2) reward noise",
        "sppo_continuous_discrete",
        "--env-id Swimmer --reward-noise-std 0.05 --alpha 0.5 --beta 50 --num-envs 1 --num-steps 2048 "
        "--num-minibatches 32 --update-epochs 10 --eval-every 0 --eval-episodes 1",
        6144,  # 3 updates: 2 measured intervals a run
    ),
    "lunar-dsa2c-seeds": SeedBatchWorkload(
        "DSA2C on LunarLanderContinuous-v3 (the A2C replication's cell, short): 4 envs x 8 steps, TF-style RMSprop, "
        "N(0, 0.05^2) reward noise, logged every 10 updates",
        "sa2c_continuous_discrete",
        "--env-id LunarLanderContinuous --reward-noise-std 0.05 --num-envs 4 --num-steps 8 --log-every 10 "
        "--eval-every 0 --eval-episodes 1",
        12800,  # 400 updates, 40 logged
    ),
}


def seed_batch_conditions(seeds):
    """-> [(label, lanes)]: a lane is a core and the runs it does one after another, each (first seed, seed count).
    The two 2-core conditions run a lane a core at once; the 1-core ones one lane, the other core idle."""
    half = seeds // 2
    return [
        (f"2 cores: 2 processes of {half} seeds", [(0, [(1, half)]), (1, [(half + 1, seeds - half)])]),
        (
            f"2 cores: {seeds} single runs, 2 at a time",
            [(0, [(s, 1) for s in range(1, half + 1)]), (1, [(s, 1) for s in range(half + 1, seeds + 1)])],
        ),
        (f"1 core: 1 process of {seeds} seeds", [(0, [(1, seeds)])]),
        (f"1 core: {seeds} single runs, one after another", [(0, [(s, 1) for s in range(1, seeds + 1)])]),
    ]


def run_lane(w, core, runs, work):
    """One core's runs, one after another (pinned with taskset where it exists). -> (seed-steps measured, seconds
    measured, seed-steps in all, wall seconds, the largest peak RSS in KiB): measured = between each run's first and
    last logged update (start-up and the first update excluded), as every setting here is measured."""
    measured_steps = measured_time = total = 0.0
    start, peak = time.time(), 0
    for first, n in runs:
        run_dir = os.path.join(work, f"core{core}_s{first}x{n}")
        argv = [sys.executable, os.path.join(ROOT, f"{w.script}.py"), *shlex.split(w.flags)]
        argv += ["--total-timesteps", str(w.steps), "--seed", str(first), "--num-seeds", str(n)]
        argv += ["--run-dir", run_dir, "--run-name", "s{seed}", "--checkpoint-every", "0"]
        if shutil.which("taskset"):
            argv = ["taskset", "-c", str(core), *argv]
        with open(run_dir + ".log", "w") as log:
            proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=run_env(1, False, None))
            _, status, usage = os.wait4(proc.pid, 0)
        proc.returncode = os.waitstatus_to_exitcode(status)
        if proc.returncode != 0:
            raise BenchError(f"exit code {proc.returncode}; see {run_dir}.log")
        peak = max(peak, usage.ru_maxrss)
        points = tb_points(os.path.join(run_dir, f"s{first}"))  # every seed of a batch logs at the same moments
        (s0, t0), (s1, t1) = points[0], points[-1]
        measured_steps, measured_time = measured_steps + n * (s1 - s0), measured_time + (t1 - t0)
        total += n * w.steps
    return measured_steps, measured_time, total, time.time() - start, peak


def run_condition(w, lanes, work):
    """The lanes at once, a thread each. -> (aggregate seed-steps/s measured, the same with start-up, peak RSS)."""
    import concurrent.futures

    with concurrent.futures.ThreadPoolExecutor(len(lanes)) as pool:
        done = list(pool.map(lambda lane: run_lane(w, lane[0], lane[1], work), lanes))
    rate = sum(m / t for m, t, *_ in done)  # lanes run side by side: their rates add up
    with_start = sum(total for _, _, total, _, _ in done) / max(wall for *_, wall, _ in done)
    return rate, with_start, max(peak for *_, peak in done)


def run_seed_batches(args):
    """Each workload's conditions interleaved, A B C D A B C D ..., --rounds rounds; the table: each condition's
    median aggregate seed-steps/s and, per round, batches / single runs on the same cores."""
    os.makedirs(os.path.expanduser(args.cache_dir), exist_ok=True)
    work = tempfile.mkdtemp(prefix="seed-batches-", dir=os.path.expanduser(args.cache_dir))
    load_start = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    conditions = seed_batch_conditions(args.num_seeds)
    out = ["## Seed batches: --num-seeds against the same seeds as single runs", ""]
    for name in args.seed_batches:
        w = SEED_BATCH_WORKLOADS[name]
        results = defaultdict(list)
        for r in range(args.rounds):
            for label, lanes in conditions:
                if args.dry_run:
                    print(f"[round {r + 1}] {name} | {label} | {lanes}")
                    continue
                t = time.time()
                folder = tempfile.mkdtemp(dir=work, prefix=f"{name}_r{r + 1}_")
                results[label].append(run_condition(w, lanes, folder))
                rate, with_start, peak = results[label][-1]
                print(f"[round {r + 1}/{args.rounds}] {name} | {label}: {rate:,.0f} seed-steps/s ({with_start:,.0f} "
                      f"with start-up), peak RSS {peak / 1024:,.0f} MiB ({time.time() - t:.0f} s)", flush=True)  # fmt: skip
        if args.dry_run:
            continue
        out += [f"### {name}: {w.title}", "", f"{args.num_seeds} seeds x {w.steps:,} steps each, {args.rounds} rounds.",
                "", "| condition | seed-steps/s, median (min–max) | with start-up | peak RSS of a process | "
                "batches / single runs, same cores |", "|---|---|---|---|---|"]  # fmt: skip
        for i, (label, _) in enumerate(conditions):
            rates = [x[0] for x in results[label]]
            ratio = ""
            if i % 2 == 0:
                ratio = fmt_ratio(ratio_stats(rates, [x[0] for x in results[conditions[i + 1][0]]]))
            peak = max(x[2] for x in results[label]) / 1024
            out.append(f"| {label} | {fmt_sps(rates)} | {fmt_sps([x[1] for x in results[label]])} | {peak:,.0f} MiB "
                       f"| {ratio} |")  # fmt: skip
        out.append("")
    if args.dry_run:
        return 0
    load = f"{os.getloadavg()[0]:.2f}" if hasattr(os, "getloadavg") else "?"
    out += [f"- commit {git('rev-parse', 'HEAD')}, {our_versions()}; {os.cpu_count()} CPUs, 1 thread a process"
            f"{', pinned with taskset' if shutil.which('taskset') else ''}; 1-min load {load_start:.2f} at the start, "
            f"{load} at the end", "- seed-steps/s: a lane's seed-steps between each run's first and last logged update "
            "over the time between them (start-up and the first update excluded), summed over the lanes that run at "
            "once; with start-up: all seed-steps over the condition's wall time"]  # fmt: skip
    text = "\n".join(out)
    print("\n" + text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
        print(f"\nwritten to {args.out}")
    return 0


# ------------------------------------------------------------------------------------------------
# --profile: where one update's time goes, in-process, the script unmodified
# ------------------------------------------------------------------------------------------------
CATEGORIES = (
    "env step",
    "rollout forward (no grad)",
    "training forward (network + loss)",
    "training backward",
    "optimizer (zero_grad, grad clip, step)",
    "logging (SummaryWriter)",
    "checkpoint (state copies, torch.save)",
    "evaluation",
    "rest (Python: storage, GAE, bookkeeping)",
)


class Profiler:
    """Wraps functions with timers. Time goes to the OUTERMOST timed call only (a forward inside the evaluation is
    evaluation; deepcopy inside an env step is env step), so categories never overlap and sum to at most the wall.
    Only calls after the training env's first reset count (before it: setup, reported apart)."""

    def __init__(self):
        self.totals = defaultdict(float)
        self.depth = 0
        self.window_start = None
        self.patches = []

    def timed(self, fn, category, on_return=None):
        @functools.wraps(fn)
        def wrapper(*a, **k):
            if self.depth:
                return fn(*a, **k)
            cat = category() if callable(category) else category
            self.depth += 1
            start = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self.depth -= 1
                if self.window_start is not None:  # before the first reset: setup, which profile() times as a whole
                    self.totals[cat] += time.perf_counter() - start
                if on_return is not None:
                    on_return()

        return wrapper

    def patch(self, owner, name, category, on_return=None):
        original = owner.__dict__[name] if isinstance(owner, type) else getattr(owner, name)
        if isinstance(original, (staticmethod, classmethod)):
            return
        self.patches.append((owner, name, original))
        setattr(owner, name, self.timed(original, category, on_return))

    def start_window(self):
        if self.window_start is None:
            self.window_start = time.perf_counter()

    def restore(self):
        for owner, name, original in reversed(self.patches):
            setattr(owner, name, original)
        self.patches.clear()


def forward_category():
    import torch

    return "training forward (network + loss)" if torch.is_grad_enabled() else "rollout forward (no grad)"


def instrument(prof, module):
    """Wrap the script's and the libraries' functions: nothing in the script is edited."""
    import copy

    import gymnasium as gym
    import torch
    from torch.utils.tensorboard import SummaryWriter

    def patch_env_class(cls):  # a class's own step and reset, once (marked)
        for name, category, on_return in (("step", "env step", None), ("reset", "setup: env reset", prof.start_window)):
            if name in cls.__dict__ and not getattr(cls.__dict__[name], "_paired_sps", False):
                prof.patch(cls, name, category, on_return)
                getattr(cls, name)._paired_sps = True

    patch_env_class(gym.vector.SyncVectorEnv)
    if hasattr(module, "make_vector_env"):  # the training env may be another class (the C++ backend's wrapper)
        make = module.make_vector_env

        def make_vector_env(*a, **k):
            envs = make(*a, **k)
            patch_env_class(type(envs))
            return envs

        prof.patches.append((module, "make_vector_env", make))
        module.make_vector_env = make_vector_env

    for name in ("forward", "hidden", "get_value", "get_logits_and_value", "dist", "act", "evaluate"):
        if name in module.Agent.__dict__:
            prof.patch(module.Agent, name, forward_category)
    for name in ("sppo_loss", "sa2c_loss"):
        if hasattr(module, name):
            prof.patch(module, name, "training forward (network + loss)")
    prof.patch(torch.Tensor, "backward", "training backward")
    optimizers = {torch.optim.Adam, torch.optim.RMSprop}
    optimizers |= {v for v in vars(module).values() if isinstance(v, type) and issubclass(v, torch.optim.Optimizer)}
    for cls in optimizers:
        if "step" in cls.__dict__:
            prof.patch(cls, "step", "optimizer (zero_grad, grad clip, step)")
    prof.patch(torch.optim.Optimizer, "zero_grad", "optimizer (zero_grad, grad clip, step)")
    prof.patch(torch.nn.utils, "clip_grad_norm_", "optimizer (zero_grad, grad clip, step)")
    for name in ("add_scalar", "add_scalars", "add_text", "add_histogram", "flush", "close"):
        prof.patch(SummaryWriter, name, "logging (SummaryWriter)")
    prof.patch(torch, "save", "checkpoint (state copies, torch.save)")
    prof.patch(copy, "deepcopy", "checkpoint (state copies, torch.save)")
    if hasattr(module, "get_env_state"):
        prof.patch(module, "get_env_state", "checkpoint (state copies, torch.save)")
    # the checksummed, fsynced write around torch.save; and the NaN guard's look at the weights after each update
    import symrl_utils.run  # the scripts write checkpoints through symrl_utils.run.RunDir

    prof.patch(symrl_utils.run, "save_checkpoint", "checkpoint (state copies, torch.save)")
    if hasattr(module, "first_non_finite"):
        prof.patch(module, "first_non_finite", "optimizer (zero_grad, grad clip, step)")
    import symrl_utils.seeds  # a seed-stacked network's clip and weight check (the continuous scripts)

    prof.patch(symrl_utils.seeds, "clip_grad_norm", "optimizer (zero_grad, grad clip, step)")
    if hasattr(module, "non_finite_seed"):
        prof.patch(module, "non_finite_seed", "optimizer (zero_grad, grad clip, step)")
    if callable(getattr(module, "evaluate", None)):
        prof.patch(module, "evaluate", "evaluation")


def profile(script, argv, threads, cuda=False):
    """Run `script`'s main() in-process with every timer in place. Returns a dict: seconds per category inside the
    window (first env reset -> main's return), the window, setup, main's whole wall time, updates."""
    import torch

    sys.path.insert(0, ROOT)
    module = importlib.import_module(script)
    old_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    flags = [a.split("=")[0] for a in argv if a.startswith("--")]
    defaults = PROFILE_SCRIPTS[script]
    base = [x for i in range(0, len(defaults), 2) if defaults[i] not in flags for x in defaults[i : i + 2]]
    prof = Profiler()
    with tempfile.TemporaryDirectory() as tmp:
        device = [] if "--cuda" in flags or "--no-cuda" in flags else ["--cuda" if cuda else "--no-cuda"]
        shown_argv = [*base, *argv, *device]
        try:
            parsed = module.parse_args([*shown_argv, "--run-dir", tmp])
        except SystemExit as e:
            raise BenchError(f"--profile-args rejected by {script}.py (exit {e.code}): see its message above") from None
        args = parsed[0]
        updates = args.total_timesteps // (args.num_envs * args.num_steps)
        try:
            instrument(prof, module)
            start = time.perf_counter()
            with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):  # the script's progress lines
                module.main(*parsed)
            end = time.perf_counter()
        finally:
            prof.restore()
            torch.set_num_threads(old_threads)
    if prof.window_start is None:
        raise BenchError(f"{script}: the training env's reset was not seen; cannot time the updates")
    window = end - prof.window_start
    evaluates = callable(getattr(module, "evaluate", None))
    cats = {c: prof.totals.get(c, 0.0) for c in CATEGORIES[:-1] if c != "evaluation" or evaluates}
    cats[CATEGORIES[-1]] = window - sum(cats.values())  # the rest: what no timer saw
    return {
        "script": script,
        "argv": shown_argv,
        "categories": cats,
        "window": window,
        "wall": end - start,
        "setup": prof.window_start - start,
        "updates": updates,
        "steps": updates * args.num_envs * args.num_steps,
        "threads": threads,
    }


def profile_table(res):
    n, w = res["updates"], res["window"]
    lines = [
        f"{res['script']}.py {shown(res['argv'])}",
        f"{n} updates, {res['steps']:,} steps in {w:.2f} s ({res['steps'] / w:,.0f} SPS) at {res['threads']} "
        f"thread(s); setup up to the end of the first env reset (excluded): {res['setup']:.2f} s",
        "",
        "| where | s per update | % of wall |",
        "|---|---|---|",
        *(f"| {c} | {v / n:.4f} | {100 * v / w:.1f} |" for c, v in res["categories"].items()),
        f"| total | {w / n:.4f} | 100.0 |",
    ]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------------
def parse_steps(text):
    """'5120' (every setting) or 'atari-ppo=5120,hopper-ppo=8192' -> {setting: steps}."""
    steps = dict(DEFAULT_STEPS)
    if text is None:
        return steps
    for part in text.split(","):
        name, _, value = part.rpartition("=")
        if name and name not in SETTINGS:
            raise BenchError(f"--steps: unknown setting {name!r} (choose from {', '.join(SETTINGS)})")
        try:
            n = int(value)
        except ValueError:
            raise BenchError(f"--steps: {value!r} is not an integer") from None
        if n < 1:
            raise BenchError(f"--steps: must be >= 1 (got {n})")
        for s in [name] if name else SETTINGS:
            steps[s] = n
    return steps


class Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not argparse's usage block
        raise BenchError(message)


def parse_args(argv=None):
    p = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--cleanrl-dir",
        help="a checkout of vwxyzjn/cleanrl, or its bare git dir, holding --cleanrl-commit "
        "(needed once: the files are copied into the cache)",
    )
    p.add_argument("--cleanrl-commit", default=CLEANRL_COMMIT, help="CleanRL commit to run (default: %(default)s)")
    p.add_argument(
        "--cache-dir",
        default="~/.cache/symmetric_rl/paired_sps",
        help="side venvs, CleanRL's files, the last invocation's logs (default: %(default)s)",
    )
    p.add_argument(
        "--only",
        default=",".join(SETTINGS),
        help=f"comma-separated settings, run in this order: {', '.join(SETTINGS)} (default: all)",
    )
    p.add_argument("--rounds", type=int, default=3, help="interleaved rounds, >= 3 (default: %(default)s)")
    p.add_argument(
        "--steps",
        help="steps per run: N for every setting, or SETTING=N,... (defaults: "
        + ", ".join(f"{k}={v}" for k, v in DEFAULT_STEPS.items())
        + "; atari-env-ceiling: env steps per count)",
    )
    p.add_argument("--threads", type=int, default=2, help="threads of every process (default: %(default)s)")
    p.add_argument("--cuda", action="store_true", help="use CUDA in every implementation (default: the CPU)")
    p.add_argument("--out", help="also write the markdown table to this file (default: print only)")
    p.add_argument("--dry-run", action="store_true", help="print the commands in order, run nothing, build nothing")
    p.add_argument(
        "--profile",
        metavar="SCRIPT",
        help=f"instead: time one of our scripts' updates by category ({', '.join(PROFILE_SCRIPTS)})",
    )
    p.add_argument(
        "--profile-args",
        default="",
        help='extra flags for the profiled script, one string (e.g. "--num-envs 2 --total-timesteps 512")',
    )
    p.add_argument(
        "--seed-batches",
        metavar="NAMES",
        help=f"instead: --num-seeds batches against single runs, comma-separated ({', '.join(SEED_BATCH_WORKLOADS)})",
    )
    p.add_argument("--num-seeds", type=int, default=30, help="with --seed-batches: seeds a condition (default: 30)")
    args = p.parse_args(argv)
    if args.seed_batches is not None:
        args.seed_batches = [s.strip() for s in args.seed_batches.split(",") if s.strip()]
        for s in args.seed_batches:
            if s not in SEED_BATCH_WORKLOADS:
                raise BenchError(f"--seed-batches: unknown {s!r} (choose from {', '.join(SEED_BATCH_WORKLOADS)})")
        if args.num_seeds < 2:
            raise BenchError(f"--num-seeds must be >= 2 (got {args.num_seeds})")
    args.only = [s.strip() for s in args.only.split(",") if s.strip()]
    for s in args.only:
        if s not in SETTINGS:
            raise BenchError(f"--only: unknown setting {s!r} (choose from {', '.join(SETTINGS)})")
    if not args.only:
        raise BenchError("--only: no setting given")
    if args.rounds < 3:
        raise BenchError(f"--rounds must be >= 3 (got {args.rounds}): a median and a range need at least 3")
    if args.profile is not None and args.profile not in PROFILE_SCRIPTS:
        raise BenchError(f"--profile {args.profile!r}: choose from {', '.join(PROFILE_SCRIPTS)}")
    if args.threads < 1:
        raise BenchError(f"--threads must be >= 1 (got {args.threads})")
    args.steps = parse_steps(args.steps)
    for s in args.only:
        period = WORKLOADS[s].log_period
        if args.steps[s] < 3 * period:
            raise BenchError(
                f"--steps: {s} needs at least {3 * period} (3 logged updates of {period} steps), got {args.steps[s]}"
            )
    return args


def main(argv=None):
    try:
        args = parse_args(argv)
        if args.profile:
            print(profile_table(profile(args.profile, shlex.split(args.profile_args), args.threads, args.cuda)))
            return 0
        if args.seed_batches:
            return run_seed_batches(args)
        return run_benchmark(args)
    except BenchError as e:
        print(f"paired_sps.py: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
