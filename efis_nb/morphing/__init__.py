"""Morphing (Sec. 5-7): the morph task, the space-time fields, metrics, correspondences.

* :mod:`~efis_nb.morphing.task`: :func:`morph` in one call (Sec. 5);
* :mod:`~efis_nb.morphing.fields`: f0, f1 and their blend (Eq. 18-19), pairwise-to-any (Sec. 7), advection;
* :mod:`~efis_nb.morphing.metrics`: E_inv, E_group (Eq. 20-21), landmark and sequence errors;
* :mod:`~efis_nb.morphing.correspondence`: landmarks with ground truth, held-out errors, Table 3.

Collections of flows to a canonical shape, trained on Dask, are run machinery: :mod:`efis_nb.runs.collection`.
"""
