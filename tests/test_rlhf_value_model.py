"""--value-model: `shared` (the value head on the policy's hidden state) against `adapter` (a LoRA adapter of the
value function's own on the same frozen base, TRIL's arrangement), in both RLHF scripts: which weights each loss
reaches, that the policy's pass is the same function either way, and that `adapter` without LoRA is refused."""

import pytest
import torch

import sppo_rlhf_imdb
import sppo_rlhf_tldr

SCRIPTS = [sppo_rlhf_imdb, sppo_rlhf_tldr]


def tiny_policy(module, value_model, seed=0):
    # imported here, not at the top: every xdist worker collects every file, and transformers + peft take seconds
    from peft import LoraConfig, get_peft_model
    from transformers import GPT2Config, GPT2LMHeadModel

    torch.manual_seed(seed)
    lm = GPT2LMHeadModel(
        GPT2Config(n_layer=2, n_embd=16, n_head=2, vocab_size=40, n_positions=32, bos_token_id=0, eos_token_id=0)
    )
    lm = get_peft_model(lm, LoraConfig(r=4, lora_alpha=8, lora_dropout=0.0, target_modules="all-linear"))
    if value_model == "adapter":
        module.add_value_adapter(lm)  # the scripts' own construction
    policy = module.PolicyWithValue(lm, value_model)
    with torch.no_grad():  # LoRA's B starts at zero: make both adapters matter, and the value head read them
        for name, p in policy.named_parameters():
            if "lora_B" in name or "value_head" in name:
                p.normal_(0, 0.5)
    return policy.eval()  # no dropout: the two models' passes are compared exactly


def batch(gen_len=5):
    g = torch.Generator().manual_seed(1)
    ids = torch.randint(0, 40, (3, 12), generator=g)
    mask = torch.ones_like(ids)
    mask[0, :3] = 0  # left padding on one row
    return ids, mask, gen_len


def grads(policy, loss):
    policy.zero_grad(set_to_none=True)
    loss.backward()
    out = {"policy": [], "value": [], "head": []}
    for name, p in policy.named_parameters():
        if not p.requires_grad:
            continue
        kind = "head" if "value_head" in name else "value" if ".value." in name else "policy"
        out[kind].append(p.grad is not None and bool(p.grad.abs().sum() > 0))
    return out


@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
def test_with_adapter_the_value_loss_leaves_the_policy_adapter_untouched(module):
    policy = tiny_policy(module, "adapter")
    assert all(p.requires_grad for n, p in policy.named_parameters() if "lora_" in n)  # both adapters train
    logits, values = policy(*batch())
    g = grads(policy, (values**2).sum())
    assert g["policy"] and not any(g["policy"])  # no gradient reaches the policy's adapter
    assert all(g["value"]) and all(g["head"])
    logits, values = policy(*batch())
    g = grads(policy, logits.logsumexp(-1).sum())
    assert not any(g["value"]) and not any(g["head"]) and any(g["policy"])  # and the policy loss not the value's


@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
def test_shared_sends_the_value_loss_into_the_policy_weights(module):
    policy = tiny_policy(module, "shared")
    _, values = policy(*batch())
    g = grads(policy, (values**2).sum())
    assert any(g["policy"]) and all(g["head"]) and not g["value"]


@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
def test_the_policy_pass_is_the_same_with_or_without_a_value_adapter(module):
    shared, adapter = tiny_policy(module, "shared"), tiny_policy(module, "adapter")
    # the same policy weights: the adapter model's extra parameters are the value adapter's only
    state = {k: v for k, v in adapter.state_dict().items() if ".value." not in k}
    shared.load_state_dict(state)
    (a, va), (b, vb) = shared(*batch()), adapter(*batch())
    assert torch.equal(a, b) and not torch.allclose(va, vb)
    assert adapter(*batch(), values=False)[1] is None
    # the value pass restores the policy adapter: generation after a forward uses the policy
    for layer in adapter.lora_layers:
        assert layer.active_adapters == ["default"]


@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
def test_adapter_without_lora_is_one_line(module, capsys):
    with pytest.raises(SystemExit) as e:
        module.parse_args(["--value-model", "adapter", "--lora-r", "0"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--value-model" in err[0] and "--lora-r" in err[0]


def test_the_defaults_follow_the_paper():
    # TL;DR: TRIL with LoRA, whose critic is an adapter of its own; IMDB: all weights fine-tuned (no LoRA to share)
    assert sppo_rlhf_tldr.Args().value_model == "adapter" and sppo_rlhf_tldr.Args().lora_r > 0
    assert sppo_rlhf_imdb.Args().value_model == "shared" and sppo_rlhf_imdb.Args().lora_r == 0


@pytest.mark.parametrize("module", SCRIPTS, ids=lambda m: m.__name__)
def test_the_reference_pass_is_the_base_model_and_leaves_both_adapters_trainable(module):
    policy = tiny_policy(module, "adapter")
    ids, mask, gen_len = batch()
    responses = ids[:, -gen_len:]
    ref = module.reference_logprobs(policy, None, ids, mask, responses, gen_len)
    # peft's disable_adapter would leave only the active adapter trainable: the value adapter would stop learning
    assert all(p.requires_grad for n, p in policy.named_parameters() if "lora_" in n)
    base = policy.lm.get_base_model()
    position_ids = (mask.cumsum(-1) - 1).clamp(min=0)
    with policy.lm.disable_adapter():
        logits = base(input_ids=ids, attention_mask=mask, position_ids=position_ids).logits[:, -gen_len - 1 : -1]
    assert torch.allclose(ref, module.token_logprobs(logits.float(), responses)[0], atol=1e-6)
    assert not torch.allclose(ref, module.token_logprobs(policy(ids, mask, gen_len)[0], responses)[0])
