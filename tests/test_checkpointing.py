"""FilledRowsCheckpointer: a TorchRL storage checkpointer that writes only the filled rows."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer

from ace_torchrl.data import FilledRowsCheckpointer, PackTransitions


def _buffer(capacity: int = 1000, compact: bool = True, **kwargs) -> TensorDictReplayBuffer:
    if compact:
        kwargs["checkpointer"] = FilledRowsCheckpointer()
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(capacity), sampler=RandomSampler(), **kwargs
    )


def _data(n: int, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "obs": torch.randn(n, 3, 2, generator=g),
            "next": {
                "done": torch.rand(n, 1, generator=g) > 0.5,
                "reward": torch.randn(n, 1, generator=g),
            },
            "step": torch.randint(0, 100, (n,), generator=g),
        },
        [n],
    )


def _restored(rb, path, rows: int, **kwargs) -> TensorDictReplayBuffer:
    """``rb`` dumped to ``path`` and loaded into a new buffer; its ``rows`` rows must match."""
    rb.dumps(path)
    restored = _buffer(**kwargs)
    restored.loads(path)
    assert len(restored) == rows
    assert (restored.storage[:rows] == rb.storage[:rows]).all()
    return restored


def test_round_trip_restores_the_rows_and_the_length(tmp_path):
    rb = _buffer()
    rb.extend(_data(37))
    rb2 = _restored(rb, tmp_path, 37)
    # the writer's cursor came back too: the next extend lands at row 37 in both
    rb.extend(_data(5, seed=1))
    rb2.extend(_data(5, seed=1))
    assert (rb2.storage[:42] == rb.storage[:42]).all()


def test_only_the_filled_rows_are_written(tmp_path):
    rb = _buffer(capacity=100_000)
    rb.extend(_data(10))
    rb.dumps(tmp_path / "compact")
    compact = sum(f.stat().st_size for f in (tmp_path / "compact").rglob("*") if f.is_file())
    full = _buffer(capacity=100_000, compact=False)
    full.extend(_data(10))
    full.dumps(tmp_path / "torchrl")
    torchrl = sum(f.stat().st_size for f in (tmp_path / "torchrl").rglob("*") if f.is_file())
    assert compact < 20_000 < torchrl  # TorchRL's dump holds all 100,000 rows


def test_a_full_ring_round_trips(tmp_path):
    rb = _buffer(capacity=16)
    rb.extend(_data(40))  # wrapped twice: every row filled, cursor mid-way
    rb2 = _restored(rb, tmp_path, 16, capacity=16)
    assert rb2._writer._cursor == rb._writer._cursor


def test_nested_batch_dims_come_back(tmp_path):
    # a multi-agent group keeps its agent dim ([rows, 3]) through a dump into a fresh buffer;
    # before, the restored storage was rebuilt flat and sampled "agents" as [batch]
    rb = _buffer(batch_size=4)
    data = _data(10)
    data["agents"] = TensorDict(
        {"obs": torch.randn(10, 3, 2), "id": {"x": torch.randn(10, 3, 5, 1)}}, [10, 3]
    )
    data["agents", "id"].batch_size = [10, 3, 5]
    rb.extend(data)
    restored = _restored(rb, tmp_path, 10, batch_size=4)
    assert restored.storage._storage["agents"].batch_size == rb.storage._storage["agents"].shape
    assert restored.storage._storage["agents", "id"].batch_size == torch.Size([1000, 3, 5])
    assert restored.sample()["agents"].batch_size == torch.Size([4, 3])


def test_torchrl_format_still_loads(tmp_path):
    """A checkpoint written by TorchRL's own checkpointer (an older run) resumes."""
    old = _buffer(compact=False)
    old.extend(_data(12))
    _restored(old, tmp_path, 12)  # loaded by FilledRowsCheckpointer


def test_an_empty_initialised_buffer_and_packed_rows(tmp_path):
    rb = _buffer(transform=PackTransitions())
    rb.extend(_data(8))
    rb.dumps(tmp_path / "a")
    rb2 = _buffer(transform=PackTransitions())
    rb2.loads(tmp_path / "a")
    torch.manual_seed(0)
    s1 = rb.sample(4)
    torch.manual_seed(0)
    s2 = rb2.sample(4)
    assert (s1 == s2).all()
    rb.empty()
    rb.dumps(tmp_path / "b")
    rb3 = _buffer(transform=PackTransitions())
    rb3.loads(tmp_path / "b")
    assert len(rb3) == 0


def test_other_storages_go_through_torchrl(tmp_path):
    """A two-dimensional storage is TorchRL's checkpointer's job; the round trip still holds."""
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(20, ndim=2), checkpointer=FilledRowsCheckpointer()
    )
    rb.extend(_data(12).reshape(3, 4))
    rb.dumps(tmp_path)
    assert not (tmp_path / "storage" / "filled_rows.json").exists()
    rb2 = TensorDictReplayBuffer(
        storage=LazyTensorStorage(20, ndim=2), checkpointer=FilledRowsCheckpointer()
    )
    rb2.loads(tmp_path)
    assert len(rb2) == len(rb)


def test_non_tensor_fields_go_through_torchrl_and_come_back(tmp_path):
    """A string field was written as an empty sub-tensordict and came back as ``{}``."""
    rb = _buffer()
    data = _data(4)
    data.set_non_tensor(("next", "tag"), "hello")
    rb.extend(data)
    rb.dumps(tmp_path)
    assert not (tmp_path / "storage" / "filled_rows.json").exists()
    restored = _buffer()
    restored.loads(tmp_path)
    assert restored[0:2]["next", "tag"] == ["hello", "hello"]
    assert torch.equal(restored[0:4]["obs"], data["obs"])


def test_more_rows_than_the_storage_holds_are_refused_by_name(tmp_path):
    rb = _buffer(capacity=100)
    rb.extend(_data(60))
    rb.dumps(tmp_path)
    small = _buffer(capacity=50)
    with pytest.raises(
        ValueError, match=r"holds 60 rows \(a storage of capacity 100\).*max_size=50"
    ):
        small.loads(tmp_path)
    larger = _restored(rb, tmp_path / "again", 60, capacity=200)  # a larger one takes them
    assert larger.storage.max_size == 200
