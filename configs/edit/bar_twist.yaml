# Thin-shell edit (Sec. 8, App. C): the bar's ends turned by -45 and +45 degrees about its axis (a 90-degree
# twist); the rest follows as a shell (bending 0.1, stretching 10, time term 10: the paper's weights).
# python -m efis_nb edit configs/edit/bar_twist.yaml --out out/bar_twist
name: bar_twist
shape: bar                          # a built-in shape, a mesh file path (relative to this file) or prepared:NAME
handles: {kind: twist, angle: 90}   # efis_nb.surfaces.shapes.editing_handles("bar", "twist", 90): 18 pairs on the end faces
preset: laptop                      # ci | laptop | paper (efis_nb.edit.task.EDIT_PRESETS)
train: {}                           # TrainConfig overrides, e.g. {steps: 400, time_budget_s: 300}
flow: {}                            # EFISFlow overrides
edit: {}                            # EditConfig overrides, e.g. {time_weight: authors, energy_times: final}
reconstruction:
  times: [0, 0.25, 0.5, 0.75, 1]
  res: 64
