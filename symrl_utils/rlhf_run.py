"""The RLHF scripts' run harness, the same in sppo_rlhf_imdb.py and sppo_rlhf_tldr.py and not the algorithm: their
processes (one, or one per `accelerate launch` rank) and the collectives their steps use, the checks that need the
process count, the run directory, the training loop's schedule (when to evaluate, checkpoint and pause), the
checkpoint of the trainable state and its restore, the logs, the training loop's frame (a failed write in one line,
the run's clean-up) and the non-finite stop.

Guarantees (tested in tests/test_rlhf_run.py, and end to end through both scripts):
  - under a launcher the processes wait up to 2 h for one another (the main one may be building the caches);
  - every process reaches every decision together (a refusal, a failed lock), so none is left waiting in a
    collective; a refusal is one line from the main process, exit 2, and leaves no folder this run created;
  - the run directory is created and locked (symrl_utils.run's lock) by the main process before any work, and a
    fresh run refuses one that already holds a run;
  - a checkpoint holds every process's RNGs and only the trainable weights; a failed write stops every process
    (exit 74) with the last checkpoint intact; a stop request on any process checkpoints and exits 130 on all;
    non-finite numbers stop every process (exit 3) with the last checkpoint kept.
The functions read the scripts' `args` and `Run` duck-typed (the fields they read are named where they are used).
"""

import contextlib
import os
import random
import sys
from dataclasses import asdict, dataclass, field
from typing import NoReturn

import numpy as np
import torch

from symrl_utils.media import open_writer, start_tracking
from symrl_utils.run import (
    EXIT_INTERRUPTED,
    EXIT_IO_ERROR,
    EXIT_NON_FINITE,
    StopRequest,
    WriteError,
    lock_run_dir,
    quiet_writer_thread,
    run_path,
    save_checkpoint,
    start_fresh,
    write_failed,
)

CHECKPOINT_VERSION = 1  # the RLHF scripts' checkpoint format (both scripts)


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


def start_processes(cuda: bool, script: str) -> Dist:
    """The Accelerator: this process's place among those of `accelerate launch` (or the only one), its device and
    precision (bf16 where the GPU has it). Quiets transformers: our lines are the log."""
    from datetime import timedelta

    from accelerate import Accelerator, InitProcessGroupKwargs
    from transformers.utils import logging as hf_logging

    hf_logging.set_verbosity_error()  # the LOAD REPORTs of a new classifier or score head are expected, not news
    hf_logging.disable_progress_bar()  # our progress lines are the log; errors stay one line
    bf16 = cuda and torch.cuda.is_bf16_supported()
    # 2 h, not torch's 30 min: under a launcher the other processes wait while the main one builds the caches (the
    # first time only; `--prepare-only` in one process builds them beforehand)
    accelerator = Accelerator(
        cpu=not cuda,
        mixed_precision="bf16" if bf16 else "no",
        kwargs_handlers=[InitProcessGroupKwargs(timeout=timedelta(hours=2))],
    )
    return Dist(
        accelerator,
        accelerator.device,
        accelerator.process_index,
        accelerator.num_processes,
        accelerator.is_main_process,
        bf16,
        script,
    )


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


def stop_non_finite(run, what: str) -> NoReturn:
    """Non-finite numbers in an update, found on every process at once: stop (exit 3), the last checkpoint on disk
    the resume point. `what` says which numbers and where (`loss or gradient at update 3, epoch 2`)."""
    if run.dist.is_main:
        print(f"{run.dist.script}.py: non-finite {what}; {kept(run)}; stopping", file=sys.stderr)
    sys.exit(EXIT_NON_FINITE)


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


def open_logs(run, checkpoint: dict | None, start_update: int, record: dict):
    """The main process's logs: W&B with --track, tensorboard events in the run directory (a resume drops what its
    checkpoint did not see), a new run's hyperparameters table (the Args and `record`), and the run's header line."""
    args, dist = run.args, run.dist
    if not dist.is_main:
        return
    if args.track:  # the main process's logs, as its tensorboard events
        run.wandb_id = start_tracking(args, run.path, checkpoint and checkpoint.get("wandb_id"))
    resumed_at = start_update - 1 if checkpoint is not None else None  # the update the checkpoint holds
    run.writer = open_writer(run.path, args, resumed_at, processes=dist.world, **record)
    print(
        f"{run.path}: {args.num_updates} updates x {args.trajectories_per_update} trajectories, minibatch "
        f"{args.minibatch_size}, {args.update_epochs} epochs, {args.prompt_len}+{args.gen_len} tokens, "
        f"{dist.world} process(es), {dist.device}{' bf16' if dist.bf16 else ''}"
    )


def save_run(run, update: int):
    """A checkpoint of the state after `update`: the trainable weights (the LoRA adapter, or all) and the value head,
    the optimiser, every process's RNGs, the evaluations so far. A failed write stops every process (exit 74); the
    last checkpoint on disk stands."""
    dist = run.dist
    rng = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state() if dist.device.type == "cuda" else None,
    }
    rngs, error = [rng] * dist.world, None
    if dist.world > 1:
        torch.distributed.all_gather_object(rngs, rng)
    if dist.is_main:
        state = {
            "script": dist.script,
            "version": CHECKPOINT_VERSION,
            "args": asdict(run.args),
            "update": update,
            "rng": rngs,
            "processes": dist.world,
            "history": run.history,
            "optimizer": run.optimizer.state_dict(),
            "wandb_id": run.wandb_id,
            "model": {k: v for k, v in run.policy.state_dict().items() if k in run.trainable},
        }
        try:
            save_checkpoint(state, run.ckpt_path)
        except WriteError as e:
            error = e
    if dist.anywhere(error is not None):  # the main process's write failed: every process stops, the last one stands
        if dist.is_main:
            write_failed(dist.script, run.path, error)
        sys.exit(EXIT_IO_ERROR)
    run.saved.append(update)


def exit_if_interrupted(run, update: int, stop: StopRequest):
    """After a SIGINT/SIGTERM on any process, every process checkpoints the state after `update` (unless just done)
    and exits 130, to be resumed."""
    if run.dist.anywhere(bool(stop)):
        if run.saved[-1:] != [update]:
            save_run(run, update)
        if run.dist.is_main:
            print(f"\ninterrupted; saved the state after update {update} to {run.ckpt_path}", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)


def save_model(run):
    """--save-model: the final policy (HF folder, or LoRA adapter), its tokenizer and the value head, in `model/`."""
    out = os.path.join(run.path, "model")
    run.policy.lm.save_pretrained(out)
    run.tokenizer.save_pretrained(out)
    torch.save(run.policy.value_head.state_dict(), os.path.join(out, "value_head.pt"))
    print(f"model saved to {out}")


@contextlib.contextmanager
def guard(run, lock: int | None):
    """The training loop's frame, as `RunDir.guard` is the control scripts' (the stop request stays the script's: it
    covers the updates, not the summary after them). A failed write (a full disk, a failing or read-only mount) ends
    the run in one line, exit 74, the last checkpoint standing; the writer is closed inside (its last flush can fail
    too), then the W&B run and the lock, however the loop ends."""
    quiet_writer_thread()
    try:
        yield
        if run.writer is not None:
            run.writer.close()
    except (WriteError, OSError) as e:
        write_failed(run.dist.script, run.path, e)
    finally:
        close_run(run, lock)


def close_run(run, lock: int | None):
    """The logs and the run directory's lock, released however the run ends."""
    if run.writer is not None:
        with contextlib.suppress(OSError):
            run.writer.close()
    if run.wandb_id is not None:
        import wandb

        wandb.finish()
    if lock is not None:
        os.close(lock)


def restore(checkpoint: dict, policy, optimizer, trainable: set, dist: Dist):
    """A resume: the trainable weights, the optimiser and this process's RNGs as the checkpoint holds them. Returns
    (the first update to run, the evaluations so far)."""
    missing = set(policy.load_state_dict(checkpoint["model"], strict=False).missing_keys) & trainable
    assert not missing, f"checkpoint lacks trainable weights {sorted(missing)[:3]}"
    optimizer.load_state_dict(checkpoint["optimizer"])
    rng = checkpoint["rng"][dist.rank]
    random.setstate(rng["python"])
    np.random.set_state(rng["numpy"])
    torch.set_rng_state(rng["torch"])
    if dist.device.type == "cuda" and rng["cuda"] is not None:
        torch.cuda.set_rng_state(rng["cuda"])
    return checkpoint["update"] + 1, checkpoint["history"]
