"""The SPPO replication's identity check (docs/replication_ppo.md, issue 45 point 2): with Z = -1, DSPPO (alpha 0.5,
beta 50) takes the gradient of DPPO with its actor term weighted by 50.5 (`DPPO_scaled`: alpha 50.5, beta 0).

Checked on a short seeded run of the cell's setting (Swimmer, 11 bins, SB3's PPO geometry cut to 256-step rollouts,
reward noise): at every minibatch of DSPPO's run, both arms' losses are differentiated on the same weights and the
same minibatch, and their gradients compared. Measured here (x86-64, 1 thread, 48 minibatches): the largest
difference of any gradient entry, relative to that parameter's gradient norm, is 1.5e-7, the median 3.9e-9
(float32 rounding: the two losses sum their terms in different orders; `pytest -s` prints both), so the bound is
1e-5. A change to the loss (the mask, the joint probability, Z, the sign) moves it by orders of magnitude more."""

import numpy as np
import pytest
import torch

import sppo_continuous_discrete as sppo

pytestmark = pytest.mark.slow  # a short run of the script, in-process: seconds

CELL = ["--env-id", "Swimmer", "--reward-noise-std", "0.05", "--alpha", "0.5", "--beta", "50", "--z", "-1.0",
        "--actions", "discrete", "--bins", "11", "--num-envs", "1", "--num-steps", "256", "--num-minibatches", "4",
        "--update-epochs", "3", "--total-timesteps", "1024", "--eval-every", "0", "--eval-episodes", "1",
        "--norm-adv", "--clip-coef", "0.2", "--ent-coef", "0.0", "--vf-coef", "0.5", "--seed", "999"]  # fmt: skip
BOUND = 1e-5


def test_dsppo_takes_the_gradient_of_dppo_with_its_actor_weighted_by_alpha_plus_beta(tmp_path, monkeypatch):
    real_loss, real_backward = sppo.sppo_loss, sppo.RunDir.checked_backward
    pending, worst, compared = [], [], []

    def loss(*inputs, **kw):  # DSPPO's loss as the run computes it, and DPPO_scaled's on the same inputs
        assert kw["alpha"] == 0.5 and kw["beta"] == 50.0 and kw["z"] == -1.0
        out = real_loss(*inputs, **kw)
        pending.append(real_loss(*inputs, **{**kw, "alpha": 50.5, "beta": 0.0})[0])
        return out

    def backward(self, loss, module, *a, **k):
        params = [p for p in module.parameters() if p.requires_grad]
        mine = torch.autograd.grad(loss.sum(), params, retain_graph=True, allow_unused=True)
        scaled = torch.autograd.grad(pending.pop().sum(), params, retain_graph=True, allow_unused=True)
        for g, h in zip(mine, scaled):
            if g is None and h is None:
                continue
            norm = float(torch.linalg.vector_norm(g))
            assert norm > 0, "a parameter without gradient: the comparison would prove nothing"
            worst.append(float((g - h).abs().max()) / norm)
        compared.append(1)
        return real_backward(self, loss, module, *a, **k)

    monkeypatch.setattr(sppo, "sppo_loss", loss)
    monkeypatch.setattr(sppo.RunDir, "checked_backward", backward)
    args, checkpoint = sppo.parse_args([*CELL, "--run-dir", str(tmp_path)])
    sppo.main(args, checkpoint)
    assert len(compared) == 4 * 4 * 3  # 4 updates x 4 minibatches x 3 epochs: every step DSPPO took
    print(f"largest relative gradient difference {max(worst):.3g}, median {np.median(worst):.3g}")
    assert max(worst) < BOUND, f"largest relative gradient difference {max(worst):.3g} (median {np.median(worst):.3g})"
