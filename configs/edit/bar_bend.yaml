# Thin-shell edit (Sec. 8, App. C): the bar bent into a circular arc whose end tangents differ by 90 degrees
# (each end face moved along the arc and turned with it); the rest follows as a shell.
# python -m efis_nb edit configs/edit/bar_bend.yaml --out out/bar_bend
name: bar_bend
shape: bar
handles: {shape: bar, kind: bend, angle: 90}   # efis_nb.surfaces.shapes.editing_handles: 18 pairs on the end faces
preset: laptop
train: {}
flow: {}
edit: {}
reconstruction:
  times: [0, 0.25, 0.5, 0.75, 1]
  res: 64
