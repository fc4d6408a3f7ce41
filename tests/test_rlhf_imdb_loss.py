"""The token-level mathematics of sppo_rlhf_imdb.py: reverse loss vs the paper's closed form, the Z = -1
identity with the clipped surrogate, padding contributing nothing, masked advantage normalisation (also
split over processes), KL-shaped rewards and GAE over tokens by hand, the response mask, the data splits."""

import numpy as np
import pytest
import torch

import sppo_rlhf_imdb as m


@pytest.fixture(autouse=True)
def float64():
    """Exact comparisons in double precision, for these tests only (not leaking into other test files)."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def batch(seed=0, B=3, G=4, V=7, pad_last=True):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(B, G, V, generator=g)
    tokens = torch.randint(0, V, (B, G), generator=g)
    logp_now = torch.log_softmax(logits, -1).gather(-1, tokens.unsqueeze(-1)).squeeze(-1)
    # old log-probs around the current ones: some ratios inside [0.8, 1.2], some outside (clipped)
    old = logp_now + 0.3 * torch.randn(B, G, generator=g)
    adv = torch.randn(B, G, generator=g)
    mask = torch.ones(B, G)
    if pad_last:
        mask[0, -2:] = 0  # a response that ended early: two padding tokens
        mask[2, -1:] = 0
    return logits, tokens, old, adv, mask


def grads(logits, tokens, old, adv, mask, **kw):
    z = logits.clone().requires_grad_(True)
    logp, _ = m.token_logprobs(z, tokens)
    loss, stats = m.sppo_token_loss(logp, old, adv, mask, mask.sum(), **kw)
    loss.backward()
    return z.grad, loss.detach(), stats


def test_reverse_loss_gradient_matches_closed_form():
    logits, tokens, old, adv, mask = batch()
    Z, eps, n = -0.7, 0.2, mask.sum()
    g_both, _, _ = grads(logits, tokens, old, adv, mask, alpha=1.0, beta=1.0, z=Z, clip_coef=eps)
    g_clip, _, _ = grads(logits, tokens, old, adv, mask, alpha=1.0, beta=0.0, z=Z, clip_coef=eps)
    g_rev = g_both - g_clip

    pi = torch.softmax(logits, -1)
    pi_i = pi.gather(-1, tokens.unsqueeze(-1))
    pi_old = old.exp().unsqueeze(-1)
    ratio = pi_i.squeeze(-1) / old.exp()
    inside = (ratio >= 1 - eps) & (ratio <= 1 + eps)
    unclipped_smaller = -adv * ratio >= -adv * ratio.clamp(1 - eps, 1 + eps)
    passes = ((inside | unclipped_smaller).double() * mask).unsqueeze(-1)
    onehot = torch.nn.functional.one_hot(tokens, logits.shape[-1]).double()
    A = adv.unsqueeze(-1)
    # Appendix A, RPPO: -A Z pi_i (pi_i - 1)/pi_old for y = i, -A Z pi_y pi_i / pi_old for y != i
    closed = torch.where(onehot.bool(), -A * Z * pi_i * (pi_i - 1) / pi_old, -A * Z * pi * pi_i / pi_old)
    expected = passes * closed / n
    assert torch.allclose(g_rev, expected, atol=1e-12)
    assert (passes == 0).any() and (passes == 1).any()  # both kinds of token are in the test


def test_reverse_gradient_equals_clipped_surrogate_gradient_when_z_is_minus_one():
    logits, tokens, old, adv, mask = batch(seed=1)
    g_rev = (
        grads(logits, tokens, old, adv, mask, alpha=1.0, beta=1.0, z=-1.0, clip_coef=0.2)[0]
        - grads(logits, tokens, old, adv, mask, alpha=1.0, beta=0.0, z=-1.0, clip_coef=0.2)[0]
    )
    g_clip = grads(logits, tokens, old, adv, mask, alpha=1.0, beta=0.0, z=-1.0, clip_coef=0.2)[0]
    assert torch.allclose(g_rev, g_clip, atol=1e-12)  # token by token, clipped tokens 0 in both
    # so SPPO(alpha, beta) with Z = -1 steps like PPO with its actor term scaled by alpha + beta
    g_sppo = grads(logits, tokens, old, adv, mask, alpha=0.5, beta=0.4, z=-1.0, clip_coef=0.2)[0]
    assert torch.allclose(g_sppo, 0.9 * g_clip, atol=1e-12)


def test_alpha_and_beta_weight_the_terms_and_beta_zero_is_ppo():
    logits, tokens, old, adv, mask = batch(seed=2)
    logp, _ = m.token_logprobs(logits, tokens)
    _, s = m.sppo_token_loss(logp, old, adv, mask, mask.sum(), alpha=0.5, beta=0.4, z=-1.0, clip_coef=0.2)
    assert torch.isclose(s["actor_loss"], 0.5 * s["policy_loss"] + 0.4 * s["reverse_loss"])
    # an independently written, unmasked-by-construction PPO clipped loss on the valid tokens only
    v = mask.bool()
    r = (logp - old).exp()[v]
    ppo = torch.max(-adv[v] * r, -adv[v] * r.clamp(0.8, 1.2)).mean()
    loss, _ = m.sppo_token_loss(logp, old, adv, mask, mask.sum(), alpha=1.0, beta=0.0, z=-1.0, clip_coef=0.2)
    assert torch.isclose(loss, ppo, atol=1e-12)


def test_padding_contributes_nothing_to_any_term():
    logits, tokens, old, adv, mask = batch(seed=3)
    values, old_values, returns, entropy_w = torch.randn(3, 4), torch.randn(3, 4), torch.randn(3, 4), 0.01
    pad = mask == 0

    def everything(logits, old, adv, values, old_values, returns):
        z = logits.clone().requires_grad_(True)
        v = values.clone().requires_grad_(True)
        logp, ent = m.token_logprobs(z, tokens)
        n = mask.sum()
        actor, stats = m.sppo_token_loss(logp, old, adv, mask, n, alpha=0.5, beta=0.4, z=-1.0, clip_coef=0.2)
        vl = m.value_loss(v, old_values, returns, mask, n, 0.2)
        total = actor + 0.5 * vl - entropy_w * (ent * mask).sum() / n
        total.backward()
        return total.detach(), vl.detach(), stats, z.grad, v.grad

    base = everything(logits, old, adv, values, old_values, returns)

    # garbage (large, not NaN) in every padded position of every input
    def junk(x, scale):
        return torch.where(pad.unsqueeze(-1) if x.dim() == 3 else pad, x * 0 + scale, x)

    other = everything(
        junk(logits, 50.0),
        junk(old, -30.0),
        junk(adv, 1e3),
        junk(values, 1e3),
        junk(old_values, -1e3),
        junk(returns, 7e2),
    )
    for a, b in zip(base[:2], other[:2]):
        assert torch.allclose(a, b, atol=1e-10)
    for k in base[2]:
        assert torch.allclose(base[2][k], other[2][k], atol=1e-8), k
    assert torch.allclose(base[3], other[3], atol=1e-12) and base[3][pad].abs().max() == 0
    assert torch.allclose(base[4], other[4], atol=1e-12) and base[4][pad].abs().max() == 0
    # the per-minibatch normalisation ignores padding, and leaves it 0
    norm = m.normalize_advantages(junk(adv, 1e3), mask)
    valid = adv[mask.bool()]
    assert torch.allclose(norm[mask.bool()], (valid - valid.mean()) / (valid.std() + 1e-8), atol=1e-6)
    assert norm[pad].abs().max() == 0


def test_normalisation_over_processes_equals_normalisation_of_the_whole_minibatch():
    _, _, _, adv, mask = batch(seed=4, B=4)
    halves = [(adv[:2], mask[:2]), (adv[2:], mask[2:])]
    stats = [torch.stack([(a * k).sum(), (a * a * k).sum(), k.sum()]) for a, k in halves]
    total = stats[0] + stats[1]
    # an all_reduce stand-in: every process receives the sum of both processes' statistics
    parts = [m.normalize_advantages(a, k, all_reduce=lambda s: total) for a, k in halves]
    assert torch.allclose(torch.cat(parts), m.normalize_advantages(adv, mask), atol=1e-6)


def test_kl_shaped_rewards_and_gae_over_tokens_by_hand():
    gamma, lam, c = 0.9, 0.8, 0.5
    mask = torch.tensor([[1.0, 1, 1], [1, 1, 0]])
    ref = torch.tensor([[-1.0, -2, -3], [-1.5, -0.5, -4]])
    kl = torch.tensor([[0.1, -0.2, 0.3], [0.2, 0.4, 9.0]])  # the 9.0 sits on a padding token
    scores = torch.tensor([0.8, 0.3])
    rewards, kl_out = m.token_rewards(scores, ref + kl, ref, mask, c)
    assert torch.allclose(rewards, torch.tensor([[-0.05, 0.1, -0.15 + 0.8], [-0.1, -0.2 + 0.3, 0.0]]))
    assert torch.allclose(kl_out, kl * mask)
    values = torch.tensor([[0.2, 0.4, 0.6], [0.5, 0.05, 7.0]]) * mask  # the rollout zeroes padded values
    adv, ret = m.token_gae(rewards, values, mask, gamma, lam)
    # sequence 1: d2 = 0.65 - 0.6; d1 = 0.1 + 0.9*0.6 - 0.4; d0 = -0.05 + 0.9*0.4 - 0.2; A_t = d_t + 0.72 A_{t+1}
    a2 = 0.05
    a1 = 0.24 + 0.72 * a2
    a0 = 0.11 + 0.72 * a1
    # sequence 2 ends at its second token: no bootstrap from the padding's value 7.0
    b1 = 0.1 - 0.05
    b0 = -0.1 + 0.9 * 0.05 - 0.5 + 0.72 * b1
    assert torch.allclose(adv, torch.tensor([[a0, a1, a2], [b0, b1, 0.0]]), atol=1e-12)
    assert torch.allclose(ret, torch.tensor([[a0 + 0.2, a1 + 0.4, a2 + 0.6], [b0 + 0.5, b1 + 0.05, 0.0]]), atol=1e-12)


def test_response_mask_ends_after_the_first_end_of_text():
    r = torch.tensor([[5, 6, 2, 2, 7], [5, 6, 7, 8, 9], [2, 5, 5, 5, 5]])
    assert m.response_mask(r, 2).tolist() == [[1, 1, 1, 0, 0], [1, 1, 1, 1, 1], [1, 0, 0, 0, 0]]
    assert m.response_mask(r, None).tolist() == [[1] * 5] * 3


def test_splits_are_disjoint_and_fixed_by_the_split_seed():
    args = m.Args(rm_train_size=100, rm_eval_size=50, val_size=30, trajectories_per_update=10)
    s = m.split_reviews(1000, args)
    assert [len(s[k]) for k in ("rm_train", "rm_eval", "val", "train")] == [100, 50, 30, 820]
    assert len(np.unique(np.concatenate(list(s.values())))) == 1000
    assert all((m.split_reviews(1000, args)[k] == s[k]).all() for k in s)
    with pytest.raises(ValueError, match="splits need"):
        m.split_reviews(180, args)


def test_prompt_is_the_leading_half_of_the_words():
    assert m.make_prompt("a b c d e f", 0.5) == "a b c"
    assert m.make_prompt("one", 0.5) == "one"


def test_positive_label():
    class C:
        id2label = {0: "NEGATIVE", 1: "POSITIVE"}

    class D:
        id2label = {0: "pos", 1: "neg"}

    class E:
        id2label = {0: "LABEL_0", 1: "LABEL_1"}

    assert m.positive_label(C) == 1 and m.positive_label(D) == 0 and m.positive_label(E) == 1
