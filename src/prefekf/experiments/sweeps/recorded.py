"""What a sweep folder records of the defaults it was made with, so that it resumes with
them: the option defaults, each method's selection rule (sweep.json's ``option_defaults``
and ``selection_defaults``) and the image defaults (``image_defaults``). A folder made
before a record existed resumes with the behaviour from before it (docs/sweeps.md)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from ...learning.config import default_selection
from ...learning.image_config import image_default_table
from .spec import SweepSpec

__all__ = ["chosen", "with_recorded_defaults", "recorded_image_defaults"]


def _record(out: Path) -> Any:
    """sweep.json of folder ``out``, or None for a new folder (an unreadable record is
    refused later, by the sweep)."""
    try:
        return json.loads((out / "sweep.json").read_text())
    except (OSError, ValueError):
        return None


def recorded_image_defaults(out: Path) -> dict[str, Any]:
    """The image-default table of sweep folder ``out``: recorded, today's for a new folder,
    or the one from before the added defaults for a folder that records none."""
    record = _record(out)
    if record is None:
        return image_default_table()
    table = record.get("image_defaults") if isinstance(record, dict) else None
    return table if isinstance(table, dict) else image_default_table(legacy=True)


def chosen(spec: SweepSpec, name: str) -> bool:
    return name in spec.base or name in spec.grid or any(name in o for o in spec.method_overrides.values())


def with_recorded_defaults(spec: SweepSpec, out: Path) -> SweepSpec:
    """An existing sweep folder resumes with the defaults its sweep.json records, unless
    the spec chooses them: the option defaults (a folder made before that setting existed:
    ``paper``) and each method's selection rule and exponent (a folder made before the
    methods had their own: ``argmax``, 1)."""
    record = _record(out)
    if not isinstance(record, dict):
        return spec  # a new folder
    if not chosen(spec, "option_defaults"):
        spec = dataclasses.replace(spec, base={**spec.base, "option_defaults": record.get("option_defaults", "paper")})
    recorded = record.get("selection_defaults")  # absent: a folder made before the methods had their own
    overrides = {}
    for m in spec.methods:
        got = recorded.get(m) if isinstance(recorded, dict) else ["argmax", 1.0]
        rule, power = got if isinstance(got, list) and len(got) == 2 else default_selection(m)  # a method added since
        picked = {name: value for name, value in (("selection", rule), ("selection_power", power)) if not chosen(spec, name)}
        overrides[m] = {**spec.method_overrides.get(m, {}), **picked}
    return dataclasses.replace(spec, method_overrides={**spec.method_overrides, **overrides})
