"""Conformance, continued: writers in other processes (forked and spawned) and the window.

The multiprocess contracts of TorchRL's ``test/rb`` for a uniform sampler, written for our
components: writes from other processes enter a shared window, and an unshared one refuses
them (never records slots whose data this process does not have). Split from
``test_conformance_screening.py``, whose ``items`` builder these tests reuse.
"""

from __future__ import annotations

import multiprocessing

import pytest
import torch
from test_conformance_screening import items
from torchrl.data import LazyMemmapStorage, LazyTensorStorage

from ace_torchrl.compat import TensorDictReplayBuffer
from ace_torchrl.data import ChangePointSampler, ScreenedReplayBuffer


def _shared_writer(rb, queue, action: str = "extend") -> None:
    try:
        if action == "extend":
            rb.extend(items(20, 1, start=500))
        else:
            rb.sample()
        queue.put("ok")
    except Exception as err:  # report, so the parent can assert on the message
        queue.put(f"{type(err).__name__}: {err}")


def _run_writers(rb, n: int = 2, action: str = "extend", method: str = "fork") -> list[str]:
    ctx = multiprocessing.get_context(method)
    queue = ctx.Queue()
    procs = [ctx.Process(target=_shared_writer, args=(rb, queue, action)) for _ in range(n)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=60)
    return [queue.get(timeout=10) for _ in procs]


class TestMultiprocessWrites:
    """Writers in forked processes, with a storage whose content is shared (as TorchRL needs)."""

    @pytest.mark.parametrize("how", ["share()", "shared=True"])
    @pytest.mark.parametrize("kind", ["tensor_shared_init", "memmap"])
    def test_writes_from_other_processes_enter_the_window(self, how, kind, tmp_path):
        if kind == "memmap":
            storage = LazyMemmapStorage(200, scratch_dir=tmp_path)
        else:
            storage = LazyTensorStorage(200, shared_init=True)
        rb = ScreenedReplayBuffer(storage=storage, batch_size=8, shared=how == "shared=True")
        if how == "share()":
            rb.share(True)
        rb.extend(items(100, 0))
        rb.mark_change()
        assert _run_writers(rb) == ["ok", "ok"]
        assert len(rb) == 140 and rb.window_size == 40 and rb.can_sample()
        assert (torch.cat([rb.sample()["tag"] for _ in range(5)]) == 1).all()

    @pytest.mark.parametrize("how", ["share()", "shared=True"])
    def test_a_shared_buffer_over_a_private_storage_shares_its_content_at_fork(self, how):
        """shared=True (or share()) over a plain LazyTensorStorage shared the window only: a
        forked writer's slots entered it, and every screened draw read memory that this
        process never got (uninitialised floats). The content is now shared at the fork."""
        rb = ScreenedReplayBuffer(
            storage=LazyTensorStorage(200), batch_size=8, shared=how == "shared=True"
        )
        rb.extend(items(100, 0))
        if how == "share()":
            rb.share(True)
        rb.mark_change()
        assert _run_writers(rb) == ["ok", "ok"]
        assert len(rb) == 140 and rb.window_size == 40
        assert (torch.cat([rb.sample()["tag"] for _ in range(5)]) == 1).all()

    def test_a_shared_window_refuses_a_writer_whose_storage_is_its_own(self):
        """The storage first filled in the child (no shared_init): its content is the
        child's alone, so its slots must not enter the window the parent screens."""
        rb = ScreenedReplayBuffer(storage=LazyTensorStorage(200), batch_size=8, shared=True)
        rb.mark_change()
        (answer,) = _run_writers(rb, n=1)
        assert answer.startswith("RuntimeError") and "content is private" in answer
        assert rb.window_size == 0

    def test_a_shared_init_storage_shares_the_window_by_itself(self):
        rb = ScreenedReplayBuffer(storage=LazyTensorStorage(200, shared_init=True), batch_size=8)
        assert rb.sampler.is_shared
        rb.extend(items(100, 0))
        rb.mark_change()
        assert _run_writers(rb, n=1) == ["ok"] and rb.window_size == 20

    def test_writes_before_the_change_in_other_processes(self):
        storage = LazyTensorStorage(200, shared_init=True)
        rb = ScreenedReplayBuffer(storage=storage, batch_size=8).share(True)
        rb.extend(items(100, 0))
        assert _run_writers(rb, n=1) == ["ok"]
        assert not rb.screening and len(rb) == 120

    def test_an_unshared_window_refuses_other_processes(self):
        sampler = ChangePointSampler(min_window=1)
        storage = LazyTensorStorage(200, shared_init=True)
        rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=8).share(True)
        rb.extend(items(100, 0))
        sampler.mark_change()  # never saw the storage; a plain share() does not reach it
        answers = _run_writers(rb, n=1)
        assert answers[0].startswith("RuntimeError") and "share" in answers[0]
        assert not sampler.is_shared  # it had seen no storage when the process started
        assert sampler.window_size == 0 and not rb.can_sample()  # no wrong data served
        # TorchRL's buffer wrote before it told the sampler: the rows are in the shared storage
        # (the documented order), but never in the window
        assert len(rb) == 120

    @pytest.mark.parametrize("method", ["fork", "spawn"])
    def test_a_plain_buffer_shares_the_window_when_processes_start(self, method, tmp_path):
        """TorchRL's own ``ReplayBuffer(...).share(True)`` never reaches the sampler: the window
        moves into shared memory when the processes start, once the sampler has seen a storage
        whose content they share (a memmap storage, unlike a ``shared_init`` one, does not make
        the sampler share at first sight)."""
        sampler = ChangePointSampler(min_window=1)
        storage = LazyMemmapStorage(200, scratch_dir=tmp_path)
        rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=8).share(True)
        rb.extend(items(100, 0))
        rb.sample()  # the sampler sees the storage it draws from
        sampler.mark_change()
        assert not sampler.is_shared
        assert _run_writers(rb, method=method) == ["ok", "ok"]
        assert sampler.is_shared and len(rb) == 140 and sampler.window_size == 40
        assert (torch.cat([rb.sample()["tag"] for _ in range(5)]) == 1).all()

    def test_a_window_over_a_private_storage_stays_private_at_fork(self):
        """A forked child's writes to a private storage never reach this process: the window
        must not record them (post-change slots holding old data), so it refuses them."""
        sampler = ChangePointSampler(200, min_window=1)
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(200), sampler=sampler, batch_size=8)
        rb.extend(items(100, 0))
        sampler.mark_change(storage=rb.storage)
        answers = _run_writers(rb, n=1)
        assert answers[0].startswith("RuntimeError") and "shared_init" in answers[0]
        assert not sampler.is_shared and sampler.window_size == 0

    def test_an_unshared_window_refuses_draws_in_other_processes(self):
        sampler = ChangePointSampler(min_window=1)
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(200), sampler=sampler, batch_size=8)
        rb.extend(items(100, 0))
        sampler.mark_change()
        rb.extend(items(10, 1))
        answers = _run_writers(rb, n=1, action="sample")  # a forked copy's window goes stale
        assert answers[0].startswith("RuntimeError") and "a draw from process" in answers[0]

    def test_an_unshared_window_takes_other_processes_writes_while_not_screening(self):
        """As RandomSampler: nothing to track before a change. The screening flag itself is
        shared, so a change marked later makes those writers refuse instead of going unseen."""
        sampler = ChangePointSampler(min_window=1)
        storage = LazyTensorStorage(200, shared_init=True)
        rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=8).share(True)
        rb.extend(items(100, 0))
        assert _run_writers(rb, n=1) == ["ok"] and len(rb) == 120
        sampler.mark_change()
        answers = _run_writers(rb, n=1)
        assert answers[0].startswith("RuntimeError") and sampler.window_size == 0

    def test_plain_buffer_with_a_shared_sampler(self):
        sampler = ChangePointSampler(200, min_window=1).share_memory_()
        storage = LazyTensorStorage(200, shared_init=True)
        rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=8).share(True)
        rb.extend(items(100, 0))
        sampler.mark_change(storage=rb.storage)
        assert _run_writers(rb, n=1) == ["ok"]
        assert sampler.window_size == 20 and (rb.sample()["tag"] == 1).all()

    @pytest.mark.parametrize("method", ["fork", "spawn"])
    def test_a_compilable_storage_keeps_other_processes_writes_out_of_the_window(self, method):
        """A ``compilable=True`` storage's length and rows stay private to each process, though
        TorchRL's ``_fork_safe()`` answers True for it: a write there, while screening, is
        refused rather than entering a window the owner would draw old rows from."""
        storage = LazyTensorStorage(200, compilable=True)
        rb = ScreenedReplayBuffer(storage=storage, batch_size=8, min_window=1)
        rb.extend(items(100, 0))
        rb.mark_change()
        answers = _run_writers(rb, n=1, method=method)
        assert answers[0].startswith("RuntimeError"), answers
        assert not rb.sampler.is_shared and rb.window_size == 0 and not rb.can_sample()

    def test_sharing_needs_a_bounded_capacity(self):
        with pytest.raises(ValueError, match="capacity=None"):
            ChangePointSampler().share_memory_()


def test_a_pickled_shared_sampler_is_a_private_copy_in_another_process(tmp_path):
    """A shared sampler saved with pickle (not handed to a process being started) comes back
    as a copy with its own window, owned by the process that loads it. Before, it kept the
    shared flag and the first owner's pid, and every screened draw in a new process raised
    ("a draw from process ... into a window shared with the owner ...")."""
    import pickle
    import subprocess
    import sys

    rb = ScreenedReplayBuffer(storage=LazyTensorStorage(200), batch_size=8, shared=True)
    rb.extend(items(100, 0))
    rb.share(True)
    rb.mark_change()
    rb.extend(items(20, 1, start=500))
    path = tmp_path / "sampler.pkl"
    path.write_bytes(pickle.dumps(rb.sampler))
    code = (
        "import os, pickle, sys; s = pickle.loads(open(sys.argv[1], 'rb').read()); "
        "s._check_process('draw'); "
        "print(s.is_shared, s._owner_pid == os.getpid(), s.window_size, s.screening)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split() == ["False", "True", "20", "True"]
    assert rb.sampler.is_shared  # the original is unchanged
