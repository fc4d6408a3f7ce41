"""The mathematics of sa2c_atari.py: the symmetric A2C loss against the paper's closed forms (Appendix A, B),
the plain-A2C path, advantage normalisation, the TensorFlow-style RMSprop, and n-step returns."""

import numpy as np
import pytest
import torch

from sa2c_atari import RMSpropTF, bootstrap_truncated, gae, sa2c_loss


@pytest.fixture(autouse=True)
def float64():
    """Closed forms are compared to 1e-10, not to float32 rounding (restored for the other test modules)."""
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


def batch(n, k, seed):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(n, k, generator=g) * 1.5
    actions = torch.randint(0, k, (n,), generator=g)
    advantages = torch.randn(n, generator=g)
    return logits, actions, advantages


def loss_grad(logits, actions, advantages, **kw):
    """d(loss)/d(logits) for the per-sample gradients (row n depends only on sample n)."""
    logits = logits.clone().requires_grad_(True)
    values = torch.zeros(len(actions), requires_grad=True)
    opts = dict(alpha=1.0, beta=0.0, z=-1.0, ent_coef=0.0, vf_coef=0.0, norm_adv=False)
    opts.update(kw)
    loss, stats = sa2c_loss(logits, actions, advantages, values, torch.zeros_like(values), **opts)
    loss.backward()
    return logits.grad, stats


def closed_forms(logits, actions, advantages, z):
    """Appendix A: dL/dz_y for A2C and RA2C, per sample (i = the sampled action), for a mean over n samples."""
    n, k = logits.shape
    pi = torch.softmax(logits, -1)
    pi_i = pi.gather(1, actions[:, None])
    A = advantages[:, None]
    onehot = torch.nn.functional.one_hot(actions, k).bool()
    a2c = torch.where(onehot, A * (pi_i - 1), A * pi)
    ra2c = torch.where(onehot, -A * z * pi_i * (pi_i - 1), -A * z * pi * pi_i)
    return a2c / n, ra2c / n


@pytest.mark.parametrize("k", [2, 4, 6, 18])
@pytest.mark.parametrize("z", [-1.0, -0.1, -3.0])
def test_gradients_match_appendix_a_closed_forms(k, z):
    logits, actions, advantages = batch(64, k, seed=k)
    assert (advantages > 0).any() and (advantages < 0).any()
    a2c, ra2c = closed_forms(logits, actions, advantages, z)
    g_a2c, _ = loss_grad(logits, actions, advantages, alpha=1.0, beta=0.0)
    g_ra2c, _ = loss_grad(logits, actions, advantages, alpha=0.0, beta=1.0, z=z)
    torch.testing.assert_close(g_a2c, a2c, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(g_ra2c, ra2c, rtol=1e-10, atol=1e-12)
    # alpha and beta weight the two terms linearly
    g_both, _ = loss_grad(logits, actions, advantages, alpha=0.5, beta=5.0, z=z)
    torch.testing.assert_close(g_both, 0.5 * a2c + 5.0 * ra2c, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("k", [3, 9])
@pytest.mark.parametrize("z", [-1.0, -0.5])
def test_reverse_gradient_is_a2c_direction_weighted_by_pi_a_appendix_b(k, z):
    logits, actions, advantages = batch(200, k, seed=10 + k)
    g_a2c, _ = loss_grad(logits, actions, advantages, alpha=1.0, beta=0.0)
    g_rev, _ = loss_grad(logits, actions, advantages, alpha=0.0, beta=1.0, z=z)
    assert (g_a2c != 0).all()
    assert torch.equal(torch.sign(g_a2c), torch.sign(g_rev))  # every logit, both signs of A
    pi_i = torch.softmax(logits, -1).gather(1, actions[:, None])
    torch.testing.assert_close(g_rev, -z * pi_i * g_a2c, rtol=1e-10, atol=1e-12)
    # and it is not a rescaled A2C gradient: the per-sample weight pi(a) varies
    assert pi_i.std() > 0.1
    # the A < 0 rows push pi(a) down, the A > 0 rows up: no sign-flipping case split
    i = torch.arange(len(actions))
    pos, neg = advantages > 0, advantages < 0
    assert (g_rev[i[pos], actions[pos]] < 0).all() and (g_rev[i[neg], actions[neg]] > 0).all()


def reference_a2c_loss(logits, actions, advantages, values, returns, ent_coef, vf_coef):
    """Independently written A2C loss (SB3 form): -A log pi, MSE value loss, entropy bonus; raw advantages."""
    logp_all = torch.log_softmax(logits, -1)
    logp = logp_all[torch.arange(len(actions)), actions]
    policy = -(advantages * logp).mean()
    value = torch.nn.functional.mse_loss(values, returns)
    entropy = -(logp_all.exp() * logp_all).sum(-1).mean()
    return policy + vf_coef * value - ent_coef * entropy


def test_alpha_one_beta_zero_is_plain_a2c():
    logits, actions, advantages = batch(80, 5, seed=7)
    values, returns = torch.randn(80), torch.randn(80)
    out = {}
    for name in ("ours", "ref"):
        lg, v = logits.clone().requires_grad_(True), values.clone().requires_grad_(True)
        if name == "ours":
            loss, _ = sa2c_loss(
                lg, actions, advantages, v, returns, alpha=1.0, beta=0.0, z=-1.0, ent_coef=0.01, vf_coef=0.25
            )
        else:
            loss = reference_a2c_loss(lg, actions, advantages, v, returns, 0.01, 0.25)
        loss.backward()
        out[name] = (loss.detach(), lg.grad, v.grad)
    for a, b in zip(out["ours"], out["ref"]):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_beta_zero_keeps_the_reverse_term_out_of_the_graph_but_logs_it():
    logits, actions, advantages = batch(32, 4, seed=1)
    _, stats0 = loss_grad(logits, actions, advantages, alpha=1.0, beta=0.0)
    _, stats1 = loss_grad(logits, actions, advantages, alpha=1.0, beta=1.0)
    pi_a = torch.softmax(logits, -1).gather(1, actions[:, None]).squeeze(1)
    expected = (advantages * (1 - pi_a)).mean()  # -A * Z * (1 - pi(a)), Z = -1
    torch.testing.assert_close(stats0["reverse_loss"], expected)
    assert stats0["reverse_loss"] == stats1["reverse_loss"] != 0
    torch.testing.assert_close(stats1["actor_loss"], stats1["policy_loss"] + stats1["reverse_loss"])


def test_advantages_raw_by_default_standardised_with_norm_adv():
    advantages = torch.tensor([0.0, 1.0, 2.0, 3.0, 10.0])  # mean 3.2: 1, 2, 3 turn negative; 0 is ignored
    logits, actions = torch.zeros(5, 2), torch.zeros(5, dtype=torch.long)
    _, raw = loss_grad(logits, actions, advantages)
    assert raw["sign_changes"] == 0 and raw["nonzero_advantages"] == 4
    torch.testing.assert_close(raw["policy_loss"], -(advantages * np.log(0.5)).mean())
    _, normed = loss_grad(logits, actions, advantages, norm_adv=True)
    assert normed["sign_changes"] == 3 and normed["nonzero_advantages"] == 4
    standardised = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    torch.testing.assert_close(normed["policy_loss"], -(standardised * np.log(0.5)).mean())


def test_rmsprop_tf_one_and_two_steps_by_hand_and_not_torchs():
    lr, rho, eps = 0.01, 0.99, 1e-5
    p0 = torch.tensor([1.0, -2.0, 0.5, 3.0])
    g1 = torch.tensor([0.1, -3.0, 0.0, 1e-3])
    g2 = torch.tensor([-0.2, 1.0, 0.4, 2.0])

    def run(make, grads):
        p = torch.nn.Parameter(p0.clone())
        opt = make([p])
        out = []
        for g in grads:
            p.grad = g.clone()
            opt.step()
            out.append(p.detach().clone())
        return out, opt

    (ours1, ours2), opt = run(lambda ps: RMSpropTF(ps, lr=lr, rho=rho, eps=eps), [g1, g2])
    # by hand: v starts at 1, eps inside the square root
    v1 = rho * 1.0 + (1 - rho) * g1**2
    hand1 = p0 - lr * g1 / torch.sqrt(v1 + eps)
    v2 = rho * v1 + (1 - rho) * g2**2
    hand2 = hand1 - lr * g2 / torch.sqrt(v2 + eps)
    torch.testing.assert_close(ours1, hand1, rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(ours2, hand2, rtol=1e-12, atol=1e-15)
    assert torch.equal(ours1[2], p0[2])  # a zero gradient does not move it

    # torch's RMSprop (v starts at 0, eps outside): its first step is ~ lr / sqrt(1 - rho) = 10 lr per weight
    (torch1, _), _ = run(lambda ps: torch.optim.RMSprop(ps, lr=lr, alpha=rho, eps=eps), [g1, g2])
    torch.testing.assert_close(torch1, p0 - lr * g1 / (torch.sqrt((1 - rho) * g1**2) + eps))
    step_ours, step_torch = (p0 - ours1).abs(), (p0 - torch1).abs()
    assert not torch.allclose(ours1, torch1)
    np.testing.assert_allclose(step_torch[[0, 1]].numpy(), 10 * lr, rtol=1e-3)
    assert (step_ours[[0, 3]] < step_torch[[0, 3]] / 9).all()

    # its state survives a checkpoint: a reloaded optimiser continues identically
    p = torch.nn.Parameter(ours1.clone())
    reloaded = RMSpropTF([p], lr=lr, rho=rho, eps=eps)
    state = opt.state_dict()
    state["state"][0]["square_avg"] = v1.clone()  # the state after step 1
    reloaded.load_state_dict(state)
    p.grad = g2.clone()
    reloaded.step()
    torch.testing.assert_close(p.detach(), hand2, rtol=1e-12, atol=1e-15)


def test_n_step_returns_with_a_termination_and_a_truncation():
    """lambda = 1: R_t = r_t + gamma R_{t+1} inside an episode; the rollout's end bootstraps from V(next_obs);
    a termination cuts the sum; a truncation cuts it too but its reward carries gamma V(final_obs)."""
    gamma, T = 0.9, 5
    raw = torch.tensor([[1.0, 0.0], [0.0, 2.0], [1.0, 0.0], [0.0, 1.0], [2.0, 1.0]])  # (T, envs)
    values = torch.tensor([[0.3, 0.1], [0.2, 0.4], [0.5, 0.6], [0.1, 0.2], [0.4, 0.3]])
    # env 0 terminates on step 2 (obs[3] starts a new episode); env 1 is truncated on step 1 (obs[2] is new)
    terminated = {(2, 0)}
    truncated = {(1, 1)}
    v_final = 7.0  # V(final_obs) of env 1's cut episode
    rewards = raw.clone()
    for t in range(T):
        term = np.array([(t, e) in terminated for e in range(2)])
        trunc = np.array([(t, e) in truncated for e in range(2)])
        final_obs = np.array([np.zeros(1) if trunc[e] or term[e] else None for e in range(2)], dtype=object)
        rewards[t] = torch.as_tensor(
            bootstrap_truncated(raw[t].numpy(), term, trunc, final_obs, lambda x: np.full(len(x), v_final), gamma)
        )
    dones = torch.zeros(T, 2)
    dones[3, 0] = dones[2, 1] = 1.0
    next_value, next_done = torch.tensor([0.8, 0.9]), torch.tensor([0.0, 0.0])
    adv, ret = gae(rewards, values, dones, next_value, next_done, gamma, 1.0)

    g = gamma
    env0 = [
        1 + g * (0 + g * 1),
        0 + g * 1,
        1,  # episode 1: steps 0-2, ends by termination
        0 + g * (2 + g * 0.8),
        2 + g * 0.8,
    ]  # episode 2: bootstrapped at the rollout's end
    env1 = [
        0 + g * (2 + g * v_final),
        2 + g * v_final,  # episode 1: cut by the time limit
        0 + g * (1 + g * (1 + g * 0.9)),
        1 + g * (1 + g * 0.9),
        1 + g * 0.9,
    ]
    expected = torch.tensor([env0, env1]).T
    torch.testing.assert_close(ret, expected, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(adv, expected - values, rtol=1e-12, atol=1e-12)


def test_the_a2c_scripts_share_the_optimizer():
    import inspect

    import sa2c_atari
    import sa2c_continuous_discrete

    assert inspect.getsource(sa2c_atari.RMSpropTF) == inspect.getsource(sa2c_continuous_discrete.RMSpropTF)
