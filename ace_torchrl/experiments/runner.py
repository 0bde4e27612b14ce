"""The MADDPG co-evolution runner: one readable loop over TorchRL's pieces.

One iteration, top to bottom (:meth:`Run.run`)::

    batch = next(collector)                       # TorchRL Collector, exploration noise on
    buffer.extend(joint_transitions(batch))       # both teams' transitions, one buffer
    aw.benchmark.update(batch)                    # AW methods: finished episodes -> benchmark
    for _ in range(due_updates):                  # one update per `update_every` env steps
        agent.update(buffer.sample())             # DDPGLoss (AW-wrapped) -> Adam -> SoftUpdate
    hook.step(episodes)                           # a scheduled change -> the method's actions
    metrics.write(row)                            # metrics.csv (+ wandb / TensorBoard)

The method (:mod:`ace_torchrl.experiments.methods`) decides the sampler, whether the loss is
AW-wrapped and what happens at a change; the loop itself never branches on the method name.
"""

from __future__ import annotations

import json
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import RandomSampler

from ace_torchrl.compat import Collector, TensorDictPrioritizedReplayBuffer, TensorDictReplayBuffer
from ace_torchrl.data import (
    FilledRowsCheckpointer,
    PackTransitions,
    RowGatherStorage,
    ScreenedReplayBuffer,
)
from ace_torchrl.envs.presets import Preset
from ace_torchrl.experiments.change_actions import ChangeActions
from ace_torchrl.experiments.checkpoint import (
    io_reason,
    remove_checkpoints,
    write_atomic,
)
from ace_torchrl.experiments.config import (
    TrainConfig,
    aw_settings,
    buffer_settings,
    check_here,
    validate,
)
from ace_torchrl.experiments.evaluation import PAIRINGS, TEAMS, evaluate
from ace_torchrl.experiments.maddpg import LOG_KEYS, MADDPG, NonFiniteError
from ace_torchrl.experiments.methods import Method, get_method
from ace_torchrl.experiments.persistence import (
    Interrupted,
    Persistence,
    TrainingError,
    restore_signal_handlers,
)
from ace_torchrl.experiments.recording import (
    MetricsCSV,
    log_destination,
    make_logger,
    open_metrics,
    wandb_run_id,
)
from ace_torchrl.experiments.run_env import check_buffer_fits, make_run_env, run_preset
from ace_torchrl.experiments.run_records import (
    METRIC_COLUMNS,
    Records,
    _finite,
    _progress,
)
from ace_torchrl.metrics import OnlineSteadyState, PageHinkley
from ace_torchrl.modules import JOINT
from ace_torchrl.objectives import (
    REWARD_KEYS,
    TeamRewardBenchmarks,
    add_return_keys,
)
from ace_torchrl.trainers import EnvChangeHook

__all__ = [
    "METRIC_COLUMNS",
    "PAIRINGS",
    "Interrupted",
    "Run",
    "RunResult",
    "TrainingError",
    "evaluate",
    "train",
]


@dataclass
class RunResult:
    """What :func:`train` returns: the run directory and the summary written there.

    Examples:
        >>> result = RunResult(Path("runs/ablation/ma-d/seed0"), {"episodes": 30_000})
        >>> result.run_dir.name, result.summary["episodes"]
        ('seed0', 30000)
    """

    run_dir: Path
    summary: dict[str, Any]


def train(config: TrainConfig) -> RunResult:
    """Run one training run end to end; see :class:`Run`.

    Examples:
        >>> import tempfile
        >>> cfg = TrainConfig(preset="ablation", method="ace-d", episodes=60, num_envs=10,
        ...                   eval_every=10, eval_episodes=8,
        ...                   batch_size=64, learning_starts=500, num_cells=(16, 16),
        ...                   run_dir=tempfile.mkdtemp(), progress=False)
        >>> result = train(cfg)
        >>> [p["phase"] for p in result.summary["phases"]]
        [0, 1]
    """
    return Run(config).run()


#: Minibatches drawn per buffer call: ``sample(8 * batch)`` split in 8 is the same draw
#: (uniform, with replacement, independent) as 8 calls, at a fraction of the per-call cost.
SAMPLE_CHUNK = 8


def minibatches(buffer, n: int, batch_size: int, chunk: int = SAMPLE_CHUNK):
    """Yield up to ``n`` minibatches of ``batch_size``, drawn ``chunk`` at a time.

    Stops early (yielding fewer) when the buffer cannot serve a batch, e.g. while an
    Experience Screening window is still below its ``min_window``.
    """
    left = n
    while left > 0:
        k = min(chunk, left)
        if not buffer.can_sample(batch_size):
            return
        yield from (
            buffer.sample(batch_size * k).split(batch_size)
            if k > 1
            else (buffer.sample(batch_size),)
        )
        left -= k


class Run(Persistence, ChangeActions, Records):
    """One training run: builds everything from a :class:`TrainConfig`, then :meth:`run`.

    Attributes worth knowing: ``env``, ``agent`` (:class:`MADDPG`), ``buffer``, ``collector``,
    ``hook`` (:class:`~ace_torchrl.trainers.EnvChangeHook`), ``method``, ``preset``,
    ``run_dir``. While it runs, the run directory is locked: a second process that would run
    it (a ``resume`` beside it) is refused, naming this one's pid.

    Examples:
        >>> import tempfile
        >>> run = Run(TrainConfig(preset="ablation", method="ma-s", episodes=30, num_envs=10,
        ...                       eval_every=10, eval_episodes=4, batch_size=32,
        ...                       learning_starts=250, num_cells=(8, 8),
        ...                       run_dir=tempfile.mkdtemp(), progress=False))
        >>> run.method.on_change[0], run.schedule.change_episodes
        ('reset_networks', (10,))
        >>> run.run().summary["episodes"]
        30
    """

    def __init__(self, config: TrainConfig, *, _resuming: bool = False) -> None:
        try:
            self._build(config, _resuming)
        except BaseException:  # what was built is let go (the lock is held until run())
            self._release(1)
            raise

    def _build(self, config: TrainConfig, _resuming: bool) -> None:
        validate(config)
        check_here(config)
        self.config = cfg = config
        self._resuming = _resuming
        self.method: Method = get_method(cfg.method)
        self.preset: Preset = run_preset(cfg)
        self.schedule = self.preset.schedule
        if not _resuming:
            self._fresh_run_dir()  # a directory that holds a run is refused before any build
        torch.manual_seed(cfg.seed)
        self.env = self._make_env(num_envs=cfg.num_envs, seed=cfg.seed)  # may refuse env_options
        check_buffer_fits(cfg, self.env)  # nothing is written before this point
        self.run_dir = Path(cfg.run_dir) if _resuming else self._prepare_run_dir()
        cfg = self.config  # resolved (run_dir, episodes)
        aw_options, settings = None, aw_settings(cfg)
        if self.method.adaptive_weighting:
            aw_options = {
                "mode": settings["aw_mode"],
                "m": settings["aw_m"],
                "max_duration": cfg.aw_max_episodes,
                "stop_criterion": self._aw_converged if settings["aw_stop"] == "steady" else None,
                "seed": cfg.seed,
            }
        self.agent = MADDPG(
            self.env,
            num_cells=cfg.num_cells,
            share_params=cfg.share_params,
            lr_actor=cfg.lr_actor,
            lr_critic=cfg.lr_critic,
            gamma=cfg.gamma,
            tau=cfg.tau,
            max_grad_norm=cfg.max_grad_norm,
            adaptive_weighting=aw_options,
            prioritized=self.method.sampler == "per",
            compile=cfg.compile,
            device=cfg.device,
        )
        self.layout = self.agent.layout
        #: the kind of rew_i AW weighs by (None without AW), see ace_torchrl.objectives.benchmark
        self.aw_reward: str | None = None
        if self.agent.aw is not None:
            self.aw_reward = settings["aw_reward"]
            aw = self.agent.aw
            aw.benchmark = TeamRewardBenchmarks(
                self.layout.sizes, m=settings["aw_m"], reward=self.aw_reward
            )
            aw.set_keys(reward=(JOINT, REWARD_KEYS[self.aw_reward]))
        self.buffer = self._make_buffer()
        self.frames_per_batch = cfg.num_envs * cfg.max_steps
        total_frames = self.schedule.num_episodes * cfg.max_steps
        self.explore, self.noise = self.agent.exploration_policy(
            self.env,
            kind=cfg.noise,
            sigma_init=cfg.noise_sigma_init,
            sigma_end=cfg.noise_sigma_end,
            annealing_frames=int(cfg.noise_anneal_fraction * total_frames),
        )
        env = self.env
        if cfg.noise == "ou":
            from torchrl.envs import InitTracker, TransformedEnv

            env = TransformedEnv(self.env, InitTracker())
        self.collector = Collector(
            env,
            self.explore,
            frames_per_batch=self.frames_per_batch,
            total_frames=-1,
            auto_register_policy_transforms=False,  # OU's InitTracker is added above
        )
        self.logger = make_logger(
            cfg.logger,
            self.run_dir,
            f"{cfg.preset}-{cfg.method}-seed{cfg.seed}",
            project=cfg.wandb_project,
            group=cfg.wandb_group or cfg.preset,
            job_type=cfg.method,
            config=cfg.to_dict(),
            run_id=wandb_run_id(self.run_dir) if cfg.logger == "wandb" else None,
        )
        self.hook = EnvChangeHook(
            self.schedule,
            self.env,
            on_change=self._on_change if self.method.trigger == "schedule" else (),
            collector=self.collector,
            logger=None,  # run() logs each change's env/phase after its metrics.csv row
        )
        aw_stats = self.agent.aw.stat_keys if self.agent.aw is not None else []
        self._log_keys = (*LOG_KEYS, *(k for k in aw_stats if k not in LOG_KEYS))
        self.metrics: MetricsCSV | None = None  # opened by run(), after a resume's restore
        self._eval_env = None
        self._stop: int | None = None  # a signal asked the run to stop
        self._metrics_keep_rows: int | None = None  # set by a resume
        # AW switches off once both teams' curves settle after a change (DESIGN.md 2.3)
        self._aw_detectors = {team: OnlineSteadyState() for team in TEAMS.values()}
        # trigger="detector" methods: a change detector per team, and the alarms' episodes
        self._change_detectors = {team: PageHinkley() for team in TEAMS.values()}
        self.detections: list[int] = []
        self.episodes = 0  # counters
        self.env_steps = 0
        self.updates = 0
        self._credit = 0.0
        self._returns: dict[int, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
        self._phase_wall: dict[int, float] = defaultdict(float)
        self._next_eval = cfg.eval_every if cfg.eval_every else None
        self._noise_frames = 0
        self._elapsed = 0.0
        self._platforms: list[dict[str, Any]] = []  # each stretch's platform (run() notes it)

    # --------------------------------------------------------------------- set-up
    def _make_env(self, *, num_envs: int, seed: int):
        return make_run_env(self.config, num_envs=num_envs, seed=seed)

    def _make_buffer(self):
        cfg = self.config
        storage = RowGatherStorage(cfg.buffer_size, device=cfg.device)  # index_select gathers
        generator = torch.Generator().manual_seed(cfg.seed)
        # no batch_size here: the runner always asks for its size (chunks of minibatches)
        common = {"storage": storage, "generator": generator}
        common["transform"] = PackTransitions()  # one gather per minibatch
        settings = buffer_settings(cfg)
        if self.method.sampler == "screened":
            # min_window defaults to the *update* batch, not to the chunked request's size
            buffer = ScreenedReplayBuffer(min_window=settings["es_min_window"], **common)
        elif self.method.sampler == "per":
            buffer = TensorDictPrioritizedReplayBuffer(
                alpha=settings["per_alpha"],
                beta=settings["per_beta"],
                priority_key="td_error",
                **common,
            )
        else:
            buffer = TensorDictReplayBuffer(sampler=RandomSampler(), **common)
        # checkpoints write the filled rows only, without memory-mapping the whole capacity
        # (set on the storage: TensorDictPrioritizedReplayBuffer takes no checkpointer=)
        buffer.storage.checkpointer = FilledRowsCheckpointer()
        return buffer

    # ------------------------------------------------------------------ the loop
    def run(self) -> RunResult:
        """Train to the end of the schedule (from a checkpoint when resuming); returns the result.

        Raises:
            Interrupted: SIGINT or SIGTERM arrived; a checkpoint was written first.
            TrainingError: a loss, a gradient or a reward became non-finite, or a checkpoint
                could not be written; the last good checkpoint stays loadable.
        """
        cfg = self.config
        total = self.schedule.num_episodes
        handlers = self._install_signal_handlers()  # before any record: a checkpoint first
        if self.metrics is None:
            try:  # a resume drops the rows after its checkpoint, which the logger has
                self.metrics, through = open_metrics(
                    self.run_dir, METRIC_COLUMNS, self._metrics_keep_rows, log_destination(cfg)
                )
            except Exception as err:  # a full disk, or a file damaged past its rows' parsing
                restore_signal_handlers(handlers)
                self._release(1)
                raise TrainingError(f"could not open metrics.csv ({io_reason(err)})") from err
            if self.logger is not None and through is not None:
                self.logger.skip_through(through)
        progress = _progress(total, enabled=cfg.progress, initial=self.episodes)
        start = last = time.perf_counter() - self._elapsed
        next_checkpoint = self._next_checkpoint()
        summary_path = self.run_dir / "summary.json"
        exit_code = 1  # the logger's run ends failed unless the run gets to its end
        try:
            if self.episodes >= total and summary_path.exists():  # resumed after its end
                result = RunResult(self.run_dir, json.loads(summary_path.read_text()))
                exit_code = 0  # (a summary that cannot be read is a failure)
                return result
            self._note_platform()
            # resumed at its end without its summary.json (deleted): no batch is played past
            # the schedule; the summary is written again (the final cross-play evaluated again)
            for batch in self.collector if self.episodes < total else ():
                collect_s = time.perf_counter() - last  # policy + env steps for this batch
                phase = self.hook.phase  # the phase this batch was played in
                self._check_rewards(batch)
                finished = self._record_episodes(batch)
                self.env_steps += batch.numel()
                if finished["count"]:
                    for team, detector in self._aw_detectors.items():
                        detector.update(self.episodes, finished[team])
                    if self.method.trigger == "detector":
                        self._detect_change(finished)

                self.buffer.extend(self._transitions(batch).reshape(-1))
                if self.agent.aw is not None:
                    self.agent.aw.benchmark.update(batch)
                self._anneal_noise(batch.numel())
                losses, skipped, n_updates = self._train_step(batch.numel())

                evaluation = self._maybe_evaluate(phase)  # before a change fires: the phase played
                fired = self.hook.step(self.episodes)
                row = self._row(phase, finished, losses, n_updates, skipped, start)
                row["env_steps_per_s"] = batch.numel() / max(collect_s, 1e-9)
                row.update(evaluation)
                self.metrics.write(row)
                if self.logger is not None:  # after the row: a resume replays what it lacks
                    self.logger.log_metrics(
                        {f"train/{k}": v for k, v in row.items() if _finite(v)}, step=self.episodes
                    )
                    for new_phase in fired:
                        self.logger.log_scalar("env/phase", new_phase, step=self.episodes)
                self._phase_wall[phase] += time.perf_counter() - last
                progress.update(finished["count"])
                progress.set_postfix(
                    phase=self.hook.phase,
                    hunters=f"{row['hunters_return']:.1f}",
                    prey=f"{row['prey_return']:.1f}",
                )
                if self.episodes >= total:
                    break
                self._elapsed = time.perf_counter() - start
                regular = next_checkpoint is not None and self.episodes >= next_checkpoint
                if self._stop is not None:  # no reset follows unless a regular one was due
                    path = self.checkpoint(replay_reset=not regular)
                    exit_code = 128 + self._stop  # as the shell's for a signal (130: SIGINT)
                    raise Interrupted(self._stop, self.run_dir, path, self.episodes)
                if regular:
                    self.checkpoint()
                    self.collector.reset()  # a resume starts here too (see checkpoint())
                    next_checkpoint = self._next_checkpoint()
                last = time.perf_counter()
            self._elapsed = time.perf_counter() - start
            # the end checkpoint's state from before the final cross-play draws its random
            # opponents: a resume of it (summary.json deleted) evaluates the same draws again
            end_state = self.state_dict() if cfg.keep_checkpoints else None
            summary = self._summary(self._elapsed)
            # rows, then summary.json, then the end checkpoint, each on the disk first: a kill
            # between them resumes from the previous checkpoint and rewrites the same summary
            self.metrics.sync()
            write_atomic(summary_path, json.dumps(summary, indent=2))
            if cfg.keep_checkpoints:
                self.checkpoint(state=end_state)
            else:  # a finished run needs none (e.g. a sweep's, or the demo's)
                remove_checkpoints(self.run_dir)
            exit_code = 0
        except OSError as err:  # metrics.csv or summary.json: a full disk, say
            raise TrainingError(
                f"could not write the run's records ({io_reason(err)}) at episode "
                f"{self.episodes}; {self._last_good()}"
            ) from err
        except NonFiniteError as err:
            self._record_divergence(err)  # a report tells it from a run still going
            raise TrainingError(
                f"{err} at episode {self.episodes}, after {self.updates} updates; "
                f"{self._last_good()}"
            ) from err
        finally:
            restore_signal_handlers(handlers)
            progress.close()
            self._release(exit_code)
        return RunResult(self.run_dir, summary)

    # --------------------------------------------------------------- the steps
    def _check_rewards(self, batch: TensorDictBase) -> None:
        for group in self.layout.groups:
            reward = batch.get(("next", group, "reward"))
            if not torch.isfinite(reward).all():
                bad = reward[~torch.isfinite(reward)][0].item()
                raise NonFiniteError(f"the reward of group {group!r}", bad)

    def _transitions(self, batch: TensorDictBase) -> TensorDictBase:
        """The joint transitions to store; with AW on returns, each step's ``rew_i`` too."""
        joint = self.layout.joint_transitions(batch)
        if self.aw_reward in ("return_to_go", "episode_return"):
            add_return_keys(batch, list(self.layout.groups), gamma=self.config.gamma)
            key = REWARD_KEYS[self.aw_reward]
            values = [batch.get(("next", g, key)) for g in self.layout.groups]
            joint.set(("next", JOINT, key), torch.cat(values, dim=-2))
        return joint

    def _record_episodes(self, batch: TensorDictBase) -> dict[str, Any]:
        """Team returns (sum over the episode, mean over the team) of the finished episodes."""
        done = batch.get(("next", "done")).squeeze(-1)
        count = int(done.sum())
        out: dict[str, Any] = {"count": count}
        if count:
            phases = batch.get(("next", "phase"))[done].reshape(-1).tolist()
            for group, team in TEAMS.items():
                ret = batch.get(("next", group, "episode_reward"))[done]
                ret = ret.reshape(count, -1).mean(-1).tolist()
                out[team] = sum(ret) / count
                for p, r in zip(phases, ret, strict=True):
                    self._returns[p][team].append(r)
        self.episodes += count
        return out

    def _train_step(self, frames: int) -> tuple[dict[str, float], int, int]:
        """The updates due after ``frames`` new env steps; returns mean losses, skipped, done."""
        cfg = self.config
        self._credit += frames * cfg.updates_per_round / cfg.update_every
        due = int(self._credit)
        self._credit -= due
        sums: dict[str, torch.Tensor] = {}
        done = 0
        ready = len(self.buffer) >= max(cfg.learning_starts, cfg.batch_size)
        chunk = 1 if self.method.sampler == "per" else SAMPLE_CHUNK  # PER: fresh priorities
        for sample in minibatches(self.buffer, due if ready else 0, cfg.batch_size, chunk):
            out = self.agent.update(sample)
            self.updates += 1  # (a NaN in the next one names the updates made before it)
            if self.method.sampler == "per":
                self.buffer.update_priority(
                    sample.get("index"), sample.get("td_error").detach().amax(-1)
                )
            for key in self._log_keys:
                if key in out.keys():
                    value = out.get(key).detach().float()
                    sums[key] = sums[key] + value if key in sums else value
            done += 1
        means = {k: (v / done).item() for k, v in sums.items()} if done else {}
        return means, due - done, done
