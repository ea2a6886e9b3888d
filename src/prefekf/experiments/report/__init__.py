"""Aggregate a folder of run directories into the paper's statistics, figures and a report
(:mod:`.records` → :mod:`.aggregate` tables → :mod:`.figures` → :mod:`.render`)."""

from .aggregate import Estimator
from .records import RunRecord, group_runs, load_results
from .render import SECTIONS, make_report

__all__ = ["Estimator", "RunRecord", "group_runs", "load_results", "SECTIONS", "make_report"]
