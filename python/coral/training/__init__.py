"""Training: the five-stage curriculum (:mod:`coral.training.curriculum`),
the PPO run (:mod:`coral.training.train`, ``coral train``) and its callback
(stages, stage evaluations, checkpoints, progress:
:mod:`coral.training.callbacks`)."""
