# Torus -> square ring (3D, genus 1 -> genus 1): a flow keeps the hole along the whole morph.
name: torus_to_ring
source: torus
target: square_ring
preset: laptop
train: {}
reconstruction:
  times: [0, 0.25, 0.5, 0.75, 1]
  res: 64
  modes: [forw, backw, meanw]
