"""Seed batches (`--num-seeds N`): N seeds trained in one process, each seed bit for bit its own single run.

Why it is cheaper: a continuous-control step pushes 1-4 observations through a 64x64 MLP and a PPO minibatch is 64
samples, so torch's per-call overhead, not arithmetic, is the cost. With every weight stacked along a leading seed
axis, N seeds pay it once per call.

Why it is exact: a single run *is* a batch of one seed (the scripts have one code path), and every operation on the
seed axis computes each seed's slice as it computes a batch of one (tests/test_seeds.py checks each on this machine):
  - `SeedLinear`: a batched matrix product (`baddbmm`, which works slice by slice), except for one output feature
    (the value head), where one seed's `baddbmm` takes another kernel than several seeds' and differs in the last
    bits; that layer is each seed's own `addmm`, a loop of S calls;
  - reductions over the last axis (the losses' means, the advantage's std), elementwise optimisers (Adam, RMSprop),
    and `clip_grad_norm`, the gradient norm of each seed alone;
  - random numbers: each seed draws from its own generators (`Streams`), seeded as a single run seeds torch's and
    numpy's global ones, so a seed's draws do not depend on which other seeds share its process.
What remains per seed (the reward noise, the normaliser's statistics, the evaluation) is per seed in the scripts too.
"""

import math

import numpy as np
import torch
import torch.nn as nn

from symrl_utils import cli
from symrl_utils.run import first_non_finite


class SeedLinear(nn.Module):
    """`nn.Linear` for S seeds at once: weight (S, out, in), bias (S, out); (S, B, in) -> (S, B, out).

    Seed k's slice is initialised from `generators[k]` exactly as `torch.manual_seed(seed_k)`, `nn.Linear` and an
    orthogonal re-initialisation (CleanRL's `layer_init`) leave it: nn.Linear's own uniform draws come first and are
    overwritten, so each generator ends where a single run leaves torch's global one, and samples on from there."""

    def __init__(self, n_in, n_out, generators, std=math.sqrt(2), bias_const=0.0):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(len(generators), n_out, n_in))
        self.bias = nn.Parameter(torch.empty(len(generators), n_out))
        with torch.no_grad():
            for w, b, g in zip(self.weight, self.bias, generators):
                nn.init.kaiming_uniform_(w, a=math.sqrt(5), generator=g)  # nn.Linear.reset_parameters' draws
                nn.init.uniform_(b, -1 / math.sqrt(n_in), 1 / math.sqrt(n_in), generator=g)
                nn.init.orthogonal_(w, std, generator=g)
                b.fill_(bias_const)
        self.one_output = n_out == 1

    def forward(self, x):
        if self.one_output:  # one output: baddbmm's kernel for it depends on the seed count (see above)
            if len(x) == 1:  # a single run: the loop's one call, without the loop's unbind and stack
                return torch.addmm(self.bias[0], x[0], self.weight[0].t()).unsqueeze(0)
            return torch.stack([torch.addmm(b, xk, w.t()) for xk, w, b in zip(x, self.weight, self.bias)])
        return torch.baddbmm(self.bias.unsqueeze(1), x, self.weight.transpose(1, 2))


class Streams:
    """Each seed's random streams, seeded as a single run seeds the global ones: torch (initialisation, then action
    sampling), numpy's legacy RandomState (the minibatch order, as `np.random.seed`/`np.random.shuffle`) and a
    `default_rng` for the reward noise. `state()`/`load()` are plain data, one entry per seed."""

    def __init__(self, seeds):
        self.torch = [torch.Generator().manual_seed(s) for s in seeds]
        self.numpy = [np.random.RandomState(s) for s in seeds]
        self.noise = [np.random.default_rng(s) for s in seeds]

    @classmethod
    def from_global(cls):
        """One seed whose torch draws are torch's global generator's (a test's, a notebook's `torch.manual_seed`)."""
        streams = cls([0])
        streams.torch = [torch.default_generator]
        return streams

    def exponential_like(self, x):
        """Exp(1) draws shaped like x (S, ...), seed k's slice from seed k's generator."""
        if len(x) != len(self.torch):  # each slice is a seed's: never an uninitialised one
            raise ValueError(f"exponential_like: {len(x)} slices for {len(self.torch)} seeds' streams")
        out = torch.empty(x.shape, dtype=x.dtype, device=x.device)  # contiguous: each seed's slice filled in order
        if len(self.torch) == 1:  # a single run: its one slice is the whole tensor
            return out.exponential_(generator=self.torch[0])
        for slice_, g in zip(out, self.torch):  # in place, no stack
            slice_.exponential_(generator=g)
        return out

    def normal(self, mean, std):
        """N(mean, std) draws (S, ...), seed k's from seed k's generator (torch.normal's, slice by slice)."""
        return torch.stack([torch.normal(m, s, generator=g) for m, s, g in zip(mean, std, self.torch)])

    def state(self):
        return {
            "torch": [g.get_state() for g in self.torch],
            "numpy": [r.get_state() for r in self.numpy],
            "noise": [r.bit_generator.state for r in self.noise],
        }

    def load(self, state):
        for g, s in zip(self.torch, state["torch"]):
            g.set_state(s)
        for r, s in zip(self.numpy, state["numpy"]):
            r.set_state(s)
        for r, s in zip(self.noise, state["noise"]):
            r.bit_generator.state = s


def clip_grad_norm(parameters, max_norm):
    """Each seed's global gradient-norm clip (torch's clip_grad_norm_, with each seed's norm over its own slices):
    returns the (S,) norms before clipping."""
    grads = [p.grad for p in parameters if p.grad is not None]
    norms = torch.stack([torch.linalg.vector_norm(g.flatten(1), dim=1) for g in grads], 1)
    total = torch.linalg.vector_norm(norms, dim=1)
    coef = (max_norm / (total + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(coef.view(-1, *[1] * (g.dim() - 1)))
    return total


def non_finite_seed(module, optimizer, seeds) -> str | None:
    """`run.first_non_finite` for stacked weights, naming the seed: `weight actor.0.weight of seed 3`."""
    what = first_non_finite(module, optimizer)
    if what is None or len(seeds) == 1:
        return what
    tensors = [p for p in module.parameters()] + [v for s in optimizer.state.values() for v in s.values()]
    for k, seed in enumerate(seeds):
        if any(torch.is_tensor(t) and t.dim() and not bool(torch.isfinite(t[k]).all()) for t in tensors):
            return f"{what} of seed {seed}"
    return what


# The memory estimate's terms, each about twice what was measured here: a MuJoCo env with its wrappers holds 1.0 MiB
# (Swimmer-v4, Hopper-v4: RSS over 30 envs; a Box2D env next to nothing), a seed's networks, optimizer and normaliser
# well under 1 MiB, a rollout step under 0.5 KiB a seed (its storage and the per-seed batch copies)
ENV_BYTES, SEED_BYTES, STEP_BYTES = 2 << 20, 1 << 20, 1 << 10


def check_batch(script: str, args, steps_per_rollout: int):
    """`--num-seeds`' one-line refusals, before any work: a count below 1, a batch that will not fit in the memory
    available now (estimated), and what a batch cannot do yet: film a video, or track W&B runs (one per process)."""
    cli.check_ranges(script, args, num_seeds="must be >= 1")
    if args.num_seeds > 1:
        if args.run_name and "{seed}" not in args.run_name:
            cli.fail(
                script,
                "--run-name",
                f"{args.run_name!r} needs '{{seed}}' with --num-seeds {args.num_seeds}: "
                "each seed has a run directory of its own",
            )
        if args.capture_video:
            cli.fail(script, "--capture-video", "records one seed's run: run that seed alone (--num-seeds 1)")
        if args.track:
            cli.fail(script, "--track", "starts one W&B run a process: track single-seed runs (--num-seeds 1)")
        if args.eval_only:
            cli.fail(script, "--eval-only", "evaluates one seed: --resume that seed's run directory (--num-seeds 1)")
    need = args.num_seeds * (args.num_envs * ENV_BYTES + SEED_BYTES + steps_per_rollout * STEP_BYTES)
    available = available_memory()
    if available is not None and need > available:
        cli.fail(
            script,
            "--num-seeds",
            f"{args.num_seeds} seeds need about {need / 2**30:.1f} GiB, and "
            f"{available / 2**30:.1f} GiB are available: run fewer seeds a process",
        )


def available_memory() -> int | None:
    """The kernel's estimate of the memory available to a new process (MemAvailable), in bytes; None if unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None
