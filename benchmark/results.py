"""One small result file per finished run: what a sweep keeps in git instead of event files.

    python benchmark/results.py RUN_DIR OUT.json        # benchmark/run.sh --results DIR calls this per finished job

OUT.json holds the run's identity (method, env, noise, seed and every logged argument), its scores (the mean raw
return of the last 10 training episodes: `last10`; the final deterministic evaluation: `final_eval`), the return
curve (the running mean of 10 training episodes, thinned to at most 200 points, always keeping the last), the
evaluations, the step each resumption began at (`resumed_at`: [] for a run never stopped part-way; a resumed run is
a valid run, not bit-reproducible from its seed alone), the code's commit and the package versions. A few kB: a
sweep's results can be committed as they arrive and a report rebuilt from them on a machine that never saw the runs
(benchmark/replication.py reads them).

The file is written atomically (a temporary file renamed over it), so a reader never sees half of one, and a job
killed while writing leaves no result (run.sh then runs it again).
"""

import argparse
import contextlib
import glob
import json
import os
import platform
import subprocess
import sys
import time
from importlib.metadata import version

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import report  # noqa: E402  (benchmark/report.py: the event-file reader, the curve, the noise)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CURVE_POINTS = 200


def thin(steps, values, points=CURVE_POINTS):
    """At most `points` evenly spaced entries of a series, the first and the last always among them."""
    n = len(values)
    idx = np.arange(n) if n <= points else np.unique(np.linspace(0, n - 1, points).round().astype(int))
    return [int(s) for s in np.asarray(steps)[idx]], [round(float(v), 3) for v in np.asarray(values)[idx]]


def code_version():
    """The commit of the code that ran (this file's checkout), and whether its tracked files had changes."""

    def git(*a, check=False):
        return subprocess.run(["git", "-C", ROOT, *a], capture_output=True, text=True, check=check).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD", check=True)
        return {"commit": commit, "dirty": bool(git("status", "--porcelain", "--untracked-files=no"))}
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "dirty": None}


def versions():
    out = {"python": platform.python_version()}
    for name in ("torch", "gymnasium", "numpy", "mujoco", "box2d", "ale_py"):
        with contextlib.suppress(Exception):  # not installed
            out[name] = version(name.replace("_", "-"))
    return out


def resumed_at(run_dir):
    """The global step each resumption of the run began at, in order. A resumed run writes a new event file that opens
    with a SessionLog START at its purge step, the step it resumed at + 1 (symrl_utils/media.py); a fresh run's
    file has none, and a fresh start never leaves an earlier attempt's file behind (symrl_utils/run.py)."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    from tensorboard.compat.proto.event_pb2 import SessionLog

    steps = []
    for path in glob.glob(os.path.join(run_dir, "events.out.tfevents.*")):
        for event in EventFileLoader(path).Load():
            if event.HasField("session_log") and event.session_log.status == SessionLog.START:
                steps.append(int(event.step) - 1)
                break
            if event.HasField("summary"):  # a file's first summary comes after its START, if it has one
                break
    return sorted(steps)


def result(run_dir):
    """-> the result dict of one run folder; raises ValueError(reason) for a run with no finished episode."""
    params, series = report.open_run(run_dir)
    steps, returns = series("charts/episodic_return")
    if len(returns) == 0:
        raise ValueError("no finished training episode")
    eval_steps, eval_returns = series("eval/episodic_return")
    sign_steps, sign = series("charts/adv_sign_change_rate")
    curve_steps, curve = thin(steps, report.last10_curve(returns))
    return {
        "method": params.get("exp_name", "?"),
        "env": params.get("env_id", "?"),
        "noise": report.noise_level(params),
        "seed": int(params["seed"]) if str(params.get("seed", "")).lstrip("-").isdigit() else params.get("seed"),
        "last_step": int(max(steps[-1], eval_steps[-1] if len(eval_steps) else 0)),
        "episodes": len(returns),
        "last10": float(returns[-10:].mean()),
        "final_eval": float(eval_returns[-1]) if len(eval_returns) else None,
        "final_eval_step": int(eval_steps[-1]) if len(eval_steps) else None,
        "curve": {"step": curve_steps, "return_last10": curve},
        "eval": {"step": [int(s) for s in eval_steps], "return": [round(float(v), 3) for v in eval_returns]},
        "sign_change": dict(zip(("step", "rate"), thin(sign_steps, sign))),
        "resumed_at": resumed_at(run_dir),
        "args": params,
        "code": code_version(),
        "versions": versions(),
        "run_dir": os.path.abspath(run_dir),
        "written": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def write_json(path, data):
    """`data` as JSON at `path`, atomically: a temporary file, synced, renamed over it (benchmark/authors_arm.py's
    result files too). The format (indent 1, sorted keys, a final newline) is that of the committed result files."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1, sort_keys=True)
        f.write("\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("run_dir", help="a run folder of one of the scripts (its tensorboard event files)")
    parser.add_argument("out", help="the result file to write (JSON)")
    args = parser.parse_args(argv)
    try:
        data = result(args.run_dir)
        write_json(args.out, data)
    except ValueError as e:
        print(f"results.py: error: {args.run_dir}: {e}", file=sys.stderr)
        return 1
    final = "none" if data["final_eval"] is None else f"{data['final_eval']:.1f}"
    print(
        f"result: {args.out}: {data['method']} {data['env']} seed {data['seed']}: last 10 episodes "
        f"{data['last10']:.1f}, final evaluation {final}, {data['episodes']} episodes, step {data['last_step']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
