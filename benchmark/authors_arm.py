"""The authors' own code on a replication cell, unmodified, 30 seeds an arm: what the cell's spec registers.

    python benchmark/authors_arm.py --authors-dir PATH --sweep-dir ../authors-sweep --workers 2   # the A2C cell's 60 runs
    python benchmark/authors_arm.py --cell docs/results/replication_ppo --dry-run                   # the SPPO cell's, listed
    python benchmark/authors_arm.py --authors-dir PATH --build-only       # the side venv and their files, once

What runs is data: the `[authors]` table of the cell's `cell.toml` (`--cell`, default docs/results/replication, the A2C
cell of docs/replication.md) names their commit, `algo`, env, hyperparameter file, the `--hyperparams` of their
`run_continuous_srl.sh` with each arm's robust_alpha and robust_beta, the seeds, the budget, and the packages the side
venv needs beyond the pins below (MuJoCo for a MuJoCo cell). For the A2C cell that is

    python train.py --algo sa2c --env LunarLanderContinuous-v2 -conf hyperparams/ra2c.yml \
      --eval-freq 2000000 --eval-episodes 10 --n-eval-envs 1 --seed SEED \
      --hyperparams advantage_type:normal robust_type:rce robust_alpha:A robust_beta:B bins:11 rce_Z:-1 \
      decay_term:0 noisy_type:normal noisy_value:0.05 normalize_advantage:False

PATH is a checkout of shashacks/Symmetric_RL or its bare git directory; the pinned commit's files are copied into
--cache-dir, and their code runs there, in a side virtualenv this script builds (never in this environment). The one
change from their script is `--eval-freq` (theirs: 5000): their evaluation callback then fires once, at the last of the
2M steps, which is 2-3x cheaper and leaves training unchanged (tests/test_authors_arm.py). The A2C cell reads `-conf
hyperparams/ra2c.yml` because the `sa2c.yml` their script reads is not in their repository.

Jobs run seed by seed (every arm for each seed, so an interrupted sweep leaves the arms balanced), --workers at a time,
one thread each. A job that finishes writes RESULTS/<name>.json (the fields of benchmark/results.py where they apply:
`final_eval` is the last row of their progress.txt, `last10` the last 10 training episodes of their Monitor files;
RESULTS defaults to the cell's authors/ folder) and every job that has one is skipped, so the same command carries a
sweep on, on this machine or on a new one from the committed files. Their code cannot resume mid-run: a job stopped
part-way starts again from step 0.
"""

import argparse
import hashlib
import json
import os
import platform
import shlex
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import replication  # noqa: E402  (benchmark/replication.py: the cell's spec)
import report  # noqa: E402  (benchmark/report.py: last10_curve(), the curve results.py keeps)
import results  # noqa: E402  (benchmark/results.py: thin(), code_version(), write_json())

AUTHORS_REPO = "shashacks/Symmetric_RL"
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_CELL = os.path.join("docs", "results", "replication")  # the A2C cell (docs/replication.md)


@dataclass
class Theirs:
    """A cell's `[authors]` table, as the runner needs it."""

    commit: str
    algo: str
    env: str
    conf: str | None  # their -conf (None: their train.py's default, hyperparams/<algo>.yml)
    job_env: str  # the env as a job's name gives it (as benchmark/run.sh names our jobs)
    noise: float
    steps: int
    seeds: tuple
    arms: dict  # arm -> (robust_alpha, robust_beta)
    hyperparams: str  # their run_continuous_srl.sh's --hyperparams, {alpha} and {beta} for the arm's
    packages: list  # the side venv's packages beyond VENV (pinned)


def cell_folder(folder):
    """A cell's folder as given, or else from the repository root (the default works from any directory)."""
    return folder if os.path.isfile(os.path.join(folder, "cell.toml")) else os.path.join(ROOT, folder)


def theirs(folder=DEFAULT_CELL) -> Theirs:
    """The cell's `[authors]` table (ArmError in one line if the cell has none)."""
    try:
        cell = replication.read_cell(cell_folder(folder))
    except replication.SpecError as e:
        raise ArmError(str(e)) from None
    a = cell.authors
    if not a or "algo" not in a.get("setting", {}):
        raise ArmError(f"{folder}/cell.toml has no [authors] table with their setting: nothing of theirs to run")
    first, last = a["seeds"]
    return Theirs(
        commit=a["commit"],
        algo=a["setting"]["algo"],
        env=a["setting"]["env"],
        conf=a.get("conf"),
        job_env=a["job_env"],
        noise=float(a["setting"]["noisy_value"]),
        steps=int(a["final_eval_step"]),
        seeds=tuple(range(first, last + 1)),
        arms={arm: (float(v["args"]["alpha"]), float(v["args"]["beta"])) for arm, v in a["arms"].items()},
        hyperparams=a["hyperparams"],
        packages=list(a.get("packages", [])),
    )


class ArmError(Exception):
    """Bad input or a broken side environment: printed as one line, exit code 2."""


# Every version pinned (a `pip freeze` of the venv as first built here, 2026-12-21), so a rerun runs the same code.
# Deviations from their requirements.txt, each with its reason:
#   - stable-baselines3==2.1.0 -> their fork in the repository (`pip install --no-deps -e .`): that fork is their code
#     (SA2C, the reverse loss, the reward noise); PyPI's SB3 has none of it;
#   - sb3-contrib==2.0.0 installed with --no-deps (below): its stable-baselines3>=2.0 would replace their fork;
#   - rl_zoo3==2.0.0 -> not installed: the repository carries its own modified rl_zoo3/, which train.py imports, and
#     PyPI's would bring PyPI's SB3; what rl_zoo3 imports at start-up is pinned here instead (gym, optuna,
#     huggingface_sb3, pyyaml, pandas, matplotlib, tqdm, rich, cloudpickle);
#   - gymnasium[box2d]==0.29.0 and swig==4.1.1 -> gymnasium==0.29.0 + box2d==2.3.10 + pygame-ce: the same Box2D as
#     box2d-py 2.3.5, as a wheel (box2d-py builds from source with swig and a compiler);
#   - gymnasium[mujoco] / [atari] / [accept-rom-license], mujoco==2.3.7, opencv-python, seaborn -> not installed:
#     MuJoCo, Atari (the ROM licence step downloads) and plot.py's plotting; LunarLander needs none of them (a MuJoCo
#     cell's [authors] table adds mujoco==2.3.7 and what gymnasium[mujoco] 0.29 imports, pinned: its `packages`);
#   - torch (unpinned there) -> 2.13.0, the CPU build on this project's machines; numpy (>=1.20 there) -> 1.26.4, as
#     gymnasium 0.29 predates numpy 2; Python 3.11.
VENV = [
    "torch==2.13.0",
    "gymnasium==0.29.0",
    "gym==0.26.2",
    "gym-notices==0.1.0",
    "box2d==2.3.10",
    "pygame-ce==2.5.8",
    "numpy==1.26.4",
    "optuna==5.1.0",
    "huggingface-sb3==3.0",
    "huggingface-hub==0.36.2",
    "PyYAML==6.0.5",
    "pandas==3.0.6",
    "matplotlib==3.11.2",
    "tqdm==4.70.2",
    "rich==15.0.0",
    "cloudpickle==3.1.3",
    "Farama-Notifications==0.0.6",
    "alembic==1.20.1",
    "SQLAlchemy==2.1.10",
    "colorlog==6.12.0",
    "wasabi==1.1.3",
    "typing_extensions==4.16.0",
    "packaging==26.4",
    "filelock==4.7.0",
    "fsspec==2026.9.0",
    "requests==2.34.2",
    # what the packages above install beside them, pinned too
    "certifi==2026.10.19.post1",
    "charset-normalizer==3.5.3",
    "contourpy==1.3.3",
    "cycler==0.12.1",
    "fonttools==4.69.1",
    "hf-xet==1.8.2",
    "idna==3.22",
    "Jinja2==3.1.6",
    "kiwisolver==1.5.1",
    "Mako==1.4.3",
    "markdown-it-py==4.4.0",
    "MarkupSafe==3.0.4",
    "mdurl==0.1.2",
    "mpmath==1.3.0",
    "networkx==3.6.1",
    "pillow==13.0.0",
    "Pygments==2.21.0",
    "pyparsing==3.3.4",
    "python-dateutil==4.0.0",
    "sympy==1.14.0",
    "tzdata==2026.6",
    "urllib3==2.8.1",
]
NODEPS = ["sb3-contrib==2.0.0"]
VERSIONED = ("torch", "gymnasium", "gym", "numpy", "box2d", "stable_baselines3", "sb3_contrib")
THEIRS = theirs()  # the A2C cell's: the defaults below, and the names the tests and the A2C page use
AUTHORS_COMMIT, ENV_ID, STEPS, SEEDS, ARMS, NOISE = (
    THEIRS.commit,
    THEIRS.env,
    THEIRS.steps,
    THEIRS.seeds,
    THEIRS.arms,
    THEIRS.noise,
)


# ------------------------------------------------------------------------------------------------
# The side venv and the authors' files
# ------------------------------------------------------------------------------------------------
def venv_dir(cache, t=THEIRS):
    """The side venv of these pins, the cell's extra packages and their commit (the A2C cell's has none extra)."""
    digest = hashlib.sha1("\n".join(VENV + NODEPS + t.packages + [t.commit]).encode()).hexdigest()[:10]
    return os.path.join(cache, f"venv-authors-{digest}")


def code_dir(cache, commit=AUTHORS_COMMIT):
    return os.path.join(cache, f"symmetric_rl-{commit[:12]}")


def python_of(cache, t=THEIRS):
    return os.path.join(venv_dir(cache, t), "bin", "python")


def side_env(threads=1):
    """The environment a side process runs in: one thread, and nothing of this environment's Python leaking in."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads), PYTHONHASHSEED="0", MPLBACKEND="Agg")
    return env


def copy_code(cache, source, commit=AUTHORS_COMMIT):
    """Their files at `commit`, from a checkout or a bare git directory, into the cache (once)."""
    dest = code_dir(cache, commit)
    if os.path.isfile(os.path.join(dest, "COMMIT")):
        return dest
    if source is None:
        raise ArmError(
            f"the authors' code is not in the cache: pass --authors-dir PATH (a checkout of {AUTHORS_REPO} "
            f"or its bare git dir holding commit {commit[:7]})"
        )
    if not os.path.isdir(source):
        raise ArmError(f"--authors-dir {source!r} is not a directory")
    git_dir = source if os.path.isfile(os.path.join(source, "HEAD")) else os.path.join(source, ".git")
    if not os.path.exists(git_dir):
        raise ArmError(f"--authors-dir {source!r} is not a git repository (its commit could not be checked)")
    tmp = dest + f".tmp{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    archive = subprocess.run(["git", "--git-dir", git_dir, "archive", commit], capture_output=True)
    if archive.returncode != 0:
        shutil.rmtree(tmp, ignore_errors=True)
        raise ArmError(f"--authors-dir {source!r} has no commit {commit[:7]} ({archive.stderr.decode().strip()})")
    subprocess.run(["tar", "-x", "-C", tmp], input=archive.stdout, check=True)
    if not os.path.isfile(os.path.join(tmp, "train.py")):
        shutil.rmtree(tmp, ignore_errors=True)
        raise ArmError(f"--authors-dir {source!r}: commit {commit[:7]} has no train.py (not {AUTHORS_REPO}?)")
    with open(os.path.join(tmp, "COMMIT"), "w") as f:
        f.write(commit + "\n")
    shutil.rmtree(dest, ignore_errors=True)
    os.replace(tmp, dest)
    return dest


def build(cache, source, t=THEIRS):
    """The side venv (once; one without its `.complete` marker, an interrupted build, is built again)."""
    code = copy_code(cache, source, t.commit)
    path = venv_dir(cache, t)
    if os.path.exists(os.path.join(path, ".complete")):
        return code
    shutil.rmtree(path, ignore_errors=True)
    os.makedirs(cache, exist_ok=True)
    log = path + ".build.log"
    print(f"building the authors' venv at {path}; log: {log}", flush=True)
    pip = [os.path.join(path, "bin", "python"), "-m", "pip", "install", "--no-input"]
    with open(log, "w") as f:
        for cmd in (
            [sys.executable, "-m", "venv", path],
            pip + VENV + t.packages,
            pip + ["--no-deps"] + NODEPS,
            pip + ["--no-deps", "-e", code],  # their SB3 fork, from the cache's copy of their files
        ):
            f.write(f"$ {shlex.join(cmd)}\n")
            f.flush()
            if subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=side_env()).returncode != 0:
                raise ArmError(f"building the authors' venv failed ({shlex.join(cmd[:5])} ...); see {log}")
    with open(os.path.join(path, ".complete"), "w") as f:
        f.write("\n".join(VENV + t.packages + NODEPS) + "\n")
    return code


def side_versions(cache, t=THEIRS):
    names = VERSIONED + (("mujoco",) if any(p.startswith("mujoco==") for p in t.packages) else ())
    code = "import importlib.metadata as m, json, platform\nout = {'python': platform.python_version()}\n"
    code += f"for n in {names!r}:\n    out[n] = m.version(n.replace('_', '-'))\nprint(json.dumps(out))"
    p = subprocess.run([python_of(cache, t), "-c", code], capture_output=True, text=True, env=side_env())
    if p.returncode != 0:
        where = venv_dir(cache, t)
        raise ArmError(f"the authors' venv at {where} does not run: {p.stderr.strip().splitlines()[-1:]}")
    return json.loads(p.stdout)


# ------------------------------------------------------------------------------------------------
# The jobs
# ------------------------------------------------------------------------------------------------
def job_name(arm, seed, t=THEIRS):
    return f"{arm}__{t.job_env}__n{t.noise}__s{seed}"


def jobs(seeds=None, t=THEIRS):
    """(name, arm, seed) seed by seed, every arm for each: an interrupted sweep leaves the arms balanced."""
    return [(job_name(arm, s, t), arm, s) for s in (seeds or t.seeds) for arm in t.arms]


def hyperparams(arm, t=THEIRS):
    """Their --hyperparams for `arm`, in their script's order: {key: value as written}."""
    alpha, beta = t.arms[arm]
    return dict(item.split(":", 1) for item in t.hyperparams.format(alpha=alpha, beta=beta).split())


def command(python, arm, seed, log_folder, steps=None, eval_freq=None, t=THEIRS):
    """Their train.py as run_continuous_srl.sh calls it (the cell's algo and env, the noise on), evaluating once at
    the end."""
    steps = steps or t.steps
    argv = [python, "train.py", "--algo", t.algo, "--env", t.env] + (["-conf", t.conf] if t.conf else [])
    argv += ["--eval-freq", str(eval_freq or steps), "--eval-episodes", "10", "--n-eval-envs", "1"]
    argv += ["--seed", str(seed), "-f", log_folder]
    if steps != t.steps:  # a shorter run (tests): their file's n_timesteps is the cell's budget
        argv += ["-n", str(steps)]
    return argv + ["--hyperparams"] + [f"{k}:{v}" for k, v in hyperparams(arm, t).items()]


# ------------------------------------------------------------------------------------------------
# Reading one finished run: their progress.txt and Monitor files
# ------------------------------------------------------------------------------------------------
def find_one(root, filename):
    hits = [os.path.join(d, filename) for d, _, files in os.walk(root) if filename in files]
    if len(hits) != 1:
        raise ValueError(f"{len(hits)} {filename} files under {root}, expected 1")
    return hits[0]


def read_progress(path):
    """Their evaluation log: one row per evaluation (AverageEpRet, StdEpRet, TotalEnvInteracts, ...)."""
    with open(path) as f:
        header = f.readline().rstrip("\n").split("\t")
        rows = [dict(zip(header, line.rstrip("\n").split("\t"))) for line in f if line.strip()]
    if not rows or "AverageEpRet" not in header:
        raise ValueError(f"{path}: no evaluation row")
    return rows


def read_monitors(folder):
    """Every training episode of their SB3 Monitor files (one per env: N.monitor.csv, columns r, l, t), ordered as
    they finished: env i's k-th episode ends at vector step cumsum(l)[k] (every env steps once per vector step), ties
    broken by env index. Returns (global env steps at each end, raw returns, lengths)."""
    ends, returns, lengths = [], [], []
    files = sorted(f for f in os.listdir(folder) if f.endswith(".monitor.csv"))
    if not files:
        raise ValueError(f"no *.monitor.csv in {folder}")
    for i, name in enumerate(files):
        data = np.loadtxt(os.path.join(folder, name), delimiter=",", skiprows=2, usecols=(0, 1), ndmin=2)
        if len(data):
            end = np.cumsum(data[:, 1])
            ends += [(e, i) for e in end]
            returns += list(data[:, 0])
            lengths += list(data[:, 1])
    order = sorted(range(len(ends)), key=lambda k: ends[k])
    n_envs = len(files)
    steps = np.array([ends[k][0] * n_envs for k in order], dtype=np.int64)
    return steps, np.array([returns[k] for k in order]), np.array([lengths[k] for k in order], dtype=np.int64)


def result(job_dir, arm, seed, steps=None, t=THEIRS):
    """-> the result dict of one finished job (benchmark/results.py's fields where they apply); ValueError(reason)
    for a job that did not finish its budget."""
    steps = steps or t.steps
    progress = find_one(job_dir, "progress.txt")
    rows = read_progress(progress)
    last = rows[-1]
    if int(last["TotalEnvInteracts"]) != steps:
        raise ValueError(f"{progress}: the last evaluation is at step {last['TotalEnvInteracts']}, not {steps}")
    ep_steps, returns, _ = read_monitors(os.path.dirname(progress))
    if len(returns) == 0:
        raise ValueError("no finished training episode")
    curve_steps, curve = results.thin(ep_steps, report.last10_curve(returns))
    alpha, beta = t.arms[arm]
    return {
        "method": arm,
        "env": t.env,
        "noise": t.noise,
        "seed": seed,
        "last_step": int(last["TotalEnvInteracts"]),
        "episodes": len(returns),
        "last10": float(returns[-10:].mean()),
        "final_eval": float(last["AverageEpRet"]),
        "final_eval_std": float(last["StdEpRet"]),
        "final_eval_step": int(last["TotalEnvInteracts"]),
        "curve": {"step": curve_steps, "return_last10": curve},
        "eval": {
            "step": [int(r["TotalEnvInteracts"]) for r in rows],
            "return": [round(float(r["AverageEpRet"]), 3) for r in rows],
        },
        "args": {
            "algo": t.algo,
            "env": t.env,
            **({"conf": t.conf} if t.conf else {}),
            "n_timesteps": str(steps),
            "seed": str(seed),
            "alpha": str(alpha),
            "beta": str(beta),
            "eval_freq": str(steps),
            "eval_episodes": "10",
            **hyperparams(arm, t),
        },
        "authors": {"repo": AUTHORS_REPO, "commit": t.commit},
        "code": results.code_version(),
        "run_dir": os.path.abspath(job_dir),
        "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


# ------------------------------------------------------------------------------------------------
# The sweep
# ------------------------------------------------------------------------------------------------
def start(job, cache, code, sweep, t=THEIRS):
    name, arm, seed = job
    job_dir = os.path.join(sweep, "jobs", name)
    shutil.rmtree(job_dir, ignore_errors=True)  # their runs cannot resume: a part-way job starts again from step 0
    os.makedirs(job_dir)
    log = open(os.path.join(job_dir, "train.log"), "w")
    argv = command(python_of(cache, t), arm, seed, os.path.join(job_dir, "logs"), t=t)
    log.write(f"# {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} {platform.node()}: {shlex.join(argv)}\n")
    log.flush()
    proc = subprocess.Popen(
        argv, cwd=code, stdout=log, stderr=subprocess.STDOUT, env=side_env(), start_new_session=True
    )
    return proc, log, time.time()


def finish(job, proc, log, t0, sweep, out_dir, versions, t=THEIRS):
    name, arm, seed = job
    log.close()
    job_dir = os.path.join(sweep, "jobs", name)
    if proc.returncode != 0:
        return f"FAILED (exit {proc.returncode}; see {job_dir}/train.log)"
    try:
        data = result(job_dir, arm, seed, t=t)
    except ValueError as e:
        return f"FAILED ({e})"
    data["versions"] = versions
    data["wall_s"] = round(time.time() - t0, 1)
    results.write_json(os.path.join(out_dir, f"{name}.json"), data)
    return f"final evaluation {data['final_eval']:.1f}, last 10 episodes {data['last10']:.1f}, {data['wall_s']:.0f} s"


def sweep(args, t=THEIRS):
    cache = os.path.expanduser(args.cache_dir)
    args.sweep_dir, args.results = os.path.abspath(args.sweep_dir), os.path.abspath(args.results)
    todo = [j for j in jobs(args.seeds, t) if not os.path.exists(os.path.join(args.results, f"{j[0]}.json"))]
    total = len(jobs(args.seeds, t))
    print(
        f"{total - len(todo)} of {total} jobs have a result in {args.results}; {len(todo)} to run, "
        f"{args.workers} at a time",
        flush=True,
    )
    if not todo:
        return 0
    code = build(cache, args.authors_dir, t)
    versions = side_versions(cache, t)
    os.makedirs(args.results, exist_ok=True)
    running, failed = {}, 0
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    try:
        while (todo or running) and not stop:
            while todo and len(running) < args.workers:
                job = todo.pop(0)
                running[job] = start(job, cache, code, args.sweep_dir, t)
                print(f"{time.strftime('%H:%M:%S')} started {job[0]}", flush=True)
            time.sleep(2)
            for job, (proc, log, t0) in list(running.items()):
                if proc.poll() is not None:
                    del running[job]
                    outcome = finish(job, proc, log, t0, args.sweep_dir, args.results, versions, t)
                    failed += outcome.startswith("FAILED")
                    done = sum(os.path.exists(os.path.join(args.results, f"{j[0]}.json")) for j in jobs(args.seeds, t))
                    print(f"{time.strftime('%H:%M:%S')} {job[0]}: {outcome} ({done} of {total})", flush=True)
    except KeyboardInterrupt:
        stop.append(1)
    for job, (proc, log, _) in running.items():  # stopped: their runs cannot resume, so they start again next time
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait()
        log.close()
        print(f"stopped {job[0]} part-way: it starts again from step 0 on the next run", flush=True)
    return 1 if failed or stop else 0


def parse_seeds(text):
    try:
        lo, _, hi = text.partition("-")
        seeds = tuple(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a seed or a range LO-HI") from None
    if not seeds:
        raise argparse.ArgumentTypeError(f"{text!r} is an empty range")
    return seeds


def main(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog=__doc__.split("\n\n", 1)[1],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--cell",
        default=DEFAULT_CELL,
        help="the replication cell whose cell.toml's [authors] table says what to run (default: %(default)s)",
    )
    p.add_argument(
        "--authors-dir",
        help=f"a checkout of {AUTHORS_REPO} or its bare git dir (needed once: the files are copied into the cache)",
    )
    p.add_argument(
        "--cache-dir",
        default="~/.cache/symmetric_rl/authors",
        help="the side venv and the authors' files (default: %(default)s)",
    )
    p.add_argument("--sweep-dir", default="sweeps/authors", help="the runs' folders (default: %(default)s)")
    p.add_argument(
        "--results",
        help="one result file per finished run; a job with one is skipped (default: the cell's authors/ folder)",
    )
    p.add_argument("--workers", type=int, default=2, help="runs at a time, one thread each (default: %(default)s)")
    p.add_argument("--seeds", type=parse_seeds, help="LO-HI (default: the cell's, 10000-10029 as the paper's)")
    p.add_argument("--dry-run", action="store_true", help="print the commands in order, run nothing")
    p.add_argument("--build-only", action="store_true", help="build the side venv and copy their files, then exit")
    args = p.parse_args(argv)
    if args.workers < 1:
        p.error(f"--workers {args.workers}: must be at least 1")
    try:
        t = theirs(args.cell)
        args.results = args.results or os.path.join(cell_folder(args.cell), "authors")
        cache = os.path.expanduser(args.cache_dir)
        if args.dry_run:
            for name, arm, seed in jobs(args.seeds, t):
                log_folder = os.path.join(args.sweep_dir, "jobs", name, "logs")
                argv = command(python_of(cache, t), arm, seed, log_folder, t=t)
                print(f"{name}: (cd {code_dir(cache, t.commit)} && {shlex.join(argv)})")
            return 0
        if args.build_only:
            build(cache, args.authors_dir, t)
            print(f"the authors' venv: {venv_dir(cache, t)}: {side_versions(cache, t)}")
            return 0
        return sweep(args, t)
    except ArmError as e:
        print(f"authors_arm.py: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
