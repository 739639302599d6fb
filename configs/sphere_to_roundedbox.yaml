# Sphere -> rounded box (3D, genus 0), the demo morph (make demo).
# python -m efis_nb morph configs/sphere_to_roundedbox.yaml --out out/sphere_to_roundedbox
name: sphere_to_roundedbox
source: sphere
target: rounded_box
preset: laptop            # ci | laptop | paper (efis_nb.training.settings.TRAIN_PRESETS)
train: {}                 # TrainConfig overrides, e.g. {steps: 600, lr: 3.0e-3, time_budget_s: 120}
flow: {}                  # EFISFlow overrides, e.g. {n_layers: 8, width: 64}
weights: {}               # LossWeights overrides (default: the paper's, Sec. 6.1)
reconstruction:
  times: [0, 0.25, 0.5, 0.75, 1]
  res: 64
  modes: [forw, backw, meanw]
