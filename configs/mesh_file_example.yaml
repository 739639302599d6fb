# A morph with a shape from a mesh file (PLY, OBJ, OFF or STL). Relative paths are taken from this
# file's folder. configs/meshes/blob.ply ships with the repo; the package made it itself:
#   python -c "from efis_nb import shapes; shapes.get('blob', res=40).mesh.export('configs/meshes/blob.ply')"
# The mesh is cleaned (vertices merged by position), checked (closed, manifold, its genus), centred and
# scaled into [-0.9, 0.9]^3, and given its SDF g: with the ci and laptop presets the exact signed
# distance sampled on a grid and interpolated tricubically (96^3 here, 128^3 by default; seconds),
# with the paper preset the paper's SIREN (minutes on a GPU, much longer on a CPU). The fit is cached
# by mesh and options outside the run folder (EFIS_CACHE, else the user cache folder), so a rerun or
# --force does not refit; its report
# (time, surface error, sign accuracy, topology of the zero set over [-1.2, 1.2]^3) is in
# RUN/sdf_fit.json and metrics.json. With a mesh file the laptop preset trains until the schedule says
# converged or for at most 6 minutes (train.time_budget_s: 360, lr 3e-4; give train.steps or
# train.time_budget_s to choose), and the last line printed is the morph's verdict (--strict: exit 3 when
# it fails). See README.md, "Your own meshes".
name: sphere_to_mesh_file
source: sphere
target: meshes/blob.ply
preset: laptop
# Fitting options (efis_nb.surfaces.spec.SDF_OPTIONS), all optional: method (grid | siren), res (grid),
# steps / hidden / layers / w0 (siren), repair (fill_holes | watertight: off unless asked).
sdf: {res: 96, check_res: 96}
reconstruction:
  times: [0, 0.5, 1]
  res: 64
  modes: [forw, meanw]
