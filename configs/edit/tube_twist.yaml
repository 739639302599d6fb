# Thin-shell edit (Sec. 8, App. C) of a genus-1 shape: the tube's annular ends turned by -45 and +45 degrees
# about its axis; the flow is a diffeomorphism, so the hole is kept at every t (metrics.json: topology).
# python -m efis_nb edit configs/edit/tube_twist.yaml --out out/tube_twist
name: tube_twist
shape: tube
handles: {kind: twist, angle: 90}   # efis_nb.surfaces.shapes.editing_handles("tube", "twist", 90): 16 pairs on the ends
preset: laptop
train: {}
flow: {}
edit: {}
reconstruction:
  times: [0, 0.25, 0.5, 0.75, 1]
  res: 64
