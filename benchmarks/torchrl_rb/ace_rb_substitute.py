"""A pytest plugin that runs TorchRL's own replay-buffer tests with our components substituted.

Loaded with ``-p ace_rb_substitute`` (this folder on ``PYTHONPATH``) and configured by the
environment, it replaces, before the test modules are imported, the names the tests and the
buffers' defaults use:

``ACE_RB_SUBSTITUTE``
    ``random`` (nothing replaced: the baseline), ``cps`` (``RandomSampler`` is a
    ``ChangePointSampler`` that never screens), ``cps-screening`` (a ``ChangePointSampler``
    that is screening from its construction: ``mark_change()`` before anything is written),
    ``cps-screening-min1`` (the same with ``min_window=1``), ``srb`` (``TensorDictReplayBuffer``
    is a ``ScreenedReplayBuffer`` wherever the test gives no sampler or a ``RandomSampler``),
    ``srb-screening`` (the same, ``mark_change()`` right after construction).
``ACE_RB_REPORT``
    a JSON file written at the end of the session: per test node id, its outcome (``failed``
    if any phase failed or errored, else ``skipped`` or ``passed``), whether it built the
    substitute (in the baseline: a ``RandomSampler``), and the first line of its error.

``RandomSampler(replacement=False)`` keeps RandomSampler's own dispatch to
``SamplerWithoutReplacement``. Nothing of TorchRL is copied here; ``benchmarks/torchrl_rb_suite.py``
runs the suite once per configuration and compares the outcomes.
"""

from __future__ import annotations

import json
import os
import signal
import sys
from typing import Any

import pytest
from torchrl.data import RandomSampler as _TorchRLRandomSampler
from torchrl.data import SamplerWithoutReplacement
from torchrl.data import TensorDictReplayBuffer as _TorchRLBuffer

from ace_torchrl.data import ChangePointSampler, ScreenedReplayBuffer

MODES = ("random", "cps", "cps-screening", "cps-screening-min1", "srb", "srb-screening")
_BUILT = [False]
_REPORT: dict[str, dict[str, Any]] = {}


def _replace(original: type, substitute: type, *, internal: bool) -> None:
    """Rebind ``original`` to ``substitute`` in torchrl's public namespaces (and internals)."""
    for name, module in list(sys.modules.items()):
        if module is None or not name.startswith("torchrl"):
            continue
        public = name in ("torchrl.data", "torchrl.data.replay_buffers") or name.endswith(
            ("samplers", "replay_buffers.replay_buffers")
        )
        if not (public or internal) or (not internal and name == original.__module__):
            continue  # the defining module keeps its class: TorchRL's own instances pickle
        if getattr(module, original.__name__, None) is original:
            setattr(module, original.__name__, substitute)


_MODE = os.environ.get("ACE_RB_SUBSTITUTE", "random")
_SCREENING = _MODE in ("cps-screening", "cps-screening-min1", "srb-screening")
_MIN_WINDOW = 1 if _MODE == "cps-screening-min1" else None


# Module-level classes, so that the tests that pickle a buffer (into another process, or a
# checkpoint) find them: the plugin's folder is on the children's PYTHONPATH too. Named as
# the classes they stand in for, for the tests' messages and reprs.
class RandomSampler(ChangePointSampler):
    """A ``ChangePointSampler`` under TorchRL's name; screening from construction if asked."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("min_window", _MIN_WINDOW)
        super().__init__(*args, **kwargs)
        _BUILT[0] = True
        if _SCREENING:
            self.mark_change()


class _CoversTorchRLs(type(ScreenedReplayBuffer)):
    """``isinstance(TorchRL's buffer, the stand-in)`` is True, as it is for the name it takes."""

    def __instancecheck__(cls, obj: Any) -> bool:
        return isinstance(obj, _TorchRLBuffer) or super().__instancecheck__(obj)

    def __subclasscheck__(cls, sub: type) -> bool:
        return issubclass(sub, _TorchRLBuffer) or super().__subclasscheck__(sub)


class TensorDictReplayBuffer(ScreenedReplayBuffer, metaclass=_CoversTorchRLs):
    """A ``ScreenedReplayBuffer`` wherever TorchRL's would get no sampler or a RandomSampler.

    With another sampler the test gets TorchRL's own buffer, which ``isinstance`` counts as
    this class, as the test expects of the name.
    """

    def __new__(cls, *args: Any, **kwargs: Any) -> Any:
        sampler = kwargs.get("sampler")
        foreign = args or not (sampler is None or type(sampler) is _TorchRLRandomSampler)
        if foreign and cls is TensorDictReplayBuffer:
            return _TorchRLBuffer(*args, **kwargs)  # another sampler: not ours to replace
        return super().__new__(cls)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        if type(kwargs.get("sampler")) is _TorchRLRandomSampler:
            kwargs.pop("sampler")
        super().__init__(*args, **kwargs)
        _BUILT[0] = True
        if _SCREENING:
            self.mark_change()


try:  # RandomSampler(replacement=False): TorchRL's own dispatch (torchrl >= 0.15)
    from torchrl.data.replay_buffers.samplers import base as _sampler_base

    _sampler_base._REPLACEMENT_DISPATCH[RandomSampler] = SamplerWithoutReplacement
except (ImportError, AttributeError):  # torchrl < 0.15: one samplers module, no dispatch
    pass


def pytest_configure(config: pytest.Config) -> None:
    mode = _MODE
    if mode not in MODES:
        raise pytest.UsageError(f"ACE_RB_SUBSTITUTE={mode!r} is not one of {', '.join(MODES)}")
    if mode == "random":
        _track_original()
        return
    if mode.startswith("cps"):
        _replace(_TorchRLRandomSampler, RandomSampler, internal=True)  # the defaults too
    else:
        _replace(_TorchRLBuffer, TensorDictReplayBuffer, internal=False)


def _track_original() -> None:
    """In the baseline, record which tests build a RandomSampler (for the same counts)."""
    init = _TorchRLRandomSampler.__init__

    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
        init(self, *args, **kwargs)
        _BUILT[0] = True

    _TorchRLRandomSampler.__init__ = __init__


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None):
    _BUILT[0] = False
    yield
    _REPORT.setdefault(item.nodeid, {"outcome": "passed", "error": None})["built"] = _BUILT[0]


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    entry = _REPORT.setdefault(report.nodeid, {"outcome": "passed", "error": None})
    if report.failed:
        if entry["outcome"] != "failed":
            crash = getattr(report.longrepr, "reprcrash", None)
            entry["error"] = (
                crash.message.splitlines()[0][:300] if crash else str(report.longrepr)[:300]
            )
        entry["outcome"] = "failed"
    elif report.skipped and entry["outcome"] == "passed":
        entry["outcome"] = "skipped"


def _dump() -> None:
    out = os.environ.get("ACE_RB_REPORT")
    if out:
        with open(out, "w") as f:
            json.dump(_REPORT, f, indent=0, sort_keys=True)


def _dump_and_exit(signum: int, frame: Any) -> None:  # a test that hangs, killed: keep the rest
    _dump()
    sys.exit(128 + signum)


def pytest_sessionstart(session: pytest.Session) -> None:
    signal.signal(signal.SIGTERM, _dump_and_exit)


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    _dump()
