"""benchmark/paired_sps.py's cheap parts: the ratio/median table on synthetic numbers, the interleaved plan of
--dry-run, the SPS-from-logs arithmetic, bad input as one line, and a tiny --profile run (no side venv is built)."""

import os
import subprocess
import sys
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmark"))
import paired_sps  # noqa: E402


def test_ratio_is_the_median_of_per_round_ratios_not_the_ratio_of_medians():
    ours, theirs = [100.0, 300.0, 200.0], [50.0, 300.0, 400.0]  # per-round ratios 2.0, 1.0, 0.5
    med, lo, hi = paired_sps.ratio_stats(ours, theirs)
    assert (med, lo, hi) == (1.0, 0.5, 2.0)
    assert med != 200.0 / 300.0  # the ratio of the medians would hide the pairing
    # a failed round (None) drops that round's pair only
    assert paired_sps.ratio_stats([100.0, None, 90.0], [50.0, 60.0, 90.0]) == (1.5, 1.0, 2.0)
    assert paired_sps.ratio_stats([None] * 3, [1.0] * 3) is None


def test_table_on_synthetic_numbers():
    rows = [("ours A", True), ("ours B", True), ("peer X", False), ("peer Y", False)]
    results = {
        "ours A": [100.0, 110.0, 90.0],
        "ours B": [200.0, 220.0, 180.0],
        "peer X": [100.0, 100.0, 100.0],
        "peer Y": [50.0, None, 45.0],
    }
    lines = paired_sps.table("atari-ppo", rows, results).splitlines()
    assert lines[0] == "| implementation | SPS, median (min–max) | ours / peer X | ours / peer Y |"
    assert lines[2] == "| ours A | 100 (90–110) | 1.00 (0.90–1.10) | 2.00 (2.00–2.00) |"
    assert lines[3] == "| ours B | 200 (180–220) | 2.00 (1.80–2.20) | 4.00 (4.00–4.00) |"
    assert lines[4] == "| peer X | 100 (100–100) |  |  |"
    assert lines[5] == "| peer Y | 48 (45–50, 1 failed) |  |  |"


def test_sps_between_first_and_last_logged_update():
    # start-up and the first update are outside (step 1024 at t=10 is the first point)
    assert paired_sps.sps_between([(1024, 10.0), (2048, 12.0), (4096, 18.0)]) == pytest.approx(3072 / 8.0)
    with pytest.raises(paired_sps.BenchError, match="only 1 update"):
        paired_sps.sps_between([(1024, 10.0)])
    # SB3 with log_interval 1: the first dump precedes any training, so it is dropped
    raw = {"points": [(1024, 1, 5.0), (2048, 2, 9.0), (3072, 3, 12.0)]}
    assert paired_sps.sb3_points(raw) == [(2048, 9.0), (3072, 12.0)]
    raw = {"points": [(1600, 20, 5.0), (3200, 40, 9.0)]}  # log_interval 20: nothing dropped
    assert paired_sps.sb3_points(raw) == [(1600, 5.0), (3200, 9.0)]


def test_dry_run_interleaves_rounds_a_b_c_a_b_c(tmp_path, capsys, monkeypatch):
    # a script's --help decides its flags; a stand-in help text keeps this test free of subprocesses
    monkeypatch.setitem(paired_sps._HELP, "sppo_atari", "--env-backend {ale-vector,gymnasium}  --env-threads INT")
    assert (
        paired_sps.main(["--dry-run", "--only", "atari-ppo,hopper-ppo", "--rounds", "3", "--cache-dir", str(tmp_path)])
        == 0
    )
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("[round")]
    order = [tuple(part.strip() for part in line.split("|")[:2]) for line in lines]
    per_round = len(order) // 3
    assert per_round >= 2 * 4  # our two variants (x backends) + CleanRL + SB3, for two settings
    first = [impl for _, impl in order[:per_round]]
    for r in range(3):
        chunk = order[r * per_round : (r + 1) * per_round]
        assert all(tag.startswith(f"[round {r + 1}]") for tag, _ in chunk)
        assert [impl for _, impl in chunk] == first  # A B C ... A B C ...: the same order every round
    settings = [line.split("|")[0].split("]")[1].strip() for line in lines[:per_round]]
    assert settings == sorted(settings, key=["atari-ppo", "hopper-ppo"].index)  # settings in --only's order
    assert any("CleanRL" in i for i in first) and any("SB3" in i for i in first)
    text = "\n".join(lines)
    assert "OMP_NUM_THREADS=2 MKL_NUM_THREADS=2 CUDA_VISIBLE_DEVICES=" in text and "--no-cuda" in text
    assert "--total-timesteps 5120" in text and "--num-minibatches 32" in text
    backend_rows = [line for line in lines[:per_round] if "sppo_atari.py" in line.split("|")[1]]
    assert [line.split("|")[1].strip()[-12:] for line in backend_rows] == ["[ale-vector]", " [gymnasium]"] * 2
    assert ["--env-threads 2" in line for line in backend_rows] == [True, False, True, False]  # the pool's size


GOLDEN = os.path.join(ROOT, "tests", "data", "paired_sps_dry_run.txt")


def test_the_dry_run_is_the_recorded_command_list(tmp_path, capsys, monkeypatch):
    """Every workload's commands, in order, as tests/data/paired_sps_dry_run.txt recorded them (at ac1f6b6, before the
    workloads became a table): a change to how paired_sps.py is written must leave them alone. A change meant to alter
    the commands rewrites the file: `UPDATE_GOLDEN=1 python -m pytest tests/test_paired_sps.py -k recorded`."""
    monkeypatch.setattr(os, "cpu_count", lambda: 2)  # the env ceiling runs at 1 thread and at every core
    for script in ("sppo_atari", "sa2c_atari"):
        monkeypatch.setitem(paired_sps._HELP, script, "--env-backend {ale-vector,gymnasium}  --env-threads INT")
    assert paired_sps.main(["--dry-run", "--threads", "2", "--cache-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out.replace(str(tmp_path), "CACHE").replace(sys.executable, "PYTHON")
    out = out.replace(ROOT, "ROOT")
    if os.environ.get("UPDATE_GOLDEN"):
        open(GOLDEN, "w").write(out)
        pytest.fail(f"{GOLDEN} rewritten: read its diff, then run the test without UPDATE_GOLDEN")
    assert out == open(GOLDEN).read()


def test_no_env_backend_flag_where_the_script_has_none(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(paired_sps._HELP, "sppo_atari", "--num-envs INT")
    assert paired_sps.main(["--dry-run", "--only", "atari-ppo", "--cache-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "--env-backend" not in out and "--env-threads" not in out and "[round 3]" in out
    assert not os.listdir(tmp_path)  # a dry run builds nothing


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--rounds", "2"], "--rounds must be >= 3"),
        (["--only", "atari-ppo,breakout"], "--only: unknown setting 'breakout'"),
        (["--steps", "atari-ppo=1000"], "--steps: atari-ppo needs at least 3072"),
        (["--steps", "many"], "--steps: 'many' is not an integer"),
        (["--profile", "ppo_atari"], "--profile 'ppo_atari': choose from"),
        (["--bogus"], "unrecognized arguments: --bogus"),
    ],
)
def test_bad_input_is_one_line(argv, message, capsys):
    assert paired_sps.main([*argv, "--dry-run"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("paired_sps.py: ") and message in err and "\n" not in err


@pytest.mark.slow  # a tiny in-process run of sppo_atari
def test_profile_categories_sum_to_the_wall_time():
    import copy

    import gymnasium as gym
    import torch
    from torch.utils.tensorboard import SummaryWriter

    patched = [
        (torch.Tensor, "backward"),
        (torch.optim.Adam, "step"),
        (torch.optim.Optimizer, "zero_grad"),
        (SummaryWriter, "add_scalar"),
        (gym.vector.SyncVectorEnv, "step"),
    ]
    before = [owner.__dict__[name] for owner, name in patched] + [
        copy.deepcopy,
        torch.save,
        torch.nn.utils.clip_grad_norm_,
    ]
    start = time.perf_counter()
    res = paired_sps.profile(
        "sppo_atari", ["--num-envs", "2", "--num-steps", "16", "--total-timesteps", "64"], threads=1
    )
    outside = time.perf_counter() - start
    cats = res["categories"]
    assert res["updates"] == 2 and res["steps"] == 64
    timed = sum(v for c, v in cats.items() if not c.startswith("rest"))
    assert timed <= res["window"] * 1.001  # outermost-only attribution: no time is counted twice
    assert cats["rest (Python: storage, GAE, bookkeeping)"] >= 0
    assert sum(cats.values()) == pytest.approx(res["window"])
    assert res["setup"] + res["window"] == pytest.approx(res["wall"], abs=1e-6)
    assert res["wall"] <= outside
    for c in (
        "env step",
        "rollout forward (no grad)",
        "training forward (network + loss)",
        "training backward",
        "optimizer (zero_grad, grad clip, step)",
        "logging (SummaryWriter)",
        "checkpoint (state copies, torch.save)",
    ):
        assert cats[c] > 0, c  # each part of an update was seen, rollout and training forwards told apart
    assert cats.get("evaluation", 0.0) == 0.0  # the Atari scripts evaluate only under --eval-only, never in training
    text = paired_sps.profile_table(res)
    assert "| total |" in text and "2 updates, 64 steps" in text
    # every timer is gone afterwards
    after = [owner.__dict__[name] for owner, name in patched] + [
        copy.deepcopy,
        torch.save,
        torch.nn.utils.clip_grad_norm_,
    ]
    assert all(a is b for a, b in zip(before, after))


def test_ab_sps_refuses_bad_input_in_one_line(tmp_path):
    ab = os.path.join(ROOT, "benchmark", "ab_sps.py")
    for argv, message in (
        (["--before", ROOT, "--rounds", "2"], "--rounds must be >= 3"),
        (["--before", ROOT, "--only", "nope"], "unknown script 'nope'"),
        (["--before", str(tmp_path)], f"no sppo_atari.py in {tmp_path}"),
    ):
        p = subprocess.run([sys.executable, ab, *argv], capture_output=True, text=True)
        assert p.returncode == 2 and message in p.stderr.strip().splitlines()[-1], p.stderr


def test_seed_batch_conditions_cover_the_same_seeds_on_the_same_cores(capsys):
    conditions = paired_sps.seed_batch_conditions(30)
    assert [label for label, _ in conditions] == [
        "2 cores: 2 processes of 15 seeds",
        "2 cores: 30 single runs, 2 at a time",
        "1 core: 1 process of 30 seeds",
        "1 core: 30 single runs, one after another",
    ]
    for label, lanes in conditions:  # every condition trains seeds 1..30 once, a lane a core
        seeds = sorted(s for _, runs in lanes for first, n in runs for s in range(first, first + n))
        assert seeds == list(range(1, 31)), label
        assert len({core for core, _ in lanes}) == len(lanes) == (2 if label.startswith("2") else 1)
    assert paired_sps.main(["--seed-batches", "swimmer-dsppo-seeds", "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3 * 4 and lines[0].startswith("[round 1] swimmer-dsppo-seeds | 2 cores: 2 processes")
    assert lines[4].startswith("[round 2] swimmer-dsppo-seeds | 2 cores: 2 processes")  # interleaved A B C D A ...
    assert paired_sps.main(["--seed-batches", "nope"]) == 2
    assert "--seed-batches: unknown 'nope'" in capsys.readouterr().err
