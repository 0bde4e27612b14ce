"""Experience Screening: ChangePointSampler and ScreenedReplayBuffer."""

from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    RandomSampler,
)

from ace_torchrl.compat import TensorDictReplayBuffer
from ace_torchrl.data import ChangePointSampler, ScreenedReplayBuffer, WindowTooSmallError
from ace_torchrl.envs import make_tag_env

STORAGES = {"tensor": LazyTensorStorage, "memmap": LazyMemmapStorage}


def data(n: int, tag: float, start: int = 0) -> TensorDict:
    """``n`` transitions marked with ``tag`` and a running id, with a nested group."""
    ids = torch.arange(start, start + n, dtype=torch.float32)
    return TensorDict(
        {
            "tag": torch.full((n,), float(tag)),
            "id": ids,
            "agent": TensorDict(
                {"observation": ids[:, None, None].expand(n, 3, 4).clone()}, [n, 3]
            ),
            "next": {"agent": TensorDict({"reward": torch.zeros(n, 3, 1)}, [n, 3])},
        },
        [n],
    )


def make_rb(storage: str = "tensor", capacity: int = 100, batch: int = 16, seed: int = 0, **kw):
    gen = torch.Generator().manual_seed(seed)
    return ScreenedReplayBuffer(
        storage=STORAGES[storage](capacity), batch_size=batch, generator=gen, **kw
    )


@pytest.fixture(params=sorted(STORAGES))
def storage(request) -> str:
    return request.param


class TestBeforeAnyChange:
    def test_is_exactly_random_sampler(self, storage):
        ours = make_rb(storage, seed=3)
        ref = TensorDictReplayBuffer(
            storage=STORAGES[storage](100),
            sampler=RandomSampler(),
            batch_size=16,
            generator=torch.Generator().manual_seed(3),
        )
        for rb in (ours, ref):
            rb.extend(data(70, 0))
        for _ in range(5):
            a, b = ours.sample(), ref.sample()
            torch.testing.assert_close(a["index"], b["index"])
            assert set(a.keys(True)) == set(b.keys(True))  # no extra key in the batch
        assert not ours.screening and ours.window_size == 0


class TestScreening:
    def test_only_post_change_slots_uniformly(self, storage):
        rb = make_rb(storage, capacity=200, batch=64, min_window=8, screened_key="screened")
        rb.extend(data(150, 0))
        rb.mark_change()
        rb.extend(data(20, 1, start=150))
        counts = torch.zeros(200)
        for _ in range(200):
            batch = rb.sample()
            assert (batch["tag"] == 1).all() and batch["screened"].all()
            assert (batch["agent", "observation"][:, :, 0] == batch["id"][:, None]).all()
            counts += torch.bincount(batch["index"], minlength=200)
        window = counts[150:170]
        assert counts[:150].sum() == 0 and counts[170:].sum() == 0
        # 12,800 draws over 20 slots: 640 each in expectation; a seeded, loose uniformity check
        assert window.min() > 640 * 0.8 and window.max() < 640 * 1.2

    def test_wrap_around_of_the_circular_writer(self, storage):
        rb = make_rb(storage, capacity=100, batch=8)
        rb.extend(data(130, 0))  # full, cursor at 30
        rb.mark_change()
        rb.extend(data(50, 1, start=130))  # slots 30..79
        idx = torch.cat([rb.sample()["index"] for _ in range(50)])
        assert idx.min() >= 30 and idx.max() <= 79
        rb.extend(data(40, 1, start=180))  # slots 80..99 then 0..19: still inside the window
        batch = torch.cat([rb.sample()["tag"] for _ in range(50)])
        assert (batch == 1).all() and rb.window_size == 90

    def test_storage_not_full_yet(self, storage):
        rb = make_rb(storage, capacity=1000, batch=4)
        rb.extend(data(20, 0))
        rb.mark_change()
        rb.extend(data(10, 1, start=20))
        idx = torch.cat([rb.sample()["index"] for _ in range(40)])
        assert set(idx.tolist()) == set(range(20, 30))

    def test_ends_once_the_storage_is_overwritten(self, storage):
        rb = make_rb(storage, capacity=100, batch=8, screened_key="screened")
        rb.extend(data(100, 0))
        rb.mark_change()
        rb.extend(data(99, 1, start=100))
        assert rb.screening and rb.window_size == 99
        rb.extend(data(1, 1, start=199))
        assert not rb.screening and rb.window_size == 0
        batch = rb.sample()
        assert not batch["screened"].any() and (batch["tag"] == 1).all()  # D is all new
        assert len(rb) == 100

    def test_one_write_larger_than_the_storage_ends_it_too(self):
        rb = make_rb(capacity=50, batch=8)
        rb.extend(data(50, 0))
        rb.mark_change()
        rb.extend(data(120, 1))
        assert not rb.screening

    def test_new_change_restarts_the_window_mid_screening(self, storage):
        rb = make_rb(storage, capacity=100, batch=4)
        rb.extend(data(40, 0))
        rb.mark_change()
        rb.extend(data(30, 1, start=40))
        rb.mark_change()
        assert rb.screening and rb.window_size == 0 and not rb.can_sample()
        rb.extend(data(5, 2, start=70))
        assert (torch.cat([rb.sample()["tag"] for _ in range(20)]) == 2).all()
        assert rb.sampler.num_changes == 2

    def test_add_single_transitions(self):
        rb = make_rb(capacity=10, batch=2)
        rb.extend(data(5, 0))
        rb.mark_change()
        rb.add(data(1, 1)[0])
        rb.add(data(1, 1)[0])
        assert rb.window_size == 2 and (rb.sample()["tag"] == 1).all()

    def test_empty_resets(self):
        rb = make_rb(capacity=10, batch=2)
        rb.extend(data(5, 0))
        rb.mark_change()
        rb.empty()
        assert not rb.screening and len(rb) == 0


class TestMinWindow:
    def test_default_is_the_batch_size(self):
        rb = make_rb(capacity=100, batch=16)
        rb.extend(data(50, 0))
        rb.mark_change()
        rb.extend(data(15, 1))
        assert not rb.can_sample()
        with pytest.raises(
            WindowTooSmallError, match=r"only 15 transition\(s\).*min_window=16.*can_sample\(\)"
        ):
            rb.sample()
        rb.extend(data(1, 1))
        assert rb.can_sample() and (rb.sample()["tag"] == 1).all()

    def test_explicit_min_window(self):
        rb = make_rb(capacity=100, batch=16, min_window=4)
        rb.extend(data(50, 0))
        rb.mark_change()
        rb.extend(data(4, 1))
        batch = rb.sample()  # 16 draws with replacement from 4 slots
        assert batch.shape == (16,) and set(batch["index"].tolist()) <= {50, 51, 52, 53}

    def test_plain_torchrl_buffer_with_the_sampler(self):
        sampler = ChangePointSampler(min_window=2)
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(30), sampler=sampler, batch_size=8)
        rb.extend(data(30, 0))
        sampler.mark_change()
        rb.extend(data(3, 1))
        assert rb.can_sample() and (rb.sample()["tag"] == 1).all()
        rb.extend(data(27, 1))  # capacity learned from the storage at the first sample
        assert not sampler.screening


class TestState:
    @staticmethod
    def _mid_screening(storage):
        rb = make_rb(storage, capacity=100, batch=8, seed=5)
        rb.extend(data(130, 0))
        rb.mark_change()
        rb.extend(data(25, 1, start=130))
        rb.sample()
        return rb

    @staticmethod
    def _assert_same_future(a, b):
        for step in range(6):
            sa, sb = a.sample(), b.sample()
            torch.testing.assert_close(sa, sb)
            a.extend(data(20, 2, start=1000 + 20 * step))
            b.extend(data(20, 2, start=1000 + 20 * step))
            assert (a.screening, a.window_size) == (b.screening, b.window_size)
        assert not a.screening  # 25 + 120 > 100: screening ended on both at the same write

    def test_state_dict_round_trip_mid_screening(self, storage):
        rb = self._mid_screening(storage)
        fresh = make_rb(storage, capacity=100, batch=8, seed=99)
        fresh.load_state_dict(rb.state_dict())
        assert fresh.screening and fresh.window_size == 25
        assert fresh.sampler.state_dict()["window"].tolist() == list(range(30, 55))
        self._assert_same_future(rb, fresh)

    def test_dumps_loads_round_trip_mid_screening(self, storage, tmp_path):
        rb = self._mid_screening(storage)
        rb.dumps(tmp_path / "rb")
        fresh = make_rb(storage, capacity=100, batch=8, seed=99)
        fresh.loads(tmp_path / "rb")
        assert fresh.screening and fresh.window_size == 25
        self._assert_same_future(rb, fresh)

    @pytest.mark.parametrize("how", ["state_dict", "dumps"])
    def test_a_scattered_window_comes_back_in_its_order(self, tmp_path, how):
        """The window is an ordered list that draws index into; loading it sorted it, so a
        reloaded buffer drew other transitions from the same random numbers."""
        rb = make_rb(capacity=10, batch=4, seed=0, min_window=1)
        rb.extend(data(10, 0))
        rb.mark_change()
        for slot in (7, 8, 9, 0, 1, 5):  # scattered writes (rb[i] = ...): not one run
            rb[slot] = data(1, 1, start=100 + slot)[0]
        rb[torch.tensor([3, 2, 3])] = data(3, 1, start=200)  # one call: each slot once, first
        assert rb.sampler.state_dict()["window"].tolist() == [7, 8, 9, 0, 1, 5, 3, 2]
        fresh = make_rb(capacity=10, batch=4, seed=0, min_window=1)
        if how == "state_dict":
            fresh.load_state_dict(rb.state_dict())
        else:
            rb.dumps(tmp_path / "rb")
            fresh.loads(tmp_path / "rb")
        assert fresh.sampler.state_dict()["window"].tolist() == [7, 8, 9, 0, 1, 5, 3, 2]
        for _ in range(3):
            torch.testing.assert_close(rb.sample(), fresh.sample())

    def test_dumps_loads_before_any_change(self, tmp_path):
        rb = make_rb(capacity=50)
        rb.extend(data(10, 0))
        rb.dumps(tmp_path / "rb")
        fresh = make_rb(capacity=50)
        fresh.loads(tmp_path / "rb")
        assert not fresh.screening and len(fresh) == 10


def test_real_multi_agent_batches_from_the_env():
    env = make_tag_env("vmas", num_envs=8, seed=0)
    rb = make_rb(capacity=8 * 25 * 3, batch=32)
    rb.extend(env.rollout(25).reshape(-1))
    rb.mark_change()
    env.set_phase(0)
    new = env.rollout(25)
    new["step_count"] += 1000  # mark the post-change transitions
    rb.extend(new.reshape(-1))
    batch = rb.sample()
    assert (batch["step_count"] >= 1000).all()
    assert batch["agent", "observation"].shape == (32, 3, 22)
    assert batch["next", "adversary", "reward"].shape == (32, 3, 1)


class TestBadInput:
    @pytest.mark.parametrize(
        "kw, name",
        [
            ({"min_window": 0}, "min_window"),
            ({"capacity": -5}, "capacity"),
            ({"min_window": 2.5}, "min_window"),
        ],
    )
    def test_sampler_arguments(self, kw, name):
        with pytest.raises(ValueError, match=name):
            ChangePointSampler(**kw)

    def test_a_min_window_the_storage_can_never_hold_is_refused(self):
        """A window holds at most capacity - 1 transitions (screening ends once every slot is
        rewritten): with min_window >= capacity screening skipped every update, unsaid."""
        with pytest.raises(ValueError, match=r"min_window=10 is not less than.*capacity 10"):
            ChangePointSampler(10, min_window=10)
        with pytest.raises(ValueError, match=r"min_window=10 is not less than.*capacity 10"):
            make_rb(capacity=10, batch=4, min_window=10)  # the capacity read from the storage
        make_rb(capacity=10, batch=4, min_window=9).extend(data(3, 0))  # capacity - 1 is fine

    @pytest.mark.parametrize("plain", [False, True])
    def test_a_batch_the_window_can_never_hold_is_warned_of(self, plain):
        """The batch size is min_window's default, and such a buffer works as TorchRL's
        before a change (TorchRL's own tests use them): warned of, once, when screening."""
        if plain:
            sampler = ChangePointSampler()
            rb = TensorDictReplayBuffer(
                storage=LazyTensorStorage(10), sampler=sampler, batch_size=10
            )
        else:
            rb = make_rb(capacity=10, batch=10)
        rb.extend(data(10, 0))
        assert rb.sample().shape == (10,)  # uniform before a change, as RandomSampler
        rb.sampler.mark_change()
        rb.extend(data(3, 1))
        with pytest.warns(
            UserWarning,
            match=r"the batch size \(min_window's default\)=10 is not less than the storage's capacity 10",
        ):
            assert not rb.can_sample()
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert not rb.can_sample()  # once
        rb.extend(data(7, 1))
        assert not rb.sampler.screening and rb.sample().shape == (10,)

    def test_buffer_wants_a_change_point_sampler(self):
        with pytest.raises(TypeError, match="sampler must be a ChangePointSampler"):
            ScreenedReplayBuffer(storage=LazyTensorStorage(10), sampler=RandomSampler())
        with pytest.raises(ValueError, match="min_window must be an int >= 1"):
            ScreenedReplayBuffer(storage=LazyTensorStorage(10), min_window=0)

    def test_multi_dimensional_storage_refused(self):
        sampler = ChangePointSampler(100)
        sampler.mark_change()
        with pytest.raises(ValueError, match="ndim=1"):
            sampler.extend(torch.zeros(4, 2, dtype=torch.long))
        assert not sampler.screening  # not left screening a window that can never grow

    def test_a_change_marked_before_an_ndim_2_storage_was_seen_is_refused_cleanly(self):
        """The plain buffer's sampler took the change, then every extend wrote its rows and
        raised, and every draw was a WindowTooSmallError: screening stuck for good."""
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(40, ndim=2),
            sampler=ChangePointSampler(min_window=1),
            batch_size=8,
        )
        rb.extend(TensorDict({"x": torch.zeros(4, 5)}, [4, 5]))
        rb.sampler.mark_change()  # the storage not seen yet: taken
        with pytest.raises(ValueError, match="ndim=1"):
            rb.extend(TensorDict({"x": torch.ones(4, 5)}, [4, 5]))
        assert not rb.sampler.screening
        assert rb.sample().shape == (8,)  # not screening: drawn from every row, as before
        with pytest.raises(ValueError, match="ndim=2"):
            rb.sampler.mark_change()  # the storage, seen now, is refused by name


def test_a_key_given_as_a_one_element_tuple_is_a_field_not_slots():
    """TorchRL reads ``rb[("tag",)] = ...`` as the key ``"tag"``: every item's field."""
    rb = make_rb(capacity=20, batch=8, min_window=1)
    rb.extend(data(20, 0))
    rb.mark_change()
    rb[("tag",)] = torch.ones(20)
    assert rb.window_size == 0 and (rb.storage.get(torch.arange(20))["tag"] == 1).all()
    rb[(torch.tensor([3, 4]),)] = data(2, 5)  # (slots,) are slots
    assert rb.window_size == 2 and (rb.sample()["tag"] == 5).all()


def test_a_capacity_read_from_the_storage_follows_a_new_storage():
    """``capacity=None`` reads the storage's; a new, larger storage is read again, as
    RandomSampler takes any storage. A capacity passed by the user still has to match."""
    sampler = ChangePointSampler(min_window=1)
    small, large = LazyTensorStorage(10), LazyTensorStorage(20)
    small.set(torch.arange(5), data(5, 0))
    large.set(torch.arange(15), data(15, 1))
    sampler.sample(small, 2)
    assert sampler.capacity == 10
    index, _ = sampler.sample(large, 64)
    assert sampler.capacity == 20 and int(index.max()) >= 10
    fixed = ChangePointSampler(10, min_window=1)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(20), sampler=fixed, batch_size=2)
    rb.extend(data(5, 0))
    with pytest.raises(ValueError, match=r"capacity=10\) does not match"):
        rb.sample()


def test_a_failed_check_fails_the_same_way_on_every_call():
    """TorchRL's _init consumes the components it was given: a second call must not build
    default ones and report those."""
    rb = ScreenedReplayBuffer(
        storage=LazyTensorStorage(10),
        sampler=ChangePointSampler(capacity=5),
        delayed_init=True,
        batch_size=2,
    )
    for _ in range(2):
        with pytest.raises(ValueError, match=r"capacity=5\) does not match"):
            rb.extend(data(3, 0))


def test_an_empty_draw_from_an_empty_window():
    """``sample(0)`` is an empty batch, as RandomSampler's, even right after a change."""
    rb = make_rb(capacity=20, batch=None)
    rb.extend(data(20, 0))
    rb.mark_change()
    assert rb.sample(0).batch_size == (0,)
