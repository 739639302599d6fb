"""The boxes of a run, defined once: where shapes sit, where training samples, what is meshed.

EFIS trains on Monte Carlo samples of [-1, 1]^d (Sec. 5) and the authors mesh over [-1.2, 1.2]^d.
The three boxes nest, and the implicits of real meshes are built to agree with them:

* ``EXTENT`` = 0.9: shapes (built-in and normalised meshes) lie in [-EXTENT, EXTENT]^d;
* ``TRAIN_BOUND`` = 1.0: the training box, where volume samples are drawn (the interior/exterior
  loss, Eq. 13, and the regularisers); it is also the box a fitted implicit of a mesh is *valid* in:
  :class:`efis_nb.surfaces.implicit.GridSDF` and the clipped SIREN of :mod:`efis_nb.surfaces.fitting` are the mesh's
  signed distance inside it and at least the box's own SDF, > 0, outside it, so their zero set is
  the mesh's in all of R^d, wherever the flow pulls a point from (f0(x, t) = g0(phi((x, t), -t)),
  Eq. 18);
* ``RECON_BOUND`` = 1.2: the default reconstruction bound (the authors' grid), a margin around the
  training box, so that a zero set that reaches the edge of the reconstruction grid has really been
  carried out of the training box by the flow (enlarge the bound), not left there by the implicit.

``check_boxes()`` states these inequalities; tests check that the defaults of the modules use them.
"""
from __future__ import annotations

__all__ = ["EXTENT", "RECON_BOUND", "TRAIN_BOUND", "check_boxes"]

EXTENT = 0.9
TRAIN_BOUND = 1.0
RECON_BOUND = 1.2


def check_boxes(extent: float = EXTENT, train: float = TRAIN_BOUND, recon: float = RECON_BOUND) -> None:
    """Raise ValueError unless 0 < extent < train < recon (the shapes fit strictly inside both boxes)."""
    if not 0 < extent < train < recon:
        raise ValueError(f"the boxes must nest, 0 < extent < training bound < reconstruction bound; given "
                         f"{extent}, {train}, {recon}")
