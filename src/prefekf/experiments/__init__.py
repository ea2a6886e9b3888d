"""Experiments: run directories, single runs, sweeps and reports (the orchestration layer)."""

from .rundir import RunDirError, is_complete, iter_run_dirs, read_run
from .runner import LoadedRun, NonFiniteMetricError, Result, load_run, run, write_run

__all__ = ["RunDirError", "is_complete", "iter_run_dirs", "read_run", "LoadedRun", "NonFiniteMetricError", "Result", "load_run",
           "run", "write_run"]
