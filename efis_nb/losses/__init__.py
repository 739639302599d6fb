"""The objective (Sec. 5, App. C): every loss term and energy, as functions of a flow and its samples.

* :mod:`~efis_nb.losses.terms`: Eq. 11-17 (Dirichlet, Neumann, sign, landmarks, isometry, volume,
  time), the keyframe term, :class:`LossWeights`, the morph batch and :func:`morph_losses`;
* :mod:`~efis_nb.losses.thin_shell`: the thin-shell energies of App. C (bending A7, stretching A8,
  the change-of-variables weight A9), used by editing and as morphing regularisers.

The names a notebook needs are re-exported here (``efis_nb.losses.LossWeights``).
"""
from efis_nb.losses.terms import (
    SIGN_SHARPNESS,
    LossWeights,
    MorphBatch,
    advected_surface_points,
    bend_stretch_terms,
    dirichlet_loss,
    isometry_loss,
    keyframe_loss,
    landmark_loss,
    morph_losses,
    neumann_loss,
    sample_morph_batch,
    sign_loss,
    time_loss,
    volume_loss,
)
from efis_nb.losses.thin_shell import (
    WEIGHTINGS,
    EditGeometry,
    bending,
    change_of_variables_weight,
    edit_geometry,
    editing_energies,
    stretching,
)

__all__ = ['EditGeometry', 'LossWeights', 'MorphBatch', 'SIGN_SHARPNESS', 'WEIGHTINGS', 'advected_surface_points', 'bend_stretch_terms', 'bending', 'change_of_variables_weight', 'dirichlet_loss', 'edit_geometry', 'editing_energies', 'isometry_loss', 'keyframe_loss', 'landmark_loss', 'morph_losses', 'neumann_loss', 'sample_morph_batch', 'sign_loss', 'stretching', 'time_loss', 'volume_loss']
