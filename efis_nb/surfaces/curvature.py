"""Curvature of an implicit's level sets, exact by autograd, and its spread over a surface.

:func:`mean_curvature` is div(grad g / |grad g|) / (d - 1); :func:`curvature_roughness` the standard
deviation of it at points sampled on a mesh and projected onto g = 0 (the imprint of a noisy canonical
shape, Fig. 15).
"""
from __future__ import annotations

import numpy as np
import torch
import trimesh

__all__ = ['curvature_roughness', 'mean_curvature']


def mean_curvature(g, x) -> torch.Tensor:
    """Mean curvature of the level set of ``g`` through each point: H = div(grad g / |grad g|) / (d - 1).

    Exact, by automatic differentiation (the gradient and the Hessian of g at x, d + 1 reverse passes):
    div(n) = (tr Hess g - n^T (Hess g) n) / |grad g| with n = grad g / |grad g|. In 3D, H is the mean
    (kappa_1 + kappa_2) / 2 of the principal curvatures (1 / R on a sphere of radius R, for g negative
    inside); in 2D the curvature of the curve. Independent of any mesh, so it measures the surface of a
    field, not the marching-cubes grid.

    Parameters
    ----------
    g : callable, (N, d) -> (N,), twice differentiable (an implicit, or ``field.at(t)``).
    x : (N, d) tensor or array; points on (or near) the level set.

    Returns
    -------
    (N,) tensor, detached, in the dtype of ``x``. NaN where grad g = 0.
    """
    from efis_nb.surfaces.derivatives import _grad_hessian

    x = torch.as_tensor(x)
    if x.dim() != 2 or not x.is_floating_point() or x.shape[1] not in (2, 3):
        raise ValueError(f"mean_curvature: expected floating points (N, 2) or (N, 3), given "
                         f"{tuple(x.shape)} {x.dtype}")
    with torch.enable_grad():
        grad, hess = _grad_hessian(g, x.detach())
    grad, hess = grad.detach(), hess.detach()
    norm = torch.linalg.vector_norm(grad, dim=1)
    n = grad / norm[:, None]
    div = (torch.diagonal(hess, dim1=1, dim2=2).sum(1) - torch.einsum("ni,nij,nj->n", n, hess, n)) / norm
    return div / (x.shape[1] - 1)


def curvature_roughness(g, mesh: trimesh.Trimesh, *, n: int = 2000, seed: int = 0) -> float:
    """Spread of the mean curvature over a surface: the standard deviation of H (:func:`mean_curvature`)
    at ``n`` points sampled uniformly by area on ``mesh`` and Newton-projected onto g = 0.

    ``mesh`` is only where the points start (e.g. the marching-cubes mesh of g); H is g's own. Bumps of
    amplitude a and wavelength L add about a (2 pi / L)^2 / sqrt(2) to it, so it shows the oscillations that
    a noisy canonical shape leaves mid-way in a composed morph (Fig. 15). Points where H is not finite
    (grad g = 0) are left out.
    """
    from efis_nb.surfaces.sampling import project_to_surface

    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise TypeError(f"curvature_roughness: expected a trimesh.Trimesh with faces, given {type(mesh).__name__}")
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    x0 = torch.as_tensor(np.asarray(pts))
    try:
        dtype = next(iter(g.parameters())).dtype
    except (AttributeError, StopIteration):
        dtype = x0.dtype
    x, _ = project_to_surface(g, x0.to(dtype), steps=5, with_normals=False)
    h = mean_curvature(g, x)
    h = h[torch.isfinite(h)]
    if h.numel() < 2:
        raise ValueError(f"curvature_roughness: the curvature is finite at {h.numel()} of {n} points")
    return float(h.std())
