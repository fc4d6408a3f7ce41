"""How large DSA2C's actor step is: E[pi(a)] of each finished replication run's final policy (not pre-registered).

    python benchmark/replication_pi.py ../replication-sweep          # the sweep folder, with its jobs' checkpoints

Per sample, SA2C's reverse gradient is A2C's weighted by pi(a), the joint probability of the sampled action
(sa2c_continuous_discrete.sa2c_loss), so DSA2C steps like A2C with its actor term scaled by alpha + beta * pi(a):
from alpha + beta / 121 at the uniform start (2 dimensions of 11 bins) towards alpha + beta = 5.5, DA2C_scaled's
constant scale, as the policy sharpens. This prints, per arm, the mean of pi(a) over the actions the final policy
samples, E[pi(a)] = mean over visited states of prod_d sum_k p_dk^2, from 3 sampled-action episodes per run.

It reads each job's `checkpoint.pt` (the final one: global step 2M), so it needs the sweep folder of the machine
that ran the jobs; the committed result files do not hold the policies. The episodes are seeded: the same output
for the same checkpoints.
"""

import argparse
import glob
import os
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path[:0] = [os.path.dirname(HERE), HERE]
import replication  # noqa: E402  (the cell's spec: the pre-registered arms and budget)

import sa2c_continuous_discrete as sa2c  # noqa: E402
from symrl_utils.continuous import Normalizer  # noqa: E402
from symrl_utils.run import load_checkpoint  # noqa: E402

EPISODES = 3
CELL = replication.read_cell(os.path.join(os.path.dirname(HERE), "docs", "results", "replication"))  # the A2C cell


def expected_joint_probability(logits):
    """E_{a ~ pi}[pi(a)] for independent categorical dimensions: prod_d sum_k p_dk^2, per state. `logits` (N, d, k)."""
    return (logits.softmax(-1) ** 2).sum(-1).prod(-1)


def final_policy_mean(checkpoint: dict) -> float:
    """Mean of E[pi(a)] over the states the checkpoint's policy visits in EPISODES sampled-action episodes."""
    args = sa2c.Args(**{k: v for k, v in checkpoint["args"].items() if k in sa2c.Args.__dataclass_fields__})
    env = sa2c.make_env(args.env_id)()
    agent = sa2c.Agent(env.observation_space.shape[0], env.action_space.shape[0], args.bins)
    agent.load_state_dict(checkpoint["model"])
    normalizer = Normalizer(1, env.observation_space.shape[0], 1, args)
    normalizer.load_state_dict(checkpoint["normalizer"])
    seen, logits = [], agent.logits

    def recorded(x):  # every action the evaluation draws goes through Agent.logits
        out = logits(x)
        seen.append(expected_joint_probability(out))
        return out

    agent.logits = recorded
    torch.manual_seed(0)
    policy = sa2c.Policy(agent, normalizer, env.action_space, args.bins, "cpu")
    sa2c.evaluate(policy, args.env_id, EPISODES, [7_000_000], sample=True)
    env.close()
    return torch.cat(seen).mean().item()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("sweep_dir", help="the sweep folder (benchmark/run.sh --sweep-dir); its jobs/ hold the checkpoints")
    a = p.parse_args(argv)
    if not os.path.isdir(os.path.join(a.sweep_dir, "jobs")):
        p.error(f"{a.sweep_dir!r} has no jobs/ folder: pass the folder benchmark/run.sh --sweep-dir wrote")
    torch.set_num_threads(1)
    for arm, setting in CELL.arms.args.items():
        alpha, beta = float(setting["alpha"]), float(setting["beta"])
        values = []
        for job in sorted(glob.glob(os.path.join(a.sweep_dir, "jobs", f"{arm}__LunarLanderContinuous__*"))):
            path = os.path.join(job, "checkpoint.pt")
            if not os.path.exists(path):
                continue
            try:
                checkpoint = load_checkpoint(path)  # data only: a crafted file is refused before anything in it runs
            except ValueError as e:
                print(f"replication_pi.py: error: cannot read checkpoint {path!r}: {e}", file=sys.stderr)
                return 2
            if checkpoint["global_step"] >= CELL.steps:
                values.append(final_policy_mean(checkpoint))
        if not values:
            print(f"{arm}: no finished run with a checkpoint")
            continue
        v = np.array(values)
        scale = alpha + beta * np.median(v)
        print(
            f"{arm} (alpha {alpha:g}, beta {beta:g}): {len(v)} runs; E[pi(a)] of the final policy, median "
            f"{np.median(v):.3f} [min {v.min():.3f}, max {v.max():.3f}]; actor scale alpha + beta * median {scale:.2f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
