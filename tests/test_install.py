"""The pinned torch/torchrl pair works: torchrl's C++ extension loads (PrioritizedSampler)."""

from __future__ import annotations

import importlib.metadata as md

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, PrioritizedSampler, TensorDictReplayBuffer


def test_pinned_versions():
    assert md.version("torch").startswith("2.14.1")
    assert md.version("torchrl") == "0.15.0"


def test_prioritized_sampler_constructs_and_samples():
    sampler = PrioritizedSampler(max_capacity=64, alpha=0.6, beta=0.4)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(64), sampler=sampler, batch_size=8)
    rb.extend(TensorDict({"x": torch.arange(32.0)}, batch_size=[32]))
    rb.update_priority(torch.arange(32), torch.linspace(0.1, 10.0, 32))
    batch = rb.sample()
    assert batch["x"].shape == (8,)
    assert "priority_weight" in batch.keys()
