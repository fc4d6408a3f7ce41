"""--track: a tiny run writes an offline W&B run (WANDB_MODE=offline) whose history holds our tags and whose config
is the Args; a resume continues the same W&B run; without wandb installed, --track is one line before any work."""

import glob
import importlib.util
import os
import struct
import subprocess

import fork_server
import pytest
from conftest import ROOT

import sppo_continuous_discrete

if importlib.util.find_spec("wandb") is None:  # found, not imported: wandb takes a second or two to import
    pytest.skip("wandb is not installed", allow_module_level=True)


pytestmark = pytest.mark.slow  # end-to-end: runs a script (seconds each); the quick loop is -m "not slow"

TINY = [
    "--env-id",
    "InvertedDoublePendulum",
    "--num-steps",
    "32",
    "--num-minibatches",
    "1",
    "--update-epochs",
    "1",
    "--total-timesteps",
    "128",
    "--eval-every",
    "0",
    "--eval-episodes",
    "1",
    "--beta",
    "20",
    "--alpha",
    "0.5",
]


def records(path):
    """The protobuf records of a .wandb file: a 7-byte header (":W&B", magic, version), then LevelDB-log blocks of
    32 KiB holding records (crc32: 4, length: 2, type: 1 full / 2 first / 3 middle / 4 last) + payload."""
    from wandb.proto import wandb_internal_pb2

    data = open(path, "rb").read()
    assert data[:4] == b":W&B"
    pos, block, pending = 7, 32768, b""
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # a block's tail too short for a header is padding
            pos += block - pos % block
            continue
        _, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        pending += data[pos + 7 : pos + 7 + length]
        pos += 7 + length
        if kind in (1, 4):
            record = wandb_internal_pb2.Record()
            record.ParseFromString(pending)
            pending = b""
            yield record


def offline_runs(run_dir):
    return sorted(glob.glob(os.path.join(run_dir, "wandb", "offline-run-*", "run-*.wandb")))


def run(*argv):
    env = dict(os.environ, OMP_NUM_THREADS="1", WANDB_MODE="offline", WANDB_SILENT="true")
    p = subprocess.run(
        [*fork_server.command(), os.path.join(ROOT, "sppo_continuous_discrete.py"), *argv],
        capture_output=True,
        text=True,
        env=fork_server.environment(env),
        timeout=300,
    )
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    return p


def test_track_writes_an_offline_wandb_run_with_our_tags_and_a_resume_continues_it(tmp_path):
    run(*TINY, "--track", "--run-dir", str(tmp_path), "--run-name", "r", "--stop-after-updates", "2")
    run_dir = str(tmp_path / "r")
    (first,) = offline_runs(run_dir)
    keys, config, names = set(), {}, set()
    for r in records(first):
        kind = r.WhichOneof("record_type")
        if kind == "history":
            keys |= {i.key or "/".join(i.nested_key) for i in r.history.item}
        elif kind == "run":
            config.update({i.key: i.value_json for i in r.run.config.update})
            names.add(r.run.display_name)
    assert {"charts/episodic_return", "losses/reverse_loss", "charts/adv_sign_change_rate"} <= keys, keys
    assert names == {"r"} and config["beta"] == "20.0" and config["env_id"] == '"InvertedDoublePendulum-v4"', config
    assert not glob.glob(os.path.join(run_dir, "wandb", "**", "events.out.tfevents.*"), recursive=True)  # not copied
    run("--resume", run_dir, "--stop-after-updates", "100")
    second = [p for p in offline_runs(run_dir) if p != first]
    assert len(second) == 1 and os.path.basename(second[0]) == os.path.basename(first)  # the same W&B run id
    steps = set()
    for r in records(second[0]):
        if r.WhichOneof("record_type") == "history":
            steps |= {i.value_json for i in r.history.item if (i.key or "/".join(i.nested_key)) == "global_step"}
    assert {"96", "128"} <= steps, steps


def test_track_without_wandb_is_one_line_before_any_work(monkeypatch, capsys):
    real = importlib.util.find_spec  # symrl_utils.cli asks it whether wandb is installed
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == "wandb" else real(name, *a),
    )
    with pytest.raises(SystemExit) as e:
        sppo_continuous_discrete.parse_args(["--track"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and err == [
        "sppo_continuous_discrete.py: error: --track: needs wandb, which is not installed: "
        "pip install -r requirements-track.txt"
    ]


def test_the_six_scripts_track_with_one_function():

    import sa2c_atari
    import sa2c_continuous_discrete
    import sppo_atari
    import sppo_rlhf_imdb
    import sppo_rlhf_tldr

    modules = (
        sppo_atari,
        sa2c_atari,
        sppo_continuous_discrete,
        sa2c_continuous_discrete,
        sppo_rlhf_imdb,
        sppo_rlhf_tldr,
    )
    from symrl_utils import media, rlhf_run

    # one W&B start-up, symrl_utils': the RLHF scripts reach it through their run harness (rlhf_run.open_logs)
    assert (
        all(m.start_tracking is media.start_tracking for m in modules[:4])
        and rlhf_run.start_tracking is media.start_tracking
    )
    assert all(m.open_logs is rlhf_run.open_logs for m in modules[4:])
