# Circle -> five-pointed star (2D) with landmarks (Eq. 14): each pair asks for a 36 degree twist, a point
# of the circle (radius 0.6) at angle a going to the star's tip at a + 36 degrees (radius 0.8). The last
# pair is held out: metrics.json reports its error next to the trained pairs' (Table 3), which shows
# whether the twist the other four ask for carries over.
name: circle_to_star_landmarks_2d
source: circle
target: star
dim: 2
preset: laptop
train: {}
landmarks:
  source: [[0.35267, 0.48541], [0.57063, -0.18541], [-0.35267, 0.48541], [-0.57063, -0.18541], [0.0, -0.6]]
  target: [[0.0, 0.8], [0.76085, 0.24721], [-0.76085, 0.24721], [-0.47023, -0.64721], [0.47023, -0.64721]]
  held_out: 1
reconstruction:
  times: [0, 0.25, 0.5, 0.75, 1]
  res: 128
  modes: [forw, backw, meanw]
