"""The dynamic ``simple_tag`` presets as BenchMARL tasks: ``ace/ablation``, ``ace/obstacles``, ...

Each preset of :data:`ace_torchrl.envs.PRESETS` is one member of :class:`AceTagTask`, built
by :class:`AceTagClass` through :meth:`ace_torchrl.envs.Preset.make_env`. The task only
builds the environment; the changes are fired by
:class:`~ace_torchrl.integrations.benchmarl.EnvChangeCallback`, which reads the schedule
from the task (:meth:`AceTagClass.schedule`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from benchmarl.environments.common import Task, TaskClass
from tensordict import TensorDictBase
from torchrl.data import Composite
from torchrl.envs import Compose, EnvBase, Transform

from ace_torchrl.envs import BACKENDS, get_preset
from ace_torchrl.envs.phases import ChangeSchedule
from ace_torchrl.envs.presets import REWARDS, Preset

__all__ = ["ENV_NAME", "AceTagClass", "AceTagTask", "AceTagTaskConfig"]

#: The environment name: tasks are ``ace/<preset>``.
ENV_NAME = "ace"


@dataclass
class AceTagTaskConfig:
    """Options of an ``ace/<preset>`` task (its yaml under ``conf/task/ace/``).

    Attributes:
        backend: ``"vmas"`` (vectorised, fast) or ``"mpe"`` (mpe2, exact).
        episodes: scale the preset's change schedule to this many episodes (``None``: the
            preset's own length, e.g. 30,000 with a change at 10,000). Episodes are counted
            over all parallel worlds, ``max_steps`` frames each.
        max_steps: the episode horizon (the paper's 25).
        reward: ``"shaped"`` or ``"sparse"``; ``None``: the preset's.
        mpe_faithful: VMAS only: mpe2's physics and prey boundary; ``None``: the preset's.

    Examples:
        >>> AceTagTaskConfig(episodes=3000).backend
        'vmas'
        >>> AceTagTask.ABLATION.get_task({"episodes": 3000}).config["episodes"]
        3000
    """

    backend: str = "vmas"
    episodes: int | None = None
    max_steps: int = 25
    reward: str | None = None
    mpe_faithful: bool | None = None


_FIELDS = tuple(f.name for f in dataclasses.fields(AceTagTaskConfig))


class AceTagClass(TaskClass):
    """A BenchMARL task around one dynamic ``simple_tag`` preset.

    Unknown or ill-typed options are refused when the task is built, naming the option.

    Examples:
        >>> from ace_torchrl.integrations.benchmarl import AceTagTask
        >>> task = AceTagTask.ABLATION.get_task({"episodes": 200})
        >>> task.schedule().change_episodes
        (67,)
        >>> env = task.get_env_fun(num_envs=2, continuous_actions=True, seed=0, device="cpu")()
        >>> sorted(task.observation_spec(env)["adversary"].keys())
        ['observation']
        >>> AceTagTask.ABLATION.get_task({"episode": 200})
        Traceback (most recent call last):
        ...
        ValueError: ace/ablation: unknown task option 'episode'; the options are backend, episodes, max_steps, reward, mpe_faithful
    """

    def __init__(self, name: str, config: dict[str, Any] | None) -> None:
        super().__init__(name, config)
        self.options  # noqa: B018 (checked when the task is built, naming the option)

    @property
    def options(self) -> AceTagTaskConfig:
        """``self.config`` as checked options, read afresh on every access: BenchMARL's own
        tasks read their ``config`` when they build an env, and its docs change options
        with ``task.config.update(...)``. An unknown or ill-typed option is refused, naming
        it, wherever it was set."""
        full = f"{ENV_NAME}/{self.name.lower()}"
        unknown = [k for k in self.config if k not in _FIELDS]
        if unknown:
            raise ValueError(
                f"{full}: unknown task option {unknown[0]!r}; the options are {', '.join(_FIELDS)}"
            )
        options = AceTagTaskConfig(**self.config)
        if options.backend not in BACKENDS:
            raise ValueError(f"{full}: backend must be one of {BACKENDS}, got {options.backend!r}")
        if options.reward is not None and options.reward not in REWARDS:
            raise ValueError(
                f"{full}: reward must be one of {sorted(REWARDS)} or null, got {options.reward!r}"
            )
        for field in ("episodes", "max_steps"):
            value = getattr(options, field)
            if value is not None and (
                isinstance(value, bool) or not isinstance(value, int) or value < 1
            ):
                raise ValueError(f"{full}: {field} must be an int >= 1 or null, got {value!r}")
        faithful = options.mpe_faithful
        if faithful is not None and not isinstance(faithful, bool):
            raise ValueError(f"{full}: mpe_faithful must be a bool or null, got {faithful!r}")
        if options.backend == "mpe" and faithful is False:
            raise ValueError(
                f"{full}: mpe_faithful=false is a VMAS option; the 'mpe' backend is mpe2 itself"
            )
        return options

    # ------------------------------------------------------------------ the preset
    def preset(self) -> Preset:
        """The preset, its schedule scaled to ``episodes`` when that is set."""
        preset, episodes = get_preset(self.name.lower()), self.options.episodes
        if episodes is not None:
            preset = preset.with_episodes(episodes)
        return preset

    def schedule(self) -> ChangeSchedule:
        """When the environment changes, in episodes (see :class:`EnvChangeCallback`)."""
        return self.preset().schedule

    # ------------------------------------------------------------- BenchMARL's API
    def get_env_fun(
        self, num_envs: int, continuous_actions: bool, seed: int | None, device: Any
    ) -> Callable[[], EnvBase]:
        if not continuous_actions:
            raise ValueError(f"{ENV_NAME}/{self.name.lower()} has continuous actions only")
        task = self.options
        options: dict[str, Any] = {"max_steps": task.max_steps}
        if task.reward is not None:
            options.update(REWARDS[task.reward])
        if task.mpe_faithful is not None:
            options["mpe_faithful"] = task.mpe_faithful
        preset, backend = self.preset(), task.backend

        def make() -> EnvBase:
            return preset.make_env(backend, num_envs=num_envs, seed=seed, device=device, **options)

        return make

    def supports_continuous_actions(self) -> bool:
        return True

    def supports_discrete_actions(self) -> bool:
        return False

    def has_render(self, env: EnvBase) -> bool:
        return False

    def max_steps(self, env: EnvBase) -> int:
        return self.options.max_steps

    def group_map(self, env: EnvBase) -> dict[str, list[str]]:
        spec = env.full_action_spec_unbatched
        return {
            group: [f"{group}_{i}" for i in range(spec[group, "action"].shape[0])]
            for group in spec.keys()
        }

    def observation_spec(self, env: EnvBase) -> Composite:
        """Each group's ``observation`` only: the policy's and critic's inputs."""
        full = env.full_observation_spec_unbatched
        return Composite(
            {
                group: Composite(
                    {"observation": full[group, "observation"].clone()},
                    shape=full[group].shape,
                )
                for group in self.group_map(env)
            }
        )

    def info_spec(self, env: EnvBase) -> Composite | None:
        return None

    def state_spec(self, env: EnvBase) -> Composite | None:
        return None

    def action_spec(self, env: EnvBase) -> Composite:
        return env.full_action_spec_unbatched

    def action_mask_spec(self, env: EnvBase) -> Composite | None:
        return None

    def get_reward_sum_transform(self, env: EnvBase) -> Transform:
        """None needed: the env writes each group's ``episode_reward`` itself."""
        return Compose()

    @staticmethod
    def log_info(batch: TensorDictBase) -> dict[str, float]:
        """The phase the batch was played in (``env/phase``, mean over its steps)."""
        return {"env/phase": float(batch.get("phase").float().mean())}

    @staticmethod
    def env_name() -> str:
        return ENV_NAME


class AceTagTask(Task):
    """The dynamic ``simple_tag`` presets (:data:`ace_torchrl.envs.PRESETS`) as BenchMARL tasks.

    Examples:
        >>> task = AceTagTask.AGENTS_BUNKER.get_from_yaml()  # conf/task/ace/agents_bunker.yaml
        >>> task.name, sorted(task.group_map(task.get_env_fun(2, True, 0, "cpu")()))
        ('AGENTS_BUNKER', ['adversary', 'agent'])
    """

    ABLATION = None
    OBSTACLES = None
    AGENTS_BUNKER = None
    COMPOUND = None
    CONTINUOUS_1 = None
    CONTINUOUS_2 = None

    @staticmethod
    def associated_class() -> type[TaskClass]:
        return AceTagClass

    def get_from_yaml(self, path: str | None = None) -> TaskClass:
        """The task with its yaml options (``conf/task/ace/<preset>.yaml`` here by default)."""
        from benchmarl.utils import _read_yaml_config

        from ace_torchrl.integrations.benchmarl.registry import CONF_DIR

        name = self.name.lower()
        config = _read_yaml_config(str(path or CONF_DIR / "task" / ENV_NAME / f"{name}.yaml"))
        return self.get_task(config=config)
