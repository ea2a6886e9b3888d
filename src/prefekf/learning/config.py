"""The run configuration: nested, frozen, validated, with the paper's defaults.

A :class:`RunConfig` has five sections and two top-level settings::

    task         the data and the queries: dataset, split, pool/test sizes, warm-up, oracle
    model        the reward MLP: hidden widths, activation, BT temperature β
    method       the posterior method: name, M, its own options (its frozen config's fields)
    acquisition  how queries are chosen: score function, selection rule
    runtime      memory/speed knobs that do not change results
    budget, seed

Every value is checked where it enters, against the registry that defines it (methods,
acquisitions, selection rules, activations, splits, oracle normalisations): see
:mod:`prefekf.common.fields`. Method options are validated by building the method's own config
(:data:`prefekf.posteriors.METHODS`).

**Flat names.** Every leaf setting also has a unique flat name (``dataset``, ``budget``,
``num_samples``, ``method`` = ``method.name``, ``acquisition`` = ``acquisition.name``,
``model_beta`` = ``model.beta``, ``method_options`` = ``method.options``, and the EKF's
``subspace_dim`` / ``subspace`` = ``method.options.subspace_dim`` / ``.subspace``). So
``RunConfig(dataset="synthetic", budget=30)`` works, sweep grids take flat or dotted keys
(``num_samples``, ``task.pool_size``, ``method_options.update_steps``), and the CLI flags
are generated from these names (``--pool-size``). :data:`FLAT_NAMES` lists them.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
from dataclasses import dataclass
from typing import Any, Callable, Mapping

from ..common.fields import ConfigError, build, check, setting, to_dict
from .image_config import ImageConfig

__all__ = [
    "ConfigError", "RunConfig", "TaskConfig", "ModelConfig", "MethodConfig", "AcquisitionConfig", "RuntimeConfig", "ImageConfig",
    "FLAT_NAMES", "SECTIONS", "ADDED_SETTINGS", "without_added_defaults", "with_added_legacy", "resolve_flat", "config_from_dict",
]


def _lazy_choices(module: str, name: str, *, sort: bool = False) -> Callable[[], Any]:
    """The valid values ``module.name`` (a registry; a dict gives its keys), imported when a
    setting is first checked: the registries live in modules that import this one."""

    def choices() -> Any:
        value = getattr(importlib.import_module(module, __package__), name)
        return sorted(value) if sort else (list(value) if isinstance(value, dict) else value)

    return choices


_methods = _lazy_choices("..posteriors", "METHODS", sort=True)
_option_defaults = _lazy_choices("..posteriors", "OPTION_DEFAULTS")
_epig_estimators = _lazy_choices("..maths.scoring.acquisition", "EPIG_ESTIMATORS")
_acquisitions = _lazy_choices("..maths.scoring.acquisition", "ACQUISITIONS", sort=True)
_selections = _lazy_choices("..maths.scoring.acquisition", "SELECTIONS")
_activations = _lazy_choices("..maths.reward_model", "ACTIVATIONS", sort=True)
_splits = _lazy_choices("..data.pairs", "TEST_SPLITS")
_normalizations = _lazy_choices("..data.pairs", "NORMALIZATIONS")
_features = _lazy_choices("..data.features", "FEATURES")
_oracle_norms = _lazy_choices("..data.oracles", "ORACLE_NORMS")
_oracle_ties = _lazy_choices("..data.oracles", "ORACLE_TIES")


@dataclass(frozen=True)
class TaskConfig:
    """The data and the queries (paper §5.1: segment pairs of length 50, a 150K-pair pool,
    3,000 held-out test pairs, 8 warm-up pairs, a BT annotator with β = 7)."""

    dataset: str = setting("default", help="Built-in task name, a D4RL .hdf5 file, a Minari dataset dir or a SOAR task dir (detected).")
    dataset_seed: int = setting(0, ge=0, help="Seed of a generated built-in dataset (fixed across run seeds by default).")
    segment_length: int = setting(50, ge=1, help="Segment length L (SOAR uses whole trajectories).")
    pool_size: int | None = setting(None, ge=1, help="Query pool size (default 150000, capped by the data).")
    test_size: int | None = setting(None, ge=1, help="Test pairs (default 3000, capped by the data).")
    warmup: int = setting(8, ge=0, help="Labelled warm-up pairs (0 allowed: random subspace).")
    test_split: str = setting("pairs", choices=_splits, help="Hold out test pairs (the paper) or whole trajectories: pairs or trajectories.")
    test_fraction: float = setting(0.2, gt=0.0, lt=1.0, help="Fraction of trajectories held out (--test-split trajectories).")
    normalize: str = setting("zscore", choices=_normalizations,
                             help="Input normalisation fitted on training states: zscore, or clip (z-score clipped at ±--normalize-clip).")
    normalize_clip: float = setting(5.0, gt=0.0, help="Bound of --normalize clip, in training standard deviations.")
    features: str = setting("auto", choices=_features,
                            help="Reward-model inputs: observation, goal-relative (Maze2D: plus goal − position and its length) "
                                 "or auto (goal-relative on Maze2D, else observation).")
    oracle_beta: float = setting(7.0, gt=0.0, help="Synthetic annotator temperature β.")
    oracle_norm: str = setting("zscore", choices=_oracle_norms, help="Return normalisation before the annotator: zscore or minmax.")
    oracle_ties: str = setting("coin", choices=_oracle_ties, help="The synthetic annotator's answer to a pair whose segments have "
                               "the same true return: coin (a fair coin flip, the BT model's p = ½) or equal (y = ½, as a "
                               "person answering 'equal' in prefekf annotate).")

    def __post_init__(self) -> None:
        check(self, "task")
        if not self.dataset.strip():
            raise ConfigError("task.dataset='': give a built-in name or a path")


@dataclass(frozen=True)
class ModelConfig:
    """The reward MLP r_θ(s) (paper §5.1: two hidden layers of 64 units)."""

    hidden: tuple[int, ...] = setting((64, 64), ge=1, help="Hidden layer widths, comma-separated.")
    activation: str = setting("relu", choices=_activations, help="Hidden-layer activation.")
    beta: float | None = setting(None, gt=0.0, help="Model BT temperature β (default 1/segment length).")

    def __post_init__(self) -> None:
        check(self, "model")
        if not self.hidden:
            raise ConfigError("model.hidden=(): needs at least one hidden layer")


@dataclass(frozen=True)
class MethodConfig:
    """The posterior method and its options (each method's frozen config: its fields are
    the valid ``options`` keys; see :mod:`prefekf.posteriors`)."""

    name: str = setting("ekf", choices=_methods, help="Posterior method.")
    num_samples: int | None = setting(None, ge=1, help="Models per acquisition/prediction M (default: the method's, 100; ensemble 5).")
    same_compute: bool = setting(False, help="Baselines: gradient steps per update matched to the EKF update's cost on this machine.")
    options: dict[str, Any] = setting(factory=dict, cli=False, help="Method options KEY=VALUE.")
    option_defaults: str = setting("refit20", choices=_option_defaults, help="Defaults under the given options: refit20 "
                                   "(PreferenceEKF re-fits its subspace every 20 labels), paper (the paper's fixed "
                                   "subspace), refit (every 10 labels, warm-started) or maze; the baselines are the same in all.")

    def __post_init__(self) -> None:
        check(self, "method")
        self.method_config()  # validates the options against the method's own config

    def method_config(self) -> Any:
        """The method's frozen config with these options (and ``num_samples``) applied."""
        from ..posteriors import method_config

        try:
            return method_config(self.name, self.options, num_samples=self.num_samples, defaults=self.option_defaults)
        except ConfigError:
            raise
        except (TypeError, ValueError) as e:
            raise ConfigError(f"method.options: {e}") from None


@dataclass(frozen=True)
class AcquisitionConfig:
    """How the next query is chosen (paper §4: arg-max InfoGain over the pool; PreferenceEKF
    draws it ∝ InfoGain² by default, :data:`DEFAULT_SELECTION`)."""

    name: str = setting("infogain", choices=_acquisitions, help="Acquisition score: infogain, disagreement, entropy, epig or random.")
    selection: str | None = setting(None, choices=_selections, help="Pick the next query: argmax (the paper) or power (a draw "
                                    "∝ score^power); default: the method's (power for PreferenceEKF, argmax for the baselines).")
    selection_power: float | None = setting(None, gt=0.0, help="Exponent of --selection power; default: the method's (2 for "
                                            "PreferenceEKF, 1 for the baselines).")
    scoring: str = setting("amortised", choices=("exact", "amortised"),
                           help="Pool scoring: exact (fresh posterior draws every label) or amortised (draws kept, "
                                "one group redrawn per label, importance-weighted; PreferenceEKF only).")
    refresh_groups: int = setting(10, ge=1, help="Amortised scoring: draws are refreshed in this many groups (one per label).")
    epig_targets: int = setting(256, ge=1, help="EPIG, estimator exact: target pairs drawn from the pool per pass (cost ∝ pool × M × this).")
    epig_estimator: str = setting("exact", choices=_epig_estimators, help="EPIG: exact (mutual information over --epig-targets "
                                  "drawn targets) or quadratic (its second-order expansion over every pool pair).")

    def __post_init__(self) -> None:
        check(self, "acquisition")


@dataclass(frozen=True)
class RuntimeConfig:
    """How the computation runs: memory/speed trade-offs of the pool scorer (chunks do not
    change results; ``precision`` changes probabilities by bfloat16 rounding) and the
    persistent compilation cache."""

    model_chunk: int = setting(10, ge=1, help="Models per group in the pool scorer.")
    state_chunk: int = setting(4096, ge=1, help="States per block in the pool scorer.")
    precision: str = setting("auto", choices=("float32", "bfloat16", "auto"),
                             help="Pool scorer's hidden-layer products: float32, bfloat16 inputs with float32 "
                                  "accumulation, or auto (bfloat16 where the CPU has AMX/AVX512-BF16).")
    compile_cache: bool = setting(True, help="Keep compiled programs in the user cache folder, so a second run does not recompile.")

    def __post_init__(self) -> None:
        check(self, "runtime")


#: Section name → its dataclass.
SECTIONS: dict[str, type] = {"task": TaskConfig, "model": ModelConfig, "method": MethodConfig,
                             "acquisition": AcquisitionConfig, "runtime": RuntimeConfig, "image": ImageConfig}
_TOP = ("budget", "seed")
#: Flat names whose path is not ``<section>.<same name>``.
_RENAMED = {"method": ("method", "name"), "acquisition": ("acquisition", "name"), "model_beta": ("model", "beta"),
            "method_options": ("method", "options"), "subspace_dim": ("method", "options", "subspace_dim"),
            "subspace": ("method", "options", "subspace"), "model": ("image", "model")}


def _flat_names() -> dict[str, tuple[str, ...]]:
    out: dict[str, tuple[str, ...]] = {name: (name,) for name in _TOP}
    renamed_paths = {v: k for k, v in _RENAMED.items()}
    for section, cls in SECTIONS.items():
        for f in dataclasses.fields(cls):
            path = (section, f.name)
            flat = renamed_paths.get(path, f.name)
            if flat in out:
                raise AssertionError(f"flat setting name {flat!r} is not unique")
            out[flat] = path
    for flat, path in _RENAMED.items():
        out.setdefault(flat, path)
    return out


#: Flat setting name → dotted path (see the module docstring).
FLAT_NAMES: dict[str, tuple[str, ...]] = _flat_names()


def resolve_flat(key: str) -> tuple[str, ...]:
    """The path of a flat name (``pool_size``), a dotted path (``task.pool_size``,
    ``method.options.n_linearize``) or a legacy ``method_options.KEY``."""
    key = key.strip().replace("-", "_")
    if key in FLAT_NAMES:
        return FLAT_NAMES[key]
    parts = tuple(key.split("."))
    if parts[0] == "method_options" and len(parts) > 1:
        return ("method", "options", *parts[1:])
    if parts[0] in SECTIONS and len(parts) >= 2:
        names = {f.name for f in dataclasses.fields(SECTIONS[parts[0]])}
        if parts[1] in names and (len(parts) == 2 or parts[:2] == ("method", "options")):
            return parts
    if len(parts) == 1 and parts[0] in _TOP:
        return parts
    raise ConfigError(f"{key!r}: not a run setting; known: {', '.join(sorted(FLAT_NAMES))} "
                      "(or a dotted path such as task.pool_size, method.options.KEY)")


def _set_path(tree: dict[str, Any], path: tuple[str, ...], value: Any) -> None:
    node = tree
    for p in path[:-1]:
        nxt = node.get(p)
        node[p] = dict(nxt) if isinstance(nxt, Mapping) else {}
        node = node[p]
    node[path[-1]] = value


@dataclass(frozen=True, init=False)
class RunConfig:
    """Everything a run needs (see the module docstring). ``None`` means "the paper default,
    capped by the data".

    Construct with sections (``RunConfig(task=TaskConfig(dataset="synthetic"))``), with
    flat names (``RunConfig(dataset="synthetic", budget=30, num_samples=50)``) or both;
    ``method`` and ``acquisition`` also take a plain name.
    """

    task: TaskConfig
    model: ModelConfig
    method: MethodConfig
    acquisition: AcquisitionConfig
    runtime: RuntimeConfig
    image: ImageConfig
    budget: int
    seed: int

    def __init__(self, task: TaskConfig | None = None, model: ModelConfig | None = None, method: MethodConfig | str | None = None,
                 acquisition: AcquisitionConfig | str | None = None, runtime: RuntimeConfig | None = None,
                 budget: int = 60, seed: int = 0, image: ImageConfig | None = None, **flat: Any) -> None:
        if isinstance(model, str):  # the reward model's kind (image.model)
            flat["model"], model = model, None
        if isinstance(method, str):
            flat["method"], method = method, None
        if isinstance(acquisition, str):
            flat["acquisition"], acquisition = acquisition, None
        given = {"task": task, "model": model, "method": method, "acquisition": acquisition, "runtime": runtime, "image": image}
        tree: dict[str, Any] = {k: to_dict(v) for k, v in given.items() if v is not None}
        tree["budget"], tree["seed"] = budget, seed
        # Whole tables first (``method_options``), then the leaves inside them
        # (``subspace_dim`` = method.options.subspace_dim), whatever the argument order.
        for path, value in sorted(((resolve_flat(k), v) for k, v in flat.items()), key=lambda kv: len(kv[0])):
            _set_path(tree, path, value)
        for name, cls in SECTIONS.items():
            object.__setattr__(self, name, build(cls, tree.get(name, {}), where=name))
        object.__setattr__(self, "budget", tree["budget"])
        object.__setattr__(self, "seed", tree["seed"])
        rule, power = default_selection(self.method.name)
        acq = self.acquisition  # the method's own selection defaults, recorded concretely
        if acq.selection is None or acq.selection_power is None:
            object.__setattr__(self, "acquisition", dataclasses.replace(
                acq, selection=rule if acq.selection is None else acq.selection,
                selection_power=power if acq.selection_power is None else acq.selection_power))
        check(self)
        if self.budget < 0 or self.seed < 0:
            field = "budget" if self.budget < 0 else "seed"
            raise ConfigError(f"{field}={getattr(self, field)!r}: must be >= 0")

    # -- dict forms
    def to_dict(self) -> dict[str, Any]:
        """Nested JSON-ready dict (the ``config.json`` form); an ``image`` section at its
        defaults is left out (:mod:`prefekf.learning.image_config`)."""
        tree = to_dict(self)
        if tree["image"] == to_dict(ImageConfig()):
            del tree["image"]
        return tree

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "RunConfig":
        """From :meth:`to_dict`'s nested form, a flat dict of flat names, or a mix."""
        if not isinstance(d, Mapping):
            raise ConfigError(f"run config: expected a table/mapping, got {type(d).__name__}")
        sections = {k: v for k, v in d.items() if k in SECTIONS and isinstance(v, Mapping)}
        rest = {k: v for k, v in d.items() if k not in sections}
        return cls(**sections, **rest)

    @classmethod
    def from_flat(cls, **flat: Any) -> "RunConfig":
        """``RunConfig(**flat)`` spelled out; keys are flat names or dotted paths."""
        return cls(**flat)

    def replace(self, **changes: Any) -> "RunConfig":
        """A copy with settings changed; keys are flat names or dotted paths
        (``replace(budget=10, **{"method.options.n_linearize": 3})``)."""
        tree = self.to_dict()
        paths = {resolve_flat(k) if k not in SECTIONS else (k,) for k in changes}
        if {("method",), ("method", "name")} & paths and ("acquisition",) not in paths:
            for name, old in zip(("selection", "selection_power"), default_selection(self.method.name)):
                if ("acquisition", name) not in paths and tree["acquisition"][name] == old:
                    tree["acquisition"][name] = None  # another method: its own default
        leaves = []
        for key, value in changes.items():
            if key in SECTIONS and not isinstance(value, Mapping) and dataclasses.is_dataclass(value):
                tree[key] = to_dict(value)
                continue
            leaves.append((resolve_flat(key), value))
        for path, value in sorted(leaves, key=lambda kv: len(kv[0])):  # tables before their leaves
            _set_path(tree, path, value)
        return RunConfig.from_dict(tree)

    def get(self, key: str) -> Any:
        """A setting by flat name or dotted path (``None`` for an unset method option)."""
        node: Any = self
        for p in resolve_flat(key):
            node = node.get(p) if isinstance(node, Mapping) else getattr(node, p)
            if node is None:
                return None
        return node

    def flat(self) -> dict[str, Any]:
        """Every leaf setting by flat name (method options under ``method_options``)."""
        return {name: self.get(name) for name in FLAT_NAMES if name not in ("subspace_dim", "subspace")}

    def identity(self) -> dict[str, Any]:
        """:meth:`to_dict` without the settings of :data:`ADDED_SETTINGS` that hold the value
        reproducing the behaviour from before they existed: what names a run (sweep run
        ids) and binds an annotation store, so that adding a setting renames no old run
        and refuses no old store."""
        tree = without_added_defaults(with_concrete_features(self.to_dict()))
        from ..posteriors import OPTION_DEFAULTS

        if not OPTION_DEFAULTS[self.method.option_defaults].get(self.method.name):
            tree["method"].pop("option_defaults", None)  # the same options as the paper's for this method
        return tree


def with_concrete_features(tree: dict[str, Any]) -> dict[str, Any]:
    """``tree`` (a recorded config's nested form, changed in place and returned) with
    ``task.features=auto`` spelled ``observation`` where it is that — every dataset but the
    built-in mazes — so a run or store named before the setting keeps its name (a maze
    *file* under ``auto`` changed behaviour without a new name; the built-in names did)."""
    task = tree.get("task")
    if isinstance(task, dict) and task.get("features") == "auto" and isinstance(task.get("dataset"), str):
        from ..data.datasets.maze_generated import MAZE_TASKS

        if task["dataset"].strip().lower() not in MAZE_TASKS:
            task["features"] = "observation"
    return tree


#: Settings added after run directories, sweeps and stores already existed → the value
#: that behaves as before they existed (a missing key in a recorded config means it).
ADDED_SETTINGS: dict[tuple[str, ...], Any] = {
    ("acquisition", "epig_targets"): 256,   # only read by --acquisition epig
    ("acquisition", "epig_estimator"): "exact",
    ("method", "option_defaults"): "paper",  # a record without it ran with the paper's options
    ("task", "features"): "observation",     # a record without it fed the observation itself
    ("task", "oracle_ties"): "coin",         # a record without it flipped a coin on ties
}


#: Settings whose default changed → the value a record without the key ran with (filled in
#: by :func:`with_added_legacy`; unlike :data:`ADDED_SETTINGS` they stay in the identity).
CHANGED_DEFAULTS: dict[tuple[str, ...], Any] = {
    ("acquisition", "selection"): "argmax",  # the only rule before --selection existed
    ("acquisition", "selection_power"): 1.0,
}

#: Each method's selection rule and exponent where not given: PreferenceEKF draws its query
#: ∝ score² (power selection), with which its InfoGain queries beat random pairs where
#: arg-max did not; the baselines keep the paper's arg-max (BENCHMARKS.md, "Active querying").
DEFAULT_SELECTION: dict[str, tuple[str, float]] = {"ekf": ("power", 2.0)}


def default_selection(method: str) -> tuple[str, float]:
    """(rule, exponent) of :data:`DEFAULT_SELECTION` for ``method`` (``argmax``, 1 if unnamed)."""
    return DEFAULT_SELECTION.get(method, ("argmax", 1.0))


def without_added_defaults(tree: dict[str, Any]) -> dict[str, Any]:
    """``tree`` (a :meth:`RunConfig.to_dict` form, changed in place and returned) without
    the :data:`ADDED_SETTINGS` that hold their legacy value: one spelling for a record
    written before a setting existed and one written after."""
    for path, legacy in ADDED_SETTINGS.items():
        node = tree
        for p in path[:-1]:
            node = node.get(p, {}) if isinstance(node, dict) else {}
        if isinstance(node, dict) and path[-1] in node and node[path[-1]] == legacy:
            del node[path[-1]]
    return tree


def config_from_dict(d: Mapping[str, Any], *, where: str = "config.json") -> RunConfig:
    """:meth:`RunConfig.from_dict` for a recorded config: a legacy flat dict (written before
    the nested layout; its EKF-only fields are dropped for other methods, and a missing
    ``test_split`` means the held-out trajectories those runs used) or the nested form."""
    if not isinstance(d, Mapping):
        raise ConfigError(f"{where}: expected a JSON object, got {type(d).__name__}")
    d = {k: v for k, v in d.items() if k not in ("resolved", "format_version")}
    if "dataset" in d:  # legacy flat config.json
        d.setdefault("test_split", "trajectories")
        if d.get("method", "ekf") != "ekf":
            d.pop("subspace_dim", None)
            d.pop("subspace", None)
        else:  # legacy EKF runs recorded the subspace as top-level fields
            opts = dict(d.get("method_options") or {})
            for k in ("subspace_dim", "subspace"):
                if k in d:
                    opts.setdefault(k, d.pop(k))
            d["method_options"] = opts
    try:
        return RunConfig.from_dict(with_added_legacy(d))
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None


def with_added_legacy(d: Mapping[str, Any]) -> dict[str, Any]:
    """A recorded config (nested or flat) with each :data:`ADDED_SETTINGS` it does not
    hold set to its legacy value: a record made before a setting existed runs as it ran."""
    d = json.loads(json.dumps(dict(d)))
    flat_of = {path: flat for flat, path in FLAT_NAMES.items()}
    for path, legacy in {**ADDED_SETTINGS, **CHANGED_DEFAULTS}.items():
        section, name = path
        flat = flat_of.get(path, name)
        if isinstance(d.get(section), dict):
            if flat not in d:
                d[section].setdefault(name, legacy)
        else:
            d.setdefault(flat, legacy)
    return d
