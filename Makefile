# Two commands are the whole set-up on a fresh machine: `make test` and `make demo`.
# Both create .venv when it is missing and install the package with its dev, ray and docs extras,
# at the exact versions of constraints/high.txt (today's torchrl). `make test` also builds
# .venv-low at constraints/low.txt (the oldest supported torchrl, with BenchMARL) and runs
# the fast suite there too, then builds the sdist and wheel and tests the installed wheel,
# and builds the docs strictly.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
LOCK := constraints/high.txt
EXTRAS := dev,ray,docs
LOW_VENV ?= .venv-low
LOW_PY := $(LOW_VENV)/bin/python
LOW_STAMP := $(LOW_VENV)/.installed
LOW_LOCK := constraints/low.txt
LOW_EXTRAS := dev,benchmarl

DEPS := $(VENV)/.deps
LOW_DEPS := $(LOW_VENV)/.deps

# $(call deps,VENV,LOCK): the venv with exactly the lock's packages, not yet this one. It builds
# nothing from the source tree, so the two venvs' can be installed side by side.
define deps
	test -x $(1)/bin/python || $(PYTHON) -m venv $(1)
	$(1)/bin/python -m pip install --quiet -c $(2) pip
	$(1)/bin/python -m pip install --quiet -r $(2)
	touch $(1)/.deps
endef

# $(call install,VENV,LOCK,EXTRAS): then the editable install, at exactly the lock's versions.
# It writes ace_torchrl.egg-info into the source tree: one at a time.
define install
	$(1)/bin/python -m pip install --quiet -c $(2) -e ".[$(3)]"
	touch $(1)/.installed
endef

.PHONY: docs test test-high test-low test-dist dist lock test-slow demo env-demo lint format bench clean

$(DEPS): $(LOCK)
	$(call deps,$(VENV),$(LOCK))

$(LOW_DEPS): $(LOW_LOCK)
	$(call deps,$(LOW_VENV),$(LOW_LOCK))

$(STAMP): pyproject.toml $(DEPS)
	$(call install,$(VENV),$(LOCK),$(EXTRAS))

$(LOW_STAMP): pyproject.toml $(LOW_DEPS)
	$(call install,$(LOW_VENV),$(LOW_LOCK),$(LOW_EXTRAS))

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

# Two jobs at a time (one per core, one torch thread each): the two venvs' packages side by
# side, this package into each, then the two suites, each in its own venv, then the packaging
# and the docs on whichever core frees first.
test:
	$(MAKE) -j2 --output-sync=target $(DEPS) $(LOW_DEPS)
	$(MAKE) $(STAMP) $(LOW_STAMP) lint
	OMP_NUM_THREADS=1 $(MAKE) -j2 --output-sync=target test-high test-low test-dist docs

# The fast suite at the newest supported torchrl (the lock every other target uses).
test-high: $(STAMP)
	ACE_TORCHRL_LOCK=$(LOCK) $(PY) -m pytest -q -m "not slow" --durations=25 $(HIGH_RUN_ONCE)

# The fast suite at the oldest supported torchrl, with BenchMARL 1.5.2 installed. The two
# locks differ only in torch, torchrl, tensordict and BenchMARL, so some tests run once.
# In test-low only (it is the shorter suite, so this balances the two cores): the report's
# statistics tests (synthetic run trees through numpy, SciPy, rliable, lifelines and
# matplotlib, at the same versions in both locks) and the paper-scale benchmark's smoke test
# (it checks the benchmark's arithmetic and FLOP counts, not a torch version's speed).
# So do the tests of the runner's own logic around a run: the metrics' columns, wandb's
# offline default, ACE-D-auto's detector and AW's switch-off and reward choice.
HIGH_RUN_ONCE := --ignore=tests/test_report.py --ignore=tests/test_report_changes.py \
	--deselect tests/test_benchmarks.py::test_train_benchmark_reports_a_real_run_and_its_floor \
	--deselect tests/test_runner.py::test_method_actions_are_visible_in_the_metrics \
	--deselect tests/test_runner.py::test_wandb_goes_offline_by_itself \
	--deselect tests/test_runner.py::test_ace_d_auto_acts_on_its_detector_not_on_the_schedule \
	--deselect tests/test_runner.py::test_ace_d_auto_with_its_real_detector_on_a_quiet_stream \
	--deselect tests/test_runner.py::test_aw_switches_off_once_both_teams_settle \
	--deselect tests/test_runner.py::test_aw_weighs_by_the_chosen_rew_i_and_logs_its_weights
# In test-high only: the TorchRL test/rb harness's test (it targets the TorchRL whose test/rb it runs).
# The same holds for the tests of this package's own orchestration around a run: the sweep
# driver, the CLI's sweep, SIGTERM handling and its exact resume (it replays this package's
# env random state), resume's refusals and the hook's once-only firing. The TorchRL pieces
# those runs go through (collector, DDPGLoss, the buffer and its state_dict, every method on
# both backends, an exact SIGKILL resume) are tested at both ends.
# The compiled update's equivalence test (and inductor_relu.py's) runs once too: inductor compiles for 50-75 s cold,
# and what it tests is torch's (the same torch.compile path passed at 0.11 on 2026-12-17);
# the compiled path's fallbacks run at both ends.
LOW_RUN_ONCE := --ignore=tests/test_torchrl_rb_suite.py \
	--deselect tests/test_benchmarks.py::test_learning_check \
	--deselect tests/test_equivalence.py::test_the_compiled_update_matches_the_generic_update \
	--deselect tests/test_benchmarks.py::test_inductor_relu_benchmark_times_both_patterns \
	--ignore=tests/test_sweep.py \
	--deselect tests/test_resume.py::test_the_hook_never_fires_twice_or_skips_across_a_resume \
	--deselect tests/test_resume.py::test_finished_runs_can_drop_their_checkpoints \
	--deselect tests/test_resume.py::test_resuming_a_finished_run_changes_nothing \
	--deselect tests/test_resume.py::test_resume_refuses_a_changed_config_or_schema \
	--deselect tests/test_resume.py::test_sigterm_writes_a_checkpoint_and_says_how_to_resume \
	--deselect tests/test_resume.py::test_a_real_sigterm_is_caught \
	--deselect tests/test_resume.py::test_a_resume_sends_the_logger_no_step_twice \
	--deselect tests/test_resume.py::test_a_second_crash_before_the_next_checkpoint_sends_no_step_twice \
	--deselect tests/test_resume.py::test_a_resume_that_logs_elsewhere_sends_the_replayed_steps \
	--deselect tests/test_resume.py::test_a_change_is_logged_after_its_metrics_row \
	--deselect tests/test_resume.py::test_sigterm_then_resume_equals_the_uninterrupted_run \
	--deselect tests/test_resume.py::test_sigterm_at_a_change_between_checkpoints_then_resume_equals_the_uninterrupted_run
test-low: $(LOW_STAMP)
	ACE_TORCHRL_LOCK=$(LOW_LOCK) PYTHONPATH=.ci $(LOW_PY) -m pytest -q -m "not slow" --durations=25 \
		-p no:cacheprovider -p torchrl_low $(LOW_RUN_ONCE)

# sdist + wheel, checked by twine; then the wheel installed into a fresh venv (see the test).
dist: $(STAMP)
	rm -rf dist
	$(PY) -m build --outdir dist . > /dev/null
	$(VENV)/bin/twine check --strict dist/*

# The fresh venv borrows the low-end venv's dependencies (BenchMARL included) through a .pth
# line rather than installing torch a third time; see tests/test_wheel.py.
test-dist: dist $(LOW_STAMP)
	ACE_TORCHRL_DIST=dist ACE_TORCHRL_DEPS_VENV=$(LOW_VENV) $(PY) -m pytest -q \
		-p no:cacheprovider tests/test_wheel.py

# The documentation site (mkdocs-material + mkdocstrings), built strictly into site/.
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --quiet

# Rewrite both locks from what the two venvs resolved to (after changing a range, run
# `pip install -U` in the venv first).
lock: $(STAMP) $(LOW_STAMP)
	$(PY) .ci/lock.py $(EXTRAS) > $(LOCK)
	$(LOW_PY) .ci/lock.py $(LOW_EXTRAS) > $(LOW_LOCK)

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

# A short ACE-D run on VMAS with one change (~1 min on 2 cores); prints each phase's returns.
demo: $(STAMP)
	rm -rf demo_out/ace-d
	$(VENV)/bin/ace-torchrl train --preset ablation --method ace-d --backend vmas \
		--episodes 12000 --run-dir demo_out/ace-d keep_checkpoints=false

# The dynamic environment alone: random actions through one scheduled change, phases drawn.
env-demo: $(STAMP)
	$(PY) examples/dynamic_env_demo.py --preset ablation --backend vmas --episodes 64 --out demo_out

bench: $(STAMP)
	$(PY) benchmarks/bench_envs.py --json
	$(PY) benchmarks/bench_samplers.py --json
	$(PY) benchmarks/bench_train.py --json
	$(PY) benchmarks/bench_threads.py --json

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

clean:
	rm -rf $(VENV) $(LOW_VENV) dist demo_out .pytest_cache .ruff_cache
