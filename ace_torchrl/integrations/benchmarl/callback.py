"""The BenchMARL callback that fires a dynamic task's environment changes (ES and AW listen).

Where in BenchMARL's iteration the change fires matters. A BenchMARL iteration is: collect a
batch, ``on_batch_collected``, then for each group extend its buffer, train and
``on_train_end``. Firing in ``on_batch_collected`` would let the pre-change batch into the
ES window (it is written after the callback), and the next batch would still be played in
the old phase (the collector has already reset the finished worlds). So the change fires
in ``on_train_end`` of the iteration's last group, and the collector is reset, so the next
batch is played entirely in the new phase and is the first thing in the window.
"""

from __future__ import annotations

from typing import Any

import torch
from benchmarl.experiment.callback import Callback
from tensordict import TensorDictBase

from ace_torchrl.experiments.config import EVAL_SEED_OFFSET
from ace_torchrl.metrics import OnlineSteadyState
from ace_torchrl.objectives import AdaptiveWeightingLoss, add_return_keys, episode_values
from ace_torchrl.trainers import EnvChangeHook

__all__ = ["EnvChangeCallback"]

_STATE_KEY = "ace_env_change"
_DETECTORS_KEY = "ace_aw_detectors"


class _Envs:
    """The training and evaluation envs, switched together."""

    def __init__(self, *envs: Any) -> None:
        self.envs = envs
        self.phases = envs[0].phases

    @property
    def phase(self) -> int:
        """The phase both envs will play (-1 where they differ): the hook reads it when it
        loads a state, to put the envs back in the phase that state had reached."""
        phases = {int(env.phase) for env in self.envs}
        return phases.pop() if len(phases) == 1 else -1

    def set_phase(self, index: int) -> None:
        for env in self.envs:
            env.set_phase(index)


def check_experiment(
    schedule: Any, task_name: str, max_steps: int, config: Any, on_policy: bool, who: str
) -> None:
    """Refuse (``ValueError``, naming ``who`` and the change) an experiment whose change
    falls outside its frames or would fire only after its last batch, whose two changes would
    fire after one batch (the first one's phase never played), or which collects with
    grad (its rollouts carry on from their last step, so a change could not be played from
    the next batch on)."""
    frames = config.get_max_n_frames(on_policy)
    task = task_name.lower()
    iterations = config.get_max_n_iters(on_policy)
    envs = config.n_envs_per_worker(on_policy)
    steps = -(-config.collected_frames_per_batch(on_policy) // envs)  # per world, a batch
    fires = firing_iterations(schedule.change_episodes, max_steps, envs, steps, iterations)
    for i, (episode, k) in enumerate(zip(schedule.change_episodes, fires, strict=True), 1):
        if k is not None and k < iterations:
            continue  # played from batch k + 1 on
        if episode * max_steps >= frames:
            raise ValueError(
                f"{who}: change {i} of task {task} is at episode "
                f"{episode} (frame {episode * max_steps} at {max_steps} steps an episode), "
                f"outside the experiment's max frames {frames} ({frames // max_steps} "
                "episodes): raise experiment.max_n_frames or set the task's episodes to "
                "the experiment's"
            )
        when = "never fires" if k is None else f"fires after iteration {k}, the last"
        raise ValueError(
            f"{who}: change {i} of task {task} (episode {episode}) {when} of the "
            f"experiment's {iterations} iteration(s) of {steps * envs} frames ({envs} "
            f"worlds x {steps} steps; a change fires once an iteration's batch has "
            "finished its episodes), so no batch would be played in its phase: raise "
            "experiment.max_n_frames or lower the frames per batch"
        )
    for i in range(1, len(fires)):  # two changes after one batch: the first's phase unplayed
        if fires[i] == fires[i - 1]:
            first, second = schedule.change_episodes[i - 1], schedule.change_episodes[i]
            raise ValueError(
                f"{who}: changes {i} and {i + 1} of task {task} (episodes {first} and "
                f"{second}) both fire after iteration {fires[i]}, so no batch would be "
                f"played in change {i}'s phase ({steps * envs} frames a batch: {envs} worlds "
                f"x {steps} steps): lower the frames per batch or set the task's episodes "
                "higher"
            )
    if config.collect_with_grad:
        raise ValueError(
            f"{who}: experiment.collect_with_grad=true collects without a "
            "collector, continuing each rollout from its last step, so a change could "
            "not be played from the next batch on: set experiment.collect_with_grad=false"
        )


def firing_iterations(
    change_episodes: Any, max_steps: int, envs: int, steps: int, iterations: int
) -> list[int | None]:
    """The iteration (1-based) after whose training each change fires, ``None`` for one that
    does not fire within ``iterations``: ``envs`` worlds play ``steps`` steps a batch, an
    episode ends every ``max_steps`` steps, and a firing change resets the collector (the
    worlds' unfinished episodes are dropped, uncounted), as :class:`EnvChangeCallback` does.

    Examples:
        >>> firing_iterations([8], 25, 4, 25, 6)  # one episode a world per batch
        [2]
        >>> firing_iterations([9], 25, 4, 25, 3)  # episode 12 is the first count past 9
        [3]
        >>> firing_iterations([4, 8], 25, 4, 20, 9)  # the reset at 2 drops 15 steps a world
        [2, 4]
    """
    out: list[int | None] = [None] * len(change_episodes)
    t = episodes = i = 0
    for k in range(1, iterations + 1):
        t += steps
        episodes += envs * (t // max_steps)
        t %= max_steps
        fired = False
        while i < len(change_episodes) and episodes >= change_episodes[i]:
            out[i], i, fired = k, i + 1, True
        if fired:
            t = 0
    return out


class EnvChangeCallback(Callback):
    """Fire the task's scheduled changes after the iteration's training, then reset the collector.

    At each change every group's buffer that screens (``mark_change``) and every AW loss
    (``on_change``) is told. Each batch's finished episodes feed the AW losses' benchmarks
    (with the return-to-go/episode-return keys written first where ``aw_reward`` needs them)
    and, with ``maddpg_ace``'s ``aw_stop="steady"``, one
    :class:`~ace_torchrl.metrics.OnlineSteadyState` per AW group on its team's mean episode
    reward: that group's AW switches off once the curve has settled since the change.
    The schedule comes from the task (:meth:`AceTagClass.schedule`) or is given here. The
    fired changes are saved in BenchMARL's checkpoint (the ES and AW state is in the
    buffers' and losses' own state) and restored with it.

    The evaluation env is seeded with the experiment's seed plus ``EVAL_SEED_OFFSET`` (as
    the package's runner seeds its own), unless ``experiment.evaluation_static`` is set:
    BenchMARL seeds both envs alike, and an ace env draws its episodes' starts from its own
    generator, so evaluation would replay the training envs' starts.

    Before training, a schedule whose change falls outside the experiment's frames is
    refused, naming the change, and so is ``collect_with_grad=true`` (its rollouts carry on
    from the last step, so a change could not take effect at the next batch).

    Args:
        schedule: a :class:`~ace_torchrl.envs.ChangeSchedule` (default: the task's).

    Examples:
        >>> from ace_torchrl.integrations.benchmarl import EnvChangeCallback
        >>> callback = EnvChangeCallback()  # Experiment(..., callbacks=[callback])
        >>> callback.hook is None  # built when the experiment is set up
        True
    """

    def __init__(self, schedule: Any = None) -> None:
        super().__init__()
        self.schedule = schedule
        self.hook: EnvChangeHook | None = None
        self._trained: set[str] = set()
        #: per AW group with aw_stop="steady": has its team's curve settled since the change?
        self.aw_detectors: dict[str, OnlineSteadyState] = {}

    # ---------------------------------------------------------------- set-up
    def on_setup(self) -> None:
        exp = self.experiment
        schedule = self.schedule
        if schedule is None:
            if not hasattr(exp.task, "schedule"):
                raise TypeError(
                    f"EnvChangeCallback: task {exp.task.name} has no change schedule; use an "
                    "ace/<preset> task (or a task whose envs have phases, with schedule=)"
                )
            schedule = exp.task.schedule()
        check_experiment(
            schedule, exp.task.name, exp.max_steps, exp.config, exp.on_policy, "EnvChangeCallback"
        )
        if not all(hasattr(e, "set_phase") for e in (exp.collector.env, exp.test_env)):
            raise TypeError(
                f"EnvChangeCallback: task {exp.task.name}'s envs cannot change phase (no "
                "set_phase): use an ace/<preset> task"
            )
        env = exp.collector.env
        if not exp.config.evaluation_static:  # else BenchMARL seeds it with its own seed
            # BenchMARL seeds the evaluation env with the experiment's seed, as the training
            # env: an ace env draws its starts from its own generator, so evaluation would
            # replay the training resets' starts; its seed is offset, as the runner's is
            exp.test_env.set_seed(exp.seed + EVAL_SEED_OFFSET)
        self._set_up_aw_stop()
        self.hook = EnvChangeHook(
            schedule,
            _Envs(env, exp.test_env),
            on_change=[self._tell],
            collector=exp.collector,
        )

    def _set_up_aw_stop(self) -> None:
        if getattr(self.experiment.algorithm, "aw_stop", "never") != "steady":
            return
        for group, loss in self._aw_losses().items():
            detector = self.aw_detectors[group] = OnlineSteadyState()
            loss.stop_criterion = lambda d=detector: d.converged

    def _feed_aw_detectors(self, batch: TensorDictBase) -> None:
        """Each AW group's team return (summed over the episode, averaged over the agents and
        over the batch's finished episodes), at the episode count, as the runner feeds it."""
        for group, detector in self.aw_detectors.items():
            returns = episode_values(batch, ("next", group, "episode_reward"), per_episode=True)
            if returns:  # one [n_agents] tensor per episode
                detector.update(self.hook.episodes, float(torch.stack(returns).mean()))

    def _ready(self) -> EnvChangeHook:
        if self.hook is None:
            raise RuntimeError(
                "EnvChangeCallback is used before the experiment set it up: pass it in "
                "Experiment(..., callbacks=[...]) rather than adding it afterwards"
            )
        return self.hook

    # ------------------------------------------------------------- iteration
    def on_batch_collected(self, batch: TensorDictBase) -> None:
        self._ready().count(batch)
        self._trained.clear()
        self._feed_aw_detectors(batch)
        losses = self._aw_losses()
        if not losses:
            return
        if any(loss.benchmark.reward != "step" for loss in losses.values()):
            add_return_keys(batch, list(losses), gamma=self.experiment.config.gamma)
        for group, loss in losses.items():
            loss.benchmark.update(batch, group)

    def on_train_end(self, training_td: TensorDictBase, group: str) -> None:
        self._trained.add(group)
        if self._trained >= set(self.experiment.train_group_map):
            self._ready().step()  # after the iteration's last group has trained

    def _tell(self, phase: int, episodes: int) -> None:
        for buffer in self.experiment.replay_buffers.values():
            if hasattr(buffer, "mark_change"):
                buffer.mark_change()
        for loss in self._aw_losses().values():
            loss.on_change()
        for detector in self.aw_detectors.values():
            detector.reset(episodes)

    def _aw_losses(self) -> dict[str, AdaptiveWeightingLoss]:
        return {
            g: loss
            for g, loss in self.experiment.losses.items()
            if isinstance(loss, AdaptiveWeightingLoss)
        }

    # ----------------------------------------------------------- checkpoints
    def on_state_dict(self, state_dict: dict[str, Any]) -> None:
        state_dict[_STATE_KEY] = self._ready().state_dict()
        state_dict[_DETECTORS_KEY] = {g: d.state_dict() for g, d in self.aw_detectors.items()}

    def on_load_state_dict(self, state_dict: dict[str, Any]) -> None:
        hook = self._ready()
        if _STATE_KEY not in state_dict:
            raise KeyError(
                f"EnvChangeCallback: the checkpoint has no {_STATE_KEY!r} entry; it was saved "
                "without this callback"
            )
        hook.load_state_dict(state_dict[_STATE_KEY])
        saved = state_dict.get(_DETECTORS_KEY, {})  # absent from checkpoints before aw_stop
        for group, detector in self.aw_detectors.items():
            if group in saved:
                detector.load_state_dict(saved[group])

    def __getstate__(self) -> dict[str, Any]:
        # BenchMARL pickles its callbacks beside the checkpoints: keep only the settings.
        return {"schedule": self.schedule}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["schedule"])
