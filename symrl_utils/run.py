"""The run directory and its checkpoints: one writer per run directory, checkpoints that carry their own checksum,
a failed write as one line (never a traceback, never a damaged checkpoint), SIGINT/SIGTERM as a request to stop at
the next update boundary, and the check that stops a run whose numbers are no longer finite.

Guarantees (each tested in tests/test_symrl_utils.py and, against every script, in tests/test_faults.py):
  - a second writer of a run directory is refused in one line naming the holder; a lock left by a killed process
    never blocks (an OS lock, dropped by the OS however the holder dies);
  - a checkpoint on disk is always whole: written to a temporary file, fsynced, renamed over the last one; its
    bytes are checked on reading, so damage is refused in one line, never loaded;
  - a checkpoint is data, never code: it is read with `torch.load(weights_only=True)`, so a file that pickles any
    other object (a crafted `os.system` call, say) is refused in one line before anything in it is built or run;
  - a signal only records a request, so none can interrupt a checkpoint write;
  - the exit codes: 2 bad input (cli.py), 3 non-finite numbers, 74 an I/O error, 130 stopped by a signal (resumable).
"""

import contextlib
import fcntl
import hashlib
import io
import os
import pickle
import pickletools
import re
import signal
import socket
import sys
import threading
import time
from dataclasses import asdict
from types import SimpleNamespace
from typing import NoReturn

import numpy as np
import torch

from symrl_utils.cli import fail

CHECKPOINT_HEADER = b"symmetric-rl checkpoint sha256 "  # + the payload's hex digest + b"\n", then torch.save's bytes
# The last revision whose scripts pickled numpy arrays into their checkpoints (the format this revision refuses)
LAST_PICKLING_REVISION = "87b65f8"
# Plain data is what torch.load(weights_only=True) reads: tensors, numbers, strings, bytes, lists, tuples, dicts.
# What the scripts keep that is not (numpy arrays and scalars: the normaliser, numpy's global RNG, observations) is
# written as {NDARRAY: tensor} and read back as the numpy value it was; ALE emulator states are bytes (atari.py).
NDARRAY = "__ndarray__"
EXIT_NON_FINITE, EXIT_IO_ERROR, EXIT_INTERRUPTED = 3, 74, 130  # 74: sysexits.h EX_IOERR; 130: resumable


class WriteError(Exception):
    """A write into the run directory failed; the message is the one line the user sees."""


def lock_run_dir(script: str, path: str, flag: str):
    """Create the run directory if needed and take its writer lock: an OS lock (flock) on `path/.lock`, which the
    OS drops when the holder dies, however it dies, so a stale lock never blocks a resume. Returns the lock's fd."""
    try:
        os.makedirs(path, exist_ok=True)
        fd = os.open(os.path.join(path, ".lock"), os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        fail(script, flag, f"cannot use {path!r} as a run directory: {e.strerror}")
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 200, 0).decode(errors="replace").strip() or "another process"
        fail(script, flag, f"{path!r} is in use by {holder}: one writer per run directory")
    except OSError as e:  # a filesystem without locks (some network mounts): go on, unprotected, and say so
        print(f"warning: cannot lock {path!r} ({e.strerror}): nothing stops a second writer", file=sys.stderr)
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
    for name in os.listdir(path):  # a writer killed mid-checkpoint left its temporary file; nobody else can be writing
        if name.startswith("checkpoint.pt.tmp"):
            os.remove(os.path.join(path, name))
    return fd


def start_fresh(script: str, path: str):
    """A new run in `path` (under its lock): refuse a directory that holds a run; clear the event files of an attempt
    killed before its first checkpoint (the same job, rerun, would otherwise show twice in tensorboard)."""
    if os.path.exists(os.path.join(path, "checkpoint.pt")):
        fail(
            script,
            "--run-name",
            f"{path!r} already holds a run: continue it with --resume {path}, or choose another --run-name",
        )
    stale = [name for name in os.listdir(path) if name.startswith("events.out.tfevents.")]
    for name in stale:
        os.remove(os.path.join(path, name))
    if stale:
        print(
            f"note: {path!r} held the logs of an attempt that stopped before its first checkpoint: starting over",
            file=sys.stderr,
        )


def to_data(obj):
    """`obj` as plain data: every numpy array or scalar inside it becomes {NDARRAY: a tensor of its values}."""
    if isinstance(obj, np.ndarray | np.generic):
        return {NDARRAY: torch.from_numpy(np.array(obj))}  # a copy; a 0-d array for a scalar
    if isinstance(obj, dict):
        out = type(obj)((k, to_data(v)) for k, v in obj.items())  # an OrderedDict (a state_dict) stays one
        if hasattr(obj, "_metadata"):  # a state_dict's module versions
            out._metadata = obj._metadata
        return out
    if isinstance(obj, list | tuple):
        return type(obj)(to_data(v) for v in obj)
    return obj


def from_data(obj, seen=None, open_=None):
    """to_data's inverse: each {NDARRAY: tensor} is the numpy array (or, 0-d, the numpy scalar) it was. Each container
    is decoded once (a file whose lists share their items costs its size, not the number of paths through it), and
    a container that holds itself is refused (ValueError)."""
    seen, open_ = ({}, set()) if seen is None else (seen, open_)
    if not isinstance(obj, dict | list | tuple):
        return obj
    if id(obj) in seen:
        return seen[id(obj)]
    if id(obj) in open_:
        raise ValueError("it holds a container inside itself, which no checkpoint does")
    open_.add(id(obj))
    if isinstance(obj, dict) and len(obj) == 1 and isinstance(obj.get(NDARRAY), torch.Tensor):
        value = obj[NDARRAY].numpy()
        out = value[()] if value.ndim == 0 else value
    elif isinstance(obj, dict):
        out = type(obj)((k, from_data(v, seen, open_)) for k, v in obj.items())
        if hasattr(obj, "_metadata"):
            out._metadata = obj._metadata
    else:
        out = type(obj)(from_data(v, seen, open_) for v in obj)
    open_.discard(id(obj))
    seen[id(obj)] = out
    return out


# What a checkpoint's pickle may name (torch.save's protocol 2, opcodes read by pickletools, never run): tensors and
# their storages, a state_dict's OrderedDict, bytes (protocol 2 writes them as _codecs.encode). Anything else is
# refused before torch.load, even what torch's own safe list allows (e.g. bytearray(N), which allocates N bytes).
DATA_GLOBALS = {"collections.OrderedDict", "_codecs.encode", "torch.storage.UntypedStorage", "torch._utils._rebuild_tensor_v2",
                "torch._utils._rebuild_tensor_v3", "torch._utils._rebuild_parameter"}  # fmt: skip
# What the scripts' checkpoints pickled up to LAST_PICKLING_REVISION (numpy arrays and scalars, ALE states)
OLD_FORMAT = {"numpy._core.multiarray._reconstruct", "numpy.core.multiarray._reconstruct", "numpy.ndarray",
              "numpy.dtype", "numpy._core.multiarray.scalar", "numpy.core.multiarray.scalar", "ale_py._ale_py.ALEState"}  # fmt: skip


def data_global(name: str) -> bool:
    if name in DATA_GLOBALS:
        return True
    module, _, attr = name.rpartition(".")
    # torch.FloatStorage and the other typed storages; torch.float32 and the other dtypes (_rebuild_tensor_v3's)
    return module == "torch" and (attr.endswith("Storage") or isinstance(getattr(torch, attr, None), torch.dtype))


def scan_pickle(payload: bytes):
    """(names, classic) of a torch zip's pickle, from its opcodes (pickletools parses, never runs them): the globals
    it would build, in order, and whether it is the classic form torch.save writes (protocol <= 2, every global named
    by a GLOBAL opcode). Raises ValueError(one line) for what is not a plain torch zip."""
    import zipfile

    try:
        with zipfile.ZipFile(io.BytesIO(payload)) as z:
            entries = z.infolist()
            if any(e.compress_type != zipfile.ZIP_STORED for e in entries):
                raise ValueError("a compressed zip entry, which torch.save never writes: checkpoints are data only")
            files = [e.filename for e in entries]
            roots = {f.split("/", 1)[0] for f in files}
            pkls = [e for e in entries if e.filename.count("/") == 1 and e.filename.endswith("/data.pkl")]
            # torch.save writes one folder holding one data.pkl, each name once: anything else could show this
            # check one pickle and torch.load another
            if len(set(files)) != len(files) or len(roots) != 1 or len(pkls) != 1:
                raise ValueError("not a torch file as torch.save writes one (one folder, one data.pkl, no name twice)")
            pkl = pkls[0]
            code = z.read(pkl)
    except zipfile.BadZipFile as e:
        raise ValueError(f"not a readable torch file (BadZipFile: {e})") from None
    names, classic = [], True
    try:
        for op, arg, _ in pickletools.genops(code):
            if op.name == "GLOBAL":
                names.append(arg.replace(" ", "."))
            elif op.name == "STACK_GLOBAL":  # its name comes off the stack: not the form torch.save writes
                classic = False
                names.append("a global named from the stack")
            elif op.name == "PROTO" and arg > 2:
                classic = False
    except Exception as e:  # a damaged pickle: nothing of it is run, and nothing of it is read either
        raise ValueError(f"not a readable torch file (its pickle: {type(e).__name__})") from None
    return names, classic


def refusal(names: list, classic: bool) -> str | None:
    """None if every global is plain data's; else the one line that says why the file is refused. Only a file in the
    classic form that names nothing but what the old format held is told to use the old revision: anything else
    might be a payload dressed as one, and the old revision would run it."""
    foreign = [n for n in dict.fromkeys(names) if not data_global(n)]
    if not foreign:
        return None
    if classic and all(n in OLD_FORMAT for n in foreign):
        return (
            f"it pickles numpy objects ({foreign[0]}): it was written before checkpoints were data only; "
            f"resume it with the revision that wrote it (commit {LAST_PICKLING_REVISION} or earlier), "
            "and only if you trust where it came from"
        )
    named = next((n for n in foreign if n not in OLD_FORMAT), foreign[0])
    return f"contains a pickled object ({named}): checkpoints are data only"


def save_checkpoint(state: dict, path: str):
    """Write `state` to `path` atomically and durably, under a checksum, as plain data (to_data). Raises WriteError
    (the partial temporary file removed, the previous checkpoint untouched) when the disk says no."""
    buffer = io.BytesIO()
    torch.save(to_data(state), buffer)
    payload = buffer.getbuffer()
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            f.write(CHECKPOINT_HEADER + hashlib.sha256(payload).hexdigest().encode() + b"\n")
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())  # on disk before it replaces the last good one
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise WriteError(
            f"cannot write checkpoint {path!r}: {e.strerror or e}; the previous checkpoint is unchanged"
        ) from None
    with contextlib.suppress(OSError):  # the rename itself on disk (some filesystems refuse a directory fsync)
        fd = os.open(os.path.dirname(os.path.abspath(path)), os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def load_checkpoint(path: str) -> dict:
    """Read a checkpoint, verify its checksum, and load it as data only. Raises ValueError(why, one line) for damaged
    or foreign bytes and for any file that pickles an object other than plain data, before building it. A checkpoint
    from before checksums (torch.save's zip alone) loads if it is plain data, with `unchecked` set for the caller
    to say so."""
    with open(path, "rb") as f:
        data = f.read()
    if data.startswith(b"PK\x03\x04"):
        payload, unchecked = data, True
    else:
        header, _, payload = data.partition(b"\n")
        if not header.startswith(CHECKPOINT_HEADER):
            raise ValueError("not a checkpoint of these scripts, or its header is damaged")
        if hashlib.sha256(payload).hexdigest().encode() != header[len(CHECKPOINT_HEADER) :]:
            raise ValueError("its bytes are damaged: the checksum does not match")
        unchecked = False
    checkpoint = load_data(payload)
    if isinstance(checkpoint, dict) and unchecked:
        checkpoint["unchecked"] = True
    return checkpoint


def load_data(payload: bytes):
    """torch.load's bytes as data only, as to_data wrote them: the pickle's globals are checked first (scan_pickle),
    then torch.load(weights_only=True) builds nothing but plain data. Raises ValueError(one line) for a file that is
    not plain data, or not a torch file at all."""
    names, classic = scan_pickle(payload)
    why = refusal(names, classic)
    if why:
        raise ValueError(why)
    try:
        return from_data(torch.load(io.BytesIO(payload), map_location="cpu", weights_only=True))
    except pickle.UnpicklingError as e:  # torch's own check, behind ours
        found = re.search(r"GLOBAL ([\w.]+)", str(e))
        raise ValueError(f"contains a pickled object ({found.group(1) if found else 'not plain data'}): checkpoints "
                         "are data only") from None  # fmt: skip
    except ValueError:
        raise
    except Exception as e:  # a damaged record, a truncated storage: torch's readers raise RuntimeError, EOFError, ...
        first = (str(e).strip().splitlines() or [""])[0][:120]
        raise ValueError(f"not a readable torch file ({type(e).__name__}{': ' + first if first else ''})") from None


class StopRequest:
    """SIGINT/SIGTERM (Ctrl-C, a cluster's preemption or time limit) as a request: the training loop looks at it at
    each update boundary, writes a checkpoint and exits 130. The handler only records the signal, so no signal can
    interrupt a checkpoint write; a second one says what is happening (SIGKILL still abandons the run, and then the
    last checkpoint on disk is intact)."""

    def __init__(self):
        self.signals = []

    def __enter__(self):
        self.handlers = {sig: signal.signal(sig, self.handle) for sig in (signal.SIGINT, signal.SIGTERM)}
        return self

    def __exit__(self, *exc):
        for sig, handler in self.handlers.items():
            signal.signal(sig, handler)

    def __bool__(self):
        return bool(self.signals)

    def handle(self, signum, frame):
        what = (
            "stopping at the end of this update, with a checkpoint"
            if not self.signals
            else "already stopping: the checkpoint is written at the end of this update"
        )
        os.write(2, f"\n{signal.Signals(signum).name}: {what}\n".encode())  # os.write: safe inside a print
        self.signals.append(signum)


def write_failed(script: str, path: str, e: OSError | WriteError) -> NoReturn:
    """A failed write (a full disk, a failing or read-only mount) under the run directory `path`: one line, exit 74;
    the last checkpoint stands."""
    why = e if isinstance(e, WriteError) else f"cannot write to {path!r}: {e.strerror or e}"
    print(f"{script}.py: error: {why}", file=sys.stderr)
    sys.exit(EXIT_IO_ERROR)


def quiet_writer_thread():
    """tensorboard's writer thread hands an I/O error to the main thread, which reports it in one line, and also
    prints it as a traceback of its own: keep that one off the terminal. Idempotent: runs after the first in one
    process (the tests, an evaluation after training) keep the one hook."""
    if getattr(threading.excepthook, "quiet_writer_thread", False):
        return
    default = threading.excepthook

    def hook(hook_args):
        if not (issubclass(hook_args.exc_type, OSError) and type(hook_args.thread).__name__ == "_AsyncWriterThread"):
            default(hook_args)

    hook.quiet_writer_thread = True
    threading.excepthook = hook


def first_non_finite(module, optimizer):
    """The first trainable weight or optimizer-state tensor holding inf or nan (None if there is none). The fast path
    is one sum per tensor and one host sync; only a non-finite sum (or an overflowing one) is looked at closely."""
    named = [(name, p) for name, p in module.named_parameters() if p.requires_grad]
    names = {id(p): name for name, p in named}
    named = [(f"weight {name}", p) for name, p in named] + [
        (f"optimizer state {key} of {names.get(id(p), '?')}", v)
        for p, state in optimizer.state.items()
        for key, v in state.items()
        if torch.is_tensor(v) and v.is_floating_point()
    ]
    with torch.no_grad():
        if bool(torch.isfinite(torch.stack([t.detach().sum(dtype=torch.float32) for _, t in named]).sum())):
            return None
        return next((name for name, t in named if not bool(torch.isfinite(t).all())), None)


def cloned(state):
    """A copy of a state dict whose tensors and arrays are cloned: what copy.deepcopy gives, at a fraction of its cost."""
    if isinstance(state, dict):
        return {k: cloned(v) for k, v in state.items()}
    if isinstance(state, list):
        return [cloned(v) for v in state]
    return state.clone() if torch.is_tensor(state) else state.copy() if isinstance(state, np.ndarray) else state


def run_path(run_dir: str, run_name: str, task: str, exp_name: str, seed: int) -> str:
    """The run directory of a fresh run: `run_dir/run_name`, or by default a new one, claimed at once: CleanRL's
    `{task}__{exp_name}__{seed}__{unix time}`, with `-2`, `-3`, ... appended where that name is taken (two launches
    within one second, a parallel test suite). The claim is an atomic mkdir: two processes never share a name."""
    if run_name:
        return os.path.join(run_dir, run_name)
    base = f"{task.replace('/', '_')}__{exp_name}__{seed}__{int(time.time())}"
    with contextlib.suppress(OSError):
        os.makedirs(run_dir, exist_ok=True)  # an unusable --run-dir is refused by lock_run_dir, in one line
    for k in range(1, 1000):
        path = os.path.join(run_dir, base if k == 1 else f"{base}-{k}")
        try:
            os.mkdir(path)
            return path
        except FileExistsError:
            continue
        except OSError:
            return path  # lock_run_dir says why, in one line
    return os.path.join(run_dir, base)


BATCH_FILE = "seed_batch.tsv"  # in a batch's own directory: each seed and the name of its run directory


def seed_slice(state, k: int):
    """Seed k's part of a learning state stacked over a batch of seeds (`--num-seeds`), in a single run's format (a
    batch of one): every tensor and array keeps its seed axis with one entry, every list (one entry a seed) keeps
    entry k; scalars, tuples (python's RNG state) and the optimizer's param_groups are shared."""
    if isinstance(state, dict):
        return {key: v if key == "param_groups" else seed_slice(v, k) for key, v in state.items()}
    if isinstance(state, list):
        return [state[k]]
    if torch.is_tensor(state) and state.dim():
        return state[k : k + 1].clone()
    if isinstance(state, np.ndarray) and state.ndim:
        return state[k : k + 1].copy()
    return state


def seed_name(name: str, seed) -> str:
    """`--run-name` for one seed (or a batch's seed range `1-15`): its `{seed}` filled in."""
    return name.replace("{seed}", str(seed))


class RunDir:
    """One training process's run directory: its writer lock (taken here, held until `close`), its `checkpoint.pt`
    and the updates saved to it. A fresh run refuses a directory that already holds one. The checkpoints' own
    bookkeeping (the script, its checkpoint version, the Args, the W&B run's id, the video recorder's episode) is
    added here to the learning state the script hands to `save`.

    A batch of seeds (`--num-seeds` > 1) is one run: this directory (`{seed}` or the default name's seed reads
    `1-15`) holds its lock and its checkpoint, every seed at once. Each seed also has a run directory of its own,
    named as its single run's (`seed_paths`), which the script logs into; it is locked as well, so no single run
    can write there meanwhile, and the finished batch leaves each seed's own final checkpoint in it: a finished
    seed's directory is then a finished single run's."""

    def __init__(self, script: str, version: int, args: dict, path: str, resuming_from: int | None = None):
        self.script, self.version, self.args, self.path = script, version, args, path
        self.lock = lock_run_dir(script, path, "--resume" if resuming_from is not None else "--run-dir")
        self.checkpoint = os.path.join(path, "checkpoint.pt")
        if resuming_from is None:
            start_fresh(script, path)
        self.saved = [] if resuming_from is None else [resuming_from]  # the updates on disk, the last one last
        self.first = 1 if resuming_from is None else resuming_from + 1  # this process's first update
        self.wandb_id, self.recorder = None, None  # set by the script once tracking and the recorder are started
        self.seeds = list(range(args.get("seed", 0), args.get("seed", 0) + args.get("num_seeds", 1)))
        self.seed_paths, self.seed_locks = [path], []

    @classmethod
    def open(cls, script: str, version: int, args, checkpoint: dict | None, task: str):
        """The run directory of `args`, locked before any work: a new one (`run_path`, named after `task`), or the
        one holding the checkpoint a run resumes; a batch's seeds' directories too."""
        seeds = range(args.seed, args.seed + getattr(args, "num_seeds", 1))
        label = str(args.seed) if len(seeds) == 1 else f"{seeds[0]}-{seeds[-1]}"
        if checkpoint is None:
            path = run_path(args.run_dir, seed_name(args.run_name, label), task, args.exp_name, label)
            run = cls(script, version, asdict(args), path)
        else:
            run = cls(
                script,
                version,
                asdict(args),
                os.path.dirname(os.path.abspath(checkpoint["path"])),
                checkpoint["iteration"],
            )
        if len(seeds) > 1:
            if checkpoint is None:
                names = [seed_name(args.run_name, s) if args.run_name else "" for s in seeds]
                paths = [run_path(args.run_dir, name, task, args.exp_name, s) for s, name in zip(seeds, names)]
            else:
                paths = [os.path.join(os.path.dirname(run.path), name) for name in checkpoint["seed_dirs"]]
            flag = "--resume" if checkpoint is not None else "--run-name"
            run.seed_paths, run.seed_locks = paths, [lock_run_dir(script, p, flag) for p in paths]
            if checkpoint is None:
                for p in paths:
                    start_fresh(script, p)
                # what a reader (and benchmark/report.py) finds in the batch's directory: where its seeds' runs are
                with open(os.path.join(run.path, BATCH_FILE), "w") as f:
                    f.write("".join(f"{s}\t{os.path.basename(p)}\n" for s, p in zip(seeds, paths)))
        return run

    def seed_args(self, k: int):
        """The Args of seed k as its single run has them: its seed, one seed (the logged `hyperparameters`)."""
        args = {**self.args, "seed": self.seeds[k], "num_seeds": 1}
        if len(self.seeds) > 1:
            args["run_name"] = os.path.basename(self.seed_paths[k]) if self.args["run_name"] else ""
        return SimpleNamespace(**args)

    def state(self, learning_state: dict) -> dict:
        """A checkpoint: the run's bookkeeping and the script's learning state (`iteration`, `global_step`, ...)."""
        video_episode = self.recorder.episode if self.recorder is not None else 0
        head = {"script": self.script, "version": self.version, "args": self.args, "wandb_id": self.wandb_id}
        if len(self.seeds) > 1:
            head["seed_dirs"] = [os.path.basename(p) for p in self.seed_paths]
        return {**head, "video_episode": video_episode, **learning_state}

    def save(self, learning_state: dict):
        """Write a checkpoint (raises WriteError in one line when the disk says no)."""
        state = self.state(learning_state)
        save_checkpoint(state, self.checkpoint)
        self.saved.append(state["iteration"])

    def end_update(self, iteration: int, last: int, stop, state: dict) -> bool:
        """The end of update `iteration` of `last`: `state` saved after the last update, every `--checkpoint-every`
        updates, on a stop request (then exit 130) and at `--stop-after-updates`' pause (counted in this process),
        both read from the Args. True at the pause: leave the training loop."""
        every, pause_after = self.args["checkpoint_every"], self.args["stop_after_updates"]
        done = iteration == last
        pause = bool(pause_after) and iteration - self.first + 1 >= pause_after and not done
        if done or stop or pause or (every and iteration % every == 0):
            self.save(state)
        if done and len(self.seeds) > 1:  # each seed's directory: its single run's final checkpoint
            for k, path in enumerate(self.seed_paths):
                head = {"script": self.script, "version": self.version, "args": vars(self.seed_args(k))}
                seed_state = {**head, "wandb_id": None, "video_episode": 0, **seed_slice(state, k)}
                save_checkpoint(seed_state, os.path.join(path, "checkpoint.pt"))
        if stop:
            self.interrupted(iteration)
        if pause:
            print(f"stopped after {pause_after} updates; continue with --resume {self.checkpoint}")
        return pause

    def checked_backward(self, loss, module, optimizer, max_grad_norm: float, before: dict, global_step: int, where=""):
        """The NaN guard of one optimizer step, before the step, so the weights are still finite: a non-finite loss
        (named by the weight or optimizer state it came from, if one is not finite) or gradient norm stops the run
        through `diverged`, `where` (`in epoch 2`) added to the message. Otherwise `loss`'s gradients, clipped to
        `max_grad_norm`, are ready for `optimizer.step()`."""
        if loss.dim():  # one loss a seed (a seed-stacked module): each seed's own gradient-norm clip
            return self.checked_backward_seeds(loss, module, optimizer, max_grad_norm, before, global_step, where)
        what = None if torch.isfinite(loss) else first_non_finite(module, optimizer) or f"loss ({loss.item()})"
        if what is None:
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(module.parameters(), max_grad_norm)
            what = None if torch.isfinite(grad_norm) else f"gradient norm ({grad_norm.item()})"
        if what is not None:
            self.diverged(f"{what} {where}".rstrip(), before, global_step)

    def checked_backward_seeds(self, loss, module, optimizer, max_grad_norm, before, global_step, where):
        """`checked_backward` for a batch of seeds: `loss` holds one loss a seed, whose gradients (the sum's: each
        seed's weights have only its own) are clipped seed by seed; a non-finite number names its seed."""
        from symrl_utils.seeds import clip_grad_norm, non_finite_seed

        def of_seed(k):  # a single run (a batch of one) keeps its messages
            return f" of seed {self.seeds[k]}" if len(self.seeds) > 1 else ""

        what, finite = None, torch.isfinite(loss)
        if not bool(finite.all()):
            k = int((~finite).nonzero()[0])
            what = non_finite_seed(module, optimizer, self.seeds) or f"loss ({loss[k].item()}){of_seed(k)}"
        else:
            loss.sum().backward()
            grad_norm = clip_grad_norm(module.parameters(), max_grad_norm)
            if not bool(torch.isfinite(grad_norm).all()):
                k = int((~torch.isfinite(grad_norm)).nonzero()[0])
                what = f"gradient norm ({grad_norm[k].item()}){of_seed(k)}"
        if what is not None:
            self.diverged(f"{what} {where}".rstrip(), before, global_step)

    def diverged(self, what: str, before: dict, global_step: int):
        """Non-finite numbers: stop (exit 3), with the state before this update (finite weights) as the checkpoint."""
        self.save(before)
        print(
            f"{self.script}.py: non-finite {what} at update {before['iteration'] + 1}, step {global_step}; saved the "
            f"state before this update to {self.checkpoint}; stopping",
            file=sys.stderr,
        )
        sys.exit(EXIT_NON_FINITE)

    def stop_non_finite(self, what: str, iteration: int, global_step: int):
        """Non-finite numbers where the state before the update was not copied (A2C's one step: a copy would cost
        every update): stop (exit 3), the last checkpoint on disk the resume point."""
        kept = (
            f"kept the last checkpoint, of update {self.saved[-1]}, in {self.checkpoint}"
            if self.saved
            else "no checkpoint was written before it"
        )
        print(
            f"{self.script}.py: non-finite {what} at update {iteration}, step {global_step}; {kept}; stopping",
            file=sys.stderr,
        )
        sys.exit(EXIT_NON_FINITE)

    def interrupted(self, iteration: int):
        """After a stop request, once the state after `iteration` is saved: say where it is, and exit 130."""
        print(f"\ninterrupted; saved the state after update {iteration} to {self.checkpoint}", file=sys.stderr)
        sys.exit(EXIT_INTERRUPTED)

    @contextlib.contextmanager
    def guard(self, writer, *resources, track: bool = False):
        """The training loop's frame: yields the StopRequest it looks at after each update. A failed write (a full
        disk, a failing or read-only mount) ends the run in one line, exit 74, the last checkpoint standing; the
        writer is closed inside (its last flush can fail too), then `resources` (envs, the video recorder), the W&B
        run and the lock, however the loop ends."""
        quiet_writer_thread()
        writers = writer if isinstance(writer, list) else [writer]  # a batch of seeds: one writer a seed
        try:
            with StopRequest() as stop:
                yield stop
                for w in writers:
                    w.close()
        except (WriteError, OSError) as e:
            write_failed(self.script, self.path, e)
        finally:
            for resource in resources:
                if resource is not None:
                    resource.close()
            for w in writers:
                with contextlib.suppress(OSError):
                    w.close()
            if track:
                import wandb

                wandb.finish()
            self.close()

    def close(self):
        for fd in [self.lock, *self.seed_locks]:
            os.close(fd)
