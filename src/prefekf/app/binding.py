"""A store bound to a session's settings: the meta a new store records, and the checks an
existing store must pass before the session opens it (docs/annotate.md, "The store")."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable

from ..learning.config import RunConfig, with_added_legacy, with_concrete_features
from ..data.datasets import TrajectoryDataset
from .records import config_differences, learner_record
from .store import AnswerStore, StoreClaim, StoreError

__all__ = ["store_meta", "check_store_meta", "claim_store"]


def store_meta(config: RunConfig, dataset: TrajectoryDataset, fingerprint: str, shared: bool) -> dict[str, str]:
    """What a new store records of the session: learner settings, data, posterior sharing."""
    return {"config": json.dumps(learner_record(config), sort_keys=True), "dataset_fingerprint": fingerprint,
            "dataset": dataset.source or dataset.name, "shared_posterior": "1" if shared else "0"}


def check_store_meta(path: Path, meta: dict[str, str], expected: dict[str, str], config: RunConfig) -> None:
    """StoreError naming the first way the store at ``path`` was made differently."""
    # both sides spell every added setting (a record from before one: its legacy value)
    recorded = with_concrete_features(with_added_legacy(json.loads(meta["config"])))
    diffs = config_differences(recorded, with_added_legacy(learner_record(config)))
    if diffs:
        raise StoreError(f"{path}: made with other learner settings: {'; '.join(diffs)}; use the store's settings or another --store")
    if meta.get("shared_posterior") != expected["shared_posterior"]:
        was = "with" if meta.get("shared_posterior") == "1" else "without"
        raise StoreError(f"{path}: made {was} --shared-posterior; use the same setting or another --store")
    if meta.get("dataset_fingerprint") != expected["dataset_fingerprint"]:
        raise StoreError(f"{path}: made with another dataset ({meta.get('dataset')}, fingerprint "
                         f"{meta.get('dataset_fingerprint', '')[:12]}…; now {expected['dataset']}, {expected['dataset_fingerprint'][:12]}…)")


def claim_store(path: str | os.PathLike, expected_of: Callable[[RunConfig], dict[str, str]], config: RunConfig, *,
                adopt_option_defaults: bool = False, adopt_selection: bool = False) -> tuple[StoreClaim, RunConfig]:
    """The store's writer lock and the session's config, an existing store checked against
    ``expected_of(config)`` (see :meth:`AnswerStore.claim`: a refusal changes no file);
    :meth:`StoreClaim.open` it once the session is ready to write. With
    ``adopt_option_defaults`` an existing store's ``option_defaults`` replaces the config's
    (a store made before the setting existed: ``paper``), and with ``adopt_selection`` its
    selection rule and exponent (a store made before the methods had their own: ``argmax``,
    1), so it continues as it was made."""
    claim = AnswerStore.claim(path)
    try:
        if claim.meta is not None:
            recorded = with_added_legacy(json.loads(claim.meta["config"]))
            method, acq = (recorded.get(k) if isinstance(recorded.get(k), dict) else {} for k in ("method", "acquisition"))
            stored = method.get("option_defaults")
            if adopt_option_defaults and stored is not None and stored != config.method.option_defaults:
                config = config.replace(option_defaults=stored)
            for name in ("selection", "selection_power"):
                stored = acq.get(name)
                if adopt_selection and stored is not None and stored != getattr(config.acquisition, name):
                    config = config.replace(**{name: stored})
            check_store_meta(claim.path, claim.meta, expected_of(config), config)
    except BaseException:
        claim.release()
        raise
    return claim, config
