# Figs. 16-17: poses of the built-in articulated figure through a posed canonical (its T-pose), each flow
# trained with 1% of the canonical's vertices as landmarks (Eq. 14), paired with the same vertices of the
# pose (the poses' meshes correspond vertex by vertex). Any two poses then morph by composition, and the
# canonical mesh advected by two flows corresponds vertex to vertex (efis_nb.morphing.fields.canonical_correspondences;
# notebook 04, section 6).
#   python -m efis_nb collection configs/collections/figure_poses.yaml
name: figure_poses
canonical: figure_t_pose
shapes: [figure_walk, figure_wave, figure_arms_up, figure_turned]
preset: laptop
landmarks:
  vertices: fps           # farthest-point sampling of the canonical's vertices
  fraction: 0.01
  seed: 0
reconstruction:
  times: [0, 0.5, 1]
  res: 64
  modes: [forw]
