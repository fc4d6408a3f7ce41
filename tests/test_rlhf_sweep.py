"""benchmark/run.sh and benchmark/report.py on the RLHF scripts: the RLHF presets' job lists (dry runs), a --script
sweep of an RLHF script, benchmark/gpu_smoke.sh's skip without a GPU, and (slow) the rlhf_cpu preset end to end on
tiny models (its prepare steps, its eight jobs, a rerun that skips them) into a report table."""

import os
import re
import subprocess
import sys

import fork_server
import pytest
import rlhf_fixtures
import torch
from conftest import ROOT

RUN = os.path.join(ROOT, "benchmark", "run.sh")
SMOKE = os.path.join(ROOT, "benchmark", "gpu_smoke.sh")


def sh(*argv, check=None, timeout=600, env=None, script=RUN):
    env = dict(os.environ, PYTHON=sys.executable, **(env or {}))
    env = fork_server.run_sh_environment(argv, env)  # local jobs through the fork server: no import time each
    p = subprocess.run(["bash", script, *argv], capture_output=True, text=True, env=env, timeout=timeout, cwd=ROOT)
    if check is not None:
        assert p.returncode == check, p.stdout + p.stderr
    return p


def dry(preset):
    return sh("--preset", preset, "--dry-run", check=0).stdout.splitlines()


def test_rlhf_imdb_preset_is_the_papers_ppo_vs_sppo_on_its_models():
    lines = dry("rlhf_imdb")
    assert lines[-1] == "8 jobs -> sweeps/rlhf_imdb"  # 2 arms x 4 seeds
    hub = "--policy gpt2 --reward-model lvwerra/distilbert-imdb --dataset imdb --cuda"
    assert f"PPO__imdb_gpt2__s4: python sppo_rlhf_imdb.py --exp-name PPO --seed 4 {hub} --alpha 1 --beta 0" in lines
    assert (
        f"SPPO__imdb_gpt2__s1: python sppo_rlhf_imdb.py --exp-name SPPO --seed 1 {hub} --alpha 0.5 --beta 0.4" in lines
    )


def test_rlhf_tldr_preset_has_the_gptj_and_the_qwen_runs():
    lines = dry("rlhf_tldr")
    assert lines[-1] == "20 jobs -> sweeps/rlhf_tldr"  # GPT-J 2 arms + Qwen2-0.5B 3 arms, x 4 seeds
    hub = (
        "--dataset CarperAI/openai_summarize_tldr --reward-model OpenAssistant/reward-model-deberta-v3-large-v2 "
        "--rm-max-len 512 --sft-steps 0 --cuda"
    )
    assert (
        f"SPPO__tldr_gptj__s3: python sppo_rlhf_tldr.py --exp-name SPPO --seed 3 {hub} "
        "--policy CarperAI/openai_summarize_tldr_sft --alpha 0.5 --beta 0.2" in lines
    )
    qwen = "--policy Qwen/Qwen2-0.5B --num-updates 1000 --eval-every 25"
    assert (
        f"PPO__tldr_qwen2__s4: python sppo_rlhf_tldr.py --exp-name PPO --seed 4 {hub} {qwen} --alpha 1 --beta 0"
        in lines
    )
    assert (
        f"SPPO_b20__tldr_qwen2__s2: python sppo_rlhf_tldr.py --exp-name SPPO_b20 --seed 2 {hub} {qwen} "
        "--alpha 0.5 --beta 20" in lines
    )
    assert sum(" --beta 0.2" in line and "qwen2" in line for line in lines) == 4
    other = sh("--preset", "rlhf_tldr", "--dry-run", env={"TLDR_RM": "/models/my-rm"}, check=0).stdout
    assert other.count("--reward-model /models/my-rm ") == 20


def test_rlhf_adv_norm_preset_is_ppo_with_and_without_advantage_normalisation():
    lines = dry("rlhf_adv_norm")
    assert lines[-1] == "16 jobs -> sweeps/rlhf_adv_norm"  # 2 arms x 2 tasks x 4 seeds
    off = [line for line in lines if line.startswith("PPO_no_norm_adv__")]
    assert len(off) == 8 and all(line.endswith("--alpha 1 --beta 0 --no-norm-adv") for line in off)
    on = [line for line in lines if line.startswith("PPO__")]
    assert len(on) == 8 and not any("--no-norm-adv" in line for line in on)
    assert (
        sum("sppo_rlhf_imdb.py" in line for line in on) == 4 and sum("openai_summarize_tldr_sft" in x for x in on) == 4
    )


def test_rlhf_cpu_preset_prepares_the_offline_models_then_runs_ppo_and_sppo():
    lines = dry("rlhf_cpu")
    assert lines[-1] == "8 jobs -> sweeps/rlhf_cpu"  # 2 arms x 2 tasks x 2 seeds
    prepares = [line for line in lines if line.startswith("prepare: ")]
    assert len(prepares) == 2 and all(line.endswith(" --prepare-only") for line in prepares)
    jobs = [line for line in lines if "__s" in line.split(":")[0]]
    assert len(jobs) == 8 and not any("--cuda" in line or "--policy" in line for line in jobs)  # offline defaults
    for p, task in zip(prepares, ("imdb", "tldr")):  # a prepare step has the flags its cache depends on
        job = next(line for line in jobs if f"sppo_rlhf_{task}.py" in line)
        for flag in ("--prompt-len", "--gen-len", "--sft-steps", "--rm-train-size"):
            if flag in job:
                value = job.split(flag + " ")[1].split()[0]
                assert f"{flag} {value}" in p, (flag, p)
    assert any(line.startswith("SPPO__tldr__s2: python sppo_rlhf_tldr.py") and "--beta 0.2" in line for line in jobs)
    assert any(line.startswith("SPPO__imdb__s1: python sppo_rlhf_imdb.py") and "--beta 0.4" in line for line in jobs)


def test_script_sweep_of_an_rlhf_script():
    out = sh(
        "--script", "sppo_rlhf_tldr", "--seeds", "1 2", "--methods", "PPO=1:0 SPPO=0.5:0.2", "--noise", "0 0.2",
        "--dry-run", "--", "--cuda", check=0,
    ).stdout.splitlines()  # fmt: skip
    assert out[-1] == "8 jobs -> sweeps/sppo_rlhf_tldr"
    assert (
        "SPPO__tldr__n0.2__s2: python sppo_rlhf_tldr.py --exp-name SPPO --seed 2 --rm-label-noise 0.2 --alpha 0.5 "
        "--beta 0.2 --cuda" in out
    )
    assert (
        "a1_b0__imdb__s1: python sppo_rlhf_imdb.py --exp-name a1_b0 --seed 1 --alpha 1 --beta 0"
        in sh("--script", "sppo_rlhf_imdb", "--dry-run", check=0).stdout
    )
    assert "has no noise setting" in sh("--script", "sppo_rlhf_imdb", "--noise", "0.1", "--dry-run", check=2).stderr
    assert "has no environments" in sh("--script", "sppo_rlhf_imdb", "--envs", "Pong", "--dry-run", check=2).stderr


@pytest.mark.skipif(torch.cuda.is_available(), reason="the skip path is for machines without a GPU")
@pytest.mark.slow  # runs the script four times (torch imported in each)
def test_gpu_smoke_skips_in_one_line_without_a_gpu():
    p = sh(script=SMOKE, check=0)
    assert p.stdout.splitlines() == [
        f"gpu_smoke.sh: skipped: no GPU: torch.cuda.is_available() is False (torch {torch.__version__} (CUDA "
        f"build: {torch.version.cuda or 'none'}) sees no CUDA device)"
    ]
    assert sh("--require-gpu", script=SMOKE, check=3).stdout.startswith("gpu_smoke.sh: skipped: no GPU")
    assert "--only: no script nope" in sh("--only", "nope", script=SMOKE, check=2).stderr
    assert "--require-gpu" in sh("--help", script=SMOKE, check=0).stdout


@pytest.mark.slow
def test_gpu_smoke_checks_pass_on_a_cpu_run(tmp_path):  # GPU_SMOKE_CPU=1: the same checks, on the CPU
    p = sh(
        "--only", "sa2c_continuous_discrete", "--out", str(tmp_path), script=SMOKE, env={"GPU_SMOKE_CPU": "1"}, check=0
    )
    assert re.search(
        r"^sa2c_continuous_discrete +ok +[\d,]+ steps/s; 5 losses, each logged \d+x, all finite", p.stdout, re.M
    )
    assert p.stdout.rstrip().endswith(f"all passed; runs and logs in {tmp_path}")


IMDB_TINY = (
    "--rm-train-size 1 --rm-eval-size 1 --val-size 8 --trajectories-per-update 8 --minibatch-size 4 --update-epochs 2 "
    "--prompt-len 16 --gen-len 8 --eval-prompts 4 --eval-ppl-reviews 4 --eval-batch-size 4 --ppl-len 32 "
    "--learning-rate 1e-3 --num-updates 2 --eval-every 1 --checkpoint-every 1"
)
TLDR_TINY = (
    "--val-size 8 --test-size 8 --trajectories-per-update 8 --minibatch-size 4 --update-epochs 2 --prompt-len 32 "
    "--gen-len 8 --eval-prompts 4 --test-prompts 4 --eval-batch-size 4 --sft-steps 3 --sft-batch-size 4 "
    "--rm-max-len 48 --learning-rate 1e-3 --num-updates 2 --eval-every 1 --checkpoint-every 1"
)


@pytest.mark.slow
@pytest.mark.timeout(1800)  # 8 jobs and 2 prepare steps, mostly imports: 12 min here with the cores busy
def test_rlhf_cpu_preset_on_tiny_models_through_run_sh_into_a_report(tmp_path):
    policy, rm, reviews = rlhf_fixtures.build(str(tmp_path / "imdb"))
    tldr_policy, rm_base, articles = rlhf_fixtures.build_tldr(str(tmp_path / "tldr"))
    cache = str(tmp_path / "cache")
    env = {
        "HF_HUB_OFFLINE": "1",
        "TOKENIZERS_PARALLELISM": "false",
        "IMDB_EXTRA": f"--policy {policy} --reward-model {rm} --dataset {reviews} --cache-dir {cache} {IMDB_TINY}",
        "TLDR_EXTRA": f"--policy {tldr_policy} --rm-base {rm_base} --dataset {articles} --cache-dir {cache} {TLDR_TINY}",
    }
    sweep = str(tmp_path / "sweep")
    p = sh("--preset", "rlhf_cpu", "--sweep-dir", sweep, "--workers", "2", env=env, check=0, timeout=1700)
    assert "prepare 1/2: python sppo_rlhf_imdb.py" in p.stdout and "prepare 2/2: python sppo_rlhf_tldr.py" in p.stdout
    assert "8 jobs: 8 done (0 resumed), 0 skipped (already complete), 0 failed, 0 pending" in p.stdout
    assert os.path.isdir(os.path.join(cache, "reward_models"))  # the TL;DR reward model, built by the prepare step
    logs = {f: open(os.path.join(sweep, "logs", f)).read() for f in os.listdir(os.path.join(sweep, "logs"))}
    assert "supervised warm start" in logs["prepare_2.log"] and "(once)" in logs["prepare_2.log"]
    assert not any("(once)" in text for f, text in logs.items() if not f.startswith("prepare"))  # no job built one
    assert (
        sum(os.path.isfile(os.path.join(sweep, "jobs", j, "DONE")) for j in os.listdir(os.path.join(sweep, "jobs")))
        == 8
    )
    check_report(sweep)


def check_report(sweep):
    """The report of the tiny rlhf_cpu sweep: both tasks in the score table, their metric tables, P(> PPO), robust
    statistics per task, metrics.csv."""
    r = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmark", "report.py"), sweep, "--no-plots", "--reps", "200"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    md = open(os.path.join(sweep, "report", "report.md")).read()
    print(md)  # the example table (pytest -s)
    assert "8 runs read, 0 could not be read." in md
    cell = r"-?\d+\.\d{3}( ± \d+\.\d{3})? \(2\)"
    assert re.search(rf"^\| imdb:tiny-gpt2 \| {cell} \| {cell} \| last evaluation \(eval/reward\) \|$", md, re.M), md
    assert re.search(rf"^\| tldr:tiny-gpt2 \| {cell} \| {cell} \| last evaluation \(eval/rm_score\) \|$", md, re.M), md
    assert "SPPO beats PPO on **" in md and " / 2** environments" in md
    imdb = md.split("### imdb:tiny-gpt2: RLHF metrics")[1].split("###")[0]
    assert "| method | eval/reward ↑ | eval/review_perplexity ↓ | eval/gen_perplexity_ref | charts/kl |" in imdb
    assert re.search(rf"^\| SPPO \| {cell} \| {cell} \| {cell} \| {cell} \|$", imdb, re.M), imdb
    tldr = md.split("RLHF metrics")[2].split("### ")[0]
    for tag in ("eval/rm_score ↑", "eval/rm_win_rate ↑", "eval/rouge_l ↑", "eval/ref_perplexity ↓", "test/rm_score ↑"):
        assert tag in tldr, tag
    assert "Probability of improvement over PPO per metric" in tldr
    assert md.count(": robust statistics") == 2 and "over 1 environments × 2 runs" in md
    with open(os.path.join(sweep, "report", "metrics.csv")) as f:
        assert sum(1 for line in f if ",SPPO,eval/reward," in line) == 1
