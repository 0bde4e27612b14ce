"""pytest plugin for `make test-low`: skip the tests of features that torchrl 0.11 lacks.

Each entry names a test (a node-id prefix) and the torchrl feature it exercises. They test
TorchRL's own API on plain TorchRL objects (a plain ``TensorDictReplayBuffer.can_sample``,
``ReplayBufferEnsemble(p="sampleable")``, prioritized replay's C++ extension), which this
package cannot add to TorchRL's classes; this package's own classes get the same behaviour
from ``ace_torchrl.compat`` and are tested at both ends. The skip is applied only where the
installed torchrl lacks the feature, and an entry that matches no collected test is warned
about, so the list cannot go stale silently. The better home for each is a ``skipif`` on the test
itself (``ace_torchrl.compat.HAS_BUFFER_CAN_SAMPLE`` / ``HAS_TORCHRL_EXTENSION``).
"""

from __future__ import annotations

import warnings

import pytest
from torchrl.objectives import LossModule

from ace_torchrl import compat

_CAN_SAMPLE = "torchrl < 0.14: a plain TorchRL buffer has no can_sample()"
_ENSEMBLE = 'torchrl < 0.14: ReplayBufferEnsemble has no p="sampleable"'
_EXTENSION = "torchrl's C++ extension (PrioritizedSampler) does not load with this torch"
_WEIGHTS = (
    "torchrl < 0.14: the reference, DDPGLoss itself, refuses a [B] priority weight on the "
    "[B, N] per-agent loss (JointDDPGLoss spreads it, as torchrl >= 0.14 does)"
)

# node-id prefix -> (the feature is missing, reason)
SKIPS: dict[str, tuple[bool, str]] = {
    "tests/test_screening.py::TestMinWindow::test_plain_torchrl_buffer_with_the_sampler": (
        not compat.HAS_BUFFER_CAN_SAMPLE,
        _CAN_SAMPLE,
    ),
    "tests/test_conformance_screening.py::TestEmpty::test_empty_buffer_is_refused_like_randomsampler": (
        not compat.HAS_BUFFER_CAN_SAMPLE,
        _CAN_SAMPLE,
    ),
    "tests/test_conformance_screening.py::TestEmpty::test_empty_ends_screening[sampler": (
        not compat.HAS_BUFFER_CAN_SAMPLE,
        _CAN_SAMPLE,
    ),
    "tests/test_conformance_screening.py::TestWriters::test_rejected_items_stay_out_of_the_window[sampler]": (
        not compat.HAS_BUFFER_CAN_SAMPLE,
        _CAN_SAMPLE,
    ),
    "tests/test_conformance_multiprocess.py::TestMultiprocessWrites::test_an_unshared_window_refuses_other_processes": (
        not compat.HAS_BUFFER_CAN_SAMPLE,
        _CAN_SAMPLE,
    ),
    "ace_torchrl/data/screening.py::ace_torchrl.data.screening.ChangePointSampler": (
        not compat.HAS_BUFFER_CAN_SAMPLE,
        _CAN_SAMPLE,
    ),
    "tests/test_conformance_screening.py::TestEnsemble::test_sampleable_weights_skip_a_member_below_min_window": (
        compat.TORCHRL_VERSION < (0, 14),
        _ENSEMBLE,
    ),
    "tests/test_benchmarks.py::test_sampler_benchmark_compares_with_torchrls_prioritized_sampler": (
        not compat.HAS_TORCHRL_EXTENSION,
        _EXTENSION,
    ),
    "tests/test_runner.py::test_per_really_uses_priorities": (
        not compat.HAS_TORCHRL_EXTENSION,
        _EXTENSION,
    ),
    "tests/test_equivalence.py::test_losses_gradients_and_parameters_match_the_generic_update[per]": (
        not hasattr(LossModule, "_reduce_loss"),
        _WEIGHTS,
    ),
    "tests/test_examples.py::test_sampler_benchmark_runs_and_prints_its_json": (
        not compat.HAS_TORCHRL_EXTENSION,
        _EXTENSION,
    ),
    "tests/test_runner.py::test_every_method_runs_on_both_backends[vmas-per]": (
        not compat.HAS_TORCHRL_EXTENSION,
        _EXTENSION,
    ),
    "tests/test_runner.py::test_every_method_runs_on_both_backends[mpe-per]": (
        not compat.HAS_TORCHRL_EXTENSION,
        _EXTENSION,
    ),
}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    whole_suite = not (config.option.file_or_dir or config.getoption("keyword"))
    unmatched = set(SKIPS)
    for item in items:
        for prefix, (missing, reason) in SKIPS.items():
            if item.nodeid.startswith(prefix):
                unmatched.discard(prefix)
                if missing:
                    item.add_marker(pytest.mark.skip(reason=reason))
    if unmatched and whole_suite:  # a narrowed run need not collect every listed test
        warnings.warn(
            f".ci/torchrl_low.py lists tests that do not exist: {sorted(unmatched)}", stacklevel=2
        )
