"""The pieces of sppo_rlhf_tldr.py, and of the symrl_utils modules it calls, that can be checked by hand: the
pairwise reward-model loss and its exact label-noise flipping, the preference pairs, ROUGE-L on known strings,
win-rate aggregation with ties and randomised A/B order, the judge client against a local HTTP server, the prompt
and summary encodings, and the token-level losses (the same code as the IMDB script's, whose tests cover it;
re-checked here)."""

import http.server
import inspect
import json
import socket
import threading

import numpy as np
import pytest
import torch

import sppo_rlhf_imdb
import sppo_rlhf_tldr as m
from symrl_utils import rlhf_assets, rlhf_tasks


@pytest.fixture
def float64():
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


# ---- the reward model's pairwise loss and its label noise ----
def test_pairwise_loss_value_and_gradient(float64):
    chosen = torch.tensor([1.0, -0.5, 2.0, 0.0], requires_grad=True)
    rejected = torch.tensor([0.5, 0.5, -1.0, 0.0], requires_grad=True)
    loss = rlhf_assets.pairwise_loss(chosen, rejected)
    d = (chosen - rejected).detach()
    assert torch.isclose(loss, torch.log1p(torch.exp(-d)).mean())  # -log sigmoid(d) = log(1 + e^-d)
    loss.backward()
    # d/dr_chosen = -(1 - sigmoid(d)) / n, d/dr_rejected = +(1 - sigmoid(d)) / n
    assert torch.allclose(chosen.grad, -(1 - torch.sigmoid(d)) / 4, atol=1e-12)
    assert torch.allclose(rejected.grad, (1 - torch.sigmoid(d)) / 4, atol=1e-12)
    assert rlhf_assets.pairwise_loss(torch.tensor([0.0]), torch.tensor([0.0])).item() == pytest.approx(np.log(2))


@pytest.mark.parametrize("n,p", [(1000, 0.1), (1825, 0.2), (7, 0.5), (10, 0.0), (3, 0.25)])
def test_label_noise_flips_exactly_round_p_n_pairs(n, p):
    flipped = rlhf_assets.flip_preferences(n, p, seed=1)
    assert flipped.dtype == bool and flipped.shape == (n,)
    assert flipped.sum() == int(round(p * n))
    assert np.array_equal(flipped, rlhf_assets.flip_preferences(n, p, seed=1))  # seeded
    if 0 < flipped.sum() < n:
        assert not np.array_equal(flipped, rlhf_assets.flip_preferences(n, p, seed=2))


def test_preference_pairs_take_another_summary_of_the_same_topic():
    summaries = ["a", "b", "c", "a", "d", "e", "f"]
    topics = ["x", "x", "x", "x", "y", "y", "z"]
    items = np.arange(7)
    rejected = rlhf_assets.preference_pairs(items, summaries, topics, np.random.default_rng(0))
    for i, j in zip(items, rejected):
        assert summaries[j] != summaries[i]  # never the same text (document 3 repeats document 0's summary)
        assert topics[j] == topics[i] or i == 6  # document 6 is alone in its topic: any other topic
    with pytest.raises(ValueError, match="same summary"):
        rlhf_assets.preference_pairs([0, 3], summaries, topics, np.random.default_rng(0))


# ---- ROUGE-L and win rates ----
@pytest.mark.parametrize(
    "candidate,reference,expected",
    [
        ("the cat sat on the mat", "the cat sat on the mat", 1.0),
        ("the cat on the mat", "the cat sat on the mat", 10 / 11),  # LCS 5: P 1, R 5/6
        ("police killed the gunman", "police kill the gunman", 0.75),  # Lin (2004)'s example: LCS 3 of 4 and 4
        ("the gunman kill police", "police killed the gunman", 0.5),  # LCS "the gunman"
        ("Dollar GAINS, on Greenspan's speech!", "dollar gains on greenspan s speech", 1.0),  # case and punctuation
        ("totally different words", "nothing in common", 0.0),
        ("", "a reference", 0.0),
        ("a b c d", "d c b a", 0.25),  # LCS 1 of 4 and 4: 2 x 1 / 8
    ],
)
def test_rouge_l_on_known_strings(candidate, reference, expected):
    assert rlhf_tasks.rouge_l(candidate, reference) == pytest.approx(expected)


def test_rouge_l_matches_a_brute_force_lcs():
    import itertools

    rng = np.random.default_rng(0)
    for _ in range(50):
        a = " ".join(rng.choice(list("abcd"), rng.integers(1, 7)))
        b = " ".join(rng.choice(list("abcd"), rng.integers(1, 7)))
        wa, wb = a.split(), b.split()
        lcs = max(
            k
            for k in range(len(wa) + 1)
            for sub in itertools.combinations(wa, k)
            if any(list(sub) == list(t) for t in itertools.combinations(wb, k))
        )
        assert rlhf_tasks.rouge_l(a, b) == pytest.approx(2 * lcs / (len(wa) + len(wb)))


def test_win_rate_counts_ties_as_half_and_undoes_the_random_order():
    assert rlhf_tasks.win_rate([1.0, 0.0, 0.5, 0.5]) == 0.5
    assert rlhf_tasks.win_rate([1.0, 1.0, 0.5]) == pytest.approx(2.5 / 3)
    assert np.isnan(rlhf_tasks.win_rate([]))
    assert [
        rlhf_tasks.outcome(c, a) for c, a in [("A", True), ("A", False), ("B", True), ("B", False), ("tie", True)]
    ] == [
        1,
        0,
        0,
        1,
        0.5,
    ]
    rng = np.random.default_rng(3)
    policy_is_a = rng.random(200) < 0.5
    # a judge that always prefers the policy's summary, whichever slot it is in: the win rate is 1, not ~0.5
    assert rlhf_tasks.win_rate(rlhf_tasks.outcome("A" if a else "B", a) for a in policy_is_a) == 1.0
    # a judge with a position bias (always "A") gives the policy exactly the share of pairs where it was A
    assert rlhf_tasks.win_rate(rlhf_tasks.outcome("A", a) for a in policy_is_a) == pytest.approx(policy_is_a.mean())


# ---- the judge client ----
@pytest.mark.parametrize(
    "reply,expected",
    [
        ("Comparison: A is more precise.\nPreferred: A", "A"),
        ('Comparison: B covers the point.\nPreferred: "B"', "B"),
        ("Comparison: ... Preferred: A is shorter, but\nPreferred: B", "B"),  # the last one counts
        ("comparison: equal.\npreferred: tie", "tie"),
        ("**Preferred:** <A>", "A"),
    ],
)
def test_parse_judgement(reply, expected):
    assert rlhf_assets.parse_judgement(reply) == expected


class FakeJudge(http.server.BaseHTTPRequestHandler):
    """Answers like an OpenAI chat-completions endpoint: the content and status set by the test, the request kept."""

    reply, status, requests = None, 200, []

    def do_POST(self):
        body = self.rfile.read(int(self.headers["Content-Length"]))
        type(self).requests.append(
            {"path": self.path, "auth": self.headers.get("Authorization"), "body": json.loads(body)}
        )
        out = (
            self.reply
            if isinstance(self.reply, bytes)
            else json.dumps({"choices": [{"message": {"role": "assistant", "content": self.reply}}]}).encode()
        )
        self.send_response(self.status)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(out)))
        self.end_headers()
        self.wfile.write(out)

    def log_message(self, *a):
        pass


@pytest.fixture
def judge_server():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), FakeJudge)
    threading.Thread(target=server.serve_forever, args=(0.05,), daemon=True).start()  # shutdown() waits a poll
    FakeJudge.requests, FakeJudge.status = [], 200
    yield f"http://127.0.0.1:{server.server_address[1]}/v1"
    server.shutdown()


def test_judge_client_request_and_reply(judge_server):
    FakeJudge.reply = "Comparison: Summary B names the company.\nPreferred: B"
    assert (
        rlhf_assets.judge_pair(
            judge_server, "judge-1", "sk-test", "Some article.", "first summary", "second summary", 5
        )
        == "B"
    )
    (req,) = FakeJudge.requests
    assert req["path"] == "/v1/chat/completions" and req["auth"] == "Bearer sk-test"
    body = req["body"]
    assert body["model"] == "judge-1" and body["temperature"] == 0
    (msg,) = body["messages"]
    assert msg["role"] == "user"
    assert "Some article." in msg["content"] and "Summary A:\nfirst summary" in msg["content"]
    assert "Summary B:\nsecond summary" in msg["content"] and 'Preferred: <"A" or "B">' in msg["content"]
    # no key: no Authorization header (a local server); a full .../chat/completions address is used as it is
    assert rlhf_assets.judge_pair(judge_server + "/chat/completions", "j", None, "d", "a", "b", 5) == "B"
    assert FakeJudge.requests[-1]["auth"] is None and FakeJudge.requests[-1]["path"] == "/v1/chat/completions"


@pytest.mark.parametrize(
    "reply,status,message",
    [
        ("I cannot decide.", 200, "no 'Preferred: A' or 'Preferred: B' line"),
        (b"<html>not json</html>", 200, "has no choices[0].message.content"),
        (b'{"choices": []}', 200, "has no choices[0].message.content"),
        (b'{"error": {"message": "bad key"}}', 401, "answered HTTP 401"),
        (b'{"choices": [{"message": {"content": null}}]}', 200, "has no text content"),
    ],
)
def test_a_malformed_judge_reply_is_a_clear_error(judge_server, reply, status, message):
    FakeJudge.reply, FakeJudge.status = reply, status
    with pytest.raises(rlhf_assets.JudgeError, match=message.replace("[", r"\[").replace("]", r"\]")):
        rlhf_assets.judge_pair(judge_server, "j", None, "d", "a", "b", 5)


def test_a_reply_that_is_not_http_is_a_clear_error():
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)

        def answer():
            conn, _ = server.accept()
            conn.recv(65536)
            conn.sendall(b"garbage\r\n\r\n")
            conn.close()

        threading.Thread(target=answer, daemon=True).start()
        with pytest.raises(rlhf_assets.JudgeError, match="BadStatusLine"):
            rlhf_assets.judge_pair(f"http://127.0.0.1:{server.getsockname()[1]}/v1", "j", None, "d", "a", "b", 5)


def test_server_errors_are_retried_and_client_errors_are_not(judge_server, monkeypatch):
    monkeypatch.setattr(rlhf_assets.time, "sleep", lambda s: None)
    FakeJudge.reply, FakeJudge.status = "Preferred: A", 503
    with pytest.raises(rlhf_assets.JudgeError, match="answered HTTP 503"):
        rlhf_assets.judge_pair(judge_server, "j", None, "d", "a", "b", 5, retries=2)
    assert len(FakeJudge.requests) == 3  # the first try and two retries
    FakeJudge.status = 400
    with pytest.raises(rlhf_assets.JudgeError, match="answered HTTP 400"):
        rlhf_assets.judge_pair(judge_server, "j", None, "d", "a", "b", 5, retries=2)
    assert len(FakeJudge.requests) == 4  # no retry


def test_an_unreachable_judge_is_a_clear_error():
    with socket.socket() as s:  # a port with nobody listening
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(rlhf_assets.JudgeError, match="cannot reach"):
        rlhf_assets.judge_pair(f"http://127.0.0.1:{port}/v1", "j", None, "d", "a", "b", 5, retries=0)


def test_preference_pairs_without_topics_are_fast():
    # a dataset without a `topic` column (CarperAI's 117k posts): every document shares one topic
    n = 100_000
    rejected = rlhf_assets.preference_pairs(
        np.arange(n), [str(i % 50_000) for i in range(n)], [""] * n, np.random.default_rng(0)
    )
    assert len(rejected) == n and all(r % 50_000 != i % 50_000 for i, r in zip(range(0, n, 997), rejected[::997]))


def test_a_build_finished_twice_keeps_the_first(tmp_path):
    target = tmp_path / "models" / "m"
    for k in range(2):  # two runs that built the same recipe at once
        tmp = tmp_path / f"m.tmp{k}"
        tmp.mkdir()
        (tmp / "info.json").write_text(str(k))
        assert rlhf_assets.publish(str(tmp), str(target)) == str(target) and not tmp.exists()
    assert (target / "info.json").read_text() == "0"


# ---- prompts and summaries ----
@pytest.fixture(scope="module")
def gpt2_tokenizer(tmp_path_factory):
    import rlhf_fixtures
    from transformers import GPT2Tokenizer

    return m.prepare_tokenizer(
        GPT2Tokenizer.from_pretrained(rlhf_fixtures.gpt2_tokenizer_dir(str(tmp_path_factory.mktemp("tok"))))
    )


def test_prompts_keep_the_suffix_and_the_start_of_the_document(gpt2_tokenizer):
    tok = gpt2_tokenizer
    long_doc = "The first sentence matters most. " + "filler words " * 100
    ids, mask = m.encode_prompts(tok, [long_doc, "Short one."], 24, "cpu")
    assert ids.shape == (2, 24) and mask[0].all() and not mask[1].all()
    text0 = tok.decode(ids[0])
    assert text0.startswith("The first sentence matters most.") and text0.endswith("\nTL;DR:")
    assert tok.decode(ids[1][mask[1].bool()]) == "Short one.\nTL;DR:"
    assert (mask[1][: -mask[1].sum()] == 0).all()  # left padding


def test_appended_summaries_end_with_end_of_text_and_are_cut_to_the_width(gpt2_tokenizer):
    tok = gpt2_tokenizer
    ids, mask = m.encode_prompts(tok, ["A document.", "Another document here."], 12, "cpu")
    full, full_mask, targets, target_mask = m.append_summaries(
        tok, ids, mask, ["Short headline", "a b c d e f g h i j"], 6
    )
    assert full.shape == (2, 18) and torch.equal(full[:, 12:], targets)
    n = int(target_mask[0].sum())
    assert tok.decode(targets[0][:n]) == " Short headline<|endoftext|>" and target_mask[0, n:].sum() == 0
    assert target_mask[1].all() and tok.eos_token_id not in targets[1].tolist()  # cut: no end-of-text
    assert torch.equal(full_mask[:, 12:].float(), target_mask)


# ---- the token-level losses: the IMDB script's, to the byte ----
@pytest.mark.parametrize(
    "name",
    [
        "PolicyWithValue",
        "token_logprobs",
        "response_mask",
        "masked_moments",
        "normalize_advantages",
        "sppo_token_loss",
        "value_loss",
        "token_rewards",
        "token_gae",
        "ppo_update",
        "reference_logprobs",
    ],
)
def test_the_rl_mathematics_is_the_imdb_scripts(name):
    assert inspect.getsource(getattr(m, name)) == inspect.getsource(getattr(sppo_rlhf_imdb, name))


def test_reverse_loss_gradient_matches_closed_form(float64):
    g = torch.Generator().manual_seed(0)
    logits, tokens = torch.randn(3, 4, 7, generator=g), torch.randint(0, 7, (3, 4), generator=g)
    old = torch.log_softmax(logits, -1).gather(-1, tokens.unsqueeze(-1)).squeeze(-1) + 0.3 * torch.randn(
        3, 4, generator=g
    )
    adv, mask = torch.randn(3, 4, generator=g), torch.ones(3, 4)
    mask[0, -2:] = 0
    Z, eps, n = -0.7, 0.2, mask.sum()

    def grad(beta):
        z = logits.clone().requires_grad_(True)
        loss, _ = m.sppo_token_loss(
            m.token_logprobs(z, tokens)[0], old, adv, mask, n, alpha=1.0, beta=beta, z=Z, clip_coef=eps
        )
        loss.backward()
        return z.grad

    g_rev = grad(1.0) - grad(0.0)
    pi = torch.softmax(logits, -1)
    pi_i, pi_old = pi.gather(-1, tokens.unsqueeze(-1)), old.exp().unsqueeze(-1)
    ratio = pi_i.squeeze(-1) / old.exp()
    passes = (
        (((ratio >= 1 - eps) & (ratio <= 1 + eps)) | (-adv * ratio >= -adv * ratio.clamp(1 - eps, 1 + eps))).double()
        * mask
    ).unsqueeze(-1)
    A = adv.unsqueeze(-1)
    onehot = torch.nn.functional.one_hot(tokens, 7).bool()
    closed = torch.where(onehot, -A * Z * pi_i * (pi_i - 1) / pi_old, -A * Z * pi * pi_i / pi_old)
    assert torch.allclose(g_rev, passes * closed / n, atol=1e-12)
    assert (passes == 0).any() and (passes == 1).any()


def test_undiscounted_gae_ends_at_the_summarys_end_of_text(float64):
    # gamma 1, lambda 0.95 (the TL;DR setting); the second summary ended after 2 tokens
    mask = torch.tensor([[1.0, 1, 1], [1, 1, 0]])
    rewards = torch.tensor([[0.0, 0.0, 2.0], [0.0, -1.0, 0.0]])
    values = torch.tensor([[0.5, 1.0, 1.5], [0.2, 0.3, 0.0]])
    adv, ret = m.token_gae(rewards, values, mask, 1.0, 0.95)
    a2 = 2.0 - 1.5
    a1 = (0 + 1.5 - 1.0) + 0.95 * a2
    a0 = (0 + 1.0 - 0.5) + 0.95 * a1
    b1 = -1.0 - 0.3
    b0 = (0 + 0.3 - 0.2) + 0.95 * b1
    assert torch.allclose(adv, torch.tensor([[a0, a1, a2], [b0, b1, 0.0]]), atol=1e-12)
    assert torch.allclose(ret, (adv + values) * mask, atol=1e-12)


def test_the_bbc_articles_load_deduplicated_and_split_disjointly():
    documents, summaries, topics = m.load_documents("bbc-news")
    assert len(documents) == 2089 and len(set(documents)) == len(documents)  # 136 duplicated articles dropped
    assert set(topics) == {"business", "entertainment", "politics", "sports", "tech"}
    assert "Ad sales boost Time Warner profit" in summaries and all(s and "\n" not in s for s in summaries)
    splits = m.split_documents(len(documents), m.Args())
    parts = [set(splits[k].tolist()) for k in ("val", "test", "train")]
    assert [len(p) for p in parts] == [200, 200, len(documents) - 400]
    assert not (parts[0] & parts[1]) and not (parts[0] & parts[2]) and not (parts[1] & parts[2])
    assert np.array_equal(m.split_documents(len(documents), m.Args())["val"], splits["val"])
