# A morph with a shape from a mesh file (PLY, OBJ, OFF or STL; watertight). Relative paths are taken
# from this file's folder. The mesh is centred and scaled (largest half side 0.9) and its SDF g is a
# SIREN fitted to it (the paper's g0/g1, efis_nb.implicit.fit_siren_sdf), cached in the run folder.
#
# This example needs configs/meshes/blob.ply, which the package can write itself:
#   mkdir -p configs/meshes && python -c "from efis_nb import shapes; shapes.get('blob').mesh.export('configs/meshes/blob.ply')"
name: sphere_to_mesh_file
source: sphere
target: meshes/blob.ply
preset: laptop
# SIREN fitting options (efis_nb.train.SDF_OPTIONS); these took about 2.5 min of CPU here. The paper's
# SIREN (hidden 128, layers 6, w0 60, 3000 steps) is more faithful and much slower on a CPU.
sdf: {steps: 1500, hidden: 64, layers: 4, w0: 30, sign_supervision: true}
reconstruction:
  times: [0, 0.5, 1]
  res: 64
  modes: [forw, meanw]
