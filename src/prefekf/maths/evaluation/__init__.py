"""Evaluation: test metrics and calibration (:mod:`.metrics`), reward quality
(:mod:`.reward_metrics`), and the statistics of the reports (:mod:`.stats`)."""
