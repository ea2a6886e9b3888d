"""prefekf: sample-efficient active preference-based reward learning with subspace EKF.

Quick start::

    import prefekf
    result = prefekf.run(prefekf.RunConfig(dataset="synthetic", budget=30, segment_length=10))
    print(result.final["test_loglik"])
"""

from .acquisition import ACQUISITIONS, disagreement, entropy, infogain, random_scores, select
from .config import ConfigError, RunConfig
from .datasets import DatasetError, TrajectoryDataset, list_builtin, load_dataset
from .loop import Task, build_method, prepare_task, run_loop
from .metrics import accuracy, brier, ece, evaluate, log_likelihood, reliability
from .models import LabelledPairs, RewardMLP
from .posteriors import METHODS, PosteriorMethod, make_method
from .queries import QueryError
from .runs import LoadedRun, Result, load_run, run, write_run

__version__ = "0.1.0"

__all__ = [
    "ACQUISITIONS", "ConfigError", "DatasetError", "LabelledPairs", "LoadedRun", "METHODS", "PosteriorMethod",
    "QueryError", "Result", "RewardMLP", "RunConfig", "Task", "TrajectoryDataset", "accuracy", "brier",
    "build_method", "disagreement", "ece", "entropy", "evaluate", "infogain", "list_builtin", "load_dataset",
    "load_run", "log_likelihood", "make_method", "prepare_task", "random_scores", "reliability", "run",
    "run_loop", "select", "write_run",
]
