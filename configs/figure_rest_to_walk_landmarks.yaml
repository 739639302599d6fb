# Table 3, one row, headless: the rest pose of the built-in articulated figure (efis_nb.surfaces.figure) to its
# "walk" pose, with 1% of the vertices as landmarks (Eq. 14, "Isometry + Landmarks" column). The two
# meshes have the same connectivity and vertex order, so vertex i of one corresponds to vertex i of the
# other: the landmarks are 1% of the vertices chosen by farthest-point sampling, every other vertex is
# held out, and metrics.json reports the mean squared error of the held-out vertices carried to t = 1
# (landmarks.held_out.forward, the table's entry; .backward from S1 to S0). For the "Isometry" column
# (no landmarks) remove the landmarks block; for "Bend.-Stretch." set
# weights: {iso: 0.0, bending: 0.1, stretching: 10.0}. notebooks/03_landmarks.ipynb runs the whole table.
name: figure_rest_to_walk_landmarks
source: figure_rest
target: figure_walk
dim: 3
preset: laptop
train: {}
landmarks:
  vertices: fps
  fraction: 0.01
  seed: 0
reconstruction:
  times: [0, 0.5, 1]
  res: 64
  modes: [forw]
