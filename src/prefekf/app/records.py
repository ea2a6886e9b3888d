"""What the session hands out and records: queries, answers, the store's meta, and the
errors a client can cause (each maps to one HTTP status in the server)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from ..learning.config import FLAT_NAMES, ConfigError, RunConfig
from ..data.datasets import TrajectoryDataset
from ..data.pairs import QuerySet
from ..data.datasets.images import is_image_dataset
from ..learning.image_config import image_defaults, uses_frames
from ..learning.image_task import prepare_image_task
from ..learning.task import Task, prepare_task

__all__ = [
    "image_annotation_config",
    "SessionError", "InvalidRequest", "Conflict", "QueryTimeout", "Segment", "Query", "ANSWERS", "ANNOTATOR_PATTERN",
    "check_annotator", "canonical_answer", "label_of", "dataset_fingerprint", "learner_record", "config_differences",
    "annotation_task", "request_sha", "segments_of",
]

#: Answers a client gives: the screen side preferred, about equal, or can't tell (skip).
ANSWERS = ("left", "right", "equal", "skip")
ANNOTATOR_PATTERN = r"[A-Za-z0-9_-]{1,64}"
_ANNOTATOR = re.compile(ANNOTATOR_PATTERN)


class SessionError(ValueError):
    """A request the session refuses; nothing was stored."""


class InvalidRequest(SessionError):
    """Malformed input (HTTP 422)."""


class Conflict(SessionError):
    """The request does not fit the session's state: a stale query, an ``answer_id`` reused
    with another body, nothing to undo (HTTP 409)."""


class QueryTimeout(SessionError):
    """The next query was not ready in time (HTTP 503; ask again)."""


class Segment(NamedTuple):
    """A segment: trajectory, first state (global row of the dataset) and length."""

    traj: int
    start: int
    length: int


@dataclass(frozen=True)
class Query:
    """One question for one annotator. ``prob`` (the model's p(a ≻ b)) is kept from the
    client until the question is answered."""

    query_id: str
    annotator: str
    posterior: str
    step: int            # answers of the posterior before this one
    budget: int          # warm-up + budget (progress T)
    phase: str           # "warmup" | "pool"
    index: int           # into the task's warm-up pairs or pool
    a: Segment
    b: Segment
    left: str            # "a" | "b": the stored segment shown on the left
    score: float | None  # acquisition score (pool queries)
    prob: float | None   # model's p(a ≻ b) before the answer (pool queries)
    shown_at: str | None = None
    shown: float | None = dataclasses.field(default=None, compare=False, repr=False)  # time.monotonic() when first shown

    @property
    def left_segment(self) -> Segment:
        return self.a if self.left == "a" else self.b

    @property
    def right_segment(self) -> Segment:
        return self.b if self.left == "a" else self.a

    def predicted_left(self) -> float | None:
        """The model's probability that the left segment is better."""
        if self.prob is None:
            return None
        return self.prob if self.left == "a" else 1.0 - self.prob


def check_annotator(name: Any) -> str:
    if not isinstance(name, str) or not _ANNOTATOR.fullmatch(name):
        raise InvalidRequest(f"annotator {name!r}: expected 1–64 characters from A–Z a–z 0–9 _ -")
    return name


def canonical_answer(query: Query, answer: str) -> str:
    """Screen answer → which stored segment was preferred ('a' | 'b'), or equal / skip."""
    if answer == "left":
        return query.left
    if answer == "right":
        return "b" if query.left == "a" else "a"
    if answer in ("a", "b", "equal", "skip"):
        return answer
    raise InvalidRequest(f"answer {answer!r}: expected one of {', '.join(ANSWERS)}")


def label_of(canonical: str) -> float | None:
    """y for the measurement model: a ≻ b → 1, b ≻ a → 0, equal → 0.5, skip → None."""
    return {"a": 1.0, "b": 0.0, "equal": 0.5, "skip": None}[canonical]


def request_sha(query_id: str, answer: str, annotator: str) -> str:
    body = json.dumps({"query_id": query_id, "answer": answer, "annotator": annotator}, sort_keys=True)
    return hashlib.sha256(body.encode()).hexdigest()


def dataset_fingerprint(ds: TrajectoryDataset) -> str:
    """SHA-256 over the arrays the task is built from (observations, rewards, trajectory
    bounds, success flags), with their dtypes and shapes."""
    h = hashlib.sha256()
    for name in ("observations", "rewards", "starts", "lengths", "success"):
        a = getattr(ds, name)
        h.update(name.encode())
        if a is not None:
            a = np.ascontiguousarray(a)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
    return h.hexdigest()


def learner_record(config: RunConfig) -> dict[str, Any]:
    """The settings a store is bound to: every setting but the runtime knobs (which do not
    change results); a setting added since at its old behaviour is left out
    (:meth:`RunConfig.identity`), so a store made before it existed still opens."""
    d = config.identity()
    d.pop("runtime", None)
    return d


def _leaves(d: Any, path: tuple[str, ...] = ()) -> dict[tuple[str, ...], Any]:
    """Every leaf setting by path; an empty table (``method.options = {}``) has none, so
    an option given on one side only is named by its own path."""
    if isinstance(d, dict):
        out: dict[tuple[str, ...], Any] = {}
        for k, v in d.items():
            out.update(_leaves(v, path + (str(k),)))
        return out
    return {path: d}


def _flag(path: tuple[str, ...]) -> str:
    """The command-line spelling of a setting: its flag (``--num-samples``; the EKF's
    ``--subspace-dim`` / ``--subspace`` for those two options), else ``-o KEY`` for a
    method option, else the dotted path."""
    flat = {v: k for k, v in FLAT_NAMES.items()}.get(path)
    if flat is not None:
        return "--" + flat.replace("_", "-")
    if path[:2] == ("method", "options"):
        return "-o " + ".".join(path[2:])
    return ".".join(path)


def _show(v: Any) -> str:
    """A setting's value as one would type it: ``64,64``, ``svd``, ``true``, ``0.07``;
    None (the paper default, capped by the data) as ``default``."""
    if v is None:
        return "default"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, (list, tuple)):
        return ",".join(_show(x) for x in v)
    if isinstance(v, dict):
        return json.dumps(v, sort_keys=True, separators=(",", ":"))
    return str(v)


def _option_default(record: dict[str, Any], path: tuple[str, ...]) -> str:
    """``default`` for an unset method option, with the method's value where it has one."""
    from ..common.fields import to_dict
    from ..posteriors import method_config

    try:
        method = record["method"]
        node: Any = to_dict(method_config(method["name"], {}, num_samples=method.get("num_samples")))
        for p in path[2:]:
            node = node[p]
    except (KeyError, TypeError, ValueError):
        return "default"
    return f"default ({_show(node)})"


def config_differences(recorded: dict[str, Any], given: dict[str, Any]) -> list[str]:
    """One phrase per setting that differs, named by its flag (``--num-samples 100 (store)
    vs 50 (now)``, ``--subspace-dim default (200) (store) vs 50 (now)``); the dataset is
    compared by fingerprint, not by name."""
    old, new = _leaves(recorded), _leaves(given)
    out = []
    for path in sorted(set(old) | set(new)):
        if path == ("task", "dataset"):
            continue
        missing = object()
        a, b = old.get(path, missing), new.get(path, missing)
        if a is not missing and b is not missing and json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True):
            continue
        shown = [_show(v) if v is not missing else _option_default(rec, path) if path[:2] == ("method", "options") else "unset"
                 for v, rec in ((a, recorded), (b, given))]
        out.append(f"{_flag(path)} {shown[0]} (store) vs {shown[1]} (now)")
    return out


def annotation_task(config: RunConfig, dataset: TrajectoryDataset) -> Task:
    """:func:`prefekf.learning.task.prepare_task` for a person to label. A dataset without rewards
    (and without success flags) has no synthetic annotator: the pairs are drawn as usual
    (the draw does not use rewards) from a copy with zero rewards, then every synthetic
    label is set to NaN — no autopilot, no test curve. On image data the task is the image
    task (:func:`image_annotation_config` gives its config)."""
    prepare = prepare_task
    if is_image_dataset(dataset) and uses_frames(config, True):
        prepare = prepare_image_task
    if dataset.rewards is not None or dataset.success is not None:
        return prepare(config, dataset)
    zeros = dataclasses.replace(dataset, rewards=np.zeros(dataset.num_states, np.float32))
    task = prepare(config, zeros)
    nan = lambda qs: np.full(qs.size, np.nan, np.float32)  # noqa: E731
    return dataclasses.replace(task, dataset=dataset, pool_y=nan(task.pool), warmup_y=nan(task.warmup), test_y=nan(task.test),
                               flip_rate=float("nan"))


def image_annotation_config(config: RunConfig, dataset: TrajectoryDataset, *, finetune_given: bool = False) -> RunConfig:
    """The config a session on image data runs with: the image defaults applied
    (:func:`prefekf.learning.image_config.image_defaults`) and no warm-up fine-tuning — the
    queries' embeddings must exist before the first answer, so the backbone is the
    pretrained encoder (or the weights file), frozen, and the warm-up answers fit the head
    as on state data (docs/pixels.md). ``finetune_given``: ``--finetune-steps`` was passed
    (a value above 0 is refused)."""
    if not is_image_dataset(dataset):
        return config
    if finetune_given and config.image.finetune_steps > 0:
        raise ConfigError("--finetune-steps: prefekf annotate on image data freezes the pretrained backbone before the first "
                          "answer; pass 0 or leave it out")
    if uses_frames(config, True):
        config = config.replace(finetune_steps=0)  # first: the defaults for a fine-tuned head do not apply
    return image_defaults(config, True)[0]


def segments_of(qs: QuerySet, i: int) -> tuple[Segment, Segment]:
    return (Segment(int(qs.a_traj[i]), int(qs.a_start[i]), int(qs.a_len[i])),
            Segment(int(qs.b_traj[i]), int(qs.b_start[i]), int(qs.b_len[i])))
