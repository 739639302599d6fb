"""Thin-shell editing (Sec. 8, App. C): the edit task and the ARAP baseline beside it.

* :mod:`~efis_nb.edit.task`: :func:`edit` in one call, :class:`EditConfig`, the edited shape over t;
* :mod:`~efis_nb.edit.arap`: ARAP (Sorkine and Alexa 2007) through libigl.

The energies are :mod:`efis_nb.losses.thin_shell`. The names of the task are re-exported here, so
``efis_nb.edit.edit(shape, handles)`` is the one call.
"""
from efis_nb.edit.task import (
    EDIT_BATCH_SPLITS,
    EDIT_PRESETS,
    TIME_WEIGHTS,
    AffineFlow,
    EditBatch,
    EditConfig,
    EditField,
    EditResult,
    EditWarning,
    build_edit_trainer,
    edit,
    edit_batch_counts,
    edit_config,
    edit_losses,
    handle_errors,
    sample_edit_batch,
)

__all__ = ["AffineFlow", "EDIT_BATCH_SPLITS", "EDIT_PRESETS", "EditBatch", "EditConfig", "EditField", "EditResult",
           "EditWarning", "TIME_WEIGHTS", "build_edit_trainer", "edit", "edit_batch_counts", "edit_config",
           "edit_losses", "handle_errors", "sample_edit_batch"]
