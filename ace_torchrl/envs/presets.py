"""The paper's six dynamic environments as data, and a picture of their phases.

The paper (section 4) draws its boxes in Figures 3, 5 and 7 without coordinates; the boxes
below are our reading of those figures, fixed here once so that every run, plot and report
uses the same ones (``ace_torchrl.envs.presets.PRESETS``; ``plot_phases`` draws them).

=================  ========  ==============  ============================================
preset             episodes  changes at      what changes
=================  ========  ==============  ============================================
``ablation``       30,000    10,000          prey: lower-left box -> whole map
``obstacles``      30,000    10,000          obstacles: upper-right box -> whole map
``agents_bunker``  30,000    10,000          bunker throughout; prey: upper-left box ->
                                             agents and obstacles random
``compound``       30,000    10,000          before: obstacles in B, prey in R; after:
                                             hunters in B, the rest random
``continuous_1``   60,000    10,000, 35,000  prey box -> prey random -> obstacles random
``continuous_2``   60,000    30,000, 40,000  the same phases, other times
=================  ========  ==============  ============================================
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ace_torchrl.envs.phases import ARENA_BOUND, ChangeSchedule, Phase, Region

__all__ = ["PRESETS", "REWARDS", "Preset", "get_preset", "plot_phases"]

# The boxes (see the module docstring).
LOWER_LEFT = Region((-1.0, -1.0), (-0.5, -0.5), "lower-left box")
UPPER_LEFT = Region((-1.0, 0.5), (-0.5, 1.0), "upper-left box")
UPPER_RIGHT = Region((0.3, 0.3), (0.9, 0.9), "upper-right box")
BOX_B = Region((0.3, 0.3), (0.9, 0.9), "box B")
BOX_R = Region((-1.0, -1.0), (-0.5, -0.5), "box R")
BUNKER = Region((-0.2, -0.6), (0.2, -0.2), "bunker")

#: The reward settings (``TrainConfig.reward``), as scenario options of both backends.
#: ``"shaped"`` is the paper's (section 4.1: "the hunters are rewarded by shortening the
#: distance between them and the prey as well as capturing the prey, while the prey will move
#: away from the hunters to obtain the reward"): MPE ``simple_tag``'s own shaping for both
#: teams, on top of the capture rewards and the prey's boundary penalty. ``"sparse"`` is the
#: capture rewards (and boundary penalty) alone, what the first ablation
#: (``reports/ablation-sparse/``) ran.
REWARDS: dict[str, dict[str, bool]] = {
    "shaped": {"shape_adversary_rew": True, "shape_agent_rew": True},
    "sparse": {"shape_adversary_rew": False, "shape_agent_rew": False},
}

#: Scenario options every paper preset uses: mpe2's physics on VMAS, the paper's reward.
PAPER_ENV_OPTIONS: dict[str, Any] = {"mpe_faithful": True, **REWARDS["shaped"]}


@dataclass(frozen=True)
class Preset:
    """A named dynamic environment: its phases, its change schedule and its env options.

    Examples:
        >>> p = get_preset("ablation")
        >>> p.schedule.change_episodes, len(p.phases)
        ((10000,), 2)
        >>> short = p.with_episodes(300)
        >>> short.schedule.change_episodes
        (100,)
        >>> env = short.make_env("vmas", num_envs=4, seed=0)
        >>> env.phases == p.phases
        True
    """

    name: str
    description: str
    phases: tuple[Phase, ...]
    schedule: ChangeSchedule
    env_options: dict[str, Any] = field(default_factory=lambda: dict(PAPER_ENV_OPTIONS))
    paper_table: str = ""

    def __post_init__(self) -> None:
        if len(self.phases) != self.schedule.num_phases:
            raise ValueError(
                f"preset {self.name!r}: {len(self.phases)} phases for a schedule of "
                f"{self.schedule.num_phases}"
            )

    def with_episodes(self, num_episodes: int) -> Preset:
        """The same preset over ``num_episodes``, change points scaled proportionally."""
        return Preset(
            self.name,
            self.description,
            self.phases,
            self.schedule.scaled(num_episodes),
            dict(self.env_options),
            self.paper_table,
        )

    def make_env(self, backend: str = "vmas", **kwargs: Any):
        """:func:`~ace_torchrl.envs.make_tag_env` with this preset's phases and schedule.

        ``kwargs`` (``num_envs``, ``seed``, ``device``, scenario options) override
        :attr:`env_options`.
        """
        from ace_torchrl.envs.factory import make_tag_env

        options = {**self.env_options, **kwargs}
        return make_tag_env(backend, phases=self.phases, schedule=self.schedule, **options)

    def plot(self, path: str | Path) -> Path:
        """Draw the preset's phases to a PNG at ``path``; returns the path."""
        changes = ", ".join(f"{c:,}" for c in self.schedule.change_episodes)
        title = f"{self.name}: {self.schedule.num_episodes:,} episodes, changes at {changes}"
        return plot_phases(self.phases, path, title=title)


def _preset(name, description, phases, episodes, changes, table) -> Preset:
    return Preset(
        name, description, tuple(phases), ChangeSchedule(episodes, changes), paper_table=table
    )


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        _preset(
            "ablation",
            "prey spawn: lower-left box, then the whole map (hunters, obstacles random)",
            [Phase(prey=LOWER_LEFT, name="prey in lower-left box"), Phase(name="all random")],
            30_000,
            (10_000,),
            "Table 3",
        ),
        _preset(
            "obstacles",
            "obstacle spawn: upper-right box, then the whole map",
            [Phase(obstacles=UPPER_RIGHT, name="obstacles in box"), Phase(name="all random")],
            30_000,
            (10_000,),
            "Table 4, scenario 1",
        ),
        _preset(
            "agents_bunker",
            "a bunker hides agents inside it; prey spawn: upper-left box, then all random",
            [
                Phase(prey=UPPER_LEFT, bunker=BUNKER, name="prey in box, bunker"),
                Phase(bunker=BUNKER, name="all random, bunker"),
            ],
            30_000,
            (10_000,),
            "Table 4, scenario 2",
        ),
        _preset(
            "compound",
            "before: obstacles in box B, prey in box R; after: hunters in box B, the rest random",
            [
                Phase(obstacles=BOX_B, prey=BOX_R, name="obstacles in B, prey in R"),
                Phase(hunters=BOX_B, name="hunters in B"),
            ],
            30_000,
            (10_000,),
            "Table 4, scenario 3",
        ),
        _preset(
            "continuous_1",
            "two changes: prey box -> prey random (obstacles still boxed) -> all random",
            [
                Phase(prey=LOWER_LEFT, obstacles=UPPER_RIGHT, name="prey and obstacles boxed"),
                Phase(obstacles=UPPER_RIGHT, name="obstacles boxed"),
                Phase(name="all random"),
            ],
            60_000,
            (10_000, 35_000),
            "Table 5",
        ),
        _preset(
            "continuous_2",
            "the continuous_1 phases with changes at 30,000 and 40,000",
            [
                Phase(prey=LOWER_LEFT, obstacles=UPPER_RIGHT, name="prey and obstacles boxed"),
                Phase(obstacles=UPPER_RIGHT, name="obstacles boxed"),
                Phase(name="all random"),
            ],
            60_000,
            (30_000, 40_000),
            "Table 6",
        ),
    )
}


def get_preset(name: str) -> Preset:
    """The preset called ``name``; ``ValueError`` listing the known ones otherwise."""
    try:
        return PRESETS[name]
    except (KeyError, TypeError):
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {name!r}") from None


_COLORS = {"hunters": "tab:red", "prey": "tab:green", "obstacles": "0.3"}


def plot_phases(
    phases: tuple[Phase, ...] | list[Phase], path: str | Path, *, title: str = ""
) -> Path:
    """Draw each phase's spawn regions (and bunker) side by side; write a PNG to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, len(phases), figsize=(4.2 * len(phases), 4.8), squeeze=False)
    handles: dict[str, object] = {}
    for i, (ax, phase) in enumerate(zip(axes[0], phases, strict=True)):
        ax.add_patch(
            Rectangle((-ARENA_BOUND,) * 2, 2 * ARENA_BOUND, 2 * ARENA_BOUND, fill=False, lw=1.5)
        )
        offsets = {"hunters": 0.0, "prey": 0.015, "obstacles": 0.03}
        for group, color in _COLORS.items():
            r = phase.region(group)
            d = offsets[group]
            ax.add_patch(
                Rectangle(
                    (r.low[0] + d, r.low[1] + d),
                    r.high[0] - r.low[0] - 2 * d,
                    r.high[1] - r.low[1] - 2 * d,
                    fill=False,
                    ls="--",
                    lw=1.8,
                    ec=color,
                    label=f"{group} spawn",
                )
            )
        if phase.bunker is not None:
            b = phase.bunker
            ax.add_patch(
                Rectangle(
                    b.low,
                    b.high[0] - b.low[0],
                    b.high[1] - b.low[1],
                    fc="tab:red",
                    alpha=0.25,
                    hatch="//",
                    label="bunker",
                )
            )
        ax.set_xlim(-1.15, 1.15)
        ax.set_ylim(-1.15, 1.15)
        ax.set_aspect("equal")
        ax.set_title(f"phase {i}: {phase.name}" if phase.name else f"phase {i}", fontsize=10)
        handles.update(zip(*reversed(ax.get_legend_handles_labels()), strict=True))
    if title:
        fig.suptitle(title, fontsize=11)
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=4, frameon=False)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
