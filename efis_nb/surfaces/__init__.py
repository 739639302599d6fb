"""Implicit surfaces and meshes (Sec. 3, 6): the inputs g0, g1 of a flow and everything measured on them.

implicit (analytic SDFs, RBF sums, mesh SDFs), siren (SIREN SDFs), shapes (the built-in registry),
figure (the articulated figure), mesh_io (reading and checking meshes), fitting (g of a mesh),
spec (a shape from its spec), meshing (grids, marching cubes), sampling (Monte Carlo samples),
boxes (the boxes), distances (Chamfer, Hausdorff), topology (components and genus),
curvature and derivatives (of an implicit's level sets).
"""
