"""Throughput of our scripts before and after a change: two checkouts, interleaved, in one invocation.

    git worktree add ../before COMMIT
    python benchmark/ab_sps.py --before ../before --rounds 5                 # all four control scripts
    python benchmark/ab_sps.py --before ../before --only sppo_atari -- --env-backend gymnasium

For each script, runs `before` then `after` (this checkout unless --after) for --rounds rounds, A B A B ...,
each the same tiny-but-steady setting with the same seed, one thread each (OMP_NUM_THREADS=1, --env-threads 1),
checkpoints off. A run's SPS is measured as benchmark/paired_sps.py does: the steps between its first and last
logged update over the wall time between them (tensorboard's event times of charts/SPS), so start-up is not
counted. Prints, per script, each side's median SPS and the median over rounds of the per-round ratio after/before
with its min-max. Flags after `--` go to every run. The same code at both ends reads about 1.00 within the
machine's noise.
"""

import argparse
import os
import statistics
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from paired_sps import BenchError, sps_between, tb_points  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# per script: a setting that logs every update for long enough to measure (a few seconds a run on one core)
SETTINGS = {
    "sppo_atari": ["--env-id", "Breakout", "--num-envs", "8", "--num-steps", "128", "--num-minibatches", "4",
                   "--update-epochs", "2", "--total-timesteps", "4096", "--env-threads", "1"],
    "sa2c_atari": ["--env-id", "Breakout", "--num-envs", "16", "--num-steps", "5", "--total-timesteps", "4000",
                   "--log-every", "20", "--env-threads", "1"],
    "sppo_continuous_discrete": ["--env-id", "Hopper", "--num-envs", "1", "--num-steps", "512",
                                 "--num-minibatches", "8", "--update-epochs", "4", "--total-timesteps", "3072",
                                 "--eval-every", "0", "--eval-episodes", "1"],
    "sa2c_continuous_discrete": ["--env-id", "HalfCheetah", "--total-timesteps", "16000", "--eval-every", "0",
                                 "--eval-episodes", "1", "--log-every", "20"],
}  # fmt: skip


def one_run(checkout, script, flags, scratch):
    run_dir = tempfile.mkdtemp(dir=scratch)
    argv = [sys.executable, os.path.join(checkout, f"{script}.py"), *flags, "--seed", "1", "--checkpoint-every", "0"]
    argv += ["--no-cuda", "--run-dir", run_dir]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    with open(os.path.join(run_dir, "log.txt"), "w") as log:
        p = subprocess.run(argv, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=run_dir)
    if p.returncode != 0:
        raise BenchError(f"{script} in {checkout}: exit code {p.returncode}; see {run_dir}/log.txt")
    return sps_between(tb_points(run_dir))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--before", required=True, help="a checkout of the code before the change (e.g. a git worktree)")
    p.add_argument("--after", default=ROOT, help="the code after it (default: this checkout)")
    p.add_argument("--only", default=",".join(SETTINGS), help="comma-separated scripts (default: all four)")
    p.add_argument("--rounds", type=int, default=5, help="interleaved rounds, >= 3 (default: %(default)s)")
    p.add_argument("rest", nargs=argparse.REMAINDER, help="-- flags for every run")
    args = p.parse_args(argv)
    args.before, args.after = os.path.abspath(args.before), os.path.abspath(args.after)  # the runs' cwd is a temp dir
    scripts = [s for s in args.only.split(",") if s]
    for s in scripts:
        if s not in SETTINGS:
            p.error(f"--only: unknown script {s!r} (choose from {', '.join(SETTINGS)})")
    if args.rounds < 3:
        p.error(f"--rounds must be >= 3 (got {args.rounds})")
    for side in (args.before, args.after):
        if not os.path.isfile(os.path.join(side, f"{scripts[0]}.py")):
            p.error(f"no {scripts[0]}.py in {side}")
    extra = args.rest[1:] if args.rest[:1] == ["--"] else args.rest
    lines = [
        "| script | before: median SPS | after: median SPS | after / before: median [min, max] |",
        "|---|---|---|---|",
    ]
    with tempfile.TemporaryDirectory() as scratch:
        for script in scripts:
            flags = SETTINGS[script] + extra
            before, after = [], []
            for r in range(args.rounds):
                before.append(one_run(args.before, script, flags, scratch))
                after.append(one_run(args.after, script, flags, scratch))
                print(f"{script} round {r + 1}/{args.rounds}: before {before[-1]:.0f}, after {after[-1]:.0f} SPS",
                      flush=True)  # fmt: skip
            ratios = [a / b for a, b in zip(after, before)]
            lines.append(
                f"| {script} | {statistics.median(before):.0f} | {statistics.median(after):.0f} | "
                f"{statistics.median(ratios):.3f} [{min(ratios):.3f}, {max(ratios):.3f}] |"
            )
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except BenchError as e:
        print(f"ab_sps.py: error: {e}", file=sys.stderr)
        sys.exit(1)
