"""Conformance: ChangePointSampler and ScreenedReplayBuffer keep TorchRL's buffer contracts.

The contracts TorchRL's own ``test/rb`` suite checks for a uniform sampler, written here for our
components (no TorchRL code is copied): every test runs for ``sampler`` (a plain
``TensorDictReplayBuffer`` with a ``ChangePointSampler``) and ``buffer`` (a
``ScreenedReplayBuffer``), both not screening and screening, and where it makes sense on the
three storage families. A reference buffer with TorchRL's ``RandomSampler`` is built beside
ours whenever a contract says "as RandomSampler does".

In the screening runs, the buffer holds old data (``tag`` 0) in slots 0..59 of a 100-slot
storage, then a change, then 30 new items (``tag`` 1) in slots 60..89; so every screened
batch must be all ``tag == 1`` and within 60..89. Not screening, the same 90 items are there
and sampling is uniform over all of them, exactly as RandomSampler draws.
"""

from __future__ import annotations

import functools
import itertools
import pickle

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    ListStorage,
    RandomSampler,
    ReplayBuffer,
    ReplayBufferEnsemble,
    RoundRobinWriter,
    TensorDictMaxValueWriter,
)

from ace_torchrl.compat import TORCHRL_VERSION, TensorDictReplayBuffer
from ace_torchrl.data import ChangePointSampler, ScreenedReplayBuffer

CAPACITY, OLD, NEW, BATCH = 100, 60, 30, 16
STORAGES = {"tensor": LazyTensorStorage, "memmap": LazyMemmapStorage, "list": ListStorage}
NEW_SLOTS = set(range(OLD, OLD + NEW))


def items(n: int, tag: float, start: int = 0, rank: torch.Tensor | None = None) -> TensorDict:
    """``n`` transitions with a ``tag``, a running ``id`` and a nested group."""
    ids = torch.arange(start, start + n, dtype=torch.float32)
    fields = {
        "tag": torch.full((n,), float(tag)),
        "id": ids,
        "obs": ids[:, None].expand(n, 3).clone(),
        "next": {"reward": torch.zeros(n, 1)},
    }
    if rank is not None:
        fields["rank"] = rank
    return TensorDict(fields, [n])


def build(
    component: str,
    *,
    storage: str = "tensor",
    capacity: int = CAPACITY,
    seed: int = 0,
    fill: bool = True,
    screening: bool = False,
    **kwargs,
) -> TensorDictReplayBuffer:
    """A buffer of ours, filled as the module docstring says (screening or not)."""
    make_storage = STORAGES[storage]
    common = {"batch_size": BATCH, "generator": torch.Generator().manual_seed(seed)}
    min_window = kwargs.pop("min_window", 4)
    screened_key = kwargs.pop("screened_key", None)
    if component == "sampler":
        sampler = ChangePointSampler(min_window=min_window, screened_key=screened_key)
        rb = TensorDictReplayBuffer(
            storage=make_storage(capacity), sampler=sampler, **common, **kwargs
        )
    else:
        rb = ScreenedReplayBuffer(
            storage=make_storage(capacity),
            min_window=min_window,
            screened_key=screened_key,
            **common,
            **kwargs,
        )
    if fill:
        rb.extend(items(OLD, 0))
        if screening:
            mark_change(rb)
        rb.extend(items(NEW, 1, start=OLD))
    return rb


def mark_change(rb: TensorDictReplayBuffer) -> None:
    if isinstance(rb, ScreenedReplayBuffer):
        rb.mark_change()
    else:
        rb.sampler.mark_change(storage=rb.storage)


def reference(storage: str = "tensor", seed: int = 0, **kwargs) -> TensorDictReplayBuffer:
    rb = TensorDictReplayBuffer(
        storage=STORAGES[storage](CAPACITY),
        sampler=RandomSampler(),
        batch_size=BATCH,
        generator=torch.Generator().manual_seed(seed),
        **kwargs,
    )
    rb.extend(items(OLD, 0))
    rb.extend(items(NEW, 1, start=OLD))
    return rb


def check_batch(batch: TensorDict, screening: bool) -> None:
    """Rows are intact (``obs`` matches ``id``); screened rows are all post-change."""
    assert (batch["obs"] == batch["id"][..., None]).all()
    if screening:
        assert (batch["tag"] == 1).all()
        assert set(batch["index"].reshape(-1).tolist()) <= NEW_SLOTS


@pytest.fixture(params=["sampler", "buffer"])
def component(request) -> str:
    return request.param


@pytest.fixture(params=[False, True], ids=["not_screening", "screening"])
def screening(request) -> bool:
    return request.param


@pytest.fixture(params=sorted(STORAGES))
def storage(request) -> str:
    return request.param


class TestSample:
    def test_batches_carry_randomsampler_keys(self, component, screening, storage):
        rb, ref = build(component, storage=storage, screening=screening), reference(storage)
        batch, ref_batch = rb.sample(), ref.sample()
        assert batch.batch_size == ref_batch.batch_size == (BATCH,)
        assert set(batch.keys(True, True)) == set(ref_batch.keys(True, True))
        check_batch(batch, screening)

    def test_not_screening_draws_exactly_as_randomsampler(self, component, storage):
        rb, ref = build(component, storage=storage, seed=7), reference(storage, seed=7)
        for _ in range(5):
            torch.testing.assert_close(rb.sample()["index"], ref.sample()["index"])

    def test_return_info_has_randomsampler_keys(self, component, screening):
        rb, ref = build(component, screening=screening), reference()
        _, info = rb.sample(return_info=True)
        _, ref_info = ref.sample(return_info=True)
        assert set(info) == set(ref_info) == {"index"}

    def test_opt_in_flag_is_per_item_and_fresh(self, component, screening):
        rb = build(component, screening=screening, screened_key="screened")
        batch, info = rb.sample(return_info=True)
        assert batch["screened"].shape == (BATCH,) and batch["screened"].dtype == torch.bool
        assert bool(batch["screened"].all()) is screening
        # zeroing a whole batch in place (or its info) must not reach the sampler's state
        batch.apply_(lambda x: x.zero_())
        info["screened"].fill_(not screening)
        nxt = rb.sample()
        assert bool(nxt["screened"].all()) is screening and rb.sampler.screening is screening
        check_batch(nxt, screening)

    def test_plain_replaybuffer_returns_indices_and_info(self, screening):
        sampler = ChangePointSampler(min_window=4)
        rb = ReplayBuffer(storage=LazyTensorStorage(CAPACITY), sampler=sampler, batch_size=8)
        rb.extend(torch.zeros(OLD))
        if screening:
            sampler.mark_change()
        rb.extend(torch.ones(NEW))
        data, info = rb.sample(return_info=True)
        assert data.shape == (8,) and set(info) == {"index"}
        assert info["index"].dtype == torch.long
        if screening:
            assert (data == 1).all()

    def test_iteration(self, component, screening):
        rb = build(component, screening=screening)
        for batch in itertools.islice(rb, 3):  # never runs out, as RandomSampler
            check_batch(batch, screening)

    def test_sampler_level_contract(self, screening):
        storage = LazyTensorStorage(CAPACITY)
        rb = TensorDictReplayBuffer(storage=storage, sampler=ChangePointSampler(min_window=4))
        rb.extend(items(OLD, 0))
        if screening:
            rb.sampler.mark_change(storage=storage)
        rb.extend(items(NEW, 1, start=OLD))
        index, info = rb.sampler.sample(storage, 32)
        assert index.shape == (32,) and index.dtype == torch.long and info == {}
        assert index.device == torch.device(storage.device)
        assert rb.sampler.can_sample(storage, 32)
        expected = NEW if screening else OLD + NEW
        assert rb.sampler._sampleable_count(storage, 32) == expected


class TestEmpty:
    def test_empty_buffer_is_refused_like_randomsampler(self, component):
        rb = build(component, fill=False)
        ref = TensorDictReplayBuffer(storage=LazyTensorStorage(CAPACITY), batch_size=BATCH)
        assert not rb.can_sample() and not ref.can_sample()
        with pytest.raises(RuntimeError, match="empty storage"):
            rb.sample()

    def test_empty_ends_screening(self, component, screening):
        rb = build(component, screening=screening)
        rb.empty()
        assert len(rb) == 0 and not rb.sampler.screening and not rb.can_sample()
        rb.extend(items(10, 2))
        assert (rb.sample()["tag"] == 2).all()


class TestState:
    @staticmethod
    def assert_same_future(a: TensorDictReplayBuffer, b: TensorDictReplayBuffer) -> None:
        assert (a.sampler.screening, a.sampler.window_size) == (
            b.sampler.screening,
            b.sampler.window_size,
        )
        for step in range(4):
            torch.testing.assert_close(a.sample(), b.sample())
            a.extend(items(7, 2, start=1000 + 7 * step))
            b.extend(items(7, 2, start=1000 + 7 * step))
            assert a.sampler.window_size == b.sampler.window_size

    def test_state_dict_round_trip(self, component, screening):
        rb = build(component, screening=screening, seed=3)
        fresh = build(component, fill=False, seed=3)
        fresh.load_state_dict(rb.state_dict())
        self.assert_same_future(rb, fresh)

    def test_dumps_loads_round_trip(self, component, screening, tmp_path):
        rb = build(component, storage="memmap", screening=screening, seed=4)
        rb.dumps(tmp_path / "rb")
        fresh = build(component, storage="memmap", fill=False, seed=4)
        fresh.loads(tmp_path / "rb")
        self.assert_same_future(rb, fresh)

    def test_pickle_round_trip(self, component, screening):
        rb = build(component, screening=screening)
        copy = pickle.loads(pickle.dumps(rb))
        assert (copy.sampler.screening, copy.sampler.window_size) == (
            rb.sampler.screening,
            rb.sampler.window_size,
        )
        copy.extend(items(5, 3))  # an unpickled copy takes writes in its own process
        check_batch(copy.sample(), screening=False)
        if screening:
            assert copy.sampler.window_size == NEW + 5

    def test_randomsampler_state_loads(self, component):
        """A checkpoint written with RandomSampler restores into ours: no change yet."""
        ref = reference()
        rb = build(component, fill=False)
        rb.load_state_dict(ref.state_dict())
        assert len(rb) == OLD + NEW and not rb.sampler.screening

    def test_randomsampler_dumps_load(self, component, tmp_path):
        reference(storage="memmap").dumps(tmp_path / "rb")
        rb = build(component, storage="memmap", fill=False)
        rb.loads(tmp_path / "rb")
        assert len(rb) == OLD + NEW and not rb.sampler.screening


class TestWriters:
    def max_value_rb(self, component: str) -> TensorDictReplayBuffer:
        writer = TensorDictMaxValueWriter(rank_key="rank")
        rb = build(component, capacity=10, fill=False, min_window=1, writer=writer)
        rb.extend(items(10, 0, rank=torch.arange(10.0) + 10))  # full: ranks 10..19
        mark_change(rb)
        return rb

    def test_rejected_items_stay_out_of_the_window(self, component):
        rb = self.max_value_rb(component)
        rb.extend(items(5, 1, rank=torch.zeros(5)))  # worse than everything: all rejected
        rb.add(items(1, 1, rank=torch.zeros(1))[0])  # add() of a rejected item too
        assert rb.sampler.window_size == 0 and not rb.can_sample()
        rb.extend(items(3, 2, rank=torch.tensor([100.0, 0.0, 101.0])))  # two accepted
        assert rb.sampler.window_size == 2
        assert (torch.cat([rb.sample()["tag"] for _ in range(10)]) == 2).all()

    def test_a_slot_rewritten_inside_the_window_counts_once(self, component):
        rb = self.max_value_rb(component)
        rb.extend(items(1, 2, rank=torch.tensor([50.0])))  # replaces the worst (slot 0)
        rb.extend(items(1, 3, rank=torch.tensor([11.5])))  # replaces rank 11 (slot 1)
        rb.extend(items(1, 4, rank=torch.tensor([60.0])))  # replaces 11.5: slot 1 again
        assert rb.sampler.window_size == 2
        assert set(torch.cat([rb.sample()["tag"] for _ in range(10)]).tolist()) == {2.0, 4.0}

    def test_round_robin_writer_wraps_and_ends(self, component):
        rb = build(component, screening=True)  # slots 60..89 are new
        rb.extend(items(20, 1, start=200))  # 90..99, then 0..9
        check_batch(rb.sample(), screening=False)
        assert (torch.cat([rb.sample()["tag"] for _ in range(10)]) == 1).all()
        rb.extend(items(CAPACITY - NEW - 20, 1, start=300))  # every slot is new now
        assert not rb.sampler.screening


class TestEnsemble:
    def ensemble(self, component, screening, **kwargs) -> ReplayBufferEnsemble:
        members = [build(component, screening=screening, seed=i) for i in range(2)]
        return ReplayBufferEnsemble(*members, batch_size=2 * BATCH, **kwargs)

    def test_sample_from_all_has_randomsampler_shape(self, component, screening):
        ours = self.ensemble(component, screening, sample_from_all=True)
        ref = ReplayBufferEnsemble(reference(), reference(), batch_size=2 * BATCH)
        ref_sample_from_all = ReplayBufferEnsemble(
            reference(), reference(), batch_size=2 * BATCH, sample_from_all=True
        )
        batch = ours.sample()
        assert batch.shape == ref_sample_from_all.sample().shape == (2, BATCH)
        assert ref.sample().shape == ours.sample().shape
        if screening:
            assert (batch["tag"] == 1).all()

    @pytest.mark.skipif(
        TORCHRL_VERSION < (0, 14), reason="SamplerEnsemble(p='sampleable') is torchrl >= 0.14"
    )
    def test_sampleable_weights_skip_a_member_below_min_window(self, component):
        members = [build(component, screening=True, seed=i) for i in range(2)]
        mark_change(members[1])  # member 1: empty window
        ens = ReplayBufferEnsemble(*members, batch_size=BATCH, p="sampleable")
        for _ in range(5):
            batch = ens.sample()
            assert (batch[("index", "buffer_ids")] == 0).all() and (batch["tag"] == 1).all()

    @pytest.mark.skipif(
        TORCHRL_VERSION < (0, 14), reason="SamplerEnsemble(p='sampleable') is torchrl >= 0.14"
    )
    def test_sampleable_weights_with_the_default_min_window(self):
        """The ensemble weighs members by a sub-batch (4) and then draws all its sub-batches
        (8) from the member it picked twice: with min_window taken per call, that member
        (window 6) raised WindowTooSmallError on every sample(). A draw now waits for at
        most the buffer's batch_size; a smaller one still needs only its own size."""
        members = []
        for _ in range(2):
            rb = ScreenedReplayBuffer(storage=LazyTensorStorage(100), batch_size=4)
            rb.extend(items(50, 0))
            rb.mark_change()
            members.append(rb)
        members[0].extend(items(1, 1, start=499))
        assert members[0].can_sample(1) and not members[0].can_sample(2)  # as per call
        members[0].extend(items(5, 1, start=500))  # member 1's window stays empty
        assert members[0].can_sample(16)  # one batch of 4 is enough
        ens = ReplayBufferEnsemble(*members, batch_size=8, p="sampleable")
        for _ in range(5):
            batch = ens.sample()
            assert (batch[("index", "buffer_ids")] == 0).all() and (batch["tag"] == 1).all()

    def test_the_default_min_window_is_the_loading_buffers(self):
        """The default stands in for None; it is not saved, so a buffer with another
        batch_size that loads the state keeps its own (an explicit min_window is saved)."""
        saved = ScreenedReplayBuffer(storage=LazyTensorStorage(100), batch_size=32)
        saved.extend(items(50, 0))
        saved.mark_change()
        loaded = ScreenedReplayBuffer(storage=LazyTensorStorage(100), batch_size=8)
        loaded.load_state_dict(saved.state_dict())
        assert loaded.sampler.min_window is None and loaded.sampler.screening
        loaded.extend(items(8, 1, start=500))
        assert loaded.can_sample(32)  # its own batch of 8 caps the wait, not the saved 32
        explicit = ScreenedReplayBuffer(storage=LazyTensorStorage(100), batch_size=8)
        saved = ScreenedReplayBuffer(storage=LazyTensorStorage(100), batch_size=32, min_window=5)
        saved.extend(items(50, 0))
        explicit.load_state_dict(saved.state_dict())
        assert explicit.sampler.min_window == 5


class TestPrefetch:
    def test_a_change_drops_prefetched_batches(self):
        rb = build("buffer", prefetch=3)
        for _ in range(3):
            rb.sample()  # the queue now holds 3 pre-change batches
        rb.mark_change()
        rb.extend(items(NEW, 1, start=500))
        for _ in range(5):
            batch = rb.sample()
            assert (batch["tag"] == 1).all() and (batch["id"] >= 500).all()

    def test_prefetch_not_screening_is_randomsampler(self):
        """The same draws as RandomSampler's with the same prefetch (shapes alone were
        checked: a sampler drawing from half the buffer passed)."""
        rb, ref = build("buffer", prefetch=2, seed=2), reference(seed=2, prefetch=2)
        for _ in range(4):
            batch = rb.sample()
            check_batch(batch, screening=False)
            torch.testing.assert_close(batch["index"], ref.sample()["index"])

    @pytest.mark.skip(
        reason="a bare sampler cannot reach its buffer's prefetch queue; a change with "
        "prefetching goes through ScreenedReplayBuffer.mark_change (tested above)"
    )
    def test_bare_sampler_with_prefetch(self):
        """Documented limitation, not a contract of ours."""


class TestExplicitWrites:
    def test_setitem_enters_the_window(self, storage):
        rb = build("buffer", storage=storage, screening=True)
        rb[3] = items(1, 2, start=3)[0]
        rb[torch.tensor([-1 if storage == "list" else 89, 5])] = items(2, 2)
        assert rb.window_size == NEW + 2  # slot 89 was in the window already
        assert set(torch.cat([rb.sample()["index"] for _ in range(30)]).tolist()) <= (
            NEW_SLOTS | {3, 5}
        )

    def test_setitem_past_the_length_is_not_sampleable(self):
        rb = ScreenedReplayBuffer(storage=LazyTensorStorage(50), batch_size=2, min_window=1)
        rb.extend(items(10, 0))
        rb.mark_change()
        rb[slice(20, 30)] = items(10, 1)  # beyond len(rb): TorchRL does not sample there
        assert rb.window_size == 0 and len(rb) == 10

    @pytest.mark.skip(
        reason="rb[i] = ... in a plain TensorDictReplayBuffer never reaches its sampler "
        "(TorchRL writes straight to the storage); ScreenedReplayBuffer follows it"
    )
    def test_setitem_with_a_bare_sampler(self):
        """Documented limitation, not a contract of ours."""


class TestRefusals:
    def test_capacity_that_does_not_match_the_storage(self):
        with pytest.raises(ValueError, match=r"capacity=50.*max_size=100"):
            ScreenedReplayBuffer(storage=LazyTensorStorage(100), sampler=ChangePointSampler(50))
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(100), sampler=ChangePointSampler(50), batch_size=4
        )
        rb.extend(items(10, 0))
        with pytest.raises(ValueError, match=r"capacity=50.*max_size=100"):
            rb.sampler.mark_change(storage=rb.storage)
        with pytest.raises(ValueError, match="capacity=50"):
            rb.sample()

    def test_ndim_2_storage_refused_at_mark_change_before_any_write(self, component):
        storage = LazyTensorStorage(20, ndim=2)
        if component == "buffer":
            rb = ScreenedReplayBuffer(storage=storage, batch_size=4)
        else:
            rb = TensorDictReplayBuffer(storage=storage, sampler=ChangePointSampler())
        rb.extend(TensorDict({"x": torch.zeros(2, 5)}, [2, 5]))
        assert rb.sample(4).shape == (4,)  # uniform sampling works, as RandomSampler
        with pytest.raises(ValueError, match="ndim=2"):
            mark_change(rb)
        assert len(rb) == 10 and not rb.sampler.screening

    def test_storage_and_sampler_factories(self):
        rb = ScreenedReplayBuffer(
            storage=functools.partial(LazyTensorStorage, 40),
            sampler=functools.partial(ChangePointSampler, min_window=2),
            batch_size=4,
        )
        rb.extend(items(40, 0))
        rb.mark_change()
        rb.extend(items(2, 1))
        assert rb.sampler.capacity == 40 and (rb.sample()["tag"] == 1).all()

    def test_another_sampler_is_refused_naming_it(self):
        for sampler in (RandomSampler, RandomSampler()):  # the class, or an instance
            with pytest.raises(TypeError, match=r"must be a ChangePointSampler.*RandomSampler"):
                ScreenedReplayBuffer(storage=LazyTensorStorage(10), sampler=sampler)
        # a factory is only called when the buffer initialises: refused there, before writing
        with pytest.raises(TypeError, match=r"must be a ChangePointSampler.*RandomSampler"):
            ScreenedReplayBuffer(storage=LazyTensorStorage(10), sampler=lambda: RandomSampler())
        rb = ScreenedReplayBuffer(
            storage=LazyTensorStorage(10), sampler=lambda: RandomSampler(), delayed_init=True
        )
        with pytest.raises(TypeError, match=r"must be a ChangePointSampler.*RandomSampler"):
            rb.extend(items(2, 0))

    def test_loading_a_state_of_another_capacity(self):
        small = build("buffer", capacity=100, screening=True)
        other = ScreenedReplayBuffer(storage=LazyTensorStorage(200))
        with pytest.raises(ValueError, match=r"capacity=100.*capacity=200"):
            other.sampler.load_state_dict(small.sampler.state_dict())


class TestCompile:
    """TorchRL's compilable buffer: ``extend`` + ``sample`` under ``torch.compile``, no recompiles.

    The window's size changes at every write; it must stay host-side bookkeeping, not a value
    torch.compile guards on (which recompiled at each call, 48 times in TorchRL's own test).
    """

    def test_extend_and_sample_do_not_recompile(self, screening):
        from torch._dynamo import config as dynamo_config

        torch._dynamo.reset()
        sampler = ChangePointSampler()
        if screening:
            sampler.mark_change()
        rb = ReplayBuffer(
            storage=LazyTensorStorage(1100, compilable=True),
            sampler=sampler,
            writer=RoundRobinWriter(compilable=True),
            batch_size=3,
            compilable=True,
        )
        data = torch.randn(100, 1)

        @torch.compile(backend="eager")  # dynamo's guards are the same on every backend
        def extend_and_sample(x):
            rb.extend(x)
            return rb.sample()

        for _ in range(3):  # TorchRL's test lets the first three calls compile
            extend_and_sample(data)
        with dynamo_config.patch(error_on_recompile=True):
            for _ in range(7):
                out = extend_and_sample(data)
        assert out.shape == (3, 1) and sampler.window_size == (1000 if screening else 0)
