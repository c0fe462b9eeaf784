"""Evaluation: the paper's protocol (:mod:`coral.evaluation.protocol`:
fixed episode lists played once, deterministically), its metrics
(:mod:`~coral.evaluation.metrics`), resumable evaluation runs
(:mod:`~coral.evaluation.runs`, ``coral eval``), the during-training stage
evaluations (:mod:`~coral.evaluation.stage_evals`), the paper's tables and
learning curves (:mod:`~coral.evaluation.report`, ``coral report``;
:mod:`~coral.evaluation.tables`, :mod:`~coral.evaluation.curves`) and the
autopilot demo (:mod:`~coral.evaluation.autopilot`)."""
