"""ace_torchrl.compat: the same behaviour on every supported torchrl (0.11-0.15)."""

from __future__ import annotations

import importlib.metadata as md
import math

import pytest
import torch
import torchrl.collectors
import torchrl.data
import torchrl.objectives
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, RandomSampler, SamplerWithoutReplacement

from ace_torchrl import compat
from ace_torchrl.compat import Collector, TensorDictReplayBuffer
from ace_torchrl.data import ChangePointSampler, ScreenedReplayBuffer
from ace_torchrl.envs import make_tag_env


def _items(n: int, value: float) -> TensorDict:
    return TensorDict({"x": torch.full((n,), value)}, [n])


class TestVersion:
    def test_release_parses_local_and_dev_versions(self):
        assert compat._release("0.15.0") == (0, 15, 0)
        assert compat._release("2.14.1+cu130") == (2, 14, 1)
        assert compat._release("0.11.0.dev20251201") == (0, 11, 0)
        assert compat._release("1.2rc1") == (1,)

    def test_installed_torchrl_is_in_the_supported_range(self):
        assert compat._release(md.version("torchrl")) == compat.TORCHRL_VERSION
        assert (0, 11) <= compat.TORCHRL_VERSION < (0, 16)

    def test_flags_match_the_installed_torchrl(self):
        assert (compat.TORCHRL_VERSION >= (0, 13)) == compat.HAS_AUTO_REGISTER_POLICY_TRANSFORMS
        assert hasattr(torchrl.data.ReplayBuffer, "can_sample") == compat.HAS_BUFFER_CAN_SAMPLE


class TestCollector:
    def test_is_torchrls_collector(self):
        assert issubclass(Collector, torchrl.collectors.Collector)

    @pytest.mark.parametrize("flag", [None, False])
    def test_takes_auto_register_false_on_every_release(self, flag):
        env = make_tag_env("vmas", num_envs=2, seed=0)
        collector = Collector(
            env, None, frames_per_batch=50, total_frames=50, auto_register_policy_transforms=flag
        )
        batch = next(iter(collector))
        collector.shutdown()
        assert tuple(batch.batch_size) == (2, 25)

    @pytest.mark.skipif(compat.HAS_AUTO_REGISTER_POLICY_TRANSFORMS, reason="torchrl >= 0.13")
    def test_refuses_auto_register_true_where_torchrl_cannot(self):
        env = make_tag_env("vmas", num_envs=2, seed=0)
        with pytest.raises(ValueError, match=r"auto_register_policy_transforms=True needs"):
            Collector(
                env,
                None,
                frames_per_batch=50,
                total_frames=50,
                auto_register_policy_transforms=True,
            )


class TestCanSample:
    def test_plain_sampler_needs_only_data(self):
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(10), sampler=RandomSampler(), batch_size=4
        )
        assert not rb.can_sample()
        rb.extend(_items(1, 0.0))
        assert rb.can_sample()
        assert rb.can_sample(8)

    def test_asks_the_sampler(self):
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(100), sampler=ChangePointSampler(100), batch_size=4
        )
        rb.extend(_items(50, 0.0))
        rb.sampler.mark_change()
        rb.extend(_items(3, 1.0))
        assert not rb.can_sample()  # 3 post-change items < one batch
        rb.extend(_items(1, 1.0))
        assert rb.can_sample()
        assert float(rb.sample()["x"].min()) == 1.0

    def test_without_a_batch_size_names_it(self):
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10))
        with pytest.raises(RuntimeError, match="batch_size not specified"):  # as torchrl 0.15
            rb.can_sample()

    def test_is_torchrls_own_where_torchrl_has_it(self):
        own = compat.TensorDictReplayBuffer is torchrl.data.TensorDictReplayBuffer
        assert own == compat.HAS_BUFFER_CAN_SAMPLE

    @pytest.mark.parametrize("buffer", [TensorDictReplayBuffer, ScreenedReplayBuffer])
    def test_a_delayed_init_buffer_is_initialised_first(self, buffer):
        # torchrl 0.11's shim read the sampler before the buffer had built it (AttributeError)
        rb = buffer(storage=LazyTensorStorage(10), batch_size=2, delayed_init=True)
        assert not rb.can_sample()
        rb.extend(_items(3, 0.0))
        assert rb.can_sample()

    def test_drop_last_needs_a_whole_batch(self):
        # the shim said True with 3 items for a batch of 4, then sample() raised
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(10),
            sampler=SamplerWithoutReplacement(drop_last=True),
            batch_size=4,
        )
        rb.extend(_items(3, 0.0))
        assert not rb.can_sample()
        assert rb.can_sample(3)
        rb.extend(_items(1, 0.0))
        assert rb.can_sample()
        assert rb.sample()["x"].shape == (4,)

    def test_the_shim_refuses_what_it_cannot_answer(self):
        """A SliceSampler's answer counts trajectories (torchrl >= 0.14): the shim refused
        nothing and said True for two 3-step trajectories, then sample() raised."""

        class Shimmed(compat._CanSample, torchrl.data.TensorDictReplayBuffer):
            pass

        rb = Shimmed(
            storage=LazyTensorStorage(10),
            sampler=torchrl.data.SliceSampler(num_slices=2, traj_key="t"),
            batch_size=20,
        )
        rb.extend(TensorDict({"t": torch.tensor([0, 0, 0, 1, 1, 1])}, [6]))
        if compat.HAS_BUFFER_CAN_SAMPLE:  # torchrl's sampler answers: no 10-step slice
            assert not rb.can_sample()
        else:
            with pytest.raises(NotImplementedError, match=r"SliceSampler needs torchrl >= 0.14"):
                rb.can_sample()

    @pytest.mark.skipif(not compat.HAS_BUFFER_CAN_SAMPLE, reason="needs torchrl's can_sample")
    @pytest.mark.parametrize("stored", [0, 3, 4])
    @pytest.mark.parametrize(
        "sampler", [RandomSampler, SamplerWithoutReplacement, lambda: ChangePointSampler(10)]
    )
    @pytest.mark.parametrize("delayed_init", [False, True])
    def test_the_shim_answers_as_torchrl(self, sampler, stored, delayed_init):
        """Where torchrl has its own can_sample, the shim (used before 0.14) agrees with it."""

        class Shimmed(compat._CanSample, torchrl.data.TensorDictReplayBuffer):
            pass

        answers = []
        for cls in (Shimmed, torchrl.data.TensorDictReplayBuffer):
            rb = cls(
                storage=LazyTensorStorage(10),
                sampler=sampler(),
                batch_size=4,
                delayed_init=delayed_init,
            )
            if stored:
                rb.extend(_items(stored, 0.0))
            answers.append((rb.can_sample(), rb.can_sample(3)))
        assert answers[0] == answers[1]


class TestWandbLogger:
    @pytest.mark.skipif(compat.TORCHRL_VERSION >= (0, 15), reason="torchrl >= 0.15 can do it")
    def test_refuses_log_env_packages_where_torchrl_cannot(self, tmp_path):
        with pytest.raises(ValueError, match=r"log_env_packages=True needs torchrl >= 0.15"):
            compat.WandbLogger("x", offline=True, save_dir=str(tmp_path), log_env_packages=True)


@pytest.mark.skipif(not compat.HAS_TORCHRL_EXTENSION, reason="torchrl's C++ extension absent")
def test_extension_flag_means_prioritized_sampling_works():
    rb = torchrl.data.TensorDictPrioritizedReplayBuffer(
        alpha=0.6, beta=0.4, storage=LazyTensorStorage(16), batch_size=4
    )
    rb.extend(_items(8, 0.0))
    assert rb.sample()["x"].shape == (4,)


class TestExpandLike:
    CASES = (((4,), (4, 3)), ((4, 1), (4, 3)), ((4, 3, 1), (4, 3)), ((4, 1, 1), (4,)))

    @pytest.mark.parametrize(("mask", "loss"), CASES)
    def test_broadcasts_as_torchrl(self, mask, loss):
        mask = torch.arange(math.prod(mask), dtype=torch.float).reshape(mask)
        out = compat.expand_like(mask, loss)
        assert out.shape == loss
        expand = getattr(torchrl.objectives.LossModule, "_expand_loss_mask", None)
        if expand is not None:  # torchrl >= 0.14 has its own: the same answer
            assert torch.equal(out, expand(mask, torch.zeros(loss)))

    def test_refuses_a_mask_with_more_dimensions_than_the_loss(self):
        # torch's bare "expand" RuntimeError before; torchrl's ValueError and reason now
        with pytest.raises(ValueError, match=r"more non-singleton dimensions than the loss"):
            compat.expand_like(torch.ones(4, 3, 2), (4, 3))
