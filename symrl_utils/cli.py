"""The command line's failures, each one line on stderr and exit code 2 (as argparse does), before any work starts.

Guarantees: a bad flag, a missing or damaged `--resume` checkpoint, a checkpoint of another script, version or
revision, and a flag that contradicts the checkpoint a run resumes are each refused in one line naming the flag;
nothing is created or written first. Under a multi-process launcher only the first process (RANK 0) prints.
"""

import contextlib
import importlib.util
import io
import math
import operator
import os
import re
import sys
from dataclasses import fields

import numpy as np
import tyro


def fail(script: str, flag: str, message: str):
    """`<script>.py: error: <flag>: <message>` on stderr (from the first process only, under a launcher), exit 2."""
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"{script}.py: error: {flag}: {message}", file=sys.stderr)
    sys.exit(2)


def looks_like_path(name: str) -> bool:
    """A local path, not a hub id (`owner/name`): it starts with `.`, `/` or `~`, or names a file."""
    return name.startswith((".", "/", "~")) or os.path.splitext(name)[1] in (".csv", ".jsonl", ".json", ".parquet")


def find_checkpoint(path: str) -> str:
    """A run directory stands for the `checkpoint.pt` in it."""
    return os.path.join(path, "checkpoint.pt") if os.path.isdir(path) else path


def tyro_cli(script: str, args_class, argv, default, description: str):
    """tyro's parser, with its boxed multi-line parse errors condensed to our one-line form."""
    if "-h" in argv or "--help" in argv:
        return tyro.cli(args_class, args=argv, default=default, description=description)
    captured = io.StringIO()
    try:
        with contextlib.redirect_stdout(captured), contextlib.redirect_stderr(captured):
            return tyro.cli(args_class, args=argv, default=default, description=description)
    except SystemExit:
        lines = [line.strip(" │|") for line in captured.getvalue().splitlines()]
        lines = [line for line in lines[1:] if line.strip("─-╭╮╰╯+ ")]  # drop the title and the rules
        message = lines[0] if lines else "cannot parse the arguments"
        flag = re.search(r"--[\w-]+", message)
        flag = flag.group(0) if flag else "arguments"
        fail(script, flag, message.removeprefix(f"Error parsing {flag}: "))


def read_resume(script: str, version: int, argv) -> dict | None:
    """The checkpoint named by `--resume` in `argv` (None without one), read, verified and checked to be this
    script's and version's. Its `path` is set; its `args` are still as saved (see `args_from_checkpoint`)."""
    from symrl_utils.run import load_checkpoint  # run.py's failures are cli.fail: imported here, not at the top

    checkpoint = None
    for i, token in enumerate(argv):
        if token == "--resume" or token.startswith("--resume="):
            path = token.split("=", 1)[1] if "=" in token else (argv[i + 1] if i + 1 < len(argv) else "")
            path = find_checkpoint(path)
            if not os.path.isfile(path):
                fail(script, "--resume", f"no checkpoint at {path!r}")
            try:
                checkpoint = load_checkpoint(path)
            except Exception as e:
                fail(
                    script,
                    "--resume",
                    f"cannot read checkpoint {path!r}: {e if isinstance(e, ValueError) else type(e).__name__}",
                )
            if not isinstance(checkpoint, dict) or "args" not in checkpoint:
                fail(script, "--resume", f"cannot read checkpoint {path!r} (not a checkpoint of these scripts)")
            if checkpoint.get("script") != script or checkpoint.get("version") != version:
                fail(
                    script,
                    "--resume",
                    f"{path!r} is a {checkpoint.get('script')} checkpoint, not a {script} v{version} one",
                )
            if checkpoint.pop("unchecked", False) and checkpoint.get("kind") != "model":
                if int(os.environ.get("RANK", "0")) == 0:
                    print(
                        f"note: {path!r} predates checkpoint checksums: loaded without verifying its bytes",
                        file=sys.stderr,
                    )
            checkpoint["path"] = path
    return checkpoint


def args_from_checkpoint(script: str, args_class, may_change, saved: dict, path: str) -> dict:
    """The checkpoint's Args for this revision of the script: a field it has and this revision lacks is refused
    (named); a field this revision added since takes its default, with a one-line note where it shapes training."""
    known = {f.name for f in fields(args_class)}
    unknown = sorted(set(saved) - known)
    if unknown:
        fail(
            script,
            "--resume",
            f"{path!r} was written by another revision of {script}.py: its Args have "
            f"{', '.join(unknown)}, which this revision does not; resume it with the revision that wrote it",
        )
    added = [f for f in fields(args_class) if f.name not in saved and f.name not in may_change]
    if added and int(os.environ.get("RANK", "0")) == 0:
        print(
            f"note: {path!r} predates "
            + ", ".join(f"--{f.name.replace('_', '-')}" for f in added)
            + "; resuming with the default "
            + ", ".join(repr(f.default) for f in added),
            file=sys.stderr,
        )
    defaults = args_class()
    return {f.name: saved[f.name] if f.name in saved else getattr(defaults, f.name) for f in fields(args_class)}


def check_flags(script: str, args):
    """Every float flag is a finite number, every name that becomes a path is a plain name, and `--track` has wandb."""
    for f in fields(args):
        value = getattr(args, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            fail(script, f"--{f.name.replace('_', '-')}", f"must be a finite number (got {value})")
    for name in ("exp_name", "run_name"):
        value = getattr(args, name)
        if (value or name == "exp_name") and (not value.strip() or "/" in value or ".." in value or "\0" in value):
            fail(
                script,
                f"--{name.replace('_', '-')}",
                f"{value!r} must be a plain name (no path separator, no '..'): it names a folder",
            )
    if args.track and importlib.util.find_spec("wandb") is None:
        fail(script, "--track", "needs wandb, which is not installed: pip install -r requirements-track.txt")


RANGE_TESTS = {">": operator.gt, ">=": operator.ge, "<": operator.lt, "<=": operator.le}
RANGE_TESTS |= {"(": operator.gt, "[": operator.ge, ")": operator.lt, "]": operator.le}  # an interval's two ends


def spread(values, fmt: str = ".1f") -> str:
    """A progress line's number for one seed (`12.3`), or for several their median and range (`12.3 [4.5, 20.1]`)."""
    if len(values) == 1:
        return format(values[0], fmt)
    return f"{format(float(np.median(values)), fmt)} [{format(min(values), fmt)}, {format(max(values), fmt)}]"


def check_ranges(script: str, args, **rules: str):
    """Each flag's range, written as the message that refuses it: `gamma="must be in (0, 1]"`, `z="must be < 0: it
    stands for log 0"`, `bsc="is a probability, must be in [0, 1]"`. In order, the first flag outside its range fails
    as `--flag: <message> (got <value>)`; an unset optional flag (None) passes."""
    for name, message in rules.items():
        value, rule = getattr(args, name), message.split("must be ", 1)[1].split(":")[0]  # `> 0`, `in (0, 1]`
        if value is None:
            continue
        if rule.startswith("in "):
            low, high = (float(bound) for bound in rule[4:-1].split(", "))
            ok = RANGE_TESTS[rule[3]](value, low) and RANGE_TESTS[rule[-1]](value, high)
        else:
            op, bound = rule.split(" ")
            ok = RANGE_TESTS[op](value, float(bound))
        if not ok:
            fail(script, f"--{name.replace('_', '-')}", f"{message} (got {value})")


def check_resume(script: str, args, checkpoint: dict | None, may_change, what: str):
    """With `--resume`: no flag outside `may_change` contradicts the checkpoint, and a saved model (weights only) is
    only evaluated. `--eval-only` needs `--resume`; `what` names what it evaluates (`the agent`, `the policy`)."""
    if checkpoint is not None:
        for f in fields(args):
            new, old = getattr(args, f.name), checkpoint["args"][f.name]
            if f.name not in may_change and new != old:
                fail(script, f"--{f.name.replace('_', '-')}", f"is {new!r} but the checkpoint was trained with {old!r}")
        if checkpoint.get("kind") == "model" and not getattr(args, "eval_only", False):
            fail(
                script,
                "--resume",
                f"{checkpoint['path']!r} is a saved model (weights only): evaluate it with --eval-only, or resume "
                "training from the run's checkpoint.pt",
            )
    if getattr(args, "eval_only", False) and checkpoint is None:
        fail(script, "--eval-only", f"needs --resume CHECKPOINT: {what} to evaluate")
