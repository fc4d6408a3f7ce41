"""symrl_utils, the run harness every script imports, tested once and directly: the one-line CLI failures and the
--resume checks, default run names unique below the second, the writer lock, checksummed atomic checkpoints, the
stop request, the non-finite check, RunDir's save / diverged / interrupted / guard / open / end_update /
checked_backward, the flag ranges, and the media helpers. (tests/test_faults.py drives the same guarantees through
every script end to end.)"""

import dataclasses
import errno
import fcntl
import functools
import glob
import multiprocessing
import os
import signal
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from symrl_utils import cli, media, run


@dataclasses.dataclass
class Args:
    exp_name: str = "x"
    """the experiment"""
    run_name: str = ""
    """the run"""
    seed: int = 1
    """the seed"""
    lr: float = 0.5
    """a float"""
    track: bool = False
    """W&B"""
    eval_only: bool = False
    """evaluate"""
    cuda: bool = False
    """bookkeeping: may change on a resume"""


def one_line_exit(capsys, fn, *a, code=2):
    with pytest.raises(SystemExit) as e:
        fn(*a)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == code and len(err) == 1, err
    return err[0]


# ---- cli.py ---------------------------------------------------------------------------------------------------------
def test_fail_is_one_line_and_silent_off_rank_zero(capsys, monkeypatch):
    assert one_line_exit(capsys, cli.fail, "demo", "--lr", "too big") == "demo.py: error: --lr: too big"
    monkeypatch.setenv("RANK", "1")
    with pytest.raises(SystemExit) as e:
        cli.fail("demo", "--lr", "too big")
    assert e.value.code == 2 and capsys.readouterr().err == ""


def test_tyro_errors_are_condensed_to_one_line(capsys):
    line = one_line_exit(capsys, cli.tyro_cli, "demo", Args, ["--seed", "one"], Args(), "doc")
    assert line.startswith("demo.py: error: --seed") and "one" in line
    assert cli.tyro_cli("demo", Args, ["--seed", "3"], Args(), "doc").seed == 3


def test_read_resume_refuses_what_is_not_this_scripts_checkpoint(tmp_path, capsys):
    assert cli.read_resume("demo", 1, ["--seed", "2"]) is None
    missing = one_line_exit(capsys, cli.read_resume, "demo", 1, ["--resume", str(tmp_path / "nope.pt")])
    assert "--resume: no checkpoint at" in missing
    run.save_checkpoint({"script": "other", "version": 1, "args": {}}, str(tmp_path / "checkpoint.pt"))
    foreign = one_line_exit(capsys, cli.read_resume, "demo", 1, ["--resume", str(tmp_path)])  # a directory
    assert "is a other checkpoint, not a demo v1 one" in foreign
    run.save_checkpoint({"script": "demo", "version": 1, "args": {"seed": 4}}, str(tmp_path / "checkpoint.pt"))
    ckpt = cli.read_resume("demo", 1, [f"--resume={tmp_path}"])
    assert ckpt["args"] == {"seed": 4} and ckpt["path"] == str(tmp_path / "checkpoint.pt")
    data = (tmp_path / "checkpoint.pt").read_bytes()
    (tmp_path / "checkpoint.pt").write_bytes(data[:-5] + b"xxxxx")
    damaged = one_line_exit(capsys, cli.read_resume, "demo", 1, ["--resume", str(tmp_path)])
    assert "its bytes are damaged: the checksum does not match" in damaged


def test_a_checkpoint_from_before_checksums_loads_with_a_note(tmp_path, capsys):
    torch.save({"script": "demo", "version": 1, "args": {}}, str(tmp_path / "old.pt"))  # torch's zip, no header
    ckpt = cli.read_resume("demo", 1, ["--resume", str(tmp_path / "old.pt")])
    assert "unchecked" not in ckpt and "predates checkpoint checksums" in capsys.readouterr().err


def test_args_from_checkpoint_names_unknown_fields_and_defaults_new_ones(capsys):
    refused = one_line_exit(capsys, cli.args_from_checkpoint, "demo", Args, {"cuda"}, {"gone": 1}, "p")
    assert "another revision of demo.py: its Args have gone" in refused
    args = cli.args_from_checkpoint("demo", Args, {"cuda"}, {"seed": 7, "exp_name": "y"}, "p")
    assert args["seed"] == 7 and args["lr"] == 0.5
    note = capsys.readouterr().err
    assert "predates --run-name, --lr, --track, --eval-only" in note and "--cuda" not in note  # bookkeeping: silent


def test_check_flags(capsys, monkeypatch):
    cli.check_flags("demo", Args())
    assert one_line_exit(capsys, cli.check_flags, "demo", Args(lr=float("nan"))) == (
        "demo.py: error: --lr: must be a finite number (got nan)"
    )
    assert "must be a plain name" in one_line_exit(capsys, cli.check_flags, "demo", Args(run_name="../up"))
    assert "must be a plain name" in one_line_exit(capsys, cli.check_flags, "demo", Args(exp_name=" "))
    monkeypatch.setattr(cli.importlib.util, "find_spec", lambda name: None)
    assert "--track: needs wandb" in one_line_exit(capsys, cli.check_flags, "demo", Args(track=True))


def test_check_resume(capsys):
    ckpt = {"args": dataclasses.asdict(Args(seed=2)), "path": "c.pt"}
    cli.check_resume("demo", Args(seed=2, cuda=True), ckpt, {"cuda", "eval_only"}, "the agent")  # bookkeeping only
    changed = one_line_exit(capsys, cli.check_resume, "demo", Args(seed=3), ckpt, {"cuda"}, "the agent")
    assert changed == "demo.py: error: --seed: is 3 but the checkpoint was trained with 2"
    model = {**ckpt, "kind": "model"}
    assert "is a saved model (weights only)" in one_line_exit(
        capsys, cli.check_resume, "demo", Args(seed=2), model, {"eval_only"}, "the agent"
    )
    assert "--eval-only: needs --resume CHECKPOINT: the agent to evaluate" in one_line_exit(
        capsys, cli.check_resume, "demo", Args(eval_only=True), None, set(), "the agent"
    )


# ---- run.py: names, the lock, checkpoints -------------------------------------------------------------------------
def test_run_path_is_the_given_name_or_a_new_unique_one(tmp_path, monkeypatch):
    assert run.run_path(str(tmp_path), "mine", "Env-v1", "x", 1) == str(tmp_path / "mine")
    monkeypatch.setattr(run.time, "time", lambda: 1234.5)
    names = [os.path.basename(run.run_path(str(tmp_path), "", "ALE/Pong-v5", "x", 3)) for _ in range(3)]
    assert names == ["ALE_Pong-v5__x__3__1234", "ALE_Pong-v5__x__3__1234-2", "ALE_Pong-v5__x__3__1234-3"]
    assert all((tmp_path / n).is_dir() for n in names)  # claimed: a second launch cannot take them


def claim(folder, queue):
    queue.put(run.run_path(folder, "", "Env", "x", 1))


def test_launches_within_one_second_get_different_names(tmp_path):
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    procs = [ctx.Process(target=claim, args=(str(tmp_path), queue)) for _ in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    paths = [queue.get(timeout=5) for _ in procs]
    assert len(set(paths)) == 4, paths


def test_the_lock_refuses_a_second_writer_and_clears_stale_temporaries(tmp_path, capsys):
    path = str(tmp_path / "r")
    os.makedirs(path)
    open(os.path.join(path, "checkpoint.pt.tmp999"), "w").close()
    fd = run.lock_run_dir("demo", path, "--run-dir")
    assert not glob.glob(os.path.join(path, "*.tmp*"))
    assert open(os.path.join(path, ".lock")).read().startswith(f"pid {os.getpid()} on ")
    line = one_line_exit(capsys, run.lock_run_dir, "demo", path, "--resume")  # a second open file: a second writer
    assert line.startswith(f"demo.py: error: --resume: '{path}' is in use by pid {os.getpid()}")
    os.close(fd)
    os.close(run.lock_run_dir("demo", path, "--resume"))  # released: free again
    (tmp_path / "file").write_text("")
    assert "cannot use" in one_line_exit(capsys, run.lock_run_dir, "demo", str(tmp_path / "file" / "r"), "--run-dir")


def test_start_fresh_refuses_a_run_and_clears_an_attempt_without_checkpoint(tmp_path, capsys):
    (tmp_path / "events.out.tfevents.1.host").write_text("")
    run.start_fresh("demo", str(tmp_path))
    assert not list(tmp_path.iterdir()) and "stopped before its first checkpoint" in capsys.readouterr().err
    (tmp_path / "checkpoint.pt").write_text("")
    assert "already holds a run" in one_line_exit(capsys, run.start_fresh, "demo", str(tmp_path))


def test_checkpoints_round_trip_and_a_failed_write_keeps_the_last(tmp_path, monkeypatch):
    path = str(tmp_path / "checkpoint.pt")
    run.save_checkpoint({"iteration": 1, "w": torch.ones(3), "rng": np.random.get_state()}, path)
    assert open(path, "rb").read().startswith(run.CHECKPOINT_HEADER)
    back = run.load_checkpoint(path)
    assert back["iteration"] == 1 and torch.equal(back["w"], torch.ones(3))

    def full(*a):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(run.WriteError, match="No space left on device.*previous checkpoint is unchanged"):
        run.save_checkpoint({"iteration": 2}, path)
    monkeypatch.undo()
    assert os.listdir(tmp_path) == ["checkpoint.pt"] and run.load_checkpoint(path)["iteration"] == 1
    (tmp_path / "checkpoint.pt").write_bytes(b"garbage\n123")
    with pytest.raises(ValueError, match="header is damaged"):
        run.load_checkpoint(path)


# ---- run.py: stopping -------------------------------------------------------------------------------------------
def test_a_signal_is_a_request_and_the_handlers_come_back(capfd):
    before = signal.getsignal(signal.SIGTERM)
    with run.StopRequest() as stop:
        assert not stop
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGINT)
        assert stop and stop.signals == [signal.SIGTERM, signal.SIGINT]
    assert signal.getsignal(signal.SIGTERM) is before
    err = capfd.readouterr().err
    assert "SIGTERM: stopping at the end of this update" in err and "SIGINT: already stopping" in err


def test_first_non_finite_names_the_weight_or_the_optimizer_state():
    model = torch.nn.Linear(2, 2)
    optimizer = torch.optim.Adam(model.parameters())
    model(torch.ones(1, 2)).sum().backward()
    optimizer.step()
    assert run.first_non_finite(model, optimizer) is None
    with torch.no_grad():
        optimizer.state[model.bias]["exp_avg_sq"][0] = float("inf")
    assert run.first_non_finite(model, optimizer) == "optimizer state exp_avg_sq of bias"
    with torch.no_grad():
        model.weight[0, 1] = float("nan")
    assert run.first_non_finite(model, optimizer) == "weight weight"


def test_run_dir_saves_with_its_bookkeeping_and_stops_as_promised(tmp_path, capsys):
    path = str(tmp_path / "r")
    rd = run.RunDir("demo", 7, {"seed": 1}, path)
    rd.wandb_id, rd.recorder = "abc", media.VideoRecorder(str(tmp_path / "v"), 15, episode=5)
    rd.save({"iteration": 3, "global_step": 96})
    ckpt = run.load_checkpoint(rd.checkpoint)
    assert ckpt == {"script": "demo", "version": 7, "args": {"seed": 1}, "wandb_id": "abc", "video_episode": 5,
                    "iteration": 3, "global_step": 96}  # fmt: skip
    with pytest.raises(SystemExit) as e:
        rd.diverged("loss (nan) in epoch 1", {"iteration": 3, "global_step": 96}, 128)
    assert e.value.code == run.EXIT_NON_FINITE
    assert capsys.readouterr().err.strip() == (
        f"demo.py: non-finite loss (nan) in epoch 1 at update 4, step 128; saved the state before this update to "
        f"{rd.checkpoint}; stopping"
    )
    with pytest.raises(SystemExit) as e:
        rd.stop_non_finite("weight w after the step", 5, 160)
    assert e.value.code == run.EXIT_NON_FINITE and capsys.readouterr().err.strip() == (
        f"demo.py: non-finite weight w after the step at update 5, step 160; kept the last checkpoint, of update 3, "
        f"in {rd.checkpoint}; stopping"
    )
    with pytest.raises(SystemExit) as e:
        rd.interrupted(3)
    assert e.value.code == run.EXIT_INTERRUPTED and rd.saved == [3, 3]
    assert capsys.readouterr().err.strip() == f"interrupted; saved the state after update 3 to {rd.checkpoint}"
    rd.close()
    again = run.RunDir("demo", 7, {"seed": 1}, path, resuming_from=3)  # the lock was released; a resume may open it
    assert again.saved == [3]
    again.close()
    assert "already holds a run" in one_line_exit(capsys, run.RunDir, "demo", 7, {}, path)


class Closing:
    def __init__(self, fail=False):
        self.closed, self.fail = 0, fail

    def close(self):
        self.closed += 1
        if self.fail and self.closed == 1:
            raise OSError(errno.EIO, os.strerror(errno.EIO))


def test_guard_turns_a_failed_write_into_one_line_and_closes_everything(tmp_path, capsys):
    rd = run.RunDir("demo", 1, {}, str(tmp_path / "r"))
    writer, envs = Closing(), Closing()
    with pytest.raises(SystemExit) as e, rd.guard(writer, None, envs):
        raise run.WriteError(
            "cannot write checkpoint 'x': No space left on device; the previous checkpoint is unchanged"
        )
    assert e.value.code == run.EXIT_IO_ERROR and envs.closed == 1 and writer.closed >= 1
    assert capsys.readouterr().err.strip() == (
        "demo.py: error: cannot write checkpoint 'x': No space left on device; the previous checkpoint is unchanged"
    )
    fd = os.open(os.path.join(rd.path, ".lock"), os.O_RDWR)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # the lock is free again
    os.close(fd)
    rd = run.RunDir("demo", 1, {}, str(tmp_path / "s"))
    with pytest.raises(SystemExit) as e, rd.guard(Closing(fail=True)):  # the writer's last flush fails
        pass
    assert e.value.code == run.EXIT_IO_ERROR and "cannot write to" in capsys.readouterr().err
    rd = run.RunDir("demo", 1, {}, str(tmp_path / "t"))
    with rd.guard(Closing()) as stop:
        assert not stop and signal.getsignal(signal.SIGTERM) == stop.handle
    assert signal.getsignal(signal.SIGTERM) != stop.handle


# ---- media.py -------------------------------------------------------------------------------------------------------
def test_video_schedule_is_cleanrls_and_frames_make_a_file(tmp_path):
    recorder = media.VideoRecorder(str(tmp_path), 15)
    recorded = []
    for episode in range(2001):
        recorder.episode = episode
        if recorder.recording():
            recorded.append(episode)
    assert recorded == [0, 1, 8, 27, 64, 125, 216, 343, 512, 729, 1000, 2000]
    recorder = media.VideoRecorder(str(tmp_path), 15)
    for _ in range(5):
        recorder.frame(np.zeros((84, 84), np.uint8))
    recorder.end_episode()
    assert recorder.episode == 1 and (tmp_path / "episode-0.mp4").stat().st_size > 0


def test_open_writer_logs_the_args_once_and_save_model_and_log_evaluation(tmp_path, capsys):
    writer = media.open_writer(str(tmp_path / "r"), Args(), None, batch_size=32)
    writer.close()
    acc = EventAccumulator(str(tmp_path / "r"))
    acc.Reload()
    text = acc.Tensors("hyperparameters/text_summary")[0].tensor_proto.string_val[0].decode()
    assert "|seed|1|" in text and "|batch_size|32|" in text
    writer = media.open_writer(str(tmp_path / "r2"), Args(), 64)
    writer.close()
    acc = EventAccumulator(str(tmp_path / "r2"))
    acc.Reload()
    assert "hyperparameters/text_summary" not in acc.Tags()["tensors"]
    path = media.save_model(str(tmp_path), "demo", 1, {"seed": 1}, 640, model={"w": torch.ones(1)})
    saved = torch.load(path)  # torch's default reader (weights_only=True): plain data
    assert saved["kind"] == "model" and saved["global_step"] == 640 and saved["script"] == "demo"
    media.log_evaluation({"global_step": 640, "path": path}, [1.0, 3.0], "most probable actions", "full games")
    out = capsys.readouterr().out
    assert f"eval of {path} (step 640, most probable actions): mean return 2.0 +- 1.0 over 2 full games" in out
    acc = EventAccumulator(str(tmp_path / "eval"))
    acc.Reload()
    assert [(e.step, e.value) for e in acc.Scalars("eval/episodic_return")] == [(640, 2.0)]


def test_the_package_imports_without_the_scripts():
    # symrl_utils stands alone: nothing in it imports a script (a script imports it)
    for module in (cli, run, media):
        assert not any(name in sys.modules[module.__name__].__dict__ for name in ("Args", "SCRIPT", "main"))


@dataclasses.dataclass
class Ranges:
    lr: float = 0.5
    n: int = 4
    z: float = -1.0
    p: float = 0.0
    w: float = 3.0
    stop: int | None = None


RULES = dict(
    lr="must be in (0, 1]",
    n="must be >= 1",
    z="must be < 0: it stands for log 0",
    p="is a probability, must be in [0, 1)",
    w="must be <= 3",
    stop="must be >= 1",
)


def test_check_ranges_reads_each_rule_from_its_message_and_refuses_the_first_flag_outside(capsys):
    for inside in (Ranges(), Ranges(lr=1.0, n=1, p=0.0, w=-7.0, stop=1)):  # closed ends included; None (unset) passes
        cli.check_ranges("demo", inside, **RULES)
    for outside, line in [
        (Ranges(lr=0.0), "--lr: must be in (0, 1] (got 0.0)"),
        (Ranges(lr=1.5), "--lr: must be in (0, 1] (got 1.5)"),
        (Ranges(n=0), "--n: must be >= 1 (got 0)"),
        (Ranges(z=0.0), "--z: must be < 0: it stands for log 0 (got 0.0)"),
        (Ranges(p=1.0), "--p: is a probability, must be in [0, 1) (got 1.0)"),
        (Ranges(p=-0.1), "--p: is a probability, must be in [0, 1) (got -0.1)"),
        (Ranges(w=3.5), "--w: must be <= 3 (got 3.5)"),
        (Ranges(stop=0), "--stop: must be >= 1 (got 0)"),
        (Ranges(n=0, lr=2.0, stop=0), "--lr: must be in (0, 1] (got 2.0)"),  # the first in the rules' order
    ]:
        check = functools.partial(cli.check_ranges, "demo", outside, **RULES)
        assert one_line_exit(capsys, check) == f"demo.py: error: {line}"


@dataclasses.dataclass
class RunArgs:
    run_dir: str = ""
    run_name: str = "r"
    exp_name: str = "x"
    seed: int = 1
    checkpoint_every: int = 2
    stop_after_updates: int | None = 3


def test_run_dir_open_and_end_update_save_pause_and_stop_on_schedule(tmp_path, capsys):
    args = RunArgs(run_dir=str(tmp_path))
    rd = run.RunDir.open("demo", 1, args, None, "Task")
    assert rd.path == str(tmp_path / "r") and rd.args == dataclasses.asdict(args) and rd.first == 1
    paused = [rd.end_update(i, 10, False, {"iteration": i, "global_step": 8 * i}) for i in (1, 2, 3)]
    assert paused == [False, False, True] and rd.saved == [2, 3]  # every 2nd, and at the pause after 3 updates
    assert f"stopped after 3 updates; continue with --resume {rd.checkpoint}" in capsys.readouterr().out
    rd.close()
    again = run.RunDir.open("demo", 1, args, {"path": rd.checkpoint, "iteration": 3}, "Task")
    assert again.path == rd.path and again.first == 4 and again.saved == [3]
    assert not again.end_update(4, 5, False, {"iteration": 4}) and not again.end_update(5, 5, False, {"iteration": 5})
    assert again.saved == [3, 4, 5]  # the pause counts this process's updates; the last one is saved, not a pause
    with pytest.raises(SystemExit) as e:
        again.end_update(7, 9, True, {"iteration": 7})  # a stop request: saved, exit 130
    assert e.value.code == run.EXIT_INTERRUPTED and run.load_checkpoint(again.checkpoint)["iteration"] == 7
    again.close()
    assert run.RunDir.open("demo", 1, RunArgs(run_dir=str(tmp_path), run_name=""), None, "A/B").path.startswith(
        str(tmp_path / "A_B__x__1__")
    )


def test_checked_backward_clips_or_stops_before_the_step(tmp_path, capsys):
    rd = run.RunDir("demo", 1, {}, str(tmp_path / "r"))
    module = torch.nn.Linear(3, 1)
    optimizer = torch.optim.SGD(module.parameters(), lr=0.1)
    before = {"iteration": 4, "global_step": 40}
    rd.checked_backward((module(torch.ones(5, 3)) * 100).sum(), module, optimizer, 1e-3, before, 48)
    norm = torch.cat([p.grad.flatten() for p in module.parameters()]).norm()
    assert abs(norm.item() - 1e-3) < 1e-6 and rd.saved == []  # finite: the gradients, clipped; nothing saved
    zero = (module.weight - module.weight.detach()).abs().sqrt().sum()  # 0, with a nan gradient
    for loss, what in [
        (module(torch.full((1, 3), float("nan"))).sum(), "loss (nan) in epoch 2"),
        (zero, "gradient norm (nan) in epoch 2"),
    ]:
        line = one_line_exit(
            capsys,
            rd.checked_backward,
            loss,
            module,
            optimizer,
            0.5,
            before,
            48,
            "in epoch 2",
            code=run.EXIT_NON_FINITE,
        )
        assert line == (
            f"demo.py: non-finite {what} at update 5, step 48; saved the state before this update to {rd.checkpoint}; "
            "stopping"
        )
    with torch.no_grad():
        module.bias.fill_(float("inf"))
    loss = module(torch.ones(1, 3)).sum()
    line = one_line_exit(
        capsys, rd.checked_backward, loss, module, optimizer, 0.5, before, 48, code=run.EXIT_NON_FINITE
    )
    assert line.startswith("demo.py: non-finite weight bias at update 5")  # the loss named by where it came from
    assert run.load_checkpoint(rd.checkpoint)["iteration"] == 4
    rd.close()


def test_start_evaluation_seeds_and_films_into_the_run_and_log_evaluation_closes_it(tmp_path, capsys):
    checkpoint = {"path": str(tmp_path / "r" / "checkpoint.pt"), "global_step": 64}
    args = SimpleNamespace(cuda=False, seed=3, capture_video=True)
    device, recorder = media.start_evaluation(args, checkpoint, 15)
    draw = torch.rand(2)
    torch.manual_seed(3)
    assert device == torch.device("cpu") and torch.equal(draw, torch.rand(2))  # the same draws every time
    assert recorder.folder == str(tmp_path / "r" / "eval" / "videos" / "step-64") and recorder.fps == 15
    recorder.frame(np.zeros((84, 84), np.uint8))
    media.log_evaluation(checkpoint, [2.0], "sampled actions", "episodes", recorder)
    assert recorder.video is None and (tmp_path / "r" / "eval" / "videos" / "step-64" / "episode-0.mp4").stat().st_size
    assert "mean return 2.0 +- 0.0 over 1 episodes" in capsys.readouterr().out
    assert media.start_evaluation(SimpleNamespace(cuda=False, seed=3, capture_video=False), checkpoint, 15)[1] is None


def test_cloned_copies_tensors_and_arrays_and_keeps_the_rest():
    state = {"w": torch.ones(2), "a": [np.zeros(2), {"n": 3, "s": "x"}], "t": (1, 2)}
    copied = run.cloned(state)
    state["w"].add_(1)
    state["a"][0] += 1
    assert torch.equal(copied["w"], torch.ones(2)) and not copied["a"][0].any()
    assert copied["a"][1] == {"n": 3, "s": "x"} and copied["t"] is state["t"]


def test_a_path_is_told_from_a_hub_id():
    from symrl_utils.cli import looks_like_path

    for name in ("./m", "/abs/m", "~/m", "data.csv", "d.jsonl", "d.json", "d.parquet", "owner/data.csv"):
        assert looks_like_path(name), name
    for name in ("gpt2", "lvwerra/distilbert-imdb", "CarperAI/openai_summarize_tldr", "imdb"):
        assert not looks_like_path(name), name
