# Circle -> five-pointed star (2D). Contours are written as PLY vertices + edges (z = 0).
name: circle_to_star_2d
source: circle
target: star
dim: 2
preset: laptop
train: {}
reconstruction:
  times: [0, 0.25, 0.5, 0.75, 1]
  res: 128
  modes: [forw, backw, meanw]
