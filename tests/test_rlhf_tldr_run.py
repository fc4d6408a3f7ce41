"""sppo_rlhf_tldr.py end to end with tiny random models (a GPT-2 with the real GPT-2 tokenizer, a BERT encoder)
on 40 real BBC News articles: supervised warm start -> pairwise reward model -> two PPO updates -> evaluation
JSON, with a local OpenAI-compatible judge; resume == uninterrupted, determinism, micro-batching == one batch,
a 2-process `accelerate launch`, the NaN guard, SIGTERM, label noise, and bad inputs."""

import glob
import http.server
import json
import os
import socket
import threading

import in_process
import pytest
import rlhf_fixtures
import script_runs
import torch
from conftest import ROOT
from script_runs import only_run, refused, scalars, two_processes

import sppo_rlhf_tldr
from symrl_utils.run import load_checkpoint, save_checkpoint

pytestmark = pytest.mark.slow  # end-to-end: runs a script (seconds each); the quick loop is -m "not slow"

SCRIPT = os.path.join(ROOT, "sppo_rlhf_tldr.py")
GEOMETRY = (
    "--val-size 8 --test-size 8 --trajectories-per-update 8 --minibatch-size 4 --micro-batch-size 2 "
    "--update-epochs 2 --prompt-len 32 --gen-len 8 --eval-prompts 4 --test-prompts 4 --eval-batch-size 4 "
    "--sft-steps 3 --sft-batch-size 4 --rm-max-len 48 --learning-rate 1e-3"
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
    *(
        f"{split}/{k}"
        for split in ("eval", "test")
        for k in ("rm_score", "rm_win_rate", "rouge_l", "ref_perplexity", "gen_perplexity_ref", "response_length")
    ),
    "test/judge_win_rate",
    "test/judge_pairs",
    "test/judge_failures",
}
COMPARED = (
    "charts/reward",
    "losses/actor_loss",
    "losses/reverse_loss",
    "losses/value_loss",
    "eval/rm_score",
    "test/rouge_l",
)


class Judge(http.server.BaseHTTPRequestHandler):
    """A local OpenAI-compatible judge that prefers the shorter summary (a fixed, checkable rule)."""

    seen = []

    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        text = body["messages"][0]["content"]
        a = text.split("Summary A:\n", 1)[1].split("\n\nSummary B:", 1)[0]
        b = text.split("Summary B:\n", 1)[1].split("\n\nFIRST", 1)[0]
        type(self).seen.append((a, b))
        choice = "A" if len(a) < len(b) else "B" if len(b) < len(a) else "tie"
        out = json.dumps({"choices": [{"message": {"content": f"Comparison: shorter.\nPreferred: {choice}"}}]}).encode()
        self.send_response(200)
        self.send_header("Content-Length", str(len(out)))
        self.end_headers()
        self.wfile.write(out)

    def log_message(self, *a):
        pass


@pytest.fixture(scope="module")
def judge():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Judge)
    threading.Thread(target=server.serve_forever, args=(0.05,), daemon=True).start()  # shutdown() waits a poll
    yield f"http://127.0.0.1:{server.server_address[1]}/v1"
    server.shutdown()


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tldr")
    policy, rm_base, data = rlhf_fixtures.build_tldr(str(root))
    return {
        "root": str(root),
        "cache": str(root / "cache"),
        "flags": [
            "--policy",
            policy,
            "--rm-base",
            rm_base,
            "--dataset",
            data,
            "--cache-dir",
            str(root / "cache"),
            *GEOMETRY,
        ],
    }


def run(*argv, **kw):
    """The script in a process of its own (tests/script_runs.py), offline, its tokenizers on one thread."""
    env = dict(os.environ, HF_HUB_OFFLINE="1", TOKENIZERS_PARALLELISM="false")
    env.pop("OPENAI_API_KEY", None)
    return script_runs.run(SCRIPT, *argv, env=env, **kw)


def here(*argv, check=True):
    """run() in this process (tests/in_process.py): for the tests that need no process of their own."""
    return in_process.call(sppo_rlhf_tldr, *argv, check=check)


@pytest.fixture(scope="module")
def two_updates(tiny, judge):
    parent = os.path.join(tiny["root"], "a")
    Judge.seen.clear()
    p = here(*tiny["flags"], "--num-updates", "2", "--run-dir", parent, "--save-model", "--judge-url", judge)
    return only_run(parent), p, list(Judge.seen)


def test_sft_then_reward_model_then_two_updates_then_the_evaluation_json(tiny, two_updates):
    path, p, seen = two_updates
    # the supervised warm start and the reward model were built into the cache, with their held-out numbers
    (sft,) = glob.glob(os.path.join(tiny["cache"], "policies", "sft-*", "sft.json"))
    sft = json.load(open(sft))
    assert sft["steps"] == 3 and sft["val_pairs"] == 8 and sft["val_summary_perplexity"] > 1
    (rm,) = glob.glob(os.path.join(tiny["cache"], "reward_models", "minilm-headlines-*", "reward_model.json"))
    rm = json.load(open(rm))
    assert rm["train_pairs"] == 24 and rm["held_out_pairs"] == 8 and rm["flipped_pairs"] == 0
    assert 0 <= rm["pairwise_accuracy"] <= 1
    assert "SFT warm start: validation summary perplexity" in p.stdout and "held-out pairwise accuracy" in p.stdout
    # every tag, at the right steps
    s = scalars(path)
    assert TAGS <= set(s), TAGS - set(s)
    assert [step for step, _ in s["charts/reward"]] == [1, 2]
    assert [step for step, _ in s["eval/rm_score"]] == [0, 2] and [step for step, _ in s["test/rouge_l"]] == [0, 2]
    # the evaluation JSON: before and after, on validation and test, with the judge's win rate
    summary = json.load(open(os.path.join(path, "summary.json")))
    assert summary["initial"]["update"] == 0 and summary["final"]["update"] == 2 and len(summary["evaluations"]) == 2
    for key in ("test_initial", "test_final"):
        r = summary[key]
        assert (
            0 <= r["rouge_l"] <= 1
            and 0 <= r["rm_win_rate"] <= 1
            and r["ref_perplexity"] > 1
            and r["gen_perplexity_ref"] >= 1
        )
        assert r["judge_pairs"] == 4 and r["judge_failures"] == 0 and 0 <= r["judge_win_rate"] <= 1
        assert 0 < r["response_length"] <= 8
    assert summary["sft"]["steps"] == 3 and summary["reward_model"]["train_pairs"] == 24
    assert "test (4 documents): RM score" in p.stdout and "judge win rate" in p.stdout
    # the judge saw 1 preflight pair + 4 test pairs before and 4 after; the reference was in A and in B
    assert len(seen) == 9
    assert os.path.isfile(os.path.join(path, "model", "value_head.pt")) and os.path.isfile(
        os.path.join(path, "model", "adapter_config.json")
    )


def test_the_judge_win_rate_is_recomputed_from_the_judges_choices(tiny, two_updates):
    """The shorter summary wins (the fake judge's rule): recompute the win rate from the texts it was shown."""
    _, _, seen = two_updates
    summary = json.load(open(os.path.join(two_updates[0], "summary.json")))
    documents, summaries, _ = sppo_rlhf_tldr.load_documents(tiny["flags"][5])
    refs = set(summaries)
    for pairs, key in ((seen[1:5], "test_initial"), (seen[5:9], "test_final")):
        wins = []
        for a, b in pairs:
            assert (a in refs) != (
                b in refs
            )  # one reference and one generation (a tiny random model's: never a headline)
            policy, ref = (b, a) if a in refs else (a, b)
            wins.append(1.0 if len(policy) < len(ref) else 0.0 if len(ref) < len(policy) else 0.5)
        assert summary[key]["judge_win_rate"] == pytest.approx(sum(wins) / len(wins)), key


def test_same_seed_same_run_and_micro_batches_add_up_to_the_minibatch(tiny):
    runs = {}
    for name, extra in (
        ("a", ["--micro-batch-size", "2"]),
        ("b", ["--micro-batch-size", "2"]),
        ("whole", ["--micro-batch-size", "0"]),
    ):
        parent = os.path.join(tiny["root"], f"nodrop-{name}")
        flags = [*tiny["flags"], "--num-updates", "2", "--lora-dropout", "0", *extra, "--run-dir", parent]
        if name == "a":  # a plain process of its own, then two runs in this one: the same numbers
            run(*flags, plain=True)
        else:
            here(*flags)
        runs[name] = scalars(only_run(parent))
    for tag in COMPARED:
        assert runs["a"][tag] == runs["b"][tag], tag
        for (s1, v1), (s2, v2) in zip(runs["a"][tag], runs["whole"][tag]):
            assert s1 == s2 and v1 == pytest.approx(v2, rel=1e-4, abs=1e-6), tag


def test_resume_continues_exactly(tiny, two_updates, judge):
    a = scalars(two_updates[0])
    parent = os.path.join(tiny["root"], "resumed")
    p = here(
        *tiny["flags"],
        "--num-updates",
        "2",
        "--run-dir",
        parent,
        "--stop-after-updates",
        "1",
        "--save-model",
        "--judge-url",
        judge,
    )
    assert "stopped after 1 updates" in p.stdout
    path = only_run(parent)
    assert not os.path.exists(os.path.join(path, "summary.json"))
    # the judge is the command line's to name again: a checkpoint never chooses where the key goes (test_trust.py)
    p = here("--resume", path, "--judge-url", judge)
    assert "resuming" in p.stdout
    b = scalars(path)
    for tag in (*COMPARED, "test/judge_win_rate"):
        assert [s for s, _ in b[tag]] == [s for s, _ in a[tag]], tag  # no duplicated or missing steps
        assert b[tag] == a[tag], tag  # bit for bit (LoRA dropout included: the RNGs are in the checkpoint)
    assert json.load(open(os.path.join(path, "summary.json")))["test_final"]["update"] == 2


def test_lora_trains_only_the_adapter_and_the_reference_is_the_sft_policy(tiny, two_updates):
    path = two_updates[0]
    keys = set(load_checkpoint(os.path.join(path, "checkpoint.pt"))["model"])
    assert keys and all("lora_" in k or k.startswith("value_head.") for k in keys), sorted(keys)[:5]
    # --value-model adapter (the default): the policy's adapter and the value function's own, both trained and kept
    assert any(".default." in k for k in keys) and any(".value." in k for k in keys), sorted(keys)[:5]
    (_, kl1), (_, kl2) = scalars(path)["charts/kl"]
    assert kl1 == 0.0 and kl2 != 0.0  # the adapter starts as the identity; switched off it is the reference


def test_reward_model_label_noise_flips_the_stated_fraction(tiny, tmp_path):
    p = here(*tiny["flags"], "--rm-label-noise", "0.25", "--prepare-only", "--cache-dir", str(tmp_path))
    (info,) = glob.glob(str(tmp_path / "reward_models" / "*" / "reward_model.json"))
    info = json.load(open(info))
    assert info["flipped_pairs"] == 6 and info["train_pairs"] == 24 and info["label_noise"] == 0.25
    assert "6/24 training preferences flipped" in p.stdout
    # another noise level is another cached model; the same one is found again
    here(*tiny["flags"], "--rm-label-noise", "0.25", "--prepare-only", "--cache-dir", str(tmp_path))
    assert len(glob.glob(str(tmp_path / "reward_models" / "*"))) == 1


def test_the_reward_model_reads_a_summary_longer_than_its_window(tiny):
    from transformers import AutoModelForSequenceClassification, AutoTokenizer

    base = tiny["flags"][tiny["flags"].index("--rm-base") + 1]
    model = AutoModelForSequenceClassification.from_pretrained(base, num_labels=1).eval()
    tok = AutoTokenizer.from_pretrained(base)
    long = "word " * 300  # longer than the 48-token window by itself
    scores = sppo_rlhf_tldr.rm_score(
        model, tok, [long, "a headline"], ["a document " * 50, "a document " * 50], 48, "cpu"
    )
    assert scores.shape == (2,) and torch.isfinite(scores).all()
    # a short summary is read whole, the document cut: as only_second would (what the reward model was trained on)
    a = tok(["a headline"], ["a document " * 50], truncation="longest_first", max_length=48).input_ids
    b = tok(["a headline"], ["a document " * 50], truncation="only_second", max_length=48).input_ids
    assert a == b


def test_two_process_accelerate_launch(tiny, judge):
    parent = os.path.join(tiny["root"], "ddp")
    launcher = two_processes(29527)  # through the fork server: the real launcher, without the imports
    p = run(
        *tiny["flags"], "--num-updates", "2", "--run-dir", parent, "--judge-url", judge, launcher=launcher, timeout=400
    )
    path = only_run(parent)  # one run directory for both processes
    summary = json.load(open(os.path.join(path, "summary.json")))
    assert summary["processes"] == 2 and summary["test_final"]["update"] == 2
    # each process judged its half of the 4 test pairs; the win rates are over all of them
    for key in ("test_initial", "test_final"):
        r = summary[key]
        assert r["judge_pairs"] == 4 and r["judge_failures"] == 0
        assert r["rm_win_rate"] * 4 == pytest.approx(
            round(r["rm_win_rate"] * 8) / 2
        )  # a mean of 4 outcomes in {0, ½, 1}
    assert "2 process(es)" in p.stdout and p.stdout.count("update 2/2") == 1  # only the main process prints
    assert [step for step, _ in scalars(path)["losses/actor_loss"]] == [1, 2]


def test_nan_guard_stops_before_the_step(tiny, monkeypatch, capsys):
    parent = os.path.join(tiny["root"], "nan")
    args, ckpt = sppo_rlhf_tldr.parse_args([*tiny["flags"], "--num-updates", "2", "--run-dir", parent])
    real = sppo_rlhf_tldr.sppo_token_loss

    def poisoned(*a, **kw):
        loss, stats = real(*a, **kw)
        return loss * float("nan"), stats

    monkeypatch.setattr(sppo_rlhf_tldr, "sppo_token_loss", poisoned)
    with pytest.raises(SystemExit) as e:
        sppo_rlhf_tldr.main(args, ckpt)
    assert e.value.code == 3
    assert "non-finite loss or gradient at update 1, epoch 1" in capsys.readouterr().err
    assert load_checkpoint(os.path.join(only_run(parent), "checkpoint.pt"))["update"] == 0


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


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


BAD = [
    (["--policy", "./no/such/model"], "--policy: no such file or folder"),
    (["--dataset", "./missing.csv"], "--dataset: no such file or folder"),
    (["--rm-base", "/no/such/encoder"], "--rm-base: no such file or folder"),
    (
        ["--reward-model", "/tmp", "--rm-label-noise", "0.1"],
        "applies to the offline reward model only, not to --reward-model",
    ),
    (["--rm-label-noise", "0.6"], "--rm-label-noise: must be in [0, 0.5]"),
    (["--beta", "-0.1"], "--beta: must be >= 0"),
    (["--alpha", "0"], "--alpha: must be > 0"),
    (["--z", "1"], "--z: must be < 0"),
    (["--gen-len", "0"], "--gen-len: must be >= 1"),
    (["--lora-dropout", "1"], "--lora-dropout: must be in [0, 1)"),
    (["--minibatch-size", "3"], "--minibatch-size: 3 does not divide --trajectories-per-update 8"),
    (["--test-prompts", "9"], "--test-prompts: 9 is more than --test-size 8"),
    (["--val-size", "1", "--eval-prompts", "1"], "--val-size: must be >= 2"),
    (["--judge-url", "ftp://x"], "--judge-url: must be an http:// or https:// address"),
    (["--judge-url", "http://localhost:abc/v1"], "--judge-url: must be an http:// or https:// address"),
    (["--sft-steps", "-1"], "--sft-steps: must be >= 0"),
    (["--num-updates", "x"], "--num-updates"),
    (["--resume", "/no/such/run"], "--resume: no checkpoint"),
    (
        ["--lora-r", "0", "--value-model", "adapter"],
        "--value-model: must be shared when --lora-r is 0 (adapter needs LoRA)",
    ),
]


@pytest.mark.parametrize("extra,message", BAD, ids=[b[1].split(":")[0] + str(i) for i, b in enumerate(BAD)])
def test_bad_inputs_fail_in_one_line(tiny, extra, message, capfd):
    # in-process; test_a_bad_input_from_the_command_line below runs one as a process
    argv = [*tiny["flags"], *extra, "--run-dir", os.path.join(tiny["root"], "bad")]
    line, _ = refused(sppo_rlhf_tldr.parse_args, argv, capfd)
    assert line.startswith("sppo_rlhf_tldr.py: error: ") and message in line, line
    assert not os.path.exists(os.path.join(tiny["root"], "bad"))


def test_a_bad_input_from_the_command_line(tiny):
    p = run(*tiny["flags"], "--beta", "-0.1", "--run-dir", os.path.join(tiny["root"], "bad"), check=False)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.strip() == "sppo_rlhf_tldr.py: error: --beta: must be >= 0 (got -0.1)"
    assert not os.path.exists(os.path.join(tiny["root"], "bad"))


def test_inputs_found_wrong_on_loading_fail_in_one_line_before_any_training(tiny, tmp_path, two_updates):
    empty = tmp_path / "empty"
    empty.mkdir()
    columnless = tmp_path / "columnless.csv"
    columnless.write_text("body,title\nsome text,a title\n")
    garbage = tmp_path / "garbage.pt"
    garbage.write_text("not a checkpoint")
    two_scores = os.path.join(tiny["root"], "tiny-rm")  # the IMDB fixtures' 2-class classifier
    for extra, message in (
        (["--policy", str(empty)], "--policy: cannot load"),
        (["--policy", str(empty), "--sft-steps", "0"], "--policy: cannot load"),
        (["--reward-model", str(empty)], "--reward-model: cannot load"),
        (["--reward-model", two_scores], "has 2 outputs; a reward model has one score"),
        (["--dataset", str(columnless)], "needs a document column"),
        (["--resume", str(garbage)], "--resume: cannot read checkpoint"),
        (["--judge-url", f"http://127.0.0.1:{free_port()}/v1"], "--judge-url: the judge does not answer: cannot reach"),
        (["--prompt-len", "250"], "is more than the policy's 256 positions"),
        (["--prompt-len", "5", "--sft-steps", "0"], "leaves no room for the document"),
        # hub ids without the hub (the tests run with HF_HUB_OFFLINE=1)
        (["--dataset", "CarperAI/openai_summarize_tldr"], "--dataset: cannot use 'CarperAI/openai_summarize_tldr'"),
    ):
        flags = tiny["flags"]
        if "--reward-model" in extra:  # --rm-base is refused with a reward model from elsewhere
            i = flags.index("--rm-base")
            flags = flags[:i] + flags[i + 2 :]
        p = here(*flags, *extra, "--run-dir", str(tmp_path / "runs"), check=False)
        lines = p.stderr.strip().splitlines()
        assert p.returncode == 2 and len(lines) == 1 and message in lines[0], (extra, p.stderr[-1500:])
    assert not (tmp_path / "runs").exists()
    p = here("--resume", two_updates[0], "--beta", "0", check=False)
    assert p.returncode == 2 and "--beta: is 0.0 but the checkpoint was trained with 0.2" in p.stderr


def test_a_checkpoint_from_before_value_model_resumes_with_the_shared_head(tiny):
    parent = os.path.join(tiny["root"], "old_ckpt")
    here(
        *tiny["flags"],
        "--value-model",
        "shared",
        "--num-updates",
        "2",
        "--stop-after-updates",
        "1",
        "--run-dir",
        parent,
    )
    path = only_run(parent)
    ckpt = os.path.join(path, "checkpoint.pt")
    state = load_checkpoint(ckpt)
    del state["args"]["value_model"]  # as written before the flag existed
    save_checkpoint(state, ckpt)
    p = here("--resume", path)
    assert "resuming" in p.stdout and "value_model" not in p.stderr
    assert os.path.exists(os.path.join(path, "summary.json"))
