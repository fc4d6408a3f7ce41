"""What the reverse RL loss costs in sppo_atari.py / sa2c_atari.py: beta = 0 (the plain PPO / A2C graph) vs
beta > 0, as ratios.

Two measurements, each interleaved A/B/B/A in this one process so that machine noise hits both arms alike:
  1. the update phase alone on a fixed rollout, the paper's geometry: for SPPO 4 epochs x 4 minibatches
     of 256; for SA2C 100 updates, each one gradient step on a batch of 16 envs x 5 steps;
  2. end-to-end training SPS of the script on Breakout (rollout + update), read from charts/SPS.

    python benchmark/sps_reverse_cost.py                          # SPPO, beta 1 vs 0, ~5 min on 2 cores
    python benchmark/sps_reverse_cost.py --script sa2c_atari      # SA2C, beta 5 vs 0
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
import sa2c_atari  # noqa: E402
import sppo_atari  # noqa: E402
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402


def time_sppo_update(agent, optimizer, batch, beta, epochs=4, minibatches=4):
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


def time_sa2c_updates(agent, optimizer, batch, beta, updates=100, size=80):
    obs, actions, _, advantages, returns, _ = batch
    start = time.perf_counter()
    for u in range(updates):
        mb = slice((u * size) % len(actions), (u * size) % len(actions) + size)
        logits, newvalue = agent.get_logits_and_value(obs[mb])
        loss, _ = sa2c_atari.sa2c_loss(logits, actions[mb], advantages[mb], newvalue, returns[mb], alpha=0.5,
                                       beta=beta, z=-1.0, ent_coef=0.01, vf_coef=0.25)
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
        optimizer.step()
    return time.perf_counter() - start


def update_phase(script, beta, repeats):
    torch.manual_seed(0)
    n, k = 1024, 4
    if script == "sppo_atari":
        agent = sppo_atari.Agent(k)
        optimizer = torch.optim.Adam(agent.parameters(), lr=2.5e-4, eps=1e-5)
        time_update = time_sppo_update
    else:
        agent = sa2c_atari.Agent(k)
        optimizer = sa2c_atari.RMSpropTF(agent.parameters(), lr=7e-4, rho=0.99, eps=1e-5)
        time_update = time_sa2c_updates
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


def end_to_end_sps(script, beta, repeats, timesteps):
    sps = {0.0: [], beta: []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            for b in ((0.0, beta) if r % 2 == 0 else (beta, 0.0)):
                run_dir = os.path.join(tmp, f"{b}_{r}")
                subprocess.run([sys.executable, os.path.join(ROOT, f"{script}.py"), "--env-id", "Breakout",
                                "--total-timesteps", str(timesteps), "--beta", str(b), "--run-dir", run_dir,
                                "--checkpoint-every", "0"], check=True, capture_output=True)
                (path,) = [os.path.join(run_dir, d) for d in os.listdir(run_dir)]
                acc = EventAccumulator(path)
                acc.Reload()
                sps[b].append(acc.Scalars("charts/SPS")[-1].value)  # SPS over the whole run
    return {b: statistics.median(v) for b, v in sps.items()}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--script", choices=["sppo_atari", "sa2c_atari"], default="sppo_atari")
    parser.add_argument("--beta", type=float, default=None, help="the beta > 0 arm (default: 1 for SPPO, 5 for SA2C)")
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--timesteps", type=int, default=8192)
    args = parser.parse_args()
    beta = args.beta if args.beta is not None else (1.0 if args.script == "sppo_atari" else 5.0)
    print(f"{args.script}: torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cores")

    what = "16 minibatches of 256" if args.script == "sppo_atari" else "100 updates of 80"
    t = update_phase(args.script, beta, args.repeats)
    print(f"update phase ({what}), median of {args.repeats}: beta=0 {t[0.0]:.3f} s, beta={beta:g} {t[beta]:.3f} s, "
          f"cost of the reverse term {100 * (t[beta] / t[0.0] - 1):+.1f}%")
    s = end_to_end_sps(args.script, beta, args.repeats, args.timesteps)
    print(f"end-to-end Breakout, {args.timesteps} steps, median of {args.repeats}: SPS beta=0 {s[0.0]:.0f}, "
          f"beta={beta:g} {s[beta]:.0f}, ratio beta>0 / beta=0 = {s[beta] / s[0.0]:.3f}")
