"""The fused Adam step without its Python wrappers: bit for bit ``Adam.step``, or not taken."""

from __future__ import annotations

import copy

import pytest
import torch
from torch.optim.optimizer import register_optimizer_step_post_hook

from ace_torchrl.experiments._optim import fused_adam_step, zero_grad


def _model_and_optimizer(**adam):
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.ReLU(), torch.nn.Linear(7, 3))
    groups = [
        {"params": list(model[0].parameters()), "lr": 1e-2},
        {"params": list(model[2].parameters()), "lr": 3e-3, "weight_decay": 0.1},
    ]
    return model, torch.optim.Adam(groups, **{"fused": True, **adam})


def _backward(model, seed):
    torch.manual_seed(seed)
    model(torch.randn(11, 5)).pow(2).mean().backward()


def test_the_direct_step_is_adams_step_bit_for_bit():
    ref_model, ref = _model_and_optimizer()
    model, opt = _model_and_optimizer()
    taken = []
    for step in range(6):
        for m, o in ((ref_model, ref), (model, opt)):
            o.zero_grad(set_to_none=True)
            _backward(m, step)
        ref.step()
        done = fused_adam_step(opt)
        if not done:
            opt.step()
        taken.append(done)
    # the first step initialises Adam's state: Adam's own; every later one is direct
    assert taken == [False] + [True] * 5
    for p, q in zip(ref_model.parameters(), model.parameters(), strict=True):
        assert torch.equal(p, q)
    ref_state, state = ref.state_dict(), opt.state_dict()
    assert ref_state["param_groups"] == state["param_groups"]
    for k, entry in ref_state["state"].items():
        for name, value in entry.items():
            assert torch.equal(value, state["state"][k][name]), (k, name)


def test_a_parameter_without_gradient_is_skipped_as_adam_skips_it():
    ref_model, ref = _model_and_optimizer()
    model, opt = _model_and_optimizer()
    for m, o in ((ref_model, ref), (model, opt)):
        _backward(m, 0)
        o.step()  # state for every parameter
        o.zero_grad(set_to_none=True)
        _backward(m, 1)
        m[2].bias.grad = None
    ref.step()
    assert fused_adam_step(opt)
    for p, q in zip(ref_model.parameters(), model.parameters(), strict=True):
        assert torch.equal(p, q)
    assert torch.equal(ref.state[ref_model[2].bias]["step"], opt.state[model[2].bias]["step"])


def _stepped(**adam):
    model, opt = _model_and_optimizer(**adam)
    _backward(model, 0)
    opt.step()
    opt.zero_grad(set_to_none=True)
    _backward(model, 1)
    return model, opt


@pytest.mark.parametrize(
    "adam",
    [{"fused": False}, {"fused": False, "foreach": True}, {"amsgrad": True}, {"maximize": True}],
    ids=["plain", "foreach", "amsgrad", "maximize"],
)
def test_other_adam_settings_are_left_to_adam(adam):
    model, opt = _stepped(**adam)
    before = copy.deepcopy(model.state_dict())
    assert not fused_adam_step(opt)
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k])  # nothing was done


def test_hooks_and_schedulers_are_left_to_adam():
    _, opt = _stepped()
    handle = opt.register_step_pre_hook(lambda *_: None)
    assert not fused_adam_step(opt)
    handle.remove()
    assert fused_adam_step(opt)
    torch.optim.lr_scheduler.StepLR(opt, step_size=1)  # patches the instance's step
    assert not fused_adam_step(opt)
    global_hook = register_optimizer_step_post_hook(lambda *_: None)
    try:
        _, other = _stepped()
        assert not fused_adam_step(other)
    finally:
        global_hook.remove()


def test_other_optimisers_are_left_to_themselves():
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(model.parameters(), fused=True)
    model(torch.randn(4, 3)).sum().backward()
    opt.step()
    assert not fused_adam_step(opt)


def test_zero_grad_sets_every_gradient_to_none():
    model, opt = _stepped()
    assert all(p.grad is not None for p in model.parameters())
    zero_grad(opt)
    assert all(p.grad is None for p in model.parameters())
