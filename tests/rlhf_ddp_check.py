"""One `ppo_update` of sppo_rlhf_imdb.py on a fixed rollout, in 1 process or under `accelerate launch`.

With one epoch and one minibatch of the whole rollout, the step is the same however the trajectories are
shared among processes: each process takes rows rank::world, and the advantage normalisation, the loss
means (over the minibatch's valid tokens of all processes) and DDP's gradient average must add up to the
one-process step. Rows have different lengths (padding), so the processes hold different token counts.

    python tests/rlhf_ddp_check.py POLICY_DIR OUT.pt [--poison-rank R]
"""

import argparse
import os
import sys

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import sppo_rlhf_imdb as m  # noqa: E402


def main():
    p = argparse.ArgumentParser()
    p.add_argument("policy")
    p.add_argument("out")
    p.add_argument("--poison-rank", type=int, default=-1, help="put a NaN advantage into this process's rows")
    a = p.parse_args()
    from accelerate import Accelerator
    from transformers import AutoModelForCausalLM

    accelerator = Accelerator(cpu=True)
    rank, world = accelerator.process_index, accelerator.num_processes
    torch.manual_seed(0)
    policy = m.PolicyWithValue(AutoModelForCausalLM.from_pretrained(a.policy)).eval()
    nn_init = torch.Generator().manual_seed(1)
    with torch.no_grad():  # a non-zero value head, so that the value loss has a gradient into the trunk
        policy.value_head.weight.normal_(0, 0.1, generator=nn_init)
    B, P, G = 8, 6, 5
    g = torch.Generator().manual_seed(2)
    ids = torch.randint(0, 50257, (B, P + G), generator=g)
    mask = torch.ones(B, G)
    for row, length in enumerate([5, 3, 5, 1, 4, 5, 2, 5]):
        mask[row, length:] = 0
    attention = torch.cat([torch.ones(B, P, dtype=torch.long), mask.long()], 1)
    with torch.no_grad():
        logits, values = policy(ids, attention, G)
        logprobs = m.token_logprobs(logits, ids[:, P:])[0]
    b = {
        "input_ids": ids,
        "attention_mask": attention,
        "responses": ids[:, P:],
        "mask": mask,
        "logprobs": logprobs + 0.05 * torch.randn(B, G, generator=g),
        "values": values * mask,
        "advantages": torch.randn(B, G, generator=g) * mask,
        "returns": torch.randn(B, G, generator=g) * mask,
    }
    b = {k: v[rank::world] for k, v in b.items()}
    if rank == a.poison_rank:
        b["advantages"][0, 0] = float("nan")
    args = m.Args(
        alpha=0.5,
        beta=0.4,
        trajectories_per_update=B,
        minibatch_size=B,
        update_epochs=1,
        gen_len=G,
        prompt_len=P,
        learning_rate=1e-3,
        ent_coef=0.01,
    )
    params = [q for q in policy.parameters() if q.requires_grad]
    optimizer = torch.optim.SGD(
        params, lr=1e-2
    )  # the step is lr x the gradient: differences are not rescaled, as Adam's are
    ddp_policy, optimizer = accelerator.prepare(policy, optimizer)

    def all_reduce(t):
        if world > 1:
            torch.distributed.all_reduce(t)
        return t

    try:
        sums = m.ppo_update(ddp_policy, optimizer, params, b, args, accelerator, all_reduce, 2)
    except m.NonFinite as e:
        print(f"rank {rank}: {e}", flush=True)
        sys.exit(3)
    sums = dict(zip(sums, all_reduce(torch.tensor(list(sums.values()), dtype=torch.float64)).tolist()))  # by name
    if accelerator.is_main_process:
        torch.save({"params": {n: q.detach().clone() for n, q in policy.named_parameters()}, "sums": sums}, a.out)


if __name__ == "__main__":
    main()
