"""What the reverse RL loss costs in sppo_atari.py: beta = 0 (plain PPO's graph) vs beta > 0, as ratios.

Two measurements, each interleaved A/B/B/A in this one process so that machine noise hits both arms alike:
  1. the update phase alone (4 epochs x 4 minibatches of 256 on a fixed rollout, the paper's geometry);
  2. end-to-end training SPS of the script on Breakout (rollout + update), read from charts/SPS.

    python benchmark/sps_reverse_cost.py                 # ~5 min on 2 cores
    python benchmark/sps_reverse_cost.py --repeats 5 --timesteps 16384
"""
import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import sppo_atari  # noqa: E402
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402


def time_update(agent, optimizer, batch, beta, epochs=4, minibatches=4):
    obs, actions, logprobs, advantages, returns, values = batch
    n = len(actions)
    size = n // minibatches
    start = time.perf_counter()
    for _ in range(epochs):
        perm = torch.randperm(n)
        for i in range(0, n, size):
            mb = perm[i:i + size]
            logits, newvalue = agent.get_logits_and_value(obs[mb])
            loss, _ = sppo_atari.sppo_loss(logits, actions[mb], logprobs[mb], advantages[mb], newvalue, returns[mb],
                                           values[mb], alpha=0.5, beta=beta, z=-1.0, clip_coef=0.1, ent_coef=0.01,
                                           vf_coef=0.5)
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
            optimizer.step()
    return time.perf_counter() - start


def update_phase(beta, repeats):
    torch.manual_seed(0)
    n, k = 1024, 4
    agent = sppo_atari.Agent(k)
    optimizer = torch.optim.Adam(agent.parameters(), lr=2.5e-4, eps=1e-5)
    obs = torch.randint(0, 256, (n, 4, 84, 84), dtype=torch.uint8)
    with torch.no_grad():
        logits, values = agent.get_logits_and_value(obs)
    dist = torch.distributions.Categorical(logits=logits)
    actions = dist.sample()
    batch = (obs, actions, dist.log_prob(actions), torch.randn(n), torch.randn(n), values)
    time_update(agent, optimizer, batch, beta)  # warm-up
    times = {0.0: [], beta: []}
    for r in range(repeats):
        for b in ((0.0, beta) if r % 2 == 0 else (beta, 0.0)):  # ABBA: drifts hit both arms alike
            times[b].append(time_update(agent, optimizer, batch, b))
    return {b: statistics.median(t) for b, t in times.items()}


def end_to_end_sps(beta, repeats, timesteps):
    sps = {0.0: [], beta: []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            for b in ((0.0, beta) if r % 2 == 0 else (beta, 0.0)):
                run_dir = os.path.join(tmp, f"{b}_{r}")
                subprocess.run([sys.executable, os.path.join(ROOT, "sppo_atari.py"), "--env-id", "Breakout",
                                "--total-timesteps", str(timesteps), "--beta", str(b), "--run-dir", run_dir,
                                "--checkpoint-every", "0"], check=True, capture_output=True)
                (path,) = [os.path.join(run_dir, d) for d in os.listdir(run_dir)]
                acc = EventAccumulator(path)
                acc.Reload()
                sps[b].append(acc.Scalars("charts/SPS")[-1].value)  # SPS over the whole run
    return {b: statistics.median(v) for b, v in sps.items()}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--beta", type=float, default=1.0)
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--timesteps", type=int, default=8192)
    args = parser.parse_args()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cores")

    t = update_phase(args.beta, args.repeats)
    print(f"update phase (16 minibatches of 256), median of {args.repeats}: "
          f"beta=0 {t[0.0]:.3f} s, beta={args.beta:g} {t[args.beta]:.3f} s, "
          f"cost of the reverse term {100 * (t[args.beta] / t[0.0] - 1):+.1f}%")
    s = end_to_end_sps(args.beta, args.repeats, args.timesteps)
    print(f"end-to-end Breakout, {args.timesteps} steps, median of {args.repeats}: SPS beta=0 {s[0.0]:.0f}, "
          f"beta={args.beta:g} {s[args.beta]:.0f}, ratio beta>0 / beta=0 = {s[args.beta] / s[0.0]:.3f}")
