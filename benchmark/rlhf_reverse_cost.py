"""What the reverse RL loss costs in sppo_rlhf_imdb.py: tokens/s of one PPO update, beta = 0 (plain PPO: the
reverse term is not in the graph) vs beta > 0, as a ratio.

Each arm runs `ppo_update` of the script itself (K epochs of minibatches, forward + backward + AdamW step) on
the same fixed random rollout, interleaved A/B/B/A in this one process so that machine noise hits both alike.
The rollout's prompts and continuations are random tokens: the cost of an update does not depend on what
the tokens say. Tokens/s counts the generated (trained) tokens of every epoch.

    python benchmark/rlhf_reverse_cost.py                       # SmolLM2-135M (offline), beta 0.4 vs 0
    python benchmark/rlhf_reverse_cost.py --policy gpt2 --trajectories 28 --minibatch 28 --prompt-len 64 --gen-len 48
"""

import argparse
import os
import statistics
import sys
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import sppo_rlhf_imdb as m  # noqa: E402
from symrl_utils.rlhf_assets import pretrained  # noqa: E402  (data only: trust_remote_code=False)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", default=m.OFFLINE_POLICY, help="causal LM: `smollm2` (offline), a hub id or a folder")
    p.add_argument("--cache-dir", default="~/.cache/symmetric_rl")
    p.add_argument("--beta", type=float, default=0.4, help="the beta > 0 arm (the other is alpha 1, beta 0)")
    p.add_argument("--trajectories", type=int, default=16, help="trajectories in the rollout")
    p.add_argument("--minibatch", type=int, default=8)
    p.add_argument("--epochs", type=int, default=1)
    p.add_argument("--prompt-len", type=int, default=32)
    p.add_argument("--gen-len", type=int, default=24)
    p.add_argument("--repeats", type=int, default=2, help="ABBA blocks (each arm runs 2 x repeats updates)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    a = p.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)

    from accelerate import Accelerator
    from transformers import AutoModelForCausalLM
    from transformers.utils import logging as hf_logging

    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()
    path = m.offline_policy(os.path.expanduser(a.cache_dir)) if a.policy == m.OFFLINE_POLICY else a.policy
    accelerator = Accelerator(cpu=True)
    torch.manual_seed(0)
    policy = m.PolicyWithValue(pretrained(AutoModelForCausalLM, path, dtype=torch.float32)).eval()
    vocab = policy.lm.get_output_embeddings().weight.shape[0]
    B, P, G = a.trajectories, a.prompt_len, a.gen_len
    ids = torch.randint(0, vocab, (B, P + G))
    b = {"input_ids": ids, "attention_mask": torch.ones_like(ids), "responses": ids[:, P:], "mask": torch.ones(B, G)}
    with torch.no_grad():
        logits, values = policy(ids, b["attention_mask"], G)
        b["logprobs"] = m.token_logprobs(logits, b["responses"])[0]
    b["values"], b["advantages"], b["returns"] = values, torch.randn(B, G), torch.randn(B, G)
    initial = {k: v.clone() for k, v in policy.state_dict().items()}
    params = [q for q in policy.parameters() if q.requires_grad]

    def one_update(beta):
        policy.load_state_dict(initial)  # every update starts from the same weights: same ratios, same clipping
        optimizer = torch.optim.AdamW(params, lr=5e-6, eps=1e-5, weight_decay=1e-6)
        args = m.Args(
            alpha=0.5 if beta else 1.0,
            beta=beta,
            trajectories_per_update=B,
            minibatch_size=a.minibatch,
            update_epochs=a.epochs,
            gen_len=G,
            prompt_len=P,
        )
        torch.manual_seed(1)
        start = time.perf_counter()
        m.ppo_update(policy, optimizer, params, b, args, accelerator, lambda t: t, a.minibatch)
        return B * G * a.epochs / (time.perf_counter() - start)

    print(
        f"{path}: one PPO update = {a.epochs} epoch(s) x {B // a.minibatch} minibatches of {a.minibatch} x "
        f"({P} prompt + {G} generated tokens), {torch.get_num_threads()} threads"
    )
    one_update(0.0)  # warm-up (allocator, first-call overheads), not counted
    rates = {0.0: [], a.beta: []}
    for r in range(a.repeats):
        for beta in (0.0, a.beta) if r % 2 == 0 else (a.beta, 0.0):  # ABBA: drifts hit both arms alike
            for _ in range(2):
                rates[beta].append(one_update(beta))
                print(f"  beta {beta:g}: {rates[beta][-1]:.1f} tokens/s", flush=True)
    base, rev = statistics.median(rates[0.0]), statistics.median(rates[a.beta])
    print(
        f"tokens/s of one update (median of {len(rates[0.0])}): beta 0 {base:.1f}, beta {a.beta:g} {rev:.1f}; "
        f"ratio beta>0 / beta 0 = {rev / base:.3f} ({100 * (base / rev - 1):+.1f}% time)"
    )


if __name__ == "__main__":
    main()
