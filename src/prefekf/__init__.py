"""prefekf: sample-efficient active preference-based reward learning with subspace EKF.

Quick start::

    import prefekf
    result = prefekf.run(prefekf.RunConfig(dataset="synthetic", budget=30, segment_length=10))
    print(result.final["test_loglik"])
"""

from ._moved import install as _install_moved_paths

_install_moved_paths()  # before anything imports an old module path (prefekf.models, prefekf.datasets, …)

from .app import AnnotationSession  # noqa: E402
from .maths.scoring.acquisition import ACQUISITIONS, disagreement, entropy, infogain, random_scores, select
from .learning.config import AcquisitionConfig, ConfigError, MethodConfig, ModelConfig, RunConfig, RuntimeConfig, TaskConfig
from .data.datasets import DatasetError, TrajectoryDataset, list_builtin, load_dataset
from .experiments import LoadedRun, Result, RunDirError, load_run, run, write_run
from .learning.loop import Steps, build_method, compile_steps, make_steps, run_loop
from .maths.evaluation.metrics import accuracy, brier, ece, evaluate, log_likelihood, reliability
from .maths.reward_model import LabelledPairs, RewardMLP
from .offline_rl import load_reward
from .posteriors import METHODS, PosteriorMethod, make_method
from .data.pairs import QueryError
from .learning.task import Task, prepare_task

__version__ = "0.1.0"

__all__ = [
    "ACQUISITIONS", "AcquisitionConfig", "AnnotationSession", "ConfigError", "DatasetError", "LabelledPairs", "LoadedRun", "METHODS", "MethodConfig",
    "ModelConfig", "PosteriorMethod", "QueryError", "Result", "RewardMLP", "RunConfig", "RunDirError", "RuntimeConfig", "Steps",
    "Task", "TaskConfig", "TrajectoryDataset", "accuracy", "brier", "build_method", "compile_steps", "disagreement", "ece",
    "entropy", "evaluate", "infogain", "list_builtin", "load_dataset", "load_reward", "load_run", "log_likelihood", "make_method",
    "make_steps", "prepare_task", "random_scores", "reliability", "run", "run_loop", "select", "write_run",
]
