"""The mathematics of sppo_continuous_discrete.py and sa2c_continuous_discrete.py: the action bins, the
factorised categorical's joint log-prob and entropy, the symmetric losses on the joint probability, and the
VecNormalize-style normaliser."""

import copy
import itertools
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import sa2c_continuous_discrete as sa2c
import sppo_continuous_discrete as sppo
from symrl_utils import continuous


@pytest.fixture(autouse=True)
def float64():
    previous = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(previous)


@pytest.mark.parametrize("module", [sppo, sa2c])
def test_bin_values_endpoints_count_dtype_and_per_dimension_bounds(module):
    low = np.array([-1.0, 0.0, -0.4], dtype=np.float32)
    high = np.array([1.0, 2.0, 0.4], dtype=np.float32)  # an asymmetric box: each dimension its own bounds
    table = module.bin_values(low, high, 11)
    assert table.shape == (3, 11) and table.dtype == np.float32
    np.testing.assert_array_equal(table[:, 0], low)
    np.testing.assert_array_equal(table[:, -1], high)
    np.testing.assert_allclose(table[0], np.linspace(-1, 1, 11), atol=1e-7)  # -1, -0.8, ..., 1: 0 is a bin
    np.testing.assert_allclose(table[1], np.arange(11) * 0.2, atol=1e-6)
    np.testing.assert_allclose(np.diff(table[2]), 0.08, atol=1e-6)
    np.testing.assert_array_equal(module.bin_values(low, high, 2), np.stack([low, high], axis=1))  # K = 2: the bounds

    # the agent's bin indices map to these values, dimension by dimension
    space = SimpleNamespace(low=low, high=high)
    policy = module.Policy(None, None, space, 11, "cpu")
    action = torch.tensor([[0, 10, 5], [3, 0, 10]])
    np.testing.assert_allclose(policy.to_env(action), [[-1.0, 2.0, 0.0], [-0.4, 0.0, 0.4]], atol=1e-6)
    gaussian = module.Policy(None, None, space, None, "cpu")
    np.testing.assert_array_equal(gaussian.to_env(torch.tensor([[-5.0, 1.0, 0.1]])), [[-1.0, 1.0, 0.1]])


@pytest.mark.parametrize("module", [sppo, sa2c])
def test_joint_log_prob_and_entropy_of_the_factorised_categorical(module):
    torch.manual_seed(0)
    d, k, n = 3, 4, 5
    agent = module.Agent(obs_dim=6, action_dim=d, bins=k)
    x = torch.randn(1, n, 6)  # (seeds, batch, obs): one seed
    action = torch.randint(0, k, (1, n, d))
    logprob, entropy, value = agent.evaluate(x, action)
    logprob, entropy, action = logprob[0], entropy[0], action[0]
    probs = torch.softmax(agent.actor(x).view(n, d, k), -1)
    # direct computation: the joint distribution over all k^d actions
    for row in range(n):
        joint = {
            a: np.prod([probs[row, i, a[i]].item() for i in range(d)]) for a in itertools.product(range(k), repeat=d)
        }
        assert abs(sum(joint.values()) - 1) < 1e-12
        assert logprob[row].item() == pytest.approx(np.log(joint[tuple(action[row].tolist())]), abs=1e-12)
        assert entropy[row].item() == pytest.approx(-sum(p * np.log(p) for p in joint.values()), abs=1e-10)
    assert value.shape == (1, n)
    greedy, _ = agent.act(x, deterministic=True)
    assert torch.equal(greedy[0], probs.argmax(-1))


def joint_inputs(n=300, d=2, k=5, seed=0, spread=0.4):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(n, d, k, generator=g)
    actions = torch.randint(0, k, (n, d), generator=g)
    old = torch.distributions.Categorical(logits=logits + spread * torch.randn(n, d, k, generator=g))
    return logits, actions, old.log_prob(actions).sum(-1), torch.randn(n, generator=g)


def sppo_grad(logits, actions, old_logprobs, advantages, **kw):
    logits = logits.clone().requires_grad_(True)
    dist = torch.distributions.Categorical(logits=logits)
    zeros = torch.zeros(len(actions))
    opts = dict(alpha=1.0, beta=0.0, z=-1.0, clip_coef=0.2, ent_coef=0.0, vf_coef=0.0, norm_adv=False)
    opts.update(kw)
    loss, _ = sppo.sppo_loss(
        dist.log_prob(actions).sum(-1), dist.entropy().sum(-1), old_logprobs, advantages, zeros, zeros, zeros, **opts
    )
    loss.backward()
    return logits.grad


def test_sppo_z_minus_one_reverse_gradient_equals_clipped_surrogate_gradient_on_the_joint_probability():
    logits, actions, old_logprobs, advantages = joint_inputs()
    g_clip = sppo_grad(logits, actions, old_logprobs, advantages, alpha=1.0, beta=0.0)
    g_rev = sppo_grad(logits, actions, old_logprobs, advantages, alpha=0.0, beta=20.0)
    torch.testing.assert_close(g_rev, 20.0 * g_clip, rtol=1e-9, atol=1e-12)
    # the joint ratio is clipped: some samples pass no gradient through either term, the others do
    ratio = (torch.distributions.Categorical(logits=logits).log_prob(actions).sum(-1) - old_logprobs).exp()
    clipped = ((ratio > 1.2) & (advantages > 0)) | ((ratio < 0.8) & (advantages < 0))
    assert 10 < clipped.sum() < 290
    assert (g_rev[clipped] == 0).all() and (g_rev[~clipped].abs().sum((1, 2)) > 0).all()
    # and it is the joint probability, not a per-dimension one: closed form of -A Z grad(pi(a)) / pi_old
    logits_ = logits.clone().requires_grad_(True)
    joint = torch.distributions.Categorical(logits=logits_).log_prob(actions).sum(-1).exp()
    (-(advantages * -1.0 * joint / old_logprobs.exp()) * ~clipped).mean().backward()
    torch.testing.assert_close(g_rev / 20.0, -logits_.grad, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("z", [-1.0, -0.3])
def test_ra2c_closed_form_on_the_joint_probability(z):
    logits, actions, _, advantages = joint_inputs(n=64, d=3, k=4, seed=2)
    n, d, k = logits.shape

    def grad(alpha, beta):
        lg = logits.clone().requires_grad_(True)
        dist = torch.distributions.Categorical(logits=lg)
        zeros = torch.zeros(n)
        loss, _ = sa2c.sa2c_loss(
            dist.log_prob(actions).sum(-1),
            dist.entropy().sum(-1),
            advantages,
            zeros,
            zeros,
            alpha=alpha,
            beta=beta,
            z=z,
            ent_coef=0.0,
            vf_coef=0.0,
        )
        loss.backward()
        return lg.grad

    pi = torch.softmax(logits, -1)  # (n, d, k)
    onehot = torch.nn.functional.one_hot(actions, k).to(pi.dtype)
    joint = (pi * onehot).sum(-1).prod(-1)  # pi(a) = prod_d pi_d(a_d)
    A = advantages[:, None, None]
    # d pi(a) / d z_{d,y} = pi(a) (1[y = a_d] - pi_{d,y}); L_ra2c = mean(-A Z (1 - pi(a)))
    expected_rev = (A * z * joint[:, None, None] * (onehot - pi)) / n
    expected_a2c = (-A * (onehot - pi)) / n  # L_a2c = mean(-A sum_d log pi_d(a_d))
    torch.testing.assert_close(grad(0.0, 1.0), expected_rev, rtol=1e-10, atol=1e-13)
    torch.testing.assert_close(grad(1.0, 0.0), expected_a2c, rtol=1e-10, atol=1e-13)
    # the same direction for every logit as A2C's, weighted per sample by -Z pi(a)
    torch.testing.assert_close(grad(0.0, 1.0), -z * joint[:, None, None] * grad(1.0, 0.0), rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("module", [sppo, sa2c])
def test_normalizer_matches_vecnormalize_semantics(module):
    args = SimpleNamespace(gamma=0.9, norm_obs=True, norm_reward=True, clip_obs=10.0, clip_reward=10.0)
    norm = module.Normalizer(1, 2, 2, args)  # one seed, 2 envs, 2-dimensional observations
    rng = np.random.default_rng(0)
    obs_seen, returns_seen, ret = [], [], np.zeros((1, 2))
    for t in range(50):
        obs = rng.normal(3.0, 2.0, size=(1, 2, 2))
        out = norm.obs(obs, update=True)
        obs_seen.append(obs[0])
        allobs = np.concatenate(obs_seen)
        # the running statistics equal the batch statistics of everything seen (up to the 1e-4 prior count)
        np.testing.assert_allclose(norm.obs_rms.mean[0, 0], allobs.mean(0), rtol=1e-3)
        np.testing.assert_allclose(out, np.clip((obs - norm.obs_rms.mean) / np.sqrt(norm.obs_rms.var + 1e-8), -10, 10))
        reward, dones = rng.normal(size=(1, 2)), np.array([[t % 7 == 6, t % 11 == 10]])
        ret = ret * 0.9 + reward
        returns_seen.append(ret.copy())
        scaled = norm.reward(reward, dones)
        ret[dones] = 0.0
        np.testing.assert_allclose(norm.ret_rms.var[0, 0], np.concatenate(returns_seen).var(), rtol=1e-3)
        np.testing.assert_allclose(scaled, reward / np.sqrt(norm.ret_rms.var + 1e-8))  # scaled, not centred
    np.testing.assert_array_equal(norm.returns, ret)
    frozen = norm.state_dict()
    norm.obs(rng.normal(size=(1, 2, 2)))  # update=False: statistics frozen
    assert norm.obs_rms.count == frozen["obs_rms"]["count"]
    clone = module.Normalizer(1, 2, 2, args)
    clone.load_state_dict(frozen)
    x = rng.normal(size=(1, 1, 2))
    np.testing.assert_array_equal(clone.obs(x), norm.obs(x))


# The scripts' fast paths against the straightforward computations they replace: the same bits and random draws.
def reference_dist(agent, x):
    """torch.distributions' per-dimension distributions of the agent's actor: what act() and evaluate() write out."""
    out = agent.actor(x)
    if agent.bins:
        return torch.distributions.Categorical(logits=out.view(*out.shape[:-1], agent.action_dim, agent.bins))
    return torch.distributions.Normal(out, agent.log_std.exp().expand_as(out))


def agents(module, bins, dtype):
    """Agents with (obs_dim, d, n) shapes, and observations that go from near-uniform to sharp distributions."""
    torch.manual_seed(0)
    for obs_dim, d, n in [(11, 3, 1), (17, 6, 4), (5, 1, 64)]:
        agent = module.Agent(obs_dim, d, bins).to(dtype)
        if bins is None:
            agent.log_std.data.uniform_(-1.0, 1.0)
        for seed in range(30):
            with torch.no_grad():
                agent.actor[4].weight.mul_(1.1)
            yield agent, 3 * torch.randn(1, n, obs_dim, dtype=dtype), seed  # (seeds, batch, obs): one seed


@pytest.mark.parametrize("module", [sppo, sa2c])
@pytest.mark.parametrize("bins", [11, None], ids=["discrete", "gaussian"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_act_draws_what_torch_distributions_draw(module, bins, dtype):
    # torch.default_generator is the CPU generator that torch.manual_seed seeds; seeding it alone skips the lazy
    # seeding of every accelerator torch.manual_seed also queues, with a stack trace each time (half this test's time)
    for agent, x, seed in agents(module, bins, dtype):
        with torch.no_grad():
            torch.default_generator.manual_seed(seed)
            dist = reference_dist(agent, x)
            expected = dist.sample()
            expected_logprob, expected_rng = dist.log_prob(expected).sum(-1), torch.get_rng_state()
            torch.default_generator.manual_seed(seed)
            action, logprob = agent.act(x)
            greedy, _ = agent.act(x, deterministic=True)
        assert torch.equal(action, expected) and torch.equal(logprob, expected_logprob)
        assert torch.equal(torch.get_rng_state(), expected_rng)  # the same amount of randomness used
        assert torch.equal(greedy, dist.probs.argmax(-1) if bins else dist.mean)


@pytest.mark.parametrize("module", [sppo, sa2c])
@pytest.mark.parametrize("bins", [11, None], ids=["discrete", "gaussian"])
def test_evaluate_gives_torch_distributions_values_and_gradients(module, bins):
    for agent, x, seed in agents(module, bins, torch.float32):
        if seed % 10:
            continue
        with torch.no_grad():
            action = reference_dist(agent, x).sample()
        weights = torch.Generator().manual_seed(seed)
        w1, w2, w3 = (torch.randn(x.shape[1], generator=weights) for _ in range(3))
        results = []
        for reference in (True, False):
            agent.zero_grad()
            if reference:
                dist = reference_dist(agent, x)
                logprob, entropy, value = dist.log_prob(action).sum(-1), dist.entropy().sum(-1), agent.get_value(x)
            else:
                logprob, entropy, value = agent.evaluate(x, action)
            ((w1 * logprob).sum() + (w2 * entropy).sum() + (w3 * value).sum()).backward()
            results.append([logprob, entropy, value] + [p.grad.clone() for p in agent.parameters()])
        for expected, got in zip(*results):
            assert torch.equal(got, expected)


@pytest.mark.parametrize("module", [sppo, sa2c])
def test_gae_equals_the_torch_recursion(module):
    g = torch.Generator().manual_seed(0)
    T, n, gamma, lam = 37, 3, 0.99, 0.95
    rewards, values = (
        torch.randn(T, n, generator=g, dtype=torch.float32),
        torch.randn(T, n, generator=g, dtype=torch.float32),
    )
    dones = (torch.rand(T, n, generator=g) < 0.1).float()
    next_value, next_done = torch.randn(n, generator=g, dtype=torch.float32), torch.tensor([0.0, 1.0, 0.0])
    expected = torch.zeros_like(rewards)  # the recursion in torch, as CleanRL writes it
    last = 0
    for t in reversed(range(T)):
        nonterminal, nextvalues = (1.0 - next_done, next_value) if t == T - 1 else (1.0 - dones[t + 1], values[t + 1])
        delta = rewards[t] + gamma * nextvalues * nonterminal - values[t]
        expected[t] = last = delta + gamma * lam * nonterminal * last
    advantages, returns = module.gae(rewards, values, dones, next_value, next_done, gamma, lam)
    assert advantages.dtype == torch.float32
    assert torch.equal(advantages, expected) and torch.equal(returns, expected + values)


def test_running_statistics_use_numpys_mean_and_var():  # the scripts' Normalizer's, in symrl_utils/continuous.py
    rng = np.random.default_rng(0)
    for shape in [(1,), (4,), (1, 11), (4, 17), (8, 376)]:
        rms, x = continuous.RunningMeanStd(shape[1:]), rng.normal(3.0, 2.0, size=shape) * 10.0 ** rng.integers(-3, 4)
        rms.mean, rms.var, rms.count = rng.normal(size=shape[1:]), rng.random(shape[1:]), 7.0
        batch_mean, batch_var, n = x.mean(axis=0), x.var(axis=0), x.shape[0]
        delta, total = batch_mean - rms.mean, rms.count + n
        m2 = rms.var * rms.count + batch_var * n + delta**2 * rms.count * n / total
        expected = (rms.mean + delta * n / total, m2 / total, total)
        rms.update(x)
        for got, want in zip((rms.mean, rms.var, rms.count), expected):
            np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("module", [sppo, sa2c])
def test_cloned_state_is_a_deep_copy(module):
    agent = module.Agent(4, 2, 11)
    optimizer = torch.optim.Adam(agent.parameters(), foreach=True)
    agent.critic(torch.randn(1, 3, 4)).sum().backward()
    optimizer.step()
    state = {"model": agent.state_dict(), "optimizer": optimizer.state_dict(), "ev": np.zeros(3), "n": [1, {"a": 2.0}]}
    copied = module.cloned(state)
    before = copy.deepcopy(state)
    optimizer.step()  # in place: parameters and moments
    state["ev"] += 1.0
    state["n"][1]["a"] = 5.0
    for k, v in before["model"].items():
        assert torch.equal(copied["model"][k], v)
    assert torch.equal(copied["optimizer"]["state"][0]["exp_avg"], before["optimizer"]["state"][0]["exp_avg"])
    assert copied["optimizer"]["param_groups"] == before["optimizer"]["param_groups"]
    assert (copied["ev"] == 0).all() and copied["n"] == [1, {"a": 2.0}]
