"""symrl_utils/rlhf_run.py, the RLHF scripts' harness, tested directly and in one process (no model, no launcher):
the collectives' one-process identities, a refusal's one line and the folders it leaves, the process-count checks,
the run directory's creation, lock and refusals, the loop's schedule, the non-finite stop, and the loop's guard
(the writer and lock closed however it ends, a failed write in one line). (tests/test_rlhf_imdb_run.py and
tests/test_rlhf_tldr_run.py drive the same through both scripts, under a two-process launcher too.)"""

import errno
import fcntl
import os
import sys
from dataclasses import make_dataclass
from datetime import timedelta
from types import SimpleNamespace

import pytest
import torch

from symrl_utils import rlhf_run
from symrl_utils.rlhf_run import Dist
from symrl_utils.run import save_checkpoint


def dist(world=1, is_main=True):
    return Dist(None, torch.device("cpu"), rank=0, world=world, is_main=is_main, bf16=False, script="demo")


def refusal(capsys, fn, *a):
    with pytest.raises(SystemExit) as e:
        fn(*a)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) <= 1, err
    return err[0] if err else ""


def run_args(tmp_path, **changes):
    fields = dict(prepare_only=False, run_dir=str(tmp_path / "runs"), run_name="", exp_name="e", seed=3)
    return SimpleNamespace(**{**fields, **changes})


def test_the_collectives_of_one_process_are_identities():
    d = dist()
    t = torch.tensor([1.5, -2.0])
    assert d.all_reduce(t) is t
    assert d.anywhere(True) is True and d.anywhere(False) is False
    sums = d.sum_named({"b": torch.tensor(2.0, dtype=torch.float64), "a": 3, "c": torch.tensor(0.25)})
    assert list(sums) == ["b", "a", "c"] and sums == {"b": 2.0, "a": 3.0, "c": 0.25}
    assert all(type(v) is float for v in sums.values())
    objects = ["path", 0]
    assert d.broadcast(objects) is objects and objects == ["path", 0]


def test_die_is_one_line_from_the_main_process_and_removes_the_folders_this_run_made(tmp_path, capsys):
    keep = tmp_path / "keep"
    (keep / "new" / "run").mkdir(parents=True)
    (keep / "other").mkdir()  # a folder that was there before the run: never removed
    (keep / "new" / "run" / ".lock").write_text("pid 1")
    d = dist()
    d.made = [str(keep / "new" / "run"), str(keep / "new"), str(keep)]  # deepest first; `keep` is not empty
    assert refusal(capsys, d.die, "--dataset", "cannot use 'x'") == "demo.py: error: --dataset: cannot use 'x'"
    assert not (keep / "new").exists() and (keep / "other").is_dir()
    assert refusal(capsys, dist(is_main=False).die, "--dataset", "no") == ""  # the other processes: silent, exit 2


def test_check_processes_refuses_what_does_not_divide_among_the_processes(capsys):
    args = SimpleNamespace(trajectories_per_update=8, minibatch_size=4, micro_batch_size=0)
    rlhf_run.check_processes(args, {"processes": 2}, dist(world=2))  # all fit: nothing said
    assert capsys.readouterr().err == ""
    line = refusal(capsys, rlhf_run.check_processes, args, {"processes": 1}, dist(world=2))
    assert line == "demo.py: error: --resume: the checkpoint was written by 1 process(es), this run has 2"
    odd = SimpleNamespace(trajectories_per_update=6, minibatch_size=3, micro_batch_size=0)
    assert "must both divide among the 2 processes" in refusal(capsys, rlhf_run.check_processes, odd, None, dist(2))
    micro = SimpleNamespace(trajectories_per_update=8, minibatch_size=8, micro_batch_size=3)
    line = refusal(capsys, rlhf_run.check_processes, micro, None, dist(world=2))
    assert line == "demo.py: error: --micro-batch-size: 3 does not divide the per-process minibatch of 4"


def test_a_fresh_run_directory_is_created_locked_and_named_like_cleanrls(tmp_path):
    d = dist()
    path, lock = rlhf_run.open_run_dir(run_args(tmp_path), None, d, task="imdb")
    try:
        assert os.path.dirname(path) == str(tmp_path / "runs")
        assert os.path.basename(path).startswith("imdb__e__3__")
        assert d.made == [os.path.abspath(path), str(tmp_path / "runs")]  # what a later refusal removes
        fd = os.open(os.path.join(path, ".lock"), os.O_RDWR)
        with pytest.raises(BlockingIOError):  # held: a second writer is refused
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        os.close(fd)
    finally:
        os.close(lock)
    # --prepare-only: no run directory at all
    assert rlhf_run.open_run_dir(run_args(tmp_path / "p", prepare_only=True), None, dist(), "imdb") == (None, None)
    assert not (tmp_path / "p").exists()


def test_a_run_directory_in_use_or_holding_a_run_is_refused_in_one_line(tmp_path, capsys):
    path, lock = rlhf_run.open_run_dir(run_args(tmp_path, run_name="r"), None, dist(), task="tldr")
    try:
        line = refusal(capsys, rlhf_run.open_run_dir, run_args(tmp_path, run_name="r"), None, dist(), "tldr")
        assert line.startswith("demo.py: error: --run-dir: ") and "one writer per run directory" in line
    finally:
        os.close(lock)
    save_checkpoint({"script": "demo"}, os.path.join(path, "checkpoint.pt"))
    # a resume goes on in the checkpoint's directory, whatever --run-dir says
    checkpoint = {"path": os.path.join(path, "checkpoint.pt")}
    resumed, lock = rlhf_run.open_run_dir(run_args(tmp_path / "elsewhere"), checkpoint, dist(), "tldr")
    os.close(lock)
    assert resumed == os.path.abspath(path) and not (tmp_path / "elsewhere").exists()
    # a fresh run there is not (last: the process that is refused exits, and its lock with it; here it stays held)
    line = refusal(capsys, rlhf_run.open_run_dir, run_args(tmp_path, run_name="r"), None, dist(), "tldr")
    assert "--run-name" in line and "already holds a run" in line


def test_the_schedule_evaluates_checkpoints_and_pauses_where_the_flags_say():
    args = SimpleNamespace(num_updates=10, eval_every=4, checkpoint_every=3, stop_after_updates=None)
    assert [u for u in range(1, 11) if rlhf_run.evaluation_due(args, u)] == [4, 8, 10]
    assert [u for u in range(1, 11) if rlhf_run.checkpoint_due(args, u)] == [3, 6, 9, 10]
    args.eval_every = args.checkpoint_every = 0  # 0: only after the last update
    assert [u for u in range(1, 11) if rlhf_run.evaluation_due(args, u) or rlhf_run.checkpoint_due(args, u)] == [10]
    assert not any(rlhf_run.pausing(args, u, 1) for u in range(1, 11))
    args.stop_after_updates = 3  # counted from this process's first update; never at the last one
    assert [u for u in range(5, 11) if rlhf_run.pausing(args, u, start_update=5)] == [7, 8, 9]
    assert not rlhf_run.pausing(args, 10, start_update=8)


def test_kept_non_finite_and_first_line_say_what_the_messages_need():
    run = SimpleNamespace(saved=[], ckpt_path="/r/checkpoint.pt")
    assert rlhf_run.kept(run) == "no checkpoint was written"
    run.saved = [2, 5]
    assert rlhf_run.kept(run) == "kept the last checkpoint, of update 5, in /r/checkpoint.pt"
    e = rlhf_run.NonFinite(3)
    assert e.epoch == 3 and str(e) == "non-finite loss or gradient in epoch 3"
    assert rlhf_run.first_line(ValueError("bad file\nTraceback detail")) == "bad file"
    assert rlhf_run.first_line(KeyError()) == "KeyError"


def test_stop_non_finite_is_one_line_from_the_main_process_and_exit_3(capsys):
    run = SimpleNamespace(dist=dist(), saved=[4], ckpt_path="/r/checkpoint.pt")
    with pytest.raises(SystemExit) as e:
        rlhf_run.stop_non_finite(run, "loss or gradient at update 5, epoch 2")
    assert e.value.code == 3
    assert capsys.readouterr().err == (
        "demo.py: non-finite loss or gradient at update 5, epoch 2; kept the last checkpoint, of update 4, in "
        "/r/checkpoint.pt; stopping\n"
    )
    run.dist = dist(is_main=False)
    with pytest.raises(SystemExit) as e:
        rlhf_run.stop_non_finite(run, "weights after update 5")
    assert e.value.code == 3 and capsys.readouterr().err == ""  # the other processes: silent, the same exit


class Closing:
    def __init__(self, fail=False):
        self.closed, self.fail = 0, fail

    def close(self):
        self.closed += 1
        if self.fail:
            raise OSError(28, "No space left on device")


def guarded_run(tmp_path, writer):
    return SimpleNamespace(dist=dist(), path=str(tmp_path), writer=writer, wandb_id=None)


def test_the_guard_closes_the_writer_and_the_lock_however_the_loop_ends(tmp_path, capsys):
    lock = os.open(tmp_path / ".lock", os.O_RDWR | os.O_CREAT)
    writer = Closing()
    with rlhf_run.guard(guarded_run(tmp_path, writer), lock):
        pass
    assert writer.closed == 2 and capsys.readouterr().err == ""  # closed inside, then again (a no-op) by close_run
    with pytest.raises(OSError):
        os.fstat(lock)  # released
    lock, writer = os.open(tmp_path / ".lock", os.O_RDWR), Closing()
    with pytest.raises(RuntimeError), rlhf_run.guard(guarded_run(tmp_path, writer), lock):
        raise RuntimeError("a bug is a traceback, not a one-line exit")
    assert writer.closed == 1 and capsys.readouterr().err == ""
    with pytest.raises(OSError):
        os.fstat(lock)


@pytest.mark.parametrize("code", [130, 3])  # a stop request (exit_if_interrupted), non-finite weights (stop_non_finite)
def test_the_guard_lets_the_scripts_exits_through_and_still_closes(tmp_path, capsys, code):
    lock, writer = os.open(tmp_path / ".lock", os.O_RDWR | os.O_CREAT), Closing()
    with pytest.raises(SystemExit) as e, rlhf_run.guard(guarded_run(tmp_path, writer), lock):
        sys.exit(code)
    assert e.value.code == code and writer.closed == 1 and capsys.readouterr().err == ""
    with pytest.raises(OSError):
        os.fstat(lock)


@pytest.mark.parametrize(
    "error,line",
    [
        (rlhf_run.WriteError("cannot write checkpoint /r/checkpoint.pt: disk full"), "cannot write checkpoint"),
        (OSError(30, "Read-only file system"), "cannot write to {path!r}: Read-only file system"),
    ],
)
def test_a_failed_write_in_the_loop_is_one_line_and_exit_74(tmp_path, capsys, error, line):
    lock = os.open(tmp_path / ".lock", os.O_RDWR | os.O_CREAT)
    with pytest.raises(SystemExit) as e, rlhf_run.guard(guarded_run(tmp_path, Closing()), lock):
        raise error
    err = capsys.readouterr().err.splitlines()
    assert e.value.code == 74 and len(err) == 1 and err[0].startswith("demo.py: error: ")
    assert line.format(path=str(tmp_path)) in err[0]
    with pytest.raises(OSError):
        os.fstat(lock)


def test_the_writers_last_flush_failing_is_the_same_one_line(tmp_path, capsys):
    lock = os.open(tmp_path / ".lock", os.O_RDWR | os.O_CREAT)
    with pytest.raises(SystemExit) as e, rlhf_run.guard(guarded_run(tmp_path, Closing(fail=True)), lock):
        pass
    assert e.value.code == 74 and "No space left on device" in capsys.readouterr().err
    with pytest.raises(OSError):
        os.fstat(lock)


def test_start_processes_is_one_cpu_process_that_waits_2_h_for_the_others():
    d = rlhf_run.start_processes(False, "demo")
    assert (d.rank, d.world, d.is_main, d.bf16, d.script, d.device.type) == (0, 1, True, False, "demo", "cpu")
    assert d.accelerator.init_handler.timeout == timedelta(hours=2)  # the main process may be building the caches


def test_a_failed_checkpoint_write_is_one_line_and_exit_74_and_the_last_one_stands(tmp_path, capsys, monkeypatch):
    policy = torch.nn.Linear(2, 1)
    run = SimpleNamespace(
        dist=dist(),
        path=str(tmp_path),
        args=make_dataclass("Args", [("seed", int, 3)])(),
        history={"val": []},
        optimizer=torch.optim.SGD(policy.parameters(), lr=0.1),
        wandb_id=None,
        policy=policy,
        trainable={"weight", "bias"},
        ckpt_path=str(tmp_path / "checkpoint.pt"),
        saved=[],
    )
    rlhf_run.save_run(run, 1)
    assert run.saved == [1] and capsys.readouterr().err == ""
    good = (tmp_path / "checkpoint.pt").read_bytes()

    def fsync(fd):  # where a full or failing disk reports it
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", fsync)
    with pytest.raises(SystemExit) as e:
        rlhf_run.save_run(run, 2)
    err = capsys.readouterr().err.splitlines()
    assert e.value.code == 74 and len(err) == 1 and err[0].startswith("demo.py: error: cannot write checkpoint")
    assert "No space left on device; the previous checkpoint is unchanged" in err[0] and run.saved == [1]
    assert (tmp_path / "checkpoint.pt").read_bytes() == good and os.listdir(tmp_path) == ["checkpoint.pt"]
