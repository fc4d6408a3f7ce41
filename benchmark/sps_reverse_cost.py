"""What the reverse RL loss costs: beta = 0 (the plain PPO / A2C graph, the reverse term not differentiated) vs
beta > 0 of the same script, as ratios.

Two measurements, each interleaved A/B/B/A in this one process so that machine noise hits both arms alike:
  1. the update phase alone on a fixed random rollout in the paper's geometry:
       sppo_atari                 4 epochs x 4 minibatches of 256 (Nature CNN)
       sa2c_atari                 100 updates, each one gradient step on 16 envs x 5 steps
       sppo_continuous_discrete   10 epochs x 32 minibatches of 64 (Hopper-sized MLP, 3 dims x 11 bins)
       sa2c_continuous_discrete   100 updates, each one gradient step on 4 envs x 8 steps
  2. end-to-end training SPS of the script (rollout + update; Breakout or Hopper), read from charts/SPS.

    python benchmark/sps_reverse_cost.py                                # SPPO Atari, beta 1 vs 0, ~5 min on 2 cores
    python benchmark/sps_reverse_cost.py --script sa2c_atari            # beta 5 vs 0
    python benchmark/sps_reverse_cost.py --script sppo_continuous_discrete   # beta 20 vs 0
    python benchmark/sps_reverse_cost.py --script sa2c_continuous_discrete   # beta 0.2 vs 0
"""

import argparse
import importlib
import os
import statistics
import subprocess
import sys
import tempfile
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402

# script -> (default beta > 0, update geometry (epochs, minibatch, updates), end-to-end flags, default steps)
SCRIPTS = {
    "sppo_atari": (1.0, dict(epochs=4, size=256), ["--env-id", "Breakout"], 8192),
    "sa2c_atari": (5.0, dict(epochs=1, size=80, updates=100), ["--env-id", "Breakout"], 16000),
    "sppo_continuous_discrete": (
        20.0,
        dict(epochs=10, size=64),
        ["--env-id", "Hopper", "--eval-every", "0", "--eval-episodes", "1"],
        16384,
    ),
    "sa2c_continuous_discrete": (
        0.2,
        dict(epochs=1, size=32, updates=100),
        ["--env-id", "Hopper", "--eval-every", "0", "--eval-episodes", "1"],
        16000,
    ),
}
# each script's loss as its defaults and the paper have it (alpha 0.5, Z = -1): only beta differs between the arms
LOSS_FLAGS = {
    "sppo_atari": dict(clip_coef=0.1, ent_coef=0.01, vf_coef=0.5),
    "sa2c_atari": dict(ent_coef=0.01, vf_coef=0.25),
    "sppo_continuous_discrete": dict(clip_coef=0.2, ent_coef=0.0, vf_coef=0.5),
    "sa2c_continuous_discrete": dict(ent_coef=0.0, vf_coef=0.5),
}


def make_batch(script, module, n):
    """A model, its optimiser, and a rollout of n random samples (observations, actions from the policy)."""
    torch.manual_seed(0)
    if script.endswith("atari"):
        agent = module.Agent(4)
        obs = torch.randint(0, 256, (n, 4, 84, 84), dtype=torch.uint8)
        with torch.no_grad():
            logits, values = agent.get_logits_and_value(obs)
        dist = torch.distributions.Categorical(logits=logits)
        actions = dist.sample()
        logprobs = dist.log_prob(actions)
    else:
        agent = module.Agent(11, 3, 11)
        obs = torch.randn(1, n, 11)  # (seeds, batch, obs): one seed
        with torch.no_grad():
            actions, logprobs = agent.act(obs)
            values = agent.get_value(obs)
        return agent, module_optimizer(script, module, agent), (obs, actions, logprobs, *torch.randn(2, 1, n), values)
    return agent, module_optimizer(script, module, agent), (obs, actions, logprobs, *torch.randn(2, n), values)


def module_optimizer(script, module, agent):
    if script.startswith("sppo"):
        return torch.optim.Adam(agent.parameters(), lr=2.5e-4, eps=1e-5)
    return module.RMSpropTF(agent.parameters(), lr=7e-4, rho=0.99, eps=1e-5)


def minibatch_loss(script, module, agent, batch, mb, beta):
    """The script's own loss function on one minibatch: the Atari losses take the logits, the continuous ones the
    joint log-probability and entropy of the factorised head."""
    seed_axis = not script.endswith("atari")  # the continuous scripts' tensors are (seeds, batch, ...)
    obs, actions, logprobs, advantages, returns, values = (t[:, mb] if seed_axis else t[mb] for t in batch)
    if script.endswith("atari"):
        logits, newvalue = agent.get_logits_and_value(obs)
        head = (logits, actions)
    else:
        newlogprob, entropy, newvalue = agent.evaluate(obs, actions)
        head = (newlogprob, entropy)
    kw = dict(alpha=0.5, beta=beta, z=-1.0, **LOSS_FLAGS[script])
    if script.startswith("sppo"):
        return module.sppo_loss(*head, logprobs, advantages, newvalue, returns, values, **kw)[0]
    return module.sa2c_loss(*head, advantages, newvalue, returns, **kw)[0]


def time_update(script, module, agent, optimizer, batch, beta, epochs, size, updates=None):
    """Seconds for the update phase: PPO's epochs over shuffled minibatches, or A2C's `updates` single steps."""
    n = batch[3].shape[-1]  # the advantages: (n,), or (seeds, n)
    start = time.perf_counter()
    for _ in range(epochs):
        perm = torch.randperm(n)
        chunks = (
            [perm[i : i + size] for i in range(0, n, size)]
            if updates is None
            else [torch.arange(u * size, (u + 1) * size) % n for u in range(updates)]
        )
        for mb in chunks:
            loss = minibatch_loss(script, module, agent, batch, mb, beta)
            optimizer.zero_grad()
            loss.sum().backward()  # (the continuous scripts: one loss a seed)
            torch.nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
            optimizer.step()
    return time.perf_counter() - start


def update_phase(script, beta, repeats):
    module = importlib.import_module(script)
    geometry = SCRIPTS[script][1]
    n = 1024 if script.endswith("atari") else 2048
    agent, optimizer, batch = make_batch(script, module, n)
    time_update(script, module, agent, optimizer, batch, beta, **geometry)  # warm-up
    times = {0.0: [], beta: []}
    for r in range(repeats):
        for b in (0.0, beta) if r % 2 == 0 else (beta, 0.0):  # ABBA: drifts hit both arms alike
            times[b].append(time_update(script, module, agent, optimizer, batch, b, **geometry))
    return {b: statistics.median(t) for b, t in times.items()}


def end_to_end_sps(script, beta, repeats, timesteps):
    sps = {0.0: [], beta: []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            for b in (0.0, beta) if r % 2 == 0 else (beta, 0.0):
                run_dir = os.path.join(tmp, f"{b}_{r}")
                flags = [*SCRIPTS[script][2], "--total-timesteps", str(timesteps), "--beta", str(b)]
                script_path = os.path.join(ROOT, f"{script}.py")
                cmd = [sys.executable, script_path, *flags, "--run-dir", run_dir, "--checkpoint-every", "0"]
                subprocess.run(cmd, check=True, capture_output=True)
                (path,) = [os.path.join(run_dir, d) for d in os.listdir(run_dir)]
                acc = EventAccumulator(path)
                acc.Reload()
                sps[b].append(acc.Scalars("charts/SPS")[-1].value)  # SPS over the whole run
    return {b: statistics.median(v) for b, v in sps.items()}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--script", choices=list(SCRIPTS), default="sppo_atari")
    parser.add_argument("--beta", type=float, help="the beta > 0 arm (default: the paper's for the script)")
    parser.add_argument("--repeats", type=int, default=4)
    parser.add_argument("--timesteps", type=int, help="steps per end-to-end run (default: per script)")
    args = parser.parse_args()
    beta = args.beta if args.beta is not None else SCRIPTS[args.script][0]
    timesteps = args.timesteps or SCRIPTS[args.script][3]
    print(f"{args.script}: torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cores")

    t = update_phase(args.script, beta, args.repeats)
    print(
        f"update phase ({SCRIPTS[args.script][1]}), median of {args.repeats}: beta=0 {t[0.0]:.3f} s, "
        f"beta={beta:g} {t[beta]:.3f} s, cost of the reverse term {100 * (t[beta] / t[0.0] - 1):+.1f}%"
    )
    s = end_to_end_sps(args.script, beta, args.repeats, timesteps)
    print(
        f"end-to-end {SCRIPTS[args.script][2][1]}, {timesteps} steps, median of {args.repeats}: SPS beta=0 {s[0.0]:.0f}, "
        f"beta={beta:g} {s[beta]:.0f}, ratio beta>0 / beta=0 = {s[beta] / s[0.0]:.3f}"
    )
