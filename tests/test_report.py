"""benchmark/report.py on synthetic tensorboard logs: known means, standard errors, wins and improvements come
out exactly; an empty or corrupt run is reported, not fatal."""

import csv
import os
import re
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT
from torch.utils.tensorboard import SummaryWriter

sys.path.insert(0, os.path.join(ROOT, "benchmark"))
import report  # noqa: E402


def fake_run(root, env, method, seed, finals=None, evals=None, noise_flag="bsc", noise=0.0):
    """A run folder as the scripts write it: the arguments table, episodes (or evaluations), sign changes."""
    path = os.path.join(root, "jobs", f"{env}_{method}_{noise}_{seed}", f"{env}__{method}__{seed}")
    w = SummaryWriter(path)
    args = {"exp_name": method, "env_id": env, "seed": seed, noise_flag: noise, "alpha": 0.5}
    w.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in args.items()))
    for i, r in enumerate(finals or []):
        w.add_scalar("charts/episodic_return", r, 100 * (i + 1))
    for i, r in enumerate(evals or []):
        w.add_scalar("eval/episodic_return", r, 1000 * (i + 1))
    for step in (100, 200, 300):
        w.add_scalar("charts/adv_sign_change_rate", 5.0 + seed, step)
    w.close()
    return path


@pytest.fixture
def sweep(tmp_path):
    root = str(tmp_path / "sweep")
    # Atari-like: final = mean of the last 10 episodes. 12 episodes: the first 2 must not count.
    for seed, last10 in ((1, 10.0), (2, 20.0), (3, 30.0)):
        fake_run(root, "Alien", "PPO", seed, finals=[1000.0, 1000.0] + [last10] * 10)
        fake_run(root, "Alien", "SPPO", seed, finals=[0.0, 0.0] + [last10 + 30.0] * 10)
    for seed, value in ((1, 100.0), (2, 300.0)):
        fake_run(root, "Pong", "PPO", seed, finals=[value] * 10)
        fake_run(root, "Pong", "SPPO", seed, finals=[value - 50.0] * 10)
    fake_run(root, "Alien", "PPO", 1, finals=[5.0] * 10, noise=0.1)  # another noise level
    fake_run(root, "Alien", "SPPO", 1, finals=[500.0] * 10, noise=0.1)  # +9900 %: an outlier
    fake_run(root, "Pong", "PPO", 1, finals=[10.0] * 10, noise=0.1)
    fake_run(root, "Pong", "SPPO", 1, finals=[11.0] * 10, noise=0.1)  # +10 %
    # continuous-like: final = last evaluation, not the training episodes
    fake_run(root, "Hopper-v4", "DPPO", 1, finals=[5.0] * 10, evals=[100.0, 2000.0], noise_flag="reward_noise_std")
    fake_run(root, "Hopper-v4", "DSPPO", 1, finals=[5.0] * 10, evals=[100.0, 2500.0], noise_flag="reward_noise_std")
    # broken ones
    empty = os.path.join(root, "jobs", "empty_job")
    os.makedirs(empty)
    corrupt = os.path.join(root, "jobs", "corrupt_job", "run")
    os.makedirs(corrupt)
    with open(os.path.join(corrupt, "events.out.tfevents.123.host"), "wb") as f:
        f.write(b"\x00garbage" * 10)
    fake_run(root, "Alien", "SPPO", 9)  # no episode finished
    return root


def test_report_numbers_wins_improvements_and_broken_runs(sweep):
    assert report.main([sweep, "--no-plots", "--reps", "200"]) == 0
    with open(os.path.join(sweep, "report", "scores.csv")) as f:
        rows = {(r["env"], r["noise"], r["method"]): r for r in csv.DictReader(f)}
    alien = rows[("Alien", "0.0", "PPO")]
    assert int(alien["n"]) == 3 and float(alien["mean"]) == pytest.approx(20.0)
    assert float(alien["se"]) == pytest.approx(10.0 / np.sqrt(3))  # std(10, 20, 30) = 10
    assert float(rows[("Alien", "0.0", "SPPO")]["mean"]) == pytest.approx(50.0)
    assert float(rows[("Pong", "0.0", "PPO")]["se"]) == pytest.approx(100.0)  # std(100, 300) / sqrt(2)
    hopper = rows[("Hopper-v4", "0.0", "DSPPO")]
    assert float(hopper["mean"]) == 2500.0 and hopper["score"] == "last evaluation"
    assert alien["score"] == "mean of the last 10 training episodes"

    md = open(os.path.join(sweep, "report", "report.md")).read()
    noise0 = md.split("## Noise 0.1")[0]
    assert "SPPO beats PPO on **1 / 2** environments" in noise0  # Alien yes, Pong no
    assert "DSPPO beats DPPO on **1 / 1** environments" in noise0
    # Alien +150 %, Pong (250 - 200) / 200 = -25 %: mean +62.5 %
    assert "| SPPO | +62.50 % | 2 of 2 |" in noise0
    assert "% improvement over DPPO" in noise0 and "| DSPPO | +25.00 % | 1 of 1 |" in noise0  # 2500 vs 2000
    noise1 = md.split("## Noise 0.1")[1]
    assert "SPPO beats PPO on **2 / 2** environments" in noise1
    assert "| SPPO | +4955.00 % | 2 of 2 |" in noise1  # (9900 + 10) / 2
    assert "20.0 ± 5.8 (3)" in noise0
    # the broken runs are named with their reasons, and did not stop the report
    assert "empty_job`: no event file" in md
    assert "corrupt_job" in md
    assert "no finished training episode yet" in md


@pytest.mark.slow  # draws every figure of the sweep: seconds
def test_outlier_exclusion_and_plots(sweep, tmp_path):
    out = str(tmp_path / "out")
    assert report.main([sweep, "--exclude-above", "1000", "--out", out, "--reps", "200"]) == 0
    md = open(os.path.join(out, "report.md")).read()
    assert "| SPPO | +10.00 % | 1 of 2 |" in md.split("## Noise 0.1")[1]  # the +9900 % left out
    pngs = sorted(f for f in os.listdir(out) if f.endswith(".png"))
    assert "curves_Alien_0.png" in pngs and "sign_change_Alien_0.png" in pngs and "curves_Hopper-v4_0.png" in pngs
    assert "profile_Atari_0.png" in pngs  # the robust statistics' performance profile (its numbers: the next test)
    assert all(os.path.getsize(os.path.join(out, f)) > 5000 for f in pngs)


def test_report_command_line_on_a_missing_folder():
    p = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmark", "report.py"), "/nonexistent"], capture_output=True, text=True
    )
    assert p.returncode == 2 and "is not a directory" in p.stderr


def attribution_sweep(root):
    """Four Atari arms with known human-normalised scores (the same on every game and seed) and three continuous."""
    levels = {"PPO_authors": 0.1, "PPO": 0.3, "PPO_scaled": 0.4, "SPPO": 0.7}
    for game in ("Breakout", "Pong", "Alien"):
        low, high = report.stats.ATARI_RANDOM[game], report.stats.ATARI_HUMAN[game]
        for method, level in levels.items():
            for seed in (1, 2, 3):
                fake_run(
                    root, f"{game}NoFrameskip-v4", method, seed, finals=[low + level * (high - low)] * 10, noise=0.1
                )
    for method, value in (("DPPO", 1000.0), ("DPPO_scaled", 1500.0), ("DSPPO", 1200.0)):
        for seed in (1, 2):
            fake_run(root, "Hopper-v4", method, seed, evals=[value], noise_flag="reward_noise_std", noise=0.1)


def test_attribution_splits_the_gap_into_three_steps_that_add_up(tmp_path):
    root = str(tmp_path / "sweep")
    attribution_sweep(root)
    assert report.main([root, "--no-plots", "--attribution", "--reps", "200"]) == 0
    md = open(os.path.join(root, "report", "report.md")).read()
    atari, continuous = md.split("### Atari: robust statistics")[1].split("### continuous: robust statistics")
    assert "over 3 environments × 3 runs, scores human-normalised" in atari
    assert "| advantage normalisation | PPO − PPO_authors | 0.200 [0.200, 0.200] |" in atari
    assert "| actor-loss scale | PPO_scaled − PPO | 0.100 [0.100, 0.100] |" in atari
    assert "| the rest (value/entropy balance, grad-norm clip) | SPPO − PPO_scaled | 0.300 [0.300, 0.300] |" in atari
    assert "| total | SPPO − PPO_authors | 0.600 [0.600, 0.600] |" in atari
    assert (
        "| SPPO | 0.700 [0.700, 0.700] | 0.700 [0.700, 0.700] | 0.300 [0.300, 0.300] | 1.000 [1.000, 1.000] |" in atari
    )
    assert "| PPO_authors | 0.100 [0.100, 0.100] |" in atari and "| 0.000 [0.000, 0.000] |" in atari  # P(> PPO) = 0
    # continuous: scores / |mean DPPO|; the normalisation step is zero by construction
    assert "divided by |mean of DPPO| per env" in continuous
    assert "| advantage normalisation | zero by construction" in continuous
    assert "| actor-loss scale | DPPO_scaled − DPPO | 0.500 [0.500, 0.500] |" in continuous
    assert (
        "| the rest (value/entropy balance, grad-norm clip) | DSPPO − DPPO_scaled | -0.300 [-0.300, -0.300] |"
        in continuous
    )
    with open(os.path.join(root, "report", "robust.csv")) as f:
        rows = [r for r in csv.DictReader(f) if r["method"] == "SPPO" and r["statistic"] == "IQM"]
    assert len(rows) == 1 and float(rows[0]["point"]) == pytest.approx(0.7)


def test_robust_statistics_have_intervals_that_contain_their_points(sweep, tmp_path):
    out = str(tmp_path / "out")
    # --no-plots: test_outlier_exclusion_and_plots draws this sweep's figures, the profile among them
    assert report.main([sweep, "--no-plots", "--out", out, "--reps", "300"]) == 0
    with open(os.path.join(out, "robust.csv")) as f:
        rows = list(csv.DictReader(f))
    assert {r["statistic"] for r in rows} >= {"IQM", "mean", "optimality gap", "P(> PPO)"}
    assert all(float(r["lo"]) <= float(r["point"]) + 1e-9 <= float(r["hi"]) + 2e-9 for r in rows)
    missing = [a for a in ("PPO_authors", "PPO_scaled")]
    assert report.main([sweep, "--no-plots", "--attribution", "--out", out, "--reps", "200"]) == 0
    md = open(os.path.join(out, "report.md")).read()
    assert f"arms missing at this noise level: {', '.join(missing)}" in md


def test_help_prints_every_flag():  # argparse expands % in help strings: a bare one crashed --help
    out = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmark", "report.py"), "--help"], capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert "--baseline" in out.stdout and "--exclude-above" in out.stdout and "--attribution" in out.stdout


def fake_rlhf_run(root, task, method, seed, evals, policy="gpt2", noise=0.0, final_extra=None):
    """An RLHF run folder as sppo_rlhf_imdb.py / sppo_rlhf_tldr.py write it: their arguments table (no env_id; a
    policy, a reward model, TL;DR's sft_steps and rm_label_noise) and `eval/*` scalars at updates 0, 10, 20, ..."""
    path = os.path.join(root, "jobs", f"{method}__{task}__s{seed}")
    w = SummaryWriter(path)
    args = {"exp_name": method, "seed": seed, "policy": policy, "dataset": "d", "reward_model": "rm", "alpha": 0.5}
    if task == "tldr":
        args.update(sft_steps=0, rm_label_noise=noise)
    w.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in args.items()))
    for i, values in enumerate(evals):
        for tag, v in values.items():
            w.add_scalar(tag, v, 10 * i)
    for tag, v in (final_extra or {}).items():
        w.add_scalar(tag, v, 10 * (len(evals) - 1))
    for step in (1, 2, 3):
        w.add_scalar("charts/adv_sign_change_rate", 3.0, step)
    w.close()
    return path


@pytest.mark.slow  # draws the RLHF figures: seconds
def test_rlhf_runs_get_the_score_table_metric_table_and_robust_statistics(tmp_path):
    root = str(tmp_path / "sweep")
    for seed, (ppo, sppo) in enumerate(((0.80, 0.90), (0.90, 0.95), (0.85, 0.92)), start=1):
        for method, reward, ppl in (("PPO", ppo, 40.0 + seed), ("SPPO", sppo, 39.0 + seed)):
            fake_rlhf_run(
                root,
                "imdb",
                method,
                seed,
                [
                    {"eval/reward": 0.5, "eval/review_perplexity": 33.0, "eval/gen_perplexity_ref": 10.0},
                    {"eval/reward": reward, "eval/review_perplexity": ppl, "eval/gen_perplexity_ref": 12.0},
                ],
            )
    for seed in (1, 2):
        for method, score in (("PPO", 5.9), ("SPPO", 6.1), ("SPPO_b20", 6.3)):
            fake_rlhf_run(
                root,
                "tldr",
                method,
                seed,
                [{"eval/rm_score": 5.8, "eval/rouge_l": 0.2}, {"eval/rm_score": score, "eval/rouge_l": 0.25}],
                policy="Qwen/Qwen2-0.5B",
                noise=0.2,
                final_extra={"test/rm_win_rate": 0.4 + seed / 10},
            )
    fake_run(root, "Alien", "PPO", 1, finals=[10.0] * 10)  # a control run beside them keeps its own family
    fake_run(root, "Alien", "SPPO", 1, finals=[20.0] * 10)
    assert report.main([root, "--no-plots", "--reps", "200"]) == 0
    with open(os.path.join(root, "report", "scores.csv")) as f:
        scores = {(r["env"], r["noise"], r["method"]): r for r in csv.DictReader(f)}
    imdb = scores[("imdb:gpt2", "0.0", "SPPO")]
    assert float(imdb["mean"]) == pytest.approx(0.92333333) and imdb["score"] == "last evaluation (eval/reward)"
    assert float(scores[("tldr:Qwen2-0.5B", "0.2", "SPPO_b20")]["mean"]) == pytest.approx(6.3)
    md = open(os.path.join(root, "report", "report.md")).read()
    noise0, noise02 = md.split("## Noise 0.2")
    assert "| imdb:gpt2 | 0.850 ± 0.029 (3) | 0.923 ± 0.015 (3) | last evaluation (eval/reward) |" in noise0
    assert "SPPO beats PPO on **2 / 2** environments" in noise0  # Alien and IMDB
    assert "### imdb:gpt2: RLHF metrics" in noise0 and "policy `gpt2`, dataset `d`, reward_model `rm`" in noise0
    assert "| method | eval/reward ↑ | eval/review_perplexity ↓ | eval/gen_perplexity_ref |" in noise0
    assert "| update 0 | 0.500 | 33.000 | 10.000 |" in noise0
    assert "| SPPO | 0.923 ± 0.015 (3) | 41.000 ± 0.577 (3) | 12.000 ± 0.000 (3) |" in noise0
    # P(SPPO > PPO) over the 9 seed pairs, ties 1/2: reward 8.5 / 9 (0.90 vs 0.90 ties), perplexity lower 7 / 9
    assert re.search(r"\| SPPO \| 0\.944 \[[^]]+\] \| 0\.778 \[[^]]+\] \|\n", noise0)
    assert "### imdb:gpt2: robust statistics" in noise0 and "### Atari: robust statistics" in noise0
    assert "divided by |mean of PPO| per env" in noise0.split("### imdb:gpt2: robust statistics")[1]
    assert "### tldr:Qwen2-0.5B: RLHF metrics" in noise02 and "test/rm_win_rate ↑" in noise02
    assert "| SPPO_b20 | 6.300 ± 0.000 (2) | 0.250 ± 0.000 (2) | 0.550 ± 0.050 (2) |" in noise02
    assert "| SPPO_b20 | 1.000 [1.000, 1.000] |" in noise02  # P(SPPO_b20 > PPO) on the RM score
    with open(os.path.join(root, "report", "metrics.csv")) as f:
        metrics = {(r["env"], r["method"], r["metric"]): r for r in csv.DictReader(f)}
    assert float(metrics[("imdb:gpt2", "PPO", "eval/review_perplexity")]["initial"]) == 33.0
    assert int(metrics[("tldr:Qwen2-0.5B", "SPPO", "test/rm_win_rate")]["n"]) == 2
    out = str(tmp_path / "plots")
    assert report.main([root, "--out", out, "--reps", "100"]) == 0
    pngs = set(os.listdir(out))
    assert {"curves_imdb_gpt2_0.png", "curves_imdb_gpt2_0_review_perplexity.png", "profile_imdb_gpt2_0.png"} <= pngs
    assert {"curves_tldr_Qwen2-0.5B_0.2.png", "sign_change_tldr_Qwen2-0.5B_0.2.png"} <= pngs
