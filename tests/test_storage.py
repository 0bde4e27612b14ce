"""RowGatherStorage: TorchRL's LazyTensorStorage, with sampled rows gathered by index_select."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from ace_torchrl.data import PackTransitions, RowGatherStorage, ScreenedReplayBuffer


def rows(n: int, seed: int = 0) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "obs": torch.randn(n, 3, 4, generator=gen),
            "phase": torch.randint(0, 5, (n,), generator=gen),
            "next": {"done": torch.rand(n, 1, generator=gen) > 0.5},
        },
        [n],
    )


def filled(cls, n: int = 30, capacity: int = 50):
    storage = cls(capacity)
    storage.set(torch.arange(n), rows(n))
    return storage


def assert_same(a: TensorDict, b: TensorDict) -> None:
    assert a.batch_size == b.batch_size and set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a.get(key), b.get(key)), key


@pytest.mark.parametrize("n", [30, 50])  # partly filled, full
@pytest.mark.parametrize(
    "index",
    [
        torch.tensor([3, 1, 3, 29, 0]),
        torch.tensor([3, 1, 3], dtype=torch.int32),
        torch.tensor([-1, 2]),  # negative entries: TorchRL's own get
        7,
        slice(2, 9),
        torch.tensor([], dtype=torch.long),
    ],
)
def test_get_is_lazy_tensor_storages(n, index):
    assert_same(filled(RowGatherStorage, n).get(index), filled(LazyTensorStorage, n).get(index))


def test_nested_groups_keep_their_own_batch_dimensions():
    """A MARL buffer's ``"agents"`` group is ``[n, n_agents]``: sampled, ``[k, n_agents]``."""
    gen = torch.Generator().manual_seed(1)
    data = TensorDict(
        {
            "agents": TensorDict({"obs": torch.randn(30, 3, 4, generator=gen)}, [30, 3]),
            "next": {"agents": TensorDict({"r": torch.randn(30, 3, 1, generator=gen)}, [30, 3])},
            "t": torch.arange(30),
        },
        [30],
    )
    index = torch.tensor([5, 0, 3, 5])
    out = {}
    for cls in (RowGatherStorage, LazyTensorStorage):
        storage = cls(50)
        storage.set(torch.arange(30), data)
        out[cls] = storage.get(index)
    assert out[RowGatherStorage]["agents"].batch_size == (4, 3)
    assert out[RowGatherStorage]["next", "agents"].batch_size == (4, 3)
    assert_same(out[RowGatherStorage], out[LazyTensorStorage])
    for key in ("agents", ("next", "agents")):
        a, b = out[RowGatherStorage].get(key), out[LazyTensorStorage].get(key)
        assert a.batch_size == b.batch_size


def test_rows_past_the_filled_length_raise_as_in_torchrl():
    with pytest.raises(IndexError):  # the reference behaviour
        filled(LazyTensorStorage).get(torch.tensor([40]))
    with pytest.raises(IndexError):
        filled(RowGatherStorage).get(torch.tensor([40]))


def test_the_fast_path_is_index_select(monkeypatch):
    calls = []
    original = torch.Tensor.index_select

    def spy(self, dim, index):
        calls.append(dim)
        return original(self, dim, index)

    monkeypatch.setattr(torch.Tensor, "index_select", spy)
    filled(RowGatherStorage).get(torch.tensor([1, 2]))
    assert calls == [0, 0, 0]  # one per leaf: obs, phase, next.done


@pytest.mark.parametrize("packed", [False, True])
def test_a_buffer_samples_the_same_batches(packed):
    def buffer(cls):
        kwargs = {"transform": PackTransitions()} if packed else {}
        rb = ScreenedReplayBuffer(
            storage=cls(200), generator=torch.Generator().manual_seed(0), **kwargs
        )
        rb.extend(rows(120))
        return rb

    ours, theirs = buffer(RowGatherStorage), buffer(LazyTensorStorage)
    for _ in range(3):
        assert_same(ours.sample(16), theirs.sample(16))


def test_state_dicts_load_across_both_storages():
    ours = filled(RowGatherStorage)
    theirs = LazyTensorStorage(50)
    theirs.load_state_dict(ours.state_dict())
    assert_same(theirs.get(torch.arange(30)), ours.get(torch.arange(30)))
    back = RowGatherStorage(50)
    back.load_state_dict(theirs.state_dict())
    assert_same(back.get(torch.tensor([5, 0])), ours.get(torch.tensor([5, 0])))


def test_in_a_plain_torchrl_buffer():
    rb = TensorDictReplayBuffer(storage=RowGatherStorage(100), batch_size=8)
    written = rows(40)
    rb.extend(written)
    sample = rb.sample()
    # against the rows written, not the storage's own get (which a wrong gather would match)
    assert sample.batch_size == (8,) and torch.equal(sample["obs"], written["obs"][sample["index"]])
    assert torch.equal(sample["next", "done"], written["next", "done"][sample["index"]])
