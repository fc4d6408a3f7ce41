"""The mathematics of sppo_atari.py: the symmetric loss against the paper's closed forms (Appendix A, B),
the Z = -1 identity, the plain-PPO path, advantage sign changes, GAE, truncation bootstrap and BSC noise."""

import numpy as np
import pytest
import torch

from sppo_atari import bootstrap_truncated, bsc, gae, sppo_loss


@pytest.fixture(autouse=True)
def float64():
    """Closed forms are compared to 1e-10, not to float32 rounding (restored for the other test modules)."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def batch(n, k, seed, old_spread=0.3):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(n, k, generator=g) * 1.5
    actions = torch.randint(0, k, (n,), generator=g)
    # pi_old differs from pi (so the 1/pi_old factor is visible) by a random perturbation of the logits
    old_logits = logits + old_spread * torch.randn(n, k, generator=g)
    old_logprobs = torch.log_softmax(old_logits, -1).gather(1, actions[:, None]).squeeze(1)
    advantages = torch.randn(n, generator=g)
    return logits, actions, old_logprobs, advantages


def loss_grad(logits, actions, old_logprobs, advantages, **kw):
    """d(loss)/d(logits) for the per-sample gradients (row n depends only on sample n)."""
    logits = logits.clone().requires_grad_(True)
    values = torch.zeros(len(actions), requires_grad=True)
    opts = dict(alpha=1.0, beta=0.0, z=-1.0, clip_coef=0.2, ent_coef=0.0, vf_coef=0.0, norm_adv=False)
    opts.update(kw)
    loss, stats = sppo_loss(
        logits, actions, old_logprobs, advantages, values, torch.zeros_like(values), torch.zeros_like(values), **opts
    )
    loss.backward()
    return logits.grad, stats


@pytest.mark.parametrize("k", [2, 4, 6, 18])
@pytest.mark.parametrize("z", [-1.0, -0.1, -3.0])
def test_reverse_gradient_matches_appendix_a_closed_form(k, z):
    n = 64
    logits, actions, old_logprobs, advantages = batch(n, k, seed=k)
    assert (advantages > 0).any() and (advantages < 0).any()
    # alpha = 0, beta = 1 isolates beta * L_rppo; a huge clip range keeps every sample masked in
    grad, _ = loss_grad(logits, actions, old_logprobs, advantages, alpha=0.0, beta=1.0, z=z, clip_coef=1e9)
    pi = torch.softmax(logits, -1)
    pi_i = pi.gather(1, actions[:, None])  # (n, 1)
    pi_old = old_logprobs.exp()[:, None]
    A = advantages[:, None]
    onehot = torch.nn.functional.one_hot(actions, k).bool()
    expected = torch.where(onehot, -A * z * pi_i * (pi_i - 1), -A * z * pi * pi_i) / pi_old / n
    torch.testing.assert_close(grad, expected, rtol=1e-10, atol=1e-12)
    # and the 1/pi_old factor matters: without it the result is off
    assert not torch.allclose(grad, expected * pi_old)


@pytest.mark.parametrize("k", [3, 9])
@pytest.mark.parametrize("z", [-1.0, -0.5])
def test_rl_and_reverse_gradients_point_the_same_way_appendix_b(k, z):
    logits, actions, old_logprobs, advantages = batch(200, k, seed=10 + k)
    g_ppo, _ = loss_grad(logits, actions, old_logprobs, advantages, alpha=1.0, beta=0.0, clip_coef=1e9)
    g_rev, _ = loss_grad(logits, actions, old_logprobs, advantages, alpha=0.0, beta=1.0, z=z, clip_coef=1e9)
    assert (g_ppo != 0).all()
    assert torch.equal(torch.sign(g_ppo), torch.sign(g_rev))
    # the A < 0 rows point the other way from the A > 0 rows: no sign-flipping case split
    pos, neg = advantages > 0, advantages < 0
    i = torch.arange(len(actions))
    assert (g_rev[i[pos], actions[pos]] < 0).all() and (g_rev[i[neg], actions[neg]] > 0).all()


@pytest.mark.parametrize("beta", [1.0, 10.0])
def test_z_minus_one_reverse_gradient_equals_clipped_surrogate_gradient(beta):
    # ratios spread well outside [0.9, 1.1], so some samples are clipped on each side and for each sign of A
    logits, actions, old_logprobs, advantages = batch(400, 6, seed=3, old_spread=0.5)
    clip = 0.1
    g_clip, stats = loss_grad(logits, actions, old_logprobs, advantages, alpha=1.0, beta=0.0, clip_coef=clip)
    g_rev, _ = loss_grad(logits, actions, old_logprobs, advantages, alpha=0.0, beta=beta, z=-1.0, clip_coef=clip)
    torch.testing.assert_close(g_rev, beta * g_clip, rtol=1e-9, atol=1e-12)

    ratio = (torch.log_softmax(logits, -1).gather(1, actions[:, None]).squeeze(1) - old_logprobs).exp()
    clipped = ((ratio > 1 + clip) & (advantages > 0)) | ((ratio < 1 - clip) & (advantages < 0))
    assert 20 < clipped.sum() < 380
    assert (g_rev[clipped] == 0).all() and (g_clip[clipped] == 0).all()
    assert (g_rev[~clipped].abs().sum(1) > 0).all()


def reference_ppo_loss(logits, actions, old_logprobs, advantages, values, returns, clip, ent_coef, vf_coef):
    """Independently written PPO loss (SB3 form): clipped surrogate, MSE value loss, entropy bonus."""
    logp_all = torch.log_softmax(logits, -1)
    logp = logp_all[torch.arange(len(actions)), actions]
    adv = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    ratio = torch.exp(logp - old_logprobs)
    policy = -torch.min(adv * ratio, adv * ratio.clamp(1 - clip, 1 + clip)).mean()
    value = torch.nn.functional.mse_loss(values, returns)
    entropy = -(logp_all.exp() * logp_all).sum(-1).mean()
    return policy + vf_coef * value - ent_coef * entropy


def test_alpha_one_beta_zero_is_plain_ppo():
    logits, actions, old_logprobs, advantages = batch(256, 5, seed=7, old_spread=0.4)
    values = torch.randn(256)
    returns = torch.randn(256)
    out = {}
    for name in ("ours", "ref"):
        lg, v = logits.clone().requires_grad_(True), values.clone().requires_grad_(True)
        if name == "ours":
            loss, _ = sppo_loss(
                lg,
                actions,
                old_logprobs,
                advantages,
                v,
                returns,
                torch.zeros(256),
                alpha=1.0,
                beta=0.0,
                z=-1.0,
                clip_coef=0.1,
                ent_coef=0.01,
                vf_coef=0.5,
                norm_adv=True,
            )
        else:
            loss = reference_ppo_loss(lg, actions, old_logprobs, advantages, v, returns, 0.1, 0.01, 0.5)
        loss.backward()
        out[name] = (loss.detach(), lg.grad, v.grad)
    for a, b in zip(out["ours"], out["ref"]):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_beta_zero_keeps_the_reverse_term_out_of_the_graph_but_logs_it():
    logits, actions, old_logprobs, advantages = batch(32, 4, seed=1)
    _, stats0 = loss_grad(logits, actions, old_logprobs, advantages, alpha=1.0, beta=0.0)
    _, stats1 = loss_grad(logits, actions, old_logprobs, advantages, alpha=1.0, beta=1.0)
    assert stats0["reverse_loss"] == stats1["reverse_loss"] != 0
    torch.testing.assert_close(stats1["actor_loss"], stats1["policy_loss"] + stats1["reverse_loss"])


def test_advantage_sign_changes_counts_flips_and_ignores_zeros():
    advantages = torch.tensor([0.0, 1.0, 2.0, 3.0, 10.0])  # mean 3.2: 1, 2, 3 turn negative; 0 is ignored
    logits = torch.zeros(5, 2)
    actions = torch.zeros(5, dtype=torch.long)
    _, stats = loss_grad(logits, actions, torch.log(torch.full((5,), 0.5)), advantages, norm_adv=True)
    assert stats["sign_changes"] == 3 and stats["nonzero_advantages"] == 4
    _, stats = loss_grad(logits, actions, torch.log(torch.full((5,), 0.5)), advantages, norm_adv=False)
    assert stats["sign_changes"] == 0


def test_gae_by_hand():
    gamma, lam = 0.9, 0.5
    rewards = torch.tensor([[1.0], [0.0], [2.0]])
    values = torch.tensor([[0.5], [0.2], [0.1]])
    dones = torch.tensor([[0.0], [0.0], [1.0]])  # the episode ended after step 1; obs[2] starts a new one
    adv, ret = gae(rewards, values, dones, torch.tensor([0.3]), torch.tensor([0.0]), gamma, lam)
    d2 = 2.0 + gamma * 0.3 - 0.1
    d1 = 0.0 - 0.2  # no bootstrap across the episode boundary
    d0 = 1.0 + gamma * 0.2 - 0.5
    expected = torch.tensor([[d0 + gamma * lam * d1], [d1], [d2]])
    torch.testing.assert_close(adv, expected)
    torch.testing.assert_close(ret, expected + values)


def test_truncation_is_bootstrapped_and_termination_is_not():
    reward = np.array([1.0, 1.0, 1.0, 1.0])
    terminations = np.array([False, True, False, True])
    truncations = np.array([False, False, True, True])  # env 3: both (a real end on the last frame)
    final_obs = np.array([None, np.full(2, 1.0), np.full(2, 2.0), np.full(2, 3.0)], dtype=object)
    out = bootstrap_truncated(reward, terminations, truncations, final_obs, lambda x: 10 * x[:, 0], 0.5)
    np.testing.assert_array_equal(out, [1.0, 1.0, 1.0 + 0.5 * 20.0, 1.0])
    np.testing.assert_array_equal(reward, [1.0, 1.0, 1.0, 1.0])  # input left alone


def test_bsc_flip_rate_mapping_and_seeding():
    p, n = 0.1, 200_000
    rewards = np.random.default_rng(0).choice([0.0, 1.0], size=(n // 8, 8))
    noisy, flips = bsc(rewards, p, np.random.default_rng(123))
    tol = 5 * np.sqrt(p * (1 - p) / n)  # 5 binomial standard errors
    assert abs(flips.mean() - p) < tol
    assert set(np.unique(noisy[flips] + rewards[flips])) == {1.0}  # 0 -> 1 and 1 -> 0
    np.testing.assert_array_equal(noisy[~flips], rewards[~flips])
    again, _ = bsc(rewards, p, np.random.default_rng(123))
    np.testing.assert_array_equal(noisy, again)
    other, _ = bsc(rewards, p, np.random.default_rng(124))
    assert not np.array_equal(noisy, other)
    same, none = bsc(rewards, 0.0, np.random.default_rng(5))
    assert not none.any() and np.array_equal(same, rewards)
    # the authors' formula on a negative clipped reward: -1 -> 2
    assert bsc(np.array([-1.0]), 1.0, np.random.default_rng(0))[0][0] == 2.0
