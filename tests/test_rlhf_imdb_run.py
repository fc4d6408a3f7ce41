"""sppo_rlhf_imdb.py end to end with a tiny random GPT-2 (real GPT-2 tokenizer) and a tiny reward model:
two updates with every tag and summary.json, resume == uninterrupted, determinism, micro-batching ==
one batch, LoRA, a 2-process `accelerate launch` (gloo), the NaN guard, SIGTERM, the offline builders
(MiniLM reward model, SmolLM2 conversion) and bad inputs."""

import glob
import json
import os
import shutil
import subprocess
import sys

import fork_server
import in_process
import pytest
import rlhf_fixtures
import script_runs
import torch
from conftest import ROOT
from script_runs import only_run, refused, scalars, two_processes

import sppo_rlhf_imdb
from symrl_utils.run import load_checkpoint

pytestmark = pytest.mark.slow  # end-to-end: runs a script (seconds each); the quick loop is -m "not slow"

SCRIPT = os.path.join(ROOT, "sppo_rlhf_imdb.py")
GEOMETRY = (
    "--rm-train-size 1 --rm-eval-size 1 --val-size 8 --trajectories-per-update 8 --minibatch-size 4 "
    "--micro-batch-size 2 --update-epochs 2 --prompt-len 16 --gen-len 8 --eval-prompts 4 "
    "--eval-ppl-reviews 4 --eval-batch-size 4 --ppl-len 32 --learning-rate 1e-3"
).split()
TAGS = {
    "charts/reward",
    "charts/kl",
    "charts/adv_sign_change_rate",
    "charts/learning_rate",
    "charts/generated_tokens_per_s",
    "charts/update_tokens_per_s",
    "charts/response_length",
    "losses/policy_loss",
    "losses/reverse_loss",
    "losses/actor_loss",
    "losses/value_loss",
    "losses/entropy",
    "losses/approx_kl",
    "losses/clipfrac",
    "losses/value_clipfrac",
    "losses/explained_variance",
    "eval/reward",
    "eval/gen_perplexity_ref",
    "eval/review_perplexity",
}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("rlhf")
    policy, rm, data = rlhf_fixtures.build(str(root))
    return {"root": str(root), "flags": ["--policy", policy, "--reward-model", rm, "--dataset", data, *GEOMETRY]}


def run(*argv, **kw):
    """The script in a process of its own (tests/script_runs.py), offline, its tokenizers on one thread."""
    env = dict(os.environ, HF_HUB_OFFLINE="1", TOKENIZERS_PARALLELISM="false")
    return script_runs.run(SCRIPT, *argv, env=env, **kw)


def here(*argv, check=True):
    """run() in this process (tests/in_process.py): for the tests that need no process of their own."""
    return in_process.call(sppo_rlhf_imdb, *argv, check=check)


@pytest.fixture(scope="module")
def two_updates(tiny):
    parent = os.path.join(tiny["root"], "a")
    p = here(*tiny["flags"], "--num-updates", "2", "--run-dir", parent, "--save-model")
    return only_run(parent), p


def test_two_updates_write_every_tag_and_a_summary(two_updates):
    path, p = two_updates
    s = scalars(path)
    assert TAGS <= set(s), TAGS - set(s)
    assert [step for step, _ in s["charts/reward"]] == [1, 2]
    assert [step for step, _ in s["eval/reward"]] == [0, 2]
    summary = json.load(open(os.path.join(path, "summary.json")))
    assert summary["initial"]["update"] == 0 and summary["final"]["update"] == 2
    assert 0 <= summary["final"]["reward"] <= 1 and summary["final"]["gen_perplexity_ref"] > 1
    assert summary["final"]["review_perplexity"] > 1 and summary["processes"] == 1
    assert os.path.isfile(os.path.join(path, "checkpoint.pt"))
    assert os.path.isfile(os.path.join(path, "model", "value_head.pt")) and os.path.isfile(
        os.path.join(path, "model", "config.json")
    )
    assert "update 2/2" in p.stdout and "eval update 2" in p.stdout


def test_same_seed_same_run_and_micro_batches_add_up_to_the_minibatch(tiny, two_updates):
    a = scalars(two_updates[0])  # run in this process
    parent = os.path.join(tiny["root"], "same")
    run(*tiny["flags"], "--num-updates", "2", "--run-dir", parent, plain=True)  # the same run, a process of its own
    b = scalars(only_run(parent))
    for tag in ("charts/reward", "losses/actor_loss", "losses/reverse_loss", "losses/value_loss", "eval/reward"):
        assert a[tag] == b[tag], tag
    # the same minibatch step in one forward/backward instead of two accumulated halves
    parent = os.path.join(tiny["root"], "whole")
    here(*tiny["flags"], "--num-updates", "2", "--micro-batch-size", "0", "--run-dir", parent)
    c = scalars(only_run(parent))
    for tag in ("charts/reward", "losses/actor_loss", "losses/reverse_loss", "losses/value_loss", "eval/reward"):
        for (s1, v1), (s2, v2) in zip(a[tag], c[tag]):
            assert s1 == s2 and v1 == pytest.approx(v2, rel=3e-4, abs=1e-6), tag  # 1.1e-4 apart on an AMD EPYC


def test_resume_continues_exactly(tiny, two_updates):
    a = scalars(two_updates[0])
    parent = os.path.join(tiny["root"], "resumed")
    p = here(*tiny["flags"], "--num-updates", "2", "--run-dir", parent, "--stop-after-updates", "1")
    assert "stopped after 1 updates" in p.stdout
    path = only_run(parent)
    assert not os.path.exists(os.path.join(path, "summary.json"))
    p = here("--resume", path)
    assert "resuming" in p.stdout
    b = scalars(path)
    for tag in ("charts/reward", "losses/actor_loss", "losses/reverse_loss", "losses/value_loss", "eval/reward"):
        assert [s for s, _ in b[tag]] == [s for s, _ in a[tag]], tag  # no duplicated or missing steps
        assert b[tag] == a[tag], tag  # bit for bit
    assert json.load(open(os.path.join(path, "summary.json")))["final"]["update"] == 2


def test_lora_trains_only_the_adapter_and_the_value_head(tiny):
    parent = os.path.join(tiny["root"], "lora")
    here(*tiny["flags"], "--num-updates", "1", "--lora-r", "4", "--run-dir", parent)
    ckpt = load_checkpoint(os.path.join(only_run(parent), "checkpoint.pt"))
    keys = set(ckpt["model"])
    assert keys and all("lora_" in k or k.startswith("value_head.") for k in keys), sorted(keys)[:5]
    assert {"value_head.weight", "value_head.bias"} <= keys


def test_two_process_accelerate_launch(tiny):
    parent = os.path.join(tiny["root"], "ddp")
    # a plain launch, as a user's: the launcher and both processes start their own interpreters
    p = run(
        *tiny["flags"],
        "--num-updates",
        "2",
        "--run-dir",
        parent,
        launcher=two_processes(29517, plain=True),
        timeout=400,
    )
    path = only_run(parent)  # one run directory for both processes
    summary = json.load(open(os.path.join(path, "summary.json")))
    assert summary["processes"] == 2 and summary["final"]["update"] == 2
    assert "2 process(es)" in p.stdout and p.stdout.count("update 2/2") == 1  # only the main process prints
    s = scalars(path)
    assert [step for step, _ in s["losses/actor_loss"]] == [1, 2]
    # resume under the launcher too (through the fork server: the same launcher, without the imports)
    argv = [*tiny["flags"], "--num-updates", "3", "--run-dir", os.path.join(tiny["root"], "ddp2")]
    p = run(*argv, "--stop-after-updates", "1", launcher=two_processes(29518), timeout=400)
    path2 = only_run(os.path.join(tiny["root"], "ddp2"))
    run(
        "--resume", path2, "--stop-after-updates", "5", launcher=two_processes(29520), timeout=400
    )  # the flag is inherited
    assert json.load(open(os.path.join(path2, "summary.json")))["final"]["update"] == 3


def test_nan_guard_stops_before_the_step(tiny, monkeypatch, capsys):
    parent = os.path.join(tiny["root"], "nan")
    args, ckpt = sppo_rlhf_imdb.parse_args([*tiny["flags"], "--num-updates", "2", "--run-dir", parent])
    real = sppo_rlhf_imdb.sppo_token_loss

    def poisoned(*a, **kw):
        loss, stats = real(*a, **kw)
        return loss * float("nan"), stats

    monkeypatch.setattr(sppo_rlhf_imdb, "sppo_token_loss", poisoned)
    with pytest.raises(SystemExit) as e:
        sppo_rlhf_imdb.main(args, ckpt)
    assert e.value.code == 3
    err = capsys.readouterr().err
    assert "non-finite loss or gradient at update 1, epoch 1" in err
    ckpt = load_checkpoint(os.path.join(only_run(parent), "checkpoint.pt"))
    assert ckpt["update"] == 0  # the state before the failing update


def test_weights_that_become_non_finite_stop_with_the_last_checkpoint_kept(tiny, monkeypatch, capsys):
    # an update whose loss and gradient were finite but left an infinite weight (what a huge learning rate does)
    parent = os.path.join(tiny["root"], "inf_weight")
    args, ckpt = sppo_rlhf_imdb.parse_args([*tiny["flags"], "--num-updates", "2", "--run-dir", parent])
    real = sppo_rlhf_imdb.ppo_update

    def poisoned(ddp_policy, optimizer, params, *a, **kw):
        out = real(ddp_policy, optimizer, params, *a, **kw)
        with torch.no_grad():
            params[0][(0,) * params[0].dim()] = float("inf")
        return out

    monkeypatch.setattr(sppo_rlhf_imdb, "ppo_update", poisoned)
    with pytest.raises(SystemExit) as e:
        sppo_rlhf_imdb.main(args, ckpt)
    assert e.value.code == 3
    err = capsys.readouterr().err
    assert "non-finite weight" in err and "after update 1" in err and "kept the last checkpoint, of update 0" in err, (
        err
    )
    ckpt = load_checkpoint(os.path.join(only_run(parent), "checkpoint.pt"))
    assert ckpt["update"] == 0 and all(torch.isfinite(v).all() for v in ckpt["model"].values())


def test_sigterm_checkpoints_at_the_end_of_the_update_and_resumes(tiny):
    parent = os.path.join(tiny["root"], "term")
    # at the second progress line: the checkpoint of update 1 is on disk before update 2 prints
    proc, err = script_runs.interrupted(SCRIPT, *tiny["flags"], "--num-updates", "50", "--run-dir", parent)
    assert proc.returncode == 130 and "interrupted; saved the state after update" in err and "Traceback" not in err, err
    path = only_run(parent)
    done = load_checkpoint(os.path.join(path, "checkpoint.pt"))["update"]
    assert done >= 1
    p = run("--resume", path, "--stop-after-updates", "1")
    assert f"resuming {path} at update {done + 1}" in p.stdout


def test_prepare_only_and_the_offline_reward_model_builder(tiny, tmp_path):
    p = here(*tiny["flags"], "--prepare-only", "--run-dir", str(tmp_path / "runs"))
    assert "reward model" in p.stdout and "no accuracy on record" in p.stdout
    assert not (tmp_path / "runs").exists()  # nothing trained, no run directory
    texts, labels = sppo_rlhf_imdb.load_reviews(os.path.join(tiny["root"], "reviews.csv"))
    args = sppo_rlhf_imdb.Args(
        rm_train_size=16,
        rm_eval_size=16,
        val_size=8,
        trajectories_per_update=8,
        rm_max_len=32,
        dataset=os.path.join(tiny["root"], "reviews.csv"),
    )
    splits = sppo_rlhf_imdb.split_reviews(len(texts), args)
    path = sppo_rlhf_imdb.offline_reward_model(str(tmp_path), texts, labels, splits, args)
    acc = sppo_rlhf_imdb.reward_model_accuracy(path)
    assert acc["held_out_reviews"] == 16 and 0 <= acc["accuracy"] <= 1 and acc["rm_train_size"] == 16
    stamp = os.path.getmtime(os.path.join(path, "accuracy.json"))
    assert (
        sppo_rlhf_imdb.offline_reward_model(str(tmp_path), texts, labels, splits, args) == path
    )  # cached, not rebuilt
    assert os.path.getmtime(os.path.join(path, "accuracy.json")) == stamp
    with pytest.raises(ValueError, match="no `label` column"):
        sppo_rlhf_imdb.offline_reward_model(str(tmp_path), texts, None, splits, args)


def test_the_offline_policy_conversion_keeps_the_logits(tmp_path, monkeypatch):
    from transformers import AutoModelForCausalLM, AutoTokenizer

    from symrl_utils import rlhf_assets

    # the model the conversion read from the GGUF is kept and compared with what it wrote (loading the GGUF a second
    # time, through the same transformers loader, took half a minute)
    read, real = [], rlhf_assets.pretrained
    monkeypatch.setattr(rlhf_assets, "pretrained", lambda *a, **k: read.append((real(*a, **k), k)) or read[-1][0])
    path = sppo_rlhf_imdb.offline_policy(str(tmp_path))
    ((gguf_model, how),) = [(m, k) for m, k in read if isinstance(m, torch.nn.Module)]
    assert how["gguf_file"] == "SmolLM2-135M-Instruct.Q4_1.gguf" and gguf_model.dtype == torch.float32
    tok = AutoTokenizer.from_pretrained(path)
    x = tok("This movie was", return_tensors="pt")
    with torch.no_grad():
        converted = AutoModelForCausalLM.from_pretrained(path)(**x).logits
        original = gguf_model(**x).logits
    assert torch.equal(converted, original)
    assert sppo_rlhf_imdb.offline_policy(str(tmp_path)) == path  # found, not converted again
    shutil.rmtree(path)


BAD = [
    (["--policy", "./no/such/model"], "--policy: no such file or folder"),
    (["--reward-model", "/no/such/rm"], "--reward-model: no such file or folder"),
    (["--dataset", "./missing.csv"], "--dataset: no such file or folder"),
    (["--beta", "-0.1"], "--beta: must be >= 0"),
    (["--alpha", "0"], "--alpha: must be > 0"),
    (["--z", "1"], "--z: must be < 0"),
    (["--gen-len", "0"], "--gen-len: must be >= 1"),
    (["--prompt-len", "0"], "--prompt-len: must be >= 1"),
    (["--minibatch-size", "3"], "--minibatch-size: 3 does not divide --trajectories-per-update 8"),
    (["--micro-batch-size", "3"], "--micro-batch-size: 3 does not divide --minibatch-size 4"),
    (["--kl-coef", "-1"], "--kl-coef: must be >= 0"),
    (["--prompt-fraction", "0"], "--prompt-fraction: must be in (0, 1]"),
    (["--num-updates", "x"], "--num-updates"),
    (["--resume", "/no/such/run"], "--resume: no checkpoint"),
]


@pytest.mark.parametrize("extra,message", BAD, ids=[b[1].split(":")[0] for b in BAD])
def test_bad_inputs_fail_in_one_line(tiny, extra, message, capfd):
    # in-process; test_a_bad_input_from_the_command_line below runs one as a process
    argv = [*tiny["flags"], *extra, "--run-dir", os.path.join(tiny["root"], "bad")]
    line, _ = refused(sppo_rlhf_imdb.parse_args, argv, capfd)
    assert line.startswith("sppo_rlhf_imdb.py: error: ") and message in line, line
    assert not os.path.exists(os.path.join(tiny["root"], "bad"))


def test_a_bad_input_from_the_command_line(tiny):
    p = run(*tiny["flags"], "--beta", "-0.1", "--run-dir", os.path.join(tiny["root"], "bad"), check=False)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.strip() == "sppo_rlhf_imdb.py: error: --beta: must be >= 0 (got -0.1)"
    assert not os.path.exists(os.path.join(tiny["root"], "bad"))


def test_unloadable_inputs_fail_in_one_line(tiny, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    textless = tmp_path / "textless.csv"
    textless.write_text("review,label\nfine,1\n")
    garbage = tmp_path / "garbage.pt"
    garbage.write_text("not a checkpoint")
    for extra, message in (
        (["--policy", str(empty)], "--policy: cannot load"),
        (["--reward-model", str(empty)], "--reward-model: cannot load"),
        (["--dataset", str(textless)], "has no `text` column"),
        (["--resume", str(garbage)], "--resume: cannot read checkpoint"),
        # hub ids without the hub (the tests run with HF_HUB_OFFLINE=1)
        (["--policy", "gpt2"], "--policy: cannot load 'gpt2'"),
        (["--reward-model", "lvwerra/distilbert-imdb"], "--reward-model: cannot load 'lvwerra/distilbert-imdb'"),
        (["--dataset", "imdb"], "--dataset: cannot use 'imdb'"),
    ):
        p = here(*tiny["flags"], *extra, "--run-dir", str(tmp_path / "runs"), check=False)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and message in lines[0], (extra, p.stderr[-1500:])
    assert not (tmp_path / "runs").exists()


def test_resume_refuses_a_contradicting_flag(tiny, two_updates):
    p = here("--resume", two_updates[0], "--beta", "0", check=False)
    assert p.returncode == 2 and "--beta: is 0.0 but the checkpoint was trained with 0.4" in p.stderr


def test_two_processes_take_the_one_process_step(tiny, tmp_path):
    check = os.path.join(ROOT, "tests", "rlhf_ddp_check.py")
    policy = tiny["flags"][1]
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1")
    one, two = str(tmp_path / "one.pt"), str(tmp_path / "two.pt")
    # the one-process reference in a plain interpreter (its own hash seed); the two processes are the server's children
    subprocess.run([sys.executable, check, policy, one], check=True, env=env, timeout=300, capture_output=True)
    p = subprocess.run(
        [*two_processes(29519), check, policy, two],
        env=fork_server.environment(env),
        timeout=300,
        capture_output=True,
        text=True,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    a, b = torch.load(one), torch.load(two)
    moved = 0
    for name, w in a["params"].items():
        assert torch.allclose(w, b["params"][name], rtol=1e-5, atol=1e-7), name
    # the step is not trivially zero: the weights moved away from the checkpoint's
    from transformers import AutoModelForCausalLM

    init = AutoModelForCausalLM.from_pretrained(policy).state_dict()
    for name, w in a["params"].items():
        if name.startswith("lm.") and name[3:] in init:
            moved += int(not torch.equal(w, init[name[3:]]))
    assert moved > 10
    assert a["sums"] == pytest.approx(b["sums"], rel=1e-5, abs=1e-8)  # the same loss sums, token and sign counts
    assert a["sums"]["tokens"] == 30  # 5+3+5+1+4+5+2+5 valid tokens
    # a NaN on one process only: both refuse the step and stop, neither hangs
    p = subprocess.run(
        [*two_processes(29521), check, policy, two, "--poison-rank", "1"],
        env=fork_server.environment(env),
        timeout=300,
        capture_output=True,
        text=True,
    )
    assert p.returncode != 0 and "rank 0: non-finite" in p.stdout and "rank 1: non-finite" in p.stdout, (
        p.stdout + p.stderr[-2000:]
    )


def test_generation_and_the_training_forward_agree_on_every_token(tiny):
    """The logits that sampled each token (left-padded prompts) = the training forward's: no off-by-one."""
    from transformers import AutoModelForCausalLM, AutoTokenizer, GenerationConfig

    policy_dir = tiny["flags"][1]
    tok = AutoTokenizer.from_pretrained(policy_dir)
    tok.padding_side = tok.truncation_side = "left"
    tok.pad_token = tok.eos_token
    policy = sppo_rlhf_imdb.PolicyWithValue(AutoModelForCausalLM.from_pretrained(policy_dir)).eval()
    ids, attn = sppo_rlhf_imdb.encode_prompts(tok, ["a short one", "a somewhat longer prompt than that"], 12, "cpu")
    assert (attn == 0).any()  # left padding is exercised
    torch.manual_seed(0)
    out = policy.lm.generate(
        input_ids=ids,
        attention_mask=attn,
        generation_config=GenerationConfig(
            do_sample=True,
            top_k=0,
            max_new_tokens=6,
            min_new_tokens=6,
            pad_token_id=tok.pad_token_id,
            eos_token_id=tok.eos_token_id,
        ),
        output_logits=True,
        return_dict_in_generate=True,
    )
    responses = out.sequences[:, 12:]
    at_generation = (
        torch.log_softmax(torch.stack(out.logits, 1).float(), -1).gather(-1, responses.unsqueeze(-1)).squeeze(-1)
    )
    with torch.no_grad():
        logits, values = policy(out.sequences, torch.cat([attn, torch.ones_like(responses)], 1), 6)
    assert torch.allclose(sppo_rlhf_imdb.token_logprobs(logits, responses)[0], at_generation, atol=1e-4)
    assert values.shape == responses.shape


def test_the_reference_is_the_initial_policy_and_stays_frozen(tiny, two_updates):
    s = scalars(two_updates[0])
    (step1, kl1), (step2, kl2) = s["charts/kl"]
    assert kl1 == 0.0 and kl2 != 0.0  # the first rollout's policy is the reference; after a step it is not
    parent = os.path.join(tiny["root"], "lora-kl")
    here(*tiny["flags"], "--num-updates", "2", "--lora-r", "4", "--run-dir", parent)
    (_, kl1), (_, kl2) = scalars(only_run(parent))["charts/kl"]
    assert kl1 == 0.0 and kl2 != 0.0  # the adapter starts as the identity; switched off it is the reference


def test_more_bad_inputs(tiny, two_updates):
    for extra, message in (
        (["--seed", "-1"], "--seed: must be in [0, 2**31)"),
        (["--eval-prompts", "9"], "--eval-prompts: 9 is more than the validation split's --val-size 8"),
        (["--prompt-len", "250"], "is more than the policy's 256 positions"),
    ):
        p = here(*tiny["flags"], *extra, "--run-dir", os.path.join(tiny["root"], "bad2"), check=False)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and message in lines[0], (extra, p.stderr[-1500:])
    assert not os.path.exists(os.path.join(tiny["root"], "bad2"))
    # a one-process checkpoint resumed by two processes: one line, from one process
    p = run("--resume", two_updates[0], launcher=two_processes(29523), check=False)
    assert "--resume: the checkpoint was written by 1 process(es), this run has 2" in p.stderr
    assert p.stderr.count("sppo_rlhf_imdb.py: error:") == 1


def test_track_writes_an_offline_wandb_run(tiny):
    pytest.importorskip("wandb")
    from test_track import records

    parent = os.path.join(tiny["root"], "track")
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1", WANDB_MODE="offline", WANDB_SILENT="true")
    p = subprocess.run(
        [*fork_server.command(), SCRIPT, *tiny["flags"], "--num-updates", "1", "--run-dir", parent, "--track"],
        capture_output=True,
        text=True,
        env=fork_server.environment(env),
        timeout=300,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    (path,) = glob.glob(os.path.join(only_run(parent), "wandb", "offline-run-*", "run-*.wandb"))
    keys = set()
    for r in records(path):
        if r.WhichOneof("record_type") == "history":
            keys |= {i.key or "/".join(i.nested_key) for i in r.history.item}
    assert {"charts/reward", "losses/reverse_loss", "charts/adv_sign_change_rate", "eval/reward"} <= keys, keys
