"""Choose alpha and beta (or any flags) for a new environment: an Optuna search, resumable, whose winner is re-checked
on fresh seeds.

    python benchmark/tune.py --preset dsppo_beta_cpu                     # docs/tuning.md's example, CPU-sized
    python benchmark/tune.py --env-ids Hopper-v4 --space beta=log:0.1:20 alpha=0.25:1 -- --total-timesteps 200000
    python benchmark/tune.py --study-dir sweeps/tune/NAME --summary       # where a study stands

A trial sets the --space flags, runs the script once per (seed, env), each run an ordinary run directory under
STUDY/runs (tensorboard reads them), and scores each run by the mean of the last --last-n values of --tag
(default: the last 10 training episodes' returns). With several envs each score is normalised by its --target
ENV=LO:HI, (score - LO) / (HI - LO), as CleanRL's tuner does. Seeds are the pruning steps: after each seed the
trial reports the mean so far, and the median pruner (default) stops trials below the median of earlier ones.

The study is an SQLite file in the study folder: the same command continues a search killed at any point. A trial
that was running when its worker died (its heartbeat stopped) is marked failed and retried with the same values,
never counted twice; its runs resume from their checkpoints. `--workers N` runs N workers here, and a second tune.py
with the same --study-dir joins the study. `--slurm` submits an array of workers that join it through Optuna's
journal file (SQLite is not safe on a shared filesystem), or any RDB URL given with --storage.

Then the re-check, which a search alone cannot give: the best --recheck-top trials are run on --recheck-seeds fresh
seeds that the search never saw (1001, 1002, ...). The best trial's score is the maximum of noisy estimates, biased
upward; the fresh seeds are not. STUDY/tune.md reports both, with bootstrap intervals, P(best > runner-up) on the
fresh seeds, a plain sentence when the search's winner does not hold up, the importances, the command that
reproduces the best trial, and two figures (the objective over the trials, and against the first --space flag).
"""

import ast
import contextlib
import dataclasses
import hashlib
import importlib.util
import json
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path[:0] = [ROOT, HERE]
import report  # noqa: E402  (benchmark/report.py: the event-file reader)
import stats  # noqa: E402  (benchmark/stats.py: the bootstrap and P(X > Y))

from symrl_utils import cli  # noqa: E402

SCRIPTS = (
    "sppo_atari",
    "sa2c_atari",
    "sppo_continuous_discrete",
    "sa2c_continuous_discrete",
    "sppo_rlhf_imdb",
    "sppo_rlhf_tldr",
)
RLHF = ("sppo_rlhf_imdb", "sppo_rlhf_tldr")  # no environment: their runs take no --env-id
RECHECK_SEED0 = 1001  # fresh seeds are 1001, 1002, ...: disjoint from the search's 1..--seeds
HEARTBEAT_GRACE = 3  # a running trial whose heartbeat is older than this many intervals is stale (its worker died)
PRESETS = {
    # DSPPO's beta on InvertedPendulum-v4 at a CPU-sized budget: 8 trials x 2 seeds x 10,240 steps (20 updates of
    # 512 steps, where DSPPO is still learning, so beta matters), then the best 3 on 3 fresh seeds: about 25 runs of
    # 1-2 minutes each on one core
    "dsppo_beta_cpu": dict(
        script="sppo_continuous_discrete",
        env_ids=["InvertedPendulum-v4"],
        space=["beta=log:0.1:20"],
        n_trials=8,
        seeds=2,
        recheck_top=3,
        recheck_seeds=3,
        fixed=["--alpha", "0.5", "--total-timesteps", "10240", "--num-steps", "512", "--eval-every", "0"],
    ),
}


@dataclass
class Args:
    script: str = "sppo_continuous_discrete"
    """the script to tune: one of the six (sppo_atari, sa2c_atari, sppo_continuous_discrete, ...)"""
    env_ids: list[str] = field(default_factory=lambda: ["InvertedPendulum-v4"])
    """the env id(s) each trial runs on (none for the RLHF scripts); several are normalised by --target"""
    space: list[str] = field(default_factory=lambda: ["beta=log:0.1:20"])
    """the search space, one flag each: NAME=LO:HI (uniform), NAME=log:LO:HI (log-uniform, LO > 0), NAME=int:LO:HI,
    NAME=A,B,C (a choice)"""
    target: list[str] = field(default_factory=list)
    """ENV=LO:HI per env, to normalise the scores of several envs (CleanRL's target scores)"""
    n_trials: int = 20
    """the search's size: complete and pruned trials, over all workers"""
    seeds: int = 3
    """seeds per trial (1..N), the pruning steps"""
    tag: str = "charts/episodic_return"
    """the logged scalar a run is scored by"""
    last_n: int = 10
    """a run's score: the mean of the tag's last N values"""
    pruner: str = "median"
    """median (Optuna's MedianPruner after 3 trials) or none"""
    sampler: str = "tpe"
    """tpe (seeded) or random"""
    sampler_seed: int = 0
    """the sampler's seed"""
    recheck_top: int = 3
    """how many of the best trials are re-run on fresh seeds (0: no re-check)"""
    recheck_seeds: int = 5
    """fresh seeds per re-checked trial (1001, 1002, ...: never seen by the search)"""
    study_dir: str = ""
    """the study's folder: its SQLite file, runs/, tune.md, the figures (default: sweeps/tune/<script>)"""
    storage: str = ""
    """an Optuna storage URL instead of STUDY/study.db (e.g. postgresql://...), or journal:PATH for a journal file"""
    workers: int = 1
    """workers on this machine, each running one trial at a time, one thread per run"""
    seed_batch: bool = True
    """run a trial's seeds as one process (--num-seeds: each seed bit for bit its single run) where the script has
    it; its seeds then finish together, so the pruner cannot save a seed's run and is not asked (--no-seed-batch:
    seed by seed, pruned between seeds)"""
    slurm: bool = False
    """submit --workers array tasks that join the study (through a journal file unless --storage says otherwise)"""
    slurm_args: list[str] = field(default_factory=list)
    """more #SBATCH options, without their dashes (e.g. partition=cpu time=24:00:00 account=abc)"""
    heartbeat: float = 10.0
    """seconds between a running trial's heartbeats"""
    summary: bool = False
    """print where the study stands and exit"""
    preset: str = ""
    """a named setting (dsppo_beta_cpu), its values taking the place of the defaults"""
    worker: bool = False
    """(internal) run as one worker of an existing study: what --workers and --slurm start"""
    fixed: list[str] = field(default_factory=list)
    """flags passed to every run unchanged: write them after `--`"""


class TuneError(Exception):
    """Bad input: one line, exit 2, before any trial starts."""


# ------------------------------------------------------------------------------------------------
# The search space, checked against the script before anything runs
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Param:
    name: str  # the Args field (beta), whose flag is --beta
    kind: str  # float, log, int, choice
    low: float = 0.0
    high: float = 0.0
    choices: tuple = ()

    def suggest(self, trial):
        if self.kind == "choice":
            return trial.suggest_categorical(self.name, list(self.choices))
        if self.kind == "int":
            return trial.suggest_int(self.name, int(self.low), int(self.high))
        return trial.suggest_float(self.name, self.low, self.high, log=self.kind == "log")


def script_fields(script: str) -> set:
    """The fields of the script's Args dataclass, read from its source (ast): nothing of it is imported or run."""
    with open(os.path.join(ROOT, f"{script}.py")) as f:
        tree = ast.parse(f.read())
    args = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Args")
    return {n.target.id for n in args.body if isinstance(n, ast.AnnAssign) and isinstance(n.target, ast.Name)}


def parse_space(entries: list, known: set) -> list:
    params = []
    for entry in entries:
        name, sep, spec = entry.partition("=")
        name = name.strip().lstrip("-").replace("-", "_")
        if not sep or not name or not spec:
            raise TuneError(f"--space {entry!r}: write NAME=LO:HI, NAME=log:LO:HI, NAME=int:LO:HI or NAME=A,B,C")
        if name not in known:
            raise TuneError(f"--space {entry!r}: the script has no flag --{name.replace('_', '-')}")
        if "," in spec:
            params.append(Param(name, "choice", choices=tuple(spec.split(","))))
            continue
        parts = spec.split(":")
        kind = parts.pop(0) if parts[0] in ("log", "int") else "float"
        try:
            low, high = (float(v) for v in parts)
        except ValueError:
            raise TuneError(f"--space {entry!r}: the range must be two numbers, LO:HI") from None
        if not low < high:
            raise TuneError(f"--space {entry!r}: the range is empty ({low:g} is not below {high:g})")
        if kind == "log" and low <= 0:
            raise TuneError(f"--space {entry!r}: a log range must lie above 0 (it starts at {low:g})")
        params.append(Param(name, kind, low, high))
    if not params:
        raise TuneError("--space: give at least one flag to search")
    if len({p.name for p in params}) < len(params):
        raise TuneError("--space: a flag is given twice")
    return params


def logged_tags(script: str) -> set:
    """Every scalar tag the script can log: the string literals shaped like a tag in it and in symrl_utils/."""
    files = [os.path.join(ROOT, f"{script}.py")]
    files += [os.path.join(ROOT, "symrl_utils", f) for f in os.listdir(os.path.join(ROOT, "symrl_utils"))]
    tags = set()
    for path in files:
        if path.endswith(".py"):
            with open(path) as f:
                tags |= set(re.findall(r"[\"'f]([a-z_]+/[A-Za-z0-9_]+)[\"']", f.read()))
    return tags


def parse_targets(entries: list, env_ids: list) -> dict:
    targets = {}
    for entry in entries:
        env, _, spec = entry.partition("=")
        try:
            low, high = (float(v) for v in spec.split(":"))
        except ValueError:
            raise TuneError(f"--target {entry!r}: write ENV=LO:HI") from None
        if not low < high:
            raise TuneError(f"--target {entry!r}: LO must be below HI")
        targets[env] = (low, high)
    if len(env_ids) > 1 and set(env_ids) - set(targets):
        missing = ", ".join(sorted(set(env_ids) - set(targets)))
        raise TuneError(f"--target: several envs need each one's ENV=LO:HI to be normalised (missing: {missing})")
    return targets


def check(args: Args):
    """Everything that can be refused before any trial, in one line each. -> (params, targets)."""
    if args.script not in SCRIPTS:
        raise TuneError(f"--script {args.script!r}: one of {', '.join(SCRIPTS)}")
    if args.script in RLHF and args.env_ids:
        raise TuneError(f"--env-ids: {args.script} has no environment (pass --env-ids with no value)")
    if args.script not in RLHF and not args.env_ids:
        raise TuneError("--env-ids: give at least one env id")
    known = script_fields(args.script)
    params = parse_space(args.space, known)
    reserved = sorted({p.name for p in params} & {"seed", "env_id", "run_dir", "run_name", "resume", "num_seeds"})
    if reserved:
        raise TuneError(f"--space {reserved[0]}: the tuner sets --{reserved[0].replace('_', '-')} for every run")
    fixed_names = {t[2:].split("=")[0].replace("-", "_") for t in args.fixed if t.startswith("--")}
    clashes = sorted(fixed_names & ({p.name for p in params} | {"seed", "env_id", "run_dir", "run_name", "num_seeds"}))
    if clashes:
        raise TuneError(f"--{clashes[0].replace('_', '-')} after `--`: the tuner sets it for every run")
    if args.tag not in logged_tags(args.script):
        raise TuneError(f"--tag {args.tag!r}: {args.script}.py never logs it")
    for name, value, lowest in (
        ("n-trials", args.n_trials, 1),
        ("seeds", args.seeds, 1),
        ("last-n", args.last_n, 1),
        ("recheck-top", args.recheck_top, 0),
        ("recheck-seeds", args.recheck_seeds, 1),
        ("workers", args.workers, 1),
    ):
        if value < lowest:
            raise TuneError(f"--{name} {value}: must be >= {lowest}")
    if args.pruner not in ("median", "none"):
        raise TuneError(f"--pruner {args.pruner!r}: median or none")
    args.seed_batch = args.seed_batch and "num_seeds" in known  # the continuous scripts have --num-seeds
    if args.sampler not in ("tpe", "random"):
        raise TuneError(f"--sampler {args.sampler!r}: tpe or random")
    if not args.heartbeat > 0:
        raise TuneError(f"--heartbeat {args.heartbeat}: must be > 0")
    journal = os.path.join(os.path.abspath(args.study_dir), "journal.log")
    if not args.storage and os.path.exists(journal) and not os.path.exists(os.path.join(args.study_dir, "study.db")):
        args.storage = "journal:" + journal  # a --slurm study: its re-check and --summary find it without --storage
    if args.slurm and not args.storage:
        args.storage = "journal:" + os.path.join(os.path.abspath(args.study_dir), "journal.log")
    if args.slurm and args.storage.startswith("sqlite"):
        raise TuneError("--storage: SQLite is not safe on a shared filesystem; with --slurm use journal:PATH or an RDB")
    return params, parse_targets(args.target, args.env_ids)


# ------------------------------------------------------------------------------------------------
# The study: created once, its identity (script, space, envs, seeds, tag) checked on every join
# ------------------------------------------------------------------------------------------------
def identity(args: Args) -> dict:
    return {
        "script": args.script,
        "space": sorted(args.space),
        "env_ids": list(args.env_ids),
        "seeds": args.seeds,
        "tag": args.tag,
        "last_n": args.last_n,
        "fixed": list(args.fixed),
        "target": sorted(args.target),
    }


def open_study(args: Args, create: bool):
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    if args.storage.startswith("journal:"):
        from optuna.storages.journal import JournalFileBackend

        storage = optuna.storages.JournalStorage(JournalFileBackend(args.storage.removeprefix("journal:")))
    else:
        storage = args.storage or f"sqlite:///{os.path.join(os.path.abspath(args.study_dir), 'study.db')}"
    sampler = (
        optuna.samplers.TPESampler(seed=args.sampler_seed)
        if args.sampler == "tpe"
        else optuna.samplers.RandomSampler(seed=args.sampler_seed)
    )
    pruner = optuna.pruners.MedianPruner(n_startup_trials=3) if args.pruner == "median" else optuna.pruners.NopPruner()
    name = os.path.basename(os.path.abspath(args.study_dir))
    if not create:
        if not args.storage and not os.path.exists(os.path.join(args.study_dir, "study.db")):
            raise TuneError(f"{args.study_dir!r} holds no study (no study.db; with another --storage, pass it)")
        try:
            study = optuna.load_study(study_name=name, storage=storage, sampler=sampler, pruner=pruner)
        except KeyError:
            raise TuneError(f"{args.study_dir!r} holds no study (start one without --summary)") from None
        return study
    study = optuna.create_study(
        study_name=name, storage=storage, sampler=sampler, pruner=pruner, direction="maximize", load_if_exists=True
    )
    # each process draws its own values: a resumed or joining worker seeded like the first would draw the first's
    # values again (TPE starts from seeded random draws); a new study's first worker stays reproducible
    joined = f"{len(study.trials)}:{socket.gethostname()}:{os.getpid()}" if study.trials or args.worker else ""
    seed = (
        int(hashlib.sha1(f"{args.sampler_seed}:{joined}".encode()).hexdigest()[:8], 16) if joined else args.sampler_seed
    )
    study.sampler = (
        optuna.samplers.TPESampler(seed=seed) if args.sampler == "tpe" else optuna.samplers.RandomSampler(seed=seed)
    )
    saved = study.user_attrs.get("identity")
    if saved is None:
        study.set_user_attr("identity", identity(args))
    elif saved != identity(args):
        differ = ", ".join(k for k in saved if saved[k] != identity(args).get(k))
        raise TuneError(
            f"{args.study_dir!r} holds a study of another setting ({differ} differ): use another "
            f"--study-dir, or the study's own: {shlex.join(saved['space'])} on {saved['script']}"
        )
    return study


# ------------------------------------------------------------------------------------------------
# One run of the script, and a trial's score
# ------------------------------------------------------------------------------------------------
def slug(values: dict) -> str:
    """A run folder's name part for a set of values: the same values (a retried trial) find the same runs."""
    text = "_".join(f"{k}{v:.6g}" if isinstance(v, float) else f"{k}{v}" for k, v in sorted(values.items()))
    return (
        re.sub(r"[^A-Za-z0-9_.-]", "", text)[:60]
        + "-"
        + hashlib.sha1(repr(sorted(values.items())).encode()).hexdigest()[:8]
    )


def run_command(args: Args, values: dict, env_id, seed: int, run_name: str) -> list:
    # the runs' interpreter: $PYTHON, as benchmark/run.sh reads it (e.g. another venv's python), else this one
    argv = [os.environ.get("PYTHON") or sys.executable, os.path.join(ROOT, f"{args.script}.py")]
    argv += ["--env-id", env_id] if env_id else []
    argv += ["--seed", str(seed)]
    for name, value in values.items():
        argv += [f"--{name.replace('_', '-')}", f"{value:.6g}" if isinstance(value, float) else str(value)]
    return argv + list(args.fixed) + ["--run-dir", os.path.join(args.study_dir, "runs"), "--run-name", run_name]


def die_with_parent():
    """In a run's process, before it starts: a SIGKILL of its worker kills it too (Linux's PR_SET_PDEATHSIG), so a
    retried trial never finds its run still holding the run directory's lock."""
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # 1: PR_SET_PDEATHSIG


class Stopped(Exception):
    """The worker was asked to stop (SIGTERM, SIGINT, Slurm's grace signal): its run checkpointed and exited."""


def run_name(values: dict, env_id, seed, args: Args) -> str:
    """A run's folder name under STUDY/runs: the same values (a retried trial) find the same runs."""
    return f"{slug(values)}__{env_id or args.script}__s{seed}"


def one_run(args: Args, values: dict, env_id, seed: int, stop: threading.Event) -> float:
    """The score of one run (cached in its folder's tune_score.json): the mean of the tag's last N values."""
    name = run_name(values, env_id, seed, args)
    folder = os.path.join(args.study_dir, "runs", name)
    if not os.path.exists(os.path.join(folder, "tune_score.json")):
        launch(args, run_command(args, values, env_id, seed, name), name, stop)
    return scored(args, folder, name)


def batch_runs(args: Args, values: dict, env_id, seeds: list, stop: threading.Event) -> list:
    """The scores of several seeds' runs from one --num-seeds process, each seed's folder named as `one_run` names
    it (so both ways find each other's runs). Seeds already scored are read; if the rest are not consecutive seeds,
    they run one by one."""
    runs = os.path.join(args.study_dir, "runs")
    todo = [
        s for s in seeds if not os.path.exists(os.path.join(runs, run_name(values, env_id, s, args), "tune_score.json"))
    ]
    if len(todo) > 1 and todo == list(range(todo[0], todo[0] + len(todo))):
        name = run_name(values, env_id, f"{todo[0]}-{todo[-1]}", args)  # the batch's own folder (what the script names)
        argv = run_command(args, values, env_id, todo[0], run_name(values, env_id, "{seed}", args))
        launch(args, argv + ["--num-seeds", str(len(todo))], name, stop)
    return [one_run(args, values, env_id, s, stop) for s in seeds]


def launch(args: Args, argv: list, name: str, stop: threading.Event):
    """Run the script (resuming STUDY/runs/NAME where it holds a checkpoint: a retried trial), logging to
    STUDY/logs/NAME.log; a stop request (SIGTERM) checkpoints it and raises Stopped."""
    folder = os.path.join(args.study_dir, "runs", name)
    if os.path.exists(os.path.join(folder, "checkpoint.pt")):  # a retried trial: the run resumes where it stopped
        argv = argv + ["--resume", folder]
    os.makedirs(os.path.join(args.study_dir, "logs"), exist_ok=True)
    log = os.path.join(args.study_dir, "logs", f"{name}.log")
    with open(log, "a") as f:
        f.write(f"# {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} {shlex.join(argv)}\n")
        f.flush()
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        proc = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT, env=env, preexec_fn=die_with_parent)
        while proc.poll() is None:
            if stop.wait(0.5):
                proc.send_signal(signal.SIGTERM)  # the script checkpoints at its next update and exits 130
                proc.wait()
                raise Stopped(name)
    if proc.returncode != 0:
        with open(log) as f:
            last = [line.strip() for line in f if line.strip() and not line.startswith("#")][-1:]
        raise RuntimeError(f"{name} exited {proc.returncode}: {last[0][:200] if last else 'no output'} (log: {log})")
    with open(os.path.join(folder, "tune_command.json"), "w") as f:  # what ran it (a batch: in the batch's folder)
        json.dump(argv, f)


def scored(args: Args, folder: str, name: str) -> float:
    """A finished run's score, computed once and cached in its folder's tune_score.json."""
    done = os.path.join(folder, "tune_score.json")
    if os.path.exists(done):
        with open(done) as f:
            return json.load(f)["score"]
    log = os.path.join(args.study_dir, "logs", f"{name}.log")
    try:
        _, series = report.open_run(folder)
    except ValueError as e:
        raise RuntimeError(f"{name}: {e} (log: {log})") from None
    values_logged = series(args.tag)[1]
    if len(values_logged) == 0:
        raise RuntimeError(f"{name} never logged {args.tag} (log: {log})")
    score = float(values_logged[-args.last_n :].mean())
    with open(done + ".tmp", "w") as f:
        json.dump({"score": score, "points": len(values_logged)}, f)
    os.replace(done + ".tmp", done)
    return score


def normalised(args: Args, targets: dict, env_id, score: float) -> float:
    if env_id in targets and len(args.env_ids) > 1:
        low, high = targets[env_id]
        return (score - low) / (high - low)
    return score


def seed_score(args, targets, values, seed, stop) -> float:
    """One seed's score over the envs: the mean of their (normalised) run scores."""
    envs = args.env_ids or [None]
    return float(np.mean([normalised(args, targets, e, one_run(args, values, e, seed, stop)) for e in envs]))


def seed_scores(args, targets, values, seeds, stop) -> list:
    """`seed_score` of every seed, each env's seeds as one batch (--seed-batch)."""
    per_env = [batch_runs(args, values, e, seeds, stop) for e in args.env_ids or [None]]
    return [float(np.mean([normalised(args, targets, e, r[i]) for e, r in zip(args.env_ids or [None], per_env)]))
            for i in range(len(seeds))]  # fmt: skip


# ------------------------------------------------------------------------------------------------
# A worker: ask, run seed by seed (pruning between seeds), tell; stale trials failed and retried
# ------------------------------------------------------------------------------------------------
@contextlib.contextmanager
def claim(study_dir: str):
    """An OS lock on STUDY/claim.lock: one worker at a time fails stale trials, counts and asks (SQLite's reads and
    writes are not one transaction, so two workers could otherwise both retry one lost trial, or take one waiting
    trial twice)."""
    import fcntl

    with open(os.path.join(study_dir, "claim.lock"), "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def fail_stale(study, args: Args):
    """Running trials whose heartbeat stopped (their worker was killed) -> failed, and the same values enqueued once."""
    import optuna
    from optuna.trial import TrialState

    now = time.time()
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        beat = t.user_attrs.get("heartbeat", t.datetime_start.timestamp() if t.datetime_start else now)
        every = t.user_attrs.get("heartbeat_every", args.heartbeat)  # its own worker's interval, not this one's
        if now - beat > HEARTBEAT_GRACE * every or gone(t.user_attrs.get("worker", "")):
            try:
                study._storage.set_trial_state_values(t._trial_id, state=TrialState.FAIL)
            except optuna.exceptions.UpdateFinishedTrialError:
                continue  # another worker failed it first, and enqueued its retry
            study.enqueue_trial(t.params, user_attrs={"retry_of": t.number}, skip_if_exists=False)
            print(
                f"trial {t.number} lost its worker (no heartbeat for {now - beat:.0f} s): failed, and retried",
                flush=True,
            )


def gone(worker: str) -> bool:
    """Whether a worker `host:pid` of this machine has exited (a worker elsewhere is judged by its heartbeat)."""
    host, _, pid = worker.rpartition(":")
    if host != socket.gethostname() or not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    with contextlib.suppress(OSError):  # a zombie (exited, not yet reaped by its parent) has exited too
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] == "Z"
    return False


def counted(study) -> int:
    from optuna.trial import TrialState

    states = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING, TrialState.WAITING)
    return len(study.get_trials(deepcopy=False, states=states))


def beat(study, trial_id: int, every: float, done: threading.Event):
    while not done.wait(every):
        with contextlib.suppress(Exception):  # a finished trial takes no more attributes
            study._storage.set_trial_user_attr(trial_id, "heartbeat", time.time())


def next_trial(study, args: Args, me: str):
    """The next trial to run (a retried one first), or None when the search has all its trials and none is running
    elsewhere. A worker whose count is reached waits while other workers' trials run: one of them may have lost its
    worker, and its retry then needs a taker."""
    from optuna.trial import TrialState

    while True:
        with claim(args.study_dir):
            fail_stale(study, args)
            waiting = study.get_trials(deepcopy=False, states=(TrialState.WAITING,))
            if waiting or counted(study) < args.n_trials:
                trial = study.ask()
                trial.set_user_attr("worker", me)
                trial.set_user_attr("heartbeat", time.time())
                trial.set_user_attr("heartbeat_every", args.heartbeat)
                return trial
            if not study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
                return None
        time.sleep(args.heartbeat)


def work(args: Args, params: list, targets: dict, stop: threading.Event) -> int:
    import optuna
    from optuna.trial import TrialState

    study = open_study(args, create=True)
    me, failures = f"{socket.gethostname()}:{os.getpid()}", 0
    while not stop.is_set():
        trial = next_trial(study, args, me)
        if trial is None:
            return 0
        values = {p.name: p.suggest(trial) for p in params}
        done = threading.Event()
        threading.Thread(target=beat, args=(study, trial._trial_id, args.heartbeat, done), daemon=True).start()
        scores, state = [], None
        try:
            if args.seed_batch:  # every seed at once: reported step by step as before, nothing left to prune
                for step, score in enumerate(seed_scores(args, targets, values, list(range(1, args.seeds + 1)), stop)):
                    scores.append(score)
                    trial.report(float(np.mean(scores)), step)
            else:
                for step, seed in enumerate(range(1, args.seeds + 1)):
                    scores.append(seed_score(args, targets, values, seed, stop))
                    trial.report(float(np.mean(scores)), step)
                    if step + 1 < args.seeds and trial.should_prune():
                        state = TrialState.PRUNED
                        break
            done.set()
            trial.set_user_attr("seed_scores", scores)
            if state == TrialState.PRUNED:
                study.tell(trial, state=TrialState.PRUNED)
            else:
                study.tell(trial, float(np.mean(scores)))
        except Stopped:
            done.set()
            with contextlib.suppress(optuna.exceptions.UpdateFinishedTrialError):
                study._storage.set_trial_state_values(trial._trial_id, state=TrialState.FAIL)
                study.enqueue_trial(values, user_attrs={"retry_of": trial.number}, skip_if_exists=False)
            print(f"trial {trial.number} stopped part-way: failed, and enqueued again (its runs resume)", flush=True)
            return 130
        except optuna.exceptions.UpdateFinishedTrialError:  # judged lost by another worker, which retries it
            done.set()
            print(f"trial {trial.number} was taken as lost by another worker (its retry counts instead)", flush=True)
            continue
        except RuntimeError as e:
            done.set()
            with contextlib.suppress(optuna.exceptions.UpdateFinishedTrialError):
                study.tell(trial, state=TrialState.FAIL)
            print(f"trial {trial.number} failed: {e}", flush=True)
            failures += 1
            if failures == 3:  # a run that cannot start (a bad fixed flag, say) fails every trial alike
                print("tune.py: error: three trials in a row failed: stopping (see the logs above)", file=sys.stderr)
                return 1
            continue
        failures = 0
        shown = " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in values.items())
        outcome = "pruned" if state == TrialState.PRUNED else f"{np.mean(scores):.2f}"
        finished = len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED)))
        print(
            f"{time.strftime('%H:%M:%S')} trial {trial.number} ({shown}): {outcome} over {len(scores)} seed(s); "
            f"{finished} of {args.n_trials} trials done",
            flush=True,
        )
    return 130


# ------------------------------------------------------------------------------------------------
# The re-check on fresh seeds, and the report
# ------------------------------------------------------------------------------------------------
def best_trials(study, k: int) -> list:
    from optuna.trial import TrialState

    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    return sorted(complete, key=lambda t: (-t.value, t.number))[:k]


def recheck(args, params, targets, study, stop) -> dict:
    """trial number -> its scores on the fresh seeds (RECHECK_SEED0, ...), run as the search's runs are."""
    fresh = list(range(RECHECK_SEED0, RECHECK_SEED0 + args.recheck_seeds))
    out = {}
    for t in best_trials(study, args.recheck_top):
        values = {p.name: t.params[p.name] for p in params}
        if args.seed_batch:
            out[t.number] = seed_scores(args, targets, values, fresh, stop)
        else:
            out[t.number] = [seed_score(args, targets, values, s, stop) for s in fresh]
        print(
            f"{time.strftime('%H:%M:%S')} re-check of trial {t.number}: fresh-seed mean "
            f"{np.mean(out[t.number]):.2f} ({len(fresh)} seeds) against {t.value:.2f} in the search",
            flush=True,
        )
    return out


def fmt_values(params, t) -> str:
    return ", ".join(
        f"{p.name} {t.params[p.name]:.4g}" if p.kind != "choice" else f"{p.name} {t.params[p.name]}" for p in params
    )


def verdict(rows) -> str:
    """A plain sentence on whether the search's winner holds up on the fresh seeds."""
    if len(rows) < 2:
        return "Only one trial was re-checked: there is no runner-up to compare it with."
    winner, by_fresh = rows[0], sorted(rows, key=lambda r: -r["fresh"][0])
    p, lo, hi = rows[0]["p_vs_next"]
    if by_fresh[0] is not winner:
        return (
            f"**The search's winner does not hold up:** on the fresh seeds trial {by_fresh[0]['trial']} scores "
            f"{by_fresh[0]['fresh'][0]:.2f} and the winner, trial {winner['trial']}, {winner['fresh'][0]:.2f}."
        )
    if hi < 0.5:  # not for the fresh-seed winner, whose mean is the higher; said plainly should it happen
        return f"The fresh seeds favour the runner-up: P(best > runner-up) = {p:.2f} [{lo:.2f}, {hi:.2f}]."
    if lo <= 0.5:
        return (
            f"The search's winner keeps its rank on the fresh seeds, but cannot be told from the runner-up: "
            f"P(best > runner-up) = {p:.2f} [{lo:.2f}, {hi:.2f}], an interval that holds 0.5."
        )
    return f"The search's winner holds up on the fresh seeds: P(best > runner-up) = {p:.2f} [{lo:.2f}, {hi:.2f}]."


def reproduce(args, params, t) -> str:
    values = {p.name: t.params[p.name] for p in params}
    argv = run_command(args, values, args.env_ids[0] if args.env_ids else None, 1, "best")[1:-4]
    # the script as a user types it from the repository root, wherever tune.py was started (a path relative to
    # tune.py's cwd, e.g. ../../sppo_continuous_discrete.py, means nothing to a reader of the report)
    return shlex.join(["python", os.path.relpath(argv[0], ROOT), *argv[1:]])


def write_report(args, params, study, fresh: dict) -> str:
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    by_state = {s.name.lower(): sum(t.state == s for t in trials) for s in TrialState}
    rows = []
    ranked = best_trials(study, args.recheck_top)
    for i, t in enumerate(ranked):
        if t.number not in fresh:
            continue
        x = np.array(fresh[t.number])[:, None]
        row = {"trial": t.number, "t": t, "search": t.value, "fresh": stats.interval(stats.mean, x, reps=2000)}
        if i + 1 < len(ranked) and ranked[i + 1].number in fresh:
            y = np.array(fresh[ranked[i + 1].number])[:, None]
            row["p_vs_next"] = stats.interval(stats.probability_of_improvement, x, y, reps=2000)
        rows.append(row)
    lines = [f"# Tuning {args.script}: {', '.join(p.name for p in params)}", ""]
    lines += [
        f"Study `{os.path.basename(os.path.abspath(args.study_dir))}`: {len(trials)} trials "
        f"({', '.join(f'{n} {s}' for s, n in by_state.items() if n)}), {args.seeds} seed(s) each on "
        f"{', '.join(args.env_ids) or 'the task'}; score: the mean of the last {args.last_n} `{args.tag}`. "
        f"Space: `{' '.join(args.space)}`; fixed flags: `{shlex.join(args.fixed) or 'none'}`.",
        "",
    ]
    if rows:
        lines += [
            f"## The best {len(rows)} trials, re-run on {args.recheck_seeds} fresh seeds "
            f"({RECHECK_SEED0}-{RECHECK_SEED0 + args.recheck_seeds - 1})",
            "",
        ]
        lines += [
            "| rank | trial | values | search score | fresh-seed mean [95 % CI] | P(this > next) [95 % CI] |",
            "|---|---|---|---|---|---|",
        ]
        for rank, r in enumerate(rows, 1):
            m, lo, hi = r["fresh"]
            pv = "{:.2f} [{:.2f}, {:.2f}]".format(*r["p_vs_next"]) if "p_vs_next" in r else ""
            lines.append(
                f"| {rank} | {r['trial']} | {fmt_values(params, r['t'])} | {r['search']:.2f} | "
                f"{m:.2f} [{lo:.2f}, {hi:.2f}] | {pv} |"
            )
        lines += [
            "",
            verdict(rows),
            "",
            "The search score is the mean over the search's seeds of the best of many noisy trials, so it is "
            "biased upward; the fresh seeds are not.",
            "",
        ]
    if ranked:
        lines += ["## Reproduce the best trial", "", "```", reproduce(args, params, ranked[0]), "```", ""]
    with contextlib.suppress(Exception), warnings.catch_warnings():  # importances need 2+ complete trials
        warnings.simplefilter("ignore")
        import optuna

        evaluator = optuna.importance.PedAnovaImportanceEvaluator()  # Optuna 5's default
        imp = optuna.importance.get_param_importances(study, evaluator=evaluator)
        lines += ["## Importances (Optuna's PED-ANOVA)", "", "| flag | importance |", "|---|---|"]
        lines += [f"| {k} | {v:.3f} |" for k, v in imp.items()] + [""]
    lines += ["## Figures", "", "![objective over the trials](objective.png)", ""]
    path = os.path.join(args.study_dir, "tune.md")
    with open(path, "w") as f:
        f.write("\n".join(lines))
    plot(args, params, study, os.path.join(args.study_dir, "objective.png"))
    return path


def plot(args, params, study, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from optuna.trial import TrialState

    done = [t for t in study.get_trials(deepcopy=False) if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
    for t in done:
        value = t.value if t.state == TrialState.COMPLETE else (list(t.intermediate_values.values()) or [np.nan])[-1]
        style = dict(color="C0", marker="o") if t.state == TrialState.COMPLETE else dict(color="0.6", marker="x")
        a.scatter(t.number, value, **style)
        b.scatter(t.params.get(params[0].name), value, **style)
    complete = sorted((t.number, t.value) for t in done if t.state == TrialState.COMPLETE)
    if complete:
        a.step(
            [n for n, _ in complete],
            np.maximum.accumulate([v for _, v in complete]),
            where="post",
            color="C1",
            label="best so far",
        )
        a.legend(loc="lower right")
    a.set(xlabel="trial", ylabel="objective (x: pruned, its last report)", title="the objective over the trials")
    b.set(xlabel=params[0].name, title=f"the objective against {params[0].name}")
    if params[0].kind == "log":
        b.set_xscale("log")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def summary(args) -> int:
    from optuna.trial import TrialState

    journal = os.path.join(os.path.abspath(args.study_dir), "journal.log")
    if not args.storage and os.path.exists(journal):
        args.storage = "journal:" + journal

    study = open_study(args, create=False)
    trials = study.get_trials(deepcopy=False)
    counts = {s.name.lower(): sum(t.state == s for t in trials) for s in TrialState}
    saved = study.user_attrs.get("identity", {})
    print(
        f"{args.study_dir}: {saved.get('script', '?')} over {' '.join(saved.get('space', []))}; "
        + ", ".join(f"{n} {s}" for s, n in counts.items() if n)
    )
    best = [t for t in trials if t.state == TrialState.COMPLETE]
    if best:
        t = max(best, key=lambda t: t.value)
        print(f"best so far: trial {t.number} ({', '.join(f'{k} {v}' for k, v in t.params.items())}): {t.value:.3f}")
    fresh = study.user_attrs.get("recheck")
    print(f"re-check: {'done, see ' + os.path.join(args.study_dir, 'tune.md') if fresh else 'not yet'}")
    return 0


# ------------------------------------------------------------------------------------------------
# main
# ------------------------------------------------------------------------------------------------
def parse_args(argv):
    argv = list(argv)
    fixed = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    default = Args()
    if "--preset" in argv and argv.index("--preset") + 1 < len(argv):
        name = argv[argv.index("--preset") + 1]
        if name not in PRESETS:
            cli.fail("tune", "--preset", f"{name!r} is not a preset (one of {', '.join(PRESETS)})")
        default = dataclasses.replace(default, preset=name, **PRESETS[name])
    args = cli.tyro_cli("tune", Args, argv, default, __doc__)
    args.fixed = list(args.fixed) + fixed
    args.study_dir = args.study_dir or os.path.join("sweeps", "tune", args.preset or args.script)
    return args


def slurm_submit(args, argv: list) -> int:
    os.makedirs(os.path.join(args.study_dir, "slurm"), exist_ok=True)
    cmd = shlex.join(worker_command([a for a in argv if a != "--slurm"], "--storage", args.storage))
    lines = [
        "#!/usr/bin/env bash",
        f"#SBATCH --job-name=tune-{os.path.basename(args.study_dir)}",
        f"#SBATCH --array=0-{args.workers - 1}",
        "#SBATCH --cpus-per-task=1",
        "#SBATCH --requeue",
        "#SBATCH --signal=B:TERM@120",
        f"#SBATCH --output={os.path.abspath(args.study_dir)}/slurm/%A_%a.out",
    ]
    lines += [f"#SBATCH --{a.lstrip('-')}" for a in args.slurm_args]
    lines += [
        "# each task is one worker of the study: a grace signal stops its run with a checkpoint and enqueues the",
        "# trial again (the worker exits 130); the task then requeues itself, and its next start resumes that run",
        "trap 'kill -TERM \"$child\" 2>/dev/null' TERM",
        f"{cmd} &",
        "child=$!",
        "rc=0",
        'while kill -0 "$child" 2>/dev/null; do wait "$child"; rc=$?; done  # a trapped signal ends wait early',
        'if [ "$rc" -eq 130 ]; then scontrol requeue "${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}"; fi',
        'exit "$rc"',
    ]
    script = os.path.join(args.study_dir, "slurm", "tune.sbatch")
    with open(script, "w") as f:
        f.write("\n".join(lines) + "\n")
    p = subprocess.run(["sbatch", script], capture_output=True, text=True)
    if p.returncode != 0:
        cli.fail("tune", "--slurm", f"sbatch failed: {(p.stderr or p.stdout).strip()[:200]}")
    print(
        f"{p.stdout.strip()}: {args.workers} workers joining {args.storage}; when they are done, the same command "
        f"without --slurm runs the re-check and writes tune.md (it finds the study in {args.study_dir})"
    )
    return 0


def worker_command(argv: list, *more) -> list:
    """This command as one more worker of the same study: `more` options added before the flags after `--`."""
    opts, fixed = (argv[: argv.index("--")], argv[argv.index("--") :]) if "--" in argv else (argv, [])
    return [sys.executable, os.path.abspath(__file__), *opts, *more, "--worker", *fixed]


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    if importlib.util.find_spec("optuna") is None:
        cli.fail("tune", "optuna", "is not installed: pip install -r requirements-tune.txt")
    try:
        if args.summary:
            return summary(args)
        params, targets = check(args)
        os.makedirs(args.study_dir, exist_ok=True)
        study = open_study(args, create=True)  # refuses a study of another setting, before any trial
    except TuneError as e:
        flag, _, message = str(e).partition(" ") if str(e).startswith("--") else ("--study-dir", "", str(e))
        cli.fail("tune", flag, message)
    except OSError as e:
        cli.fail("tune", "--study-dir", f"cannot use {args.study_dir!r}: {e.strerror or e}")
    except Exception as e:  # a storage URL Optuna cannot open, say
        first = (str(e).strip().splitlines() or [""])[0][:160]
        cli.fail("tune", "--storage", f"cannot open the study: {type(e).__name__}: {first}")
    if args.slurm:
        return slurm_submit(args, argv)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    if args.worker:
        return work(args, params, targets, stop)
    helpers = [subprocess.Popen(worker_command(argv)) for _ in range(args.workers - 1)]
    print(
        f"study {args.study_dir}: {args.workers} worker(s), {args.n_trials} trials of {args.seeds} seed(s)", flush=True
    )
    rc = work(args, params, targets, stop)
    for h in helpers:
        if rc != 0:
            h.send_signal(signal.SIGTERM)
        code = h.wait()
        rc = rc or (code if code >= 0 else 128 - code)  # a helper killed by signal N: 128 + N
    if rc != 0 or stop.is_set():
        return rc or 130
    from optuna.trial import TrialState

    if study.get_trials(deepcopy=False, states=(TrialState.RUNNING, TrialState.WAITING)):
        print("other workers are still running trials: the re-check waits for them (run the command again)")
        return 0
    import fcntl

    with open(os.path.join(args.study_dir, "recheck.lock"), "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print("another tune.py is running this study's re-check: it writes tune.md", flush=True)
            return 0
        fresh = {}
        if args.recheck_top:
            try:
                fresh = recheck(args, params, targets, study, stop)
            except (Stopped, RuntimeError) as e:
                print(f"the re-check stopped ({e}); the same command resumes it", flush=True)
                return 130
            study.set_user_attr("recheck", {str(k): v for k, v in fresh.items()})
        print(f"report: {write_report(args, params, study, fresh)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
