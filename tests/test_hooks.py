"""EnvChangeHook: fires each scheduled change exactly once, in a loop and on TorchRL's Trainer."""

from __future__ import annotations

from functools import partial
from types import SimpleNamespace

import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import SerialEnv
from torchrl.trainers import Trainer

from ace_torchrl.envs import ChangeSchedule, make_tag_env
from ace_torchrl.trainers import EnvChangeHook


class Recorder:
    def __init__(self):
        self.calls = []

    def set_phase(self, index):
        self.calls.append(("set_phase", index))

    def reset(self):
        self.calls.append(("reset",))


def test_fires_exactly_at_the_scheduled_episodes_once():
    env = Recorder()
    fired = []
    hook = EnvChangeHook(
        ChangeSchedule(100, (30, 60)), env, on_change=lambda p, e: fired.append((p, e))
    )
    for episodes in range(0, 101, 10):
        hook.step(episodes)
        hook.step(episodes)  # a repeated check never fires again
    assert fired == [(1, 30), (2, 60)]
    assert env.calls == [("set_phase", 1), ("set_phase", 2)]
    assert hook.phase == 2 and hook.next_change is None


def test_changes_passed_at_once_fire_in_order_and_reset_the_collector_once():
    env, collector = Recorder(), Recorder()
    order = []
    hook = EnvChangeHook(
        ChangeSchedule(100, (10, 20)),
        env,
        collector=collector,
        on_change=[lambda p, e: order.append(p)],
    )
    assert hook.step(50) == [1, 2]
    assert order == [1, 2] and collector.calls == [("reset",)]


def test_counts_episodes_from_batches():
    schedule = ChangeSchedule(20, (8,))
    env = make_tag_env("vmas", num_envs=4, seed=0, schedule=schedule)
    hook = EnvChangeHook(schedule, env)
    batch = env.rollout(25, break_when_any_done=False)
    hook.count(batch)
    assert hook.episodes == 4 and hook.step() == []
    hook.count(batch)
    assert hook.step() == [1] and env.phase == 1


def test_state_round_trip_never_fires_twice():
    env = Recorder()
    hook = EnvChangeHook(ChangeSchedule(100, (30, 60)), env)
    hook.step(40)
    restored_env = Recorder()
    restored = EnvChangeHook(ChangeSchedule(100, (30, 60)), restored_env)
    restored.load_state_dict(hook.state_dict())
    assert restored_env.calls == [("set_phase", 1)]  # the env is put back in phase 1
    assert restored.step(45) == [] and restored.step(60) == [2]
    with pytest.raises(ValueError, match="schedule"):
        EnvChangeHook(ChangeSchedule(100, (50,)), Recorder()).load_state_dict(hook.state_dict())


class PhasedRecorder(Recorder):
    """A Recorder that says its phase, as the package's envs do (``env.phase``)."""

    phase = 0

    def set_phase(self, index):
        super().set_phase(index)
        self.phase = index


def test_a_state_from_before_the_change_puts_a_changed_env_back_in_phase_0():
    """Rolling a live hook back to a pre-change state left its env in phase 1 (only a state
    with a fired change set the env's phase), and the change then fired a second time."""
    env, collector = PhasedRecorder(), Recorder()
    fired = []
    hook = EnvChangeHook(
        ChangeSchedule(100, (40,)), env, collector=collector, on_change=lambda p, e: fired.append(e)
    )
    hook.step(20)
    saved = hook.state_dict()
    hook.step(60)
    assert env.phase == 1 and fired == [60]
    hook.load_state_dict(saved)
    assert hook.phase == 0 and env.phase == 0 and collector.calls[-1] == ("reset",)
    calls = len(env.calls)
    fresh = EnvChangeHook(ChangeSchedule(100, (40,)), env)  # an env already in phase 0
    fresh.load_state_dict(saved)
    assert len(env.calls) == calls  # left alone: nothing to set, no reset


def test_a_resumed_hook_plays_the_first_batch_in_the_phase_it_had_reached():
    # a collector built before the load has reset its worlds in phase 0; without a reset
    # the first batch after the resume was played in the old phase
    schedule = ChangeSchedule(24, (8,))
    state = {"episodes": 12, "fired": [(1, 8)], "schedule": schedule.to_dict()}
    env = make_tag_env("vmas", num_envs=4, seed=0, schedule=schedule)
    collector = Collector(env, None, frames_per_batch=100, total_frames=-1)
    hook = EnvChangeHook(schedule, env, collector=collector)
    hook.load_state_dict(state)
    batch = next(iter(collector))
    assert batch["phase"].unique().tolist() == [1]
    collector.shutdown()


def test_bad_arguments():
    with pytest.raises(TypeError, match="schedule must be a ChangeSchedule"):
        EnvChangeHook((30,), Recorder())
    with pytest.raises(TypeError, match="env must have set_phase"):
        EnvChangeHook(ChangeSchedule(10, (5,)), object())
    with pytest.raises(ValueError, match="2 phases but env has 1"):
        EnvChangeHook(ChangeSchedule(10, (5,)), make_tag_env("vmas", num_envs=1, seed=0))


def test_bad_callbacks_done_keys_and_episodes_are_refused_up_front():
    """They were taken unchecked: a bad callback failed at the change, after the env had
    switched and the change was recorded, leaving the run half-switched."""
    schedule = ChangeSchedule(10, (5,))
    with pytest.raises(TypeError, match="on_change must be callables"):
        EnvChangeHook(schedule, Recorder(), on_change=[print, 1])
    with pytest.raises(TypeError, match="done_key must be a str or a tuple of str"):
        EnvChangeHook(schedule, Recorder(), done_key=("next", 3))
    hook = EnvChangeHook(schedule, Recorder(), done_key="done")
    for bad in (7.9, -5, True):
        with pytest.raises(ValueError, match="episodes must be an int >= 0"):
            hook.step(bad)
    assert hook.episodes == 0 and hook.fired == []


def test_a_collector_that_plays_another_env_is_refused():
    """A collector built from an env factory makes its own env: the hook switched the one it
    was given, recorded the change, and every batch stayed in phase 0."""
    schedule = ChangeSchedule(16, (8,))
    factory = partial(make_tag_env, "vmas", num_envs=2, seed=0, schedule=schedule)
    env = factory()
    collector = Collector(factory, policy=None, frames_per_batch=50, total_frames=-1)
    with pytest.raises(ValueError, match=r"give the hook collector\.env"):
        EnvChangeHook(schedule, env, collector=collector)
    hook = EnvChangeHook(schedule, collector.env, collector=collector)  # its own env: taken
    serial = SerialEnv(1, factory)  # a batched env answers any attribute: not asked (it
    with pytest.raises(ValueError, match=r"give the hook collector\.env"):  # recursed)
        EnvChangeHook(schedule, serial, collector=collector)
    assert serial.is_closed
    ops = []
    trainer = SimpleNamespace(  # what register uses of TorchRL's Trainer
        collector=collector,
        register_op=lambda name, op: ops.append(name),
        register_module=lambda name, module: ops.append(name),
    )
    with pytest.raises(ValueError, match=r"give the hook collector\.env"):
        EnvChangeHook(schedule, env).register(trainer)  # the trainer's collector, checked too
    assert ops == []
    hook.register(trainer)
    assert ops == ["batch_process", "post_steps", "env_change"]
    collector.shutdown()


def test_a_collector_with_worker_processes_is_refused():
    from torchrl.collectors import MultiSyncCollector

    schedule = ChangeSchedule(16, (8,))
    factory = partial(make_tag_env, "vmas", num_envs=2, seed=0, schedule=schedule)
    collector = MultiSyncCollector([factory], None, frames_per_batch=50, total_frames=50)
    try:
        with pytest.raises(ValueError, match="collector: a MultiSyncCollector plays its envs"):
            EnvChangeHook(schedule, factory(), collector=collector)
    finally:
        collector.shutdown()


def test_registers_on_torchrls_trainer():
    """The hook on TorchRL's own Trainer: the env changes phase at the scheduled episode."""
    schedule = ChangeSchedule(16, (8,))
    env = make_tag_env("vmas", num_envs=4, seed=0, schedule=schedule)
    collector = Collector(env, policy=None, frames_per_batch=4 * 25, total_frames=4 * 25 * 4)
    dummy = torch.nn.Linear(1, 1)

    class NoLoss(torch.nn.Module):
        def forward(self, td):
            from tensordict import TensorDict

            return TensorDict({"loss": dummy.weight.sum() * 0}, [])

    trainer = Trainer(
        collector=collector,
        total_frames=4 * 25 * 4,
        frame_skip=1,
        optim_steps_per_batch=1,
        loss_module=NoLoss(),
        optimizer=torch.optim.SGD(dummy.parameters(), lr=0.0),
        progress_bar=False,
        save_trainer_file=None,
    )
    phases = []
    hook = EnvChangeHook(
        ChangeSchedule(16, (8,)), env, on_change=lambda p, e: phases.append((p, e))
    )
    hook.register(trainer, "env_change")
    trainer.train()
    assert phases == [(1, 8)] and env.phase == 1 and hook.episodes == 16


def test_register_refuses_a_trainer_that_hands_it_no_batches():
    """With ``async_collection=True`` (or a collector writing into the buffer) TorchRL's
    Trainer never calls ``"batch_process"``: the hook would count nothing and never fire."""
    from types import SimpleNamespace

    schedule = ChangeSchedule(10, (5,))
    hook = EnvChangeHook(schedule, make_tag_env("vmas", num_envs=1, seed=0, schedule=schedule))
    noop = SimpleNamespace(register_op=lambda *a: None, register_module=lambda *a: None)
    for trainer in (
        SimpleNamespace(**vars(noop), async_collection=True, collector=None),
        SimpleNamespace(
            **vars(noop), async_collection=False, collector=SimpleNamespace(replay_buffer=[])
        ),
    ):
        with pytest.raises(ValueError, match="passes none to 'batch_process'"):
            hook.register(trainer)


def test_a_per_agent_done_key_counts_each_env_once():
    from tensordict import TensorDict

    schedule = ChangeSchedule(10, (5,))
    env = make_tag_env("vmas", num_envs=1, seed=0, schedule=schedule)
    hook = EnvChangeHook(schedule, env, done_key=("next", "agents", "done"))
    done = torch.zeros(4, 3, 1, dtype=torch.bool)
    done[1] = True  # env 1: all three agents done
    done[2, 0] = True  # env 2: one agent done
    group = TensorDict({"done": done}, [4, 3])  # a group's batch size adds its agents
    batch = TensorDict({"next": TensorDict({"agents": group}, [4])}, [4])
    hook.count(batch)
    assert hook.episodes == 2  # not 4, the agents' count
    hook.count(TensorDict({"next": {"agents": {"done": done.any(1)}}}, [4]))
    assert hook.episodes == 4  # a per-env key nested in a group is summed as it is


@pytest.mark.parametrize("batched", ["serial", "parallel"])
def test_a_serial_or_parallel_env_is_read_through_its_workers(batched):
    """TorchRL's batched envs answer ``phases`` with one list per worker (``SerialEnv``: its
    length was the worker count, so a 3-phase schedule was refused on 2 workers) or a
    dispatcher with no ``len`` (``ParallelEnv``: a TypeError). Firing reaches every worker,
    and a loaded state puts workers in the phase it reached."""
    from torchrl.envs import ParallelEnv, SerialEnv

    from ace_torchrl.envs import get_preset

    preset = get_preset("continuous_1").with_episodes(30)  # 3 phases, changes at 5 and 18
    make = SerialEnv if batched == "serial" else ParallelEnv
    env = make(2, partial(preset.make_env, "vmas", num_envs=2, seed=0))
    try:
        EnvChangeHook(preset.schedule, env)  # not started: its workers cannot answer yet
        env.reset()  # started: its workers answer
        hook = EnvChangeHook(preset.schedule, env)
        before = hook.state_dict()  # before the first change
        assert hook.step(preset.schedule.change_episodes[0]) == [1]
        assert list(env.phase) == [1, 1]
        saved = hook.state_dict()
        hook.step(30)
        assert list(env.phase) == [2, 2]
        hook.load_state_dict(saved)
        assert list(env.phase) == [1, 1]
        hook.load_state_dict(before)  # rolled back: phase 0 again, in every worker
        assert list(env.phase) == [0, 0]
        fresh = make(2, partial(preset.make_env, "vmas", num_envs=2, seed=0))  # not started:
        EnvChangeHook(preset.schedule, fresh).load_state_dict(saved)  # a resume's, before any
        assert list(fresh.phase) == [1, 1]  # rollout (its workers did not exist: recursion)
        fresh.close()
        static = make(2, partial(make_tag_env, "vmas", num_envs=1))  # 1 phase
        static.reset()
        try:
            if batched == "serial":
                with pytest.raises(ValueError, match="3 phases but env has 1"):
                    EnvChangeHook(preset.schedule, static)
            else:  # a worker process without the attribute would die answering: not asked
                EnvChangeHook(preset.schedule, static)
                assert static.rollout(2).batch_size == (2, 1, 2)  # its workers are alive
        finally:
            static.close()
    finally:
        env.close()


@pytest.mark.parametrize("hook_class", ["torchrl", "screened", "screened-iterate"])
def test_a_trainer_with_an_es_buffer_trains_through_a_change(hook_class):
    """TorchRL's ReplayBufferTrainer samples at every optimisation step: one world's batch
    (25 transitions) after a change is fewer than a minibatch of 32, and ``train()`` died on
    ES's WindowTooSmallError. ScreenedReplayBufferTrainer skips that batch's updates, with
    ``iterate=True`` too (it drew through the buffer's iterator unchecked, and died)."""
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage
    from torchrl.trainers import ReplayBufferTrainer

    from ace_torchrl.data import ScreenedReplayBuffer, WindowTooSmallError
    from ace_torchrl.envs import get_preset
    from ace_torchrl.trainers import ScreenedReplayBufferTrainer
    from ace_torchrl.trainers.replay import TRAINER_TAKES_SKIPPED_BATCHES

    preset = get_preset("ablation").with_episodes(12)  # the change at episode 4
    env = preset.make_env("vmas", num_envs=1, seed=0)
    collector = Collector(env, None, frames_per_batch=25, total_frames=12 * 25)
    param = torch.nn.Parameter(torch.zeros(()))
    phases = []  # the phases each update's minibatch was played in

    class Loss(torch.nn.Module):
        def forward(self, td):
            phases.append(td["phase"].unique().tolist())
            return TensorDict({"loss_x": (param - 1) ** 2}, [])

    trainer = Trainer(
        collector=collector,
        total_frames=12 * 25,
        frame_skip=1,
        optim_steps_per_batch=1,
        loss_module=Loss(),
        optimizer=torch.optim.SGD([param], lr=0.1),
        progress_bar=False,
        save_trainer_file=None,
    )
    rb = ScreenedReplayBuffer(storage=LazyTensorStorage(10_000), batch_size=32)
    make = ReplayBufferTrainer if hook_class == "torchrl" else ScreenedReplayBufferTrainer
    iterate = {"iterate": True} if hook_class == "screened-iterate" else {}
    replay = make(rb, batch_size=32, flatten_tensordicts=True, **iterate)
    if hook_class != "torchrl" and not TRAINER_TAKES_SKIPPED_BATCHES:  # torchrl 0.11
        with pytest.raises(RuntimeError, match=r"Trainer \(0\.11\.0\) fails on a batch with no"):
            replay.register(trainer)  # refused before training: it could not skip a batch
        return
    replay.register(trainer)
    hook = EnvChangeHook(
        preset.schedule, env, collector=collector, on_change=lambda p, e: rb.mark_change()
    )
    hook.register(trainer)
    if hook_class == "torchrl":
        with pytest.raises(WindowTooSmallError):
            trainer.train()
        return
    trainer.train()
    assert hook.fired == [(1, 4)] and replay.skipped == 1  # 25 new transitions, then 50
    assert phases[:4] == [[0]] * 4 and phases[4:] == [[1]] * 7  # no update in batch 5
