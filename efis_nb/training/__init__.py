"""Training machinery: the generic Trainer, its settings and presets, checkpoints.

* :mod:`~efis_nb.training.trainer`: :class:`Trainer` (any module, any loss closure), the schedule, guards;
* :mod:`~efis_nb.training.settings`: :class:`TrainConfig` and the presets ci / laptop / paper;
* :mod:`~efis_nb.training.checkpoint`: atomic, CPU-loadable checkpoints and :func:`load_flow`.
"""
