"""The RLHF scripts' run harness, the same in sppo_rlhf_imdb.py and sppo_rlhf_tldr.py and not the algorithm: their
processes (one, or one per `accelerate launch` rank) and the collectives their steps use, the checks that need the
process count, the run directory, and the training loop's schedule (when to evaluate, checkpoint and pause).

Guarantees (tested in tests/test_rlhf_run.py, and end to end through both scripts):
  - every process reaches every decision together (a refusal, a failed lock), so none is left waiting in a
    collective; a refusal is one line from the main process, exit 2, and leaves no folder this run created;
  - the run directory is created and locked (symrl_utils.run's lock) by the main process before any work, and a
    fresh run refuses one that already holds a run.
The functions read the scripts' `args` and `Run` duck-typed (the fields they read are named where they are used).
"""

import contextlib
import os
import sys
from dataclasses import dataclass, field

import torch

from symrl_utils.run import lock_run_dir, run_path, start_fresh


class NonFinite(Exception):
    def __init__(self, epoch):
        super().__init__(f"non-finite loss or gradient in epoch {epoch}")
        self.epoch = epoch


@dataclass
class Dist:
    """This run's processes (one, or one per `accelerate launch` rank) and the few collectives the steps use; with one
    process each collective is the identity."""

    accelerator: object  # accelerate.Accelerator
    device: torch.device
    rank: int
    world: int
    is_main: bool
    bf16: bool
    script: str  # the script's name, which its one-line refusals start with
    made: list = field(default_factory=list)  # folders created before the inputs were checked: die() removes them

    def all_reduce(self, t):
        """A sum over processes (the identity with one)."""
        if self.world > 1:
            t = t.to(self.device)
            torch.distributed.all_reduce(t)
        return t

    def anywhere(self, flag: bool) -> bool:
        """True on every process if it is true on one."""
        return bool(self.all_reduce(torch.tensor([float(flag)], dtype=torch.float64)).item())

    def sum_named(self, sums: dict) -> dict:
        """Named statistics, each summed over processes, in one all-reduce: stacked as float64 in the dict's key order,
        which is the same on every process (the same code built it). Values are Python floats."""
        total = self.all_reduce(torch.stack([torch.as_tensor(v, dtype=torch.float64).cpu() for v in sums.values()]))
        return dict(zip(sums, total.cpu().tolist()))

    def broadcast(self, objects: list) -> list:
        """The main process's `objects` (a list, filled in place) on every process."""
        if self.world > 1:
            torch.distributed.broadcast_object_list(objects, src=0)
        return objects

    def die(self, flag: str, message: str):
        """fail() from the main process only (one line, however many processes), leaving no folder this run made."""
        if self.is_main:
            print(f"{self.script}.py: error: {flag}: {message}", file=sys.stderr)
            with contextlib.suppress(OSError):
                if self.made:
                    os.remove(os.path.join(self.made[0], ".lock"))
                for folder in self.made:  # the run directory, then the parents it needed, while they stay empty
                    os.rmdir(folder)
        sys.exit(2)


def first_line(e: Exception) -> str:
    return str(e).splitlines()[0] if str(e) else type(e).__name__


def check_processes(args, checkpoint: dict | None, dist: Dist):
    """The flag checks that need the process count: a checkpoint resumes with as many processes as wrote it (each
    holds its own RNG state), and every batch divides evenly among them."""
    world = dist.world
    if checkpoint is not None and checkpoint["processes"] != world:
        dist.die(
            "--resume", f"the checkpoint was written by {checkpoint['processes']} process(es), this run has {world}"
        )
    if args.trajectories_per_update % world or args.minibatch_size % world:
        dist.die(
            "--minibatch-size",
            f"--trajectories-per-update {args.trajectories_per_update} and --minibatch-size "
            f"{args.minibatch_size} must both divide among the {world} processes",
        )
    if args.micro_batch_size and (args.minibatch_size // world) % args.micro_batch_size:
        dist.die(
            "--micro-batch-size",
            f"{args.micro_batch_size} does not divide the per-process minibatch of {args.minibatch_size // world}",
        )


def open_run_dir(args, checkpoint: dict | None, dist: Dist, task: str):
    """The run directory (a new one, or the checkpoint's), created and locked by the main process before any work;
    its name and the verdict go to every process, so all stop together when it is refused. Returns (path, the lock's
    fd or None)."""
    lock, verdict = None, [None, 0]  # the run directory, and the exit code of its refusal (0: none)
    if checkpoint is not None:
        verdict[0] = os.path.dirname(os.path.abspath(checkpoint["path"]))
    if dist.is_main and not args.prepare_only:
        if checkpoint is None:  # a new run directory; die() removes the folders this run creates, deepest first
            folder = os.path.abspath(args.run_dir)
            while not os.path.exists(folder):
                dist.made.append(folder)
                folder = os.path.dirname(folder)
            named = os.path.join(args.run_dir, args.run_name)
            new = not args.run_name or not os.path.exists(named)  # run_path claims a default name as a new folder
            verdict[0] = run_path(args.run_dir, args.run_name, task, args.exp_name, args.seed)
            if new:
                dist.made.insert(0, os.path.abspath(verdict[0]))
        try:
            lock = lock_run_dir(dist.script, verdict[0], "--resume" if checkpoint else "--run-dir")
            if checkpoint is None:
                start_fresh(dist.script, verdict[0])
        except SystemExit as e:  # its one line is printed: every process leaves with its code
            verdict[1] = e.code
    path, code = dist.broadcast(verdict)
    if code:
        sys.exit(code)
    return path, lock


def kept(run) -> str:
    if run.saved:
        return f"kept the last checkpoint, of update {run.saved[-1]}, in {run.ckpt_path}"
    return "no checkpoint was written"


def evaluation_due(args, update: int) -> bool:
    """Every --eval-every updates, and after the last (the one before the first is main's)."""
    return bool(args.eval_every and update % args.eval_every == 0) or update == args.num_updates


def checkpoint_due(args, update: int) -> bool:
    """Every --checkpoint-every updates, and after the last."""
    return update == args.num_updates or bool(args.checkpoint_every and update % args.checkpoint_every == 0)


def pausing(args, update: int, start_update: int) -> bool:
    """--stop-after-updates reached before the last update: checkpoint and stop, to be resumed."""
    return (
        bool(args.stop_after_updates)
        and update - start_update + 1 >= args.stop_after_updates
        and update < args.num_updates
    )
