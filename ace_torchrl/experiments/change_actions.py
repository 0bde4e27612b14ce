"""What a run does at an environment change, and the exploration noise's schedule.

Mixed into :class:`~ace_torchrl.experiments.runner.Run`; it reads the run's attributes. A
method (:mod:`ace_torchrl.experiments.methods`) names its change actions; each is an
``_action_<name>`` here, run in the method's declared order.
"""

from __future__ import annotations

from typing import Any

__all__ = ["ChangeActions"]


class ChangeActions:
    """The change actions and the noise schedule of :class:`~ace_torchrl.experiments.runner.Run`."""

    def _on_change(self, phase: int, episodes: int) -> None:
        """Run the method's change actions, in its declared order."""
        for action in self.method.on_change:
            getattr(self, f"_action_{action}")()

    def _detect_change(self, finished: dict[str, Any]) -> None:
        """Feed the change detectors; on an alarm, the method's change actions run now."""
        alarms = [d.update(finished[team]) for team, d in self._change_detectors.items()]
        if any(alarms):
            self.detections.append(self.episodes)
            for detector in self._change_detectors.values():
                detector.reset()
            self._on_change(self.hook.phase, self.episodes)

    def _action_mark_change(self) -> None:
        self.buffer.mark_change()

    def _action_aw_on_change(self) -> None:
        self.agent.aw.on_change()
        for detector in self._aw_detectors.values():
            detector.reset(self.episodes)

    def _aw_converged(self) -> bool:
        return all(d.converged for d in self._aw_detectors.values())

    def _action_reset_buffer(self) -> None:
        self.buffer.empty()

    def _action_reset_networks(self) -> None:
        self.agent.reset_networks()

    def _action_reset_optimizers(self) -> None:
        self.agent.make_optimizers()

    def _action_reset_noise(self) -> None:
        self._noise_frames = 0
        self._anneal_noise(0)

    def _anneal_noise(self, frames: int) -> None:
        """Linear annealing of the noise scale over ``noise_anneal_fraction`` of the run.

        (TorchRL's ``module.step(frames)`` loops once per frame; this sets the value directly.)
        """
        cfg = self.config
        self._noise_frames += frames
        horizon = max(
            1, int(cfg.noise_anneal_fraction * self.schedule.num_episodes * cfg.max_steps)
        )
        frac = min(1.0, self._noise_frames / horizon)
        value = cfg.noise_sigma_init + frac * (cfg.noise_sigma_end - cfg.noise_sigma_init)
        for module in self.noise:
            scale = module.sigma if hasattr(module, "sigma") else module.eps  # Gaussian / OU
            scale.data.fill_(value)
