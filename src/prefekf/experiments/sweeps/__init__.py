"""Experiment sweeps: a grid of runs (spec, presets, plan), executed on Ray or in-process,
resumable (see :mod:`.spec`, :mod:`.presets`, :mod:`.plan`, :mod:`.execute`)."""

from .execute import SweepResult, check_results_dir, run_jobs, run_sweep
from .plan import RESULTS_SUBDIR, PlannedRun, plan
from .presets import ALL_METHODS, BASELINES, OFFLINE_RL_PRESET, PRESETS, SAME_COMPUTE_UPDATE_STEPS, canonical_task, find_soar_tasks, preset, \
    resolve_spec, task_label
from .spec import SweepSpec, load_spec_file, parse_seeds, spec_summary

__all__ = ["SweepResult", "check_results_dir", "run_jobs", "run_sweep", "RESULTS_SUBDIR", "PlannedRun", "plan", "ALL_METHODS", "BASELINES", "OFFLINE_RL_PRESET", "PRESETS",
           "SAME_COMPUTE_UPDATE_STEPS", "canonical_task", "find_soar_tasks", "preset", "resolve_spec", "task_label", "SweepSpec",
           "load_spec_file", "parse_seeds", "spec_summary"]
