"""The run configuration: one frozen dataclass holding every setting of a run, with the
paper's defaults (SPEC §1–§5). Method-specific knobs go in ``method_options`` and are
passed to the method's own frozen config (see :mod:`prefekf.posteriors`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

__all__ = ["RunConfig", "ConfigError", "RUN_DIR_LEGACY_DEFAULTS", "with_legacy_defaults"]


class ConfigError(ValueError):
    """An invalid setting; the message names the field and the value."""


#: Settings a run directory's config.json may lack because it was written before the
#: setting existed, with the value such a run actually used (test pairs then came only
#: from held-out trajectories). Fields added later with the old behaviour as default need
#: no entry.
RUN_DIR_LEGACY_DEFAULTS: dict[str, Any] = {"test_split": "trajectories"}


def with_legacy_defaults(recorded: dict[str, Any]) -> dict[str, Any]:
    """A recorded config.json dict with :data:`RUN_DIR_LEGACY_DEFAULTS` filled in."""
    return {**RUN_DIR_LEGACY_DEFAULTS, **recorded}


@dataclass(frozen=True)
class RunConfig:
    """Everything a run needs. ``None`` means "the paper default, capped by the data".

    Attributes:
        dataset: built-in task name (``"default"`` = the default built-in task), a D4RL
            ``.hdf5`` file, a Minari dataset directory or a SOAR task directory.
        method: posterior method name (``ekf``, ``ensemble``, ``dropout``, ``laplace``, ``llmcmc``).
        acquisition: ``infogain`` | ``disagreement`` | ``entropy`` | ``random``.
        selection / selection_power: how the next query is picked from the scores:
            ``argmax`` (the paper) or ``power`` (a draw ∝ score^selection_power; see
            :mod:`prefekf.acquisition`). Ignored for ``random``.
        budget: number of labels queried after warm-up (B).
        num_samples: models per acquisition/prediction (M); ``None`` = the method's default
            (100, or 5 members for the ensemble).
        subspace_dim / subspace: PreferenceEKF subspace dimension d and construction.
        segment_length: L (ignored for SOAR, which uses whole trajectories).
        pool_size / test_size: number of pool / test pairs; ``None`` = 150,000 / 3,000, or
            every distinct pair the data allow if fewer (an explicit value that is too large
            is an error).
        warmup: number of labelled warm-up pairs drawn from the pool before the loop.
        test_split: how the test set is held out: ``pairs`` (default, the paper: test
            pairs disjoint from the pool, from the same trajectories) or ``trajectories``
            (test pairs only from held-out trajectories; see :mod:`prefekf.queries`).
        test_fraction: fraction of trajectories held out (``test_split="trajectories"``).
        hidden / activation: reward MLP architecture.
        oracle_beta: temperature β of the synthetic BT annotator.
        oracle_norm: return normalisation before the annotator's logit: ``zscore`` (default)
            or ``minmax`` (see :mod:`prefekf.oracles`).
        model_beta: β in the model's BT likelihood σ(β (R_a − R_b)); ``None`` = 1 / segment
            length, i.e. the BT model on mean per-step rewards. With β = 1 a freshly
            initialised MLP's sum over 50 correlated steps gives logits of ±20 or more, so
            every prediction starts saturated and the EKF's Jacobian vanishes; 1/L keeps
            initial logits O(1) without changing the model class (β only rescales r_θ).
        seed: seeds everything (data split, pairs, labels, initialisation, sampling).
        dataset_seed: seed of a *generated* built-in dataset (ignored for files). Fixed at 0
            by default, so runs with different ``seed`` share one dataset, as runs on a D4RL
            file do; the run seed still varies the split, pairs, labels and model.
        method_options: extra keyword overrides for the method config (e.g. ``n_linearize``).
        same_compute: baselines only — set their gradient steps per update so an update
            costs what an EKF update costs on this machine (SPEC §6.4; see
            :mod:`prefekf.compute_match`). The steps used are recorded in config.json.
        model_chunk / state_chunk: memory/speed trade-off of the pool scorer.
    """

    dataset: str = "default"
    method: str = "ekf"
    acquisition: str = "infogain"
    selection: str = "argmax"
    selection_power: float = 1.0
    budget: int = 60
    num_samples: int | None = None
    subspace_dim: int = 200
    subspace: str = "svd"
    segment_length: int = 50
    pool_size: int | None = None
    test_size: int | None = None
    warmup: int = 8
    test_split: str = "pairs"
    test_fraction: float = 0.2
    hidden: tuple[int, ...] = (64, 64)
    activation: str = "relu"
    oracle_beta: float = 7.0
    oracle_norm: str = "zscore"
    model_beta: float | None = None
    seed: int = 0
    dataset_seed: int = 0
    method_options: dict[str, Any] = field(default_factory=dict)
    same_compute: bool = False
    model_chunk: int = 10
    state_chunk: int = 4096

    def __post_init__(self) -> None:
        def need(cond: bool, name: str, what: str) -> None:
            if not cond:
                raise ConfigError(f"{name}={getattr(self, name)!r}: {what}")

        need(self.budget >= 0, "budget", "must be >= 0")
        need(self.warmup >= 0, "warmup", "must be >= 0")
        need(self.num_samples is None or self.num_samples >= 1, "num_samples", "must be >= 1")
        need(self.subspace_dim >= 1, "subspace_dim", "must be >= 1")
        need(self.segment_length >= 1, "segment_length", "must be >= 1")
        need(self.pool_size is None or self.pool_size >= 1, "pool_size", "must be >= 1")
        need(self.test_size is None or self.test_size >= 1, "test_size", "must be >= 1")
        need(0.0 < self.test_fraction < 1.0, "test_fraction", "must be in (0, 1)")
        need(len(self.hidden) >= 1 and all(int(h) >= 1 for h in self.hidden), "hidden", "needs widths >= 1")
        need(self.oracle_beta > 0, "oracle_beta", "must be > 0")
        need(self.model_beta is None or self.model_beta > 0, "model_beta", "must be > 0")
        need(self.model_chunk >= 1 and self.state_chunk >= 1, "model_chunk", "chunks must be >= 1")
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        from .acquisition import ACQUISITIONS

        need(self.acquisition in ACQUISITIONS, "acquisition", f"must be one of {sorted(ACQUISITIONS)}")
        need(self.selection in ("argmax", "power"), "selection", "must be 'argmax' or 'power'")
        need(self.selection_power > 0, "selection_power", "must be > 0")
        need(self.test_split in ("pairs", "trajectories"), "test_split", "must be 'pairs' or 'trajectories'")
        need(self.subspace in ("svd", "random"), "subspace", "must be 'svd' or 'random'")
        need(self.oracle_norm in ("zscore", "minmax"), "oracle_norm", "must be 'zscore' or 'minmax'")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RunConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(f"unknown config field(s) {unknown}; known: {sorted(names)}")
        d = dict(d)
        if "hidden" in d:
            d["hidden"] = tuple(d["hidden"])
        return cls(**d)

    def replace(self, **changes: Any) -> "RunConfig":
        return dataclasses.replace(self, **changes)
