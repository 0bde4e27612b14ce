"""PackTransitions: exact round trips of every dtype, flags as bits, padding not stored."""

from __future__ import annotations

import re

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from ace_torchrl.data import PackTransitions
from ace_torchrl.envs import make_tag_env
from ace_torchrl.modules import JOINT, JointActor, JointLayout, JointPolicy


def transitions(n: int, seed: int = 0) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 3, 4, generator=gen)
    obs[:, 2, 3:] = 0.0  # padding
    return TensorDict(
        {
            "obs": obs,
            "phase": torch.randint(0, 5, (n, 1), generator=gen),
            "next": {
                "done": torch.rand(n, 3, 1, generator=gen) > 0.5,
                "terminated": torch.rand(n, 30, generator=gen) > 0.7,  # more than 24 bits
                "reward": torch.randn(n, 3, 1, generator=gen),
            },
        },
        [n],
    )


def buffer(**kwargs) -> TensorDictReplayBuffer:
    return TensorDictReplayBuffer(
        storage=LazyTensorStorage(100), transform=PackTransitions(**kwargs)
    )


MASK = torch.ones(3, 4, dtype=torch.bool)
MASK[2, 3:] = False


@pytest.mark.parametrize("zeros", [None, {"obs": MASK}], ids=["plain", "zeros"])
def test_round_trip_is_exact_for_every_dtype(zeros):
    rb = buffer(zeros=zeros)
    data = transitions(50)
    rb.extend(data)
    index = torch.arange(50)
    out = rb.transform(rb.storage.get(index))
    for key in data.keys(True, True):
        assert out.get(key).dtype == data.get(key).dtype, key
        assert torch.equal(out.get(key), data.get(key)), key


def test_flags_are_bits_and_padding_is_not_stored():
    plain, lean = buffer(), buffer(zeros={"obs": MASK})
    data = transitions(10)
    plain.extend(data)
    lean.extend(data)
    # obs 12 + phase 1 + reward 3 floats, 33 flags in 2 floats; the lean one drops 1 padding
    assert plain.transform[0].width == 12 + 1 + 3 + 2
    assert lean.transform[0].width == plain.transform[0].width - 1
    assert lean.storage._storage["packed"].shape[-1] == lean.transform[0].width


def test_non_zero_padding_is_refused():
    rb = buffer(zeros={"obs": MASK})
    data = transitions(4)
    data["obs"][0, 2, 3] = 1.0
    with pytest.raises(ValueError, match="non-zero where its zeros mask says zero"):
        rb.extend(data)


def test_a_mask_of_the_wrong_shape_is_refused():
    with pytest.raises(ValueError, match="zeros"):
        buffer(zeros={"obs": torch.ones(3, 5, dtype=torch.bool)}).extend(transitions(4))


def test_state_round_trip_and_the_earlier_one_float_per_flag_state():
    rb = buffer(zeros={"obs": MASK})
    rb.extend(transitions(20))
    fresh = PackTransitions()
    fresh.load_state_dict(rb.transform[0].state_dict())
    assert fresh.width == rb.transform[0].width
    torch.testing.assert_close(
        fresh(rb.storage.get(torch.arange(20)))["obs"], transitions(20)["obs"]
    )
    # a state saved before bit-packing: one float per flag, no zeros
    old = PackTransitions()
    layout = [("flag", (2,), torch.bool), ("x", (1,), torch.float32)]
    old.set_extra_state({"layout": layout, "packed_key": "packed"})
    packed = TensorDict({"packed": torch.tensor([[1.0, 0.0, 3.5]])}, [1])
    out = old(packed)
    assert out["flag"].tolist() == [[True, False]] and out["x"].item() == 3.5


def test_joint_layout_padding_masks_drop_the_observation_padding():
    env = make_tag_env("vmas", num_envs=4, seed=0)
    layout = JointLayout.from_env(env)
    with torch.no_grad():
        joint = layout.joint_transitions(env.rollout(5, JointPolicy(JointActor(layout))))
    joint = joint.reshape(-1)
    plain, lean = buffer(), buffer(zeros=layout.padding_masks())
    plain.extend(joint)
    lean.extend(joint)
    padding = 2 * int((~layout.obs_mask).sum())
    assert lean.transform[0].width == plain.transform[0].width - padding
    out = lean.transform(lean.storage.get(torch.arange(20)))
    for key in joint.keys(True, True):
        assert torch.equal(out.get(key), joint.get(key)), key
    assert out[JOINT, "observation"].shape == (20, 6, 24)


def test_one_item_by_int_index_with_scalar_leaves():
    """``rb[1]`` returns the item without a batch dimension, as ``rb[[1]][0]``; per-item
    scalars (a reward of shape ``[]``, a flag) unpack too."""
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), transform=PackTransitions())
    gen = torch.Generator().manual_seed(0)
    data = TensorDict(
        {
            "obs": torch.randn(4, 3, generator=gen),
            "reward": torch.randn(4, generator=gen),
            "done": torch.tensor([True, False, True, False]),
        },
        [4],
    )
    rb.extend(data)
    one, row = rb[1], rb[[1]][0]
    assert one.batch_size == () and one["reward"].shape == () and one["done"].shape == ()
    for key in ("obs", "reward", "done"):
        assert torch.equal(one[key], row[key]) and torch.equal(one[key], data[1][key])


def test_float64_leaves_round_trip_exactly_in_float64_rows():
    rb = buffer()
    data = transitions(20)
    data["obs"] = data["obs"].double() / 3  # no float32 holds these exactly
    data["phase"][1] = 2**24 + 1  # nor this integer
    rb.extend(data)
    assert rb.storage._storage["packed"].dtype == torch.float64  # float32 before: rounded
    out = rb.transform(rb.storage.get(torch.arange(20)))
    for key in data.keys(True, True):
        assert out.get(key).dtype == data.get(key).dtype, key
        assert torch.equal(out.get(key), data.get(key)), key
    restored = PackTransitions()
    restored.load_state_dict(rb.transform[0].state_dict())
    assert torch.equal(restored(rb.storage.get(torch.arange(20)))["obs"], data["obs"])


def test_leaves_a_row_cannot_hold_are_refused_before_anything_is_stored():
    rb = buffer()
    data = transitions(4)
    data["obs"] = data["obs"].to(torch.complex64)
    with pytest.raises(TypeError, match=r"'obs' is torch\.complex64"):
        rb.extend(data)
    assert len(rb) == 0
    rb = buffer()
    data = transitions(4)
    data["phase"][1] = 2**24 + 1  # the first integer float32 rounds
    with pytest.raises(ValueError, match=r"'phase' holds an integer beyond 16777216"):
        rb.extend(data)
    assert len(rb) == 0
    data["phase"][1] = 2**24  # still exact
    rb.extend(data)
    assert rb.transform(rb.storage.get(torch.arange(4)))["phase"][1].item() == 2**24


def test_an_extend_with_other_leaves_than_the_first_is_refused():
    rb = buffer()
    rb.extend(transitions(4))
    extra = transitions(4)
    extra["next", "truncated"] = torch.zeros(4, 1, dtype=torch.bool)
    with pytest.raises(KeyError, match=r"new: \[\('next', 'truncated'\)\]"):
        rb.extend(extra)  # silently dropped before
    with pytest.raises(KeyError, match=r"missing: \['phase'\]"):
        rb.extend(transitions(4).exclude("phase"))
    assert len(rb) == 4


@pytest.mark.parametrize(
    ("key", "value", "dtype"),
    [
        ("phase", torch.full((4, 1), 2.5), "torch.float32"),  # was truncated to 2
        (("next", "done"), torch.full((4, 3, 1), 2), "torch.int64"),  # flipped a neighbour bit
        ("obs", torch.zeros(4, 3, 4, dtype=torch.float64), "torch.float64"),  # was rounded
    ],
)
def test_an_extend_with_other_dtypes_than_the_first_is_refused(key, value, dtype):
    rb = buffer()
    rb.extend(transitions(4))
    other = transitions(4)
    other.set(key, value)
    with pytest.raises(TypeError, match=re.escape(f"{key!r} is {dtype}, the layout")):
        rb.extend(other)
    assert len(rb) == 4


def test_a_batch_sampled_from_another_buffer_reads_back_with_this_buffers_index():
    """Its "index" (the other buffer's slots) was packed, and `rb[i]` returned it in place of
    this buffer's own slots (a prioritized buffer would update the wrong ones)."""
    src = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=8)
    src.extend(TensorDict({"obs": torch.arange(100.0) + 1000}, [100]))
    batch = src.sample()
    assert batch["index"].max() > 7  # slots this 10-slot buffer does not have
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(10), batch_size=4, transform=PackTransitions()
    )
    rb.extend(batch)
    out = rb[torch.arange(8)]
    assert out["index"].tolist() == list(range(8))
    assert torch.equal(out["obs"], batch["obs"])
    assert [k for k, _, _ in rb.transform[0]._layout] == ["obs"]


def test_a_groups_own_batch_dims_come_back_and_survive_the_state():
    """TorchRL's multi-agent layout, a group ``[B, n_agents]``: unpacked, the group came back
    ``[B]``, so per-agent operations (``unbind(1)``) failed or acted on another dimension."""
    gen = torch.Generator().manual_seed(0)
    data = TensorDict(
        {
            "agents": TensorDict(
                {"obs": torch.randn(6, 3, 4, generator=gen), "inner": {"x": torch.ones(6, 3, 2)}},
                [6, 3],
            ),
            "next": {"agents": TensorDict({"reward": torch.randn(6, 3, 1, generator=gen)}, [6, 3])},
        },
        [6],
    )
    data["agents", "inner"].batch_size = [6, 3, 2]  # a group inside a group, deeper still
    rb = buffer()
    rb.extend(data)
    back = rb.storage.get(torch.arange(6))
    back = rb.transform[0](back)
    assert back["agents"].batch_size == (6, 3) and back["next", "agents"].batch_size == (6, 3)
    assert back["agents", "inner"].batch_size == (6, 3, 2) and back["next"].batch_size == (6,)
    assert (back.exclude("index") == data).all()
    fresh = PackTransitions()
    fresh.load_state_dict(rb.transform[0].state_dict())
    assert fresh(rb.storage.get(torch.arange(6)))["next", "agents"].batch_size == (6, 3)
    assert len(rb.sample(4)["agents"].unbind(1)) == 3
