# Four genus-0 shapes (the articulated figure among them), each morphed from the sphere (the canonical shape of Sec. 7), trained as
# independent Dask tasks; any pair then morphs by composition (notebook 04, efis_nb.runs.collection).
#   python -m efis_nb collection configs/collections/genus0.yaml                  # embedded LocalCluster
#   python -m efis_nb collection configs/collections/genus0.yaml --scheduler tcp://host:8786
# Writes out/genus0/<canonical>_to_<shape>/ (ordinary run folders) and out/genus0/index.json.
name: genus0
canonical: sphere
shapes: [rounded_box, blob, bar, figure_rest]
preset: laptop            # ci | laptop | paper, shared by every flow (--preset overrides)
train: {}                 # TrainConfig overrides, as in a run config
flow: {}
weights: {}
reconstruction:
  times: [0, 0.5, 1]
  res: 48
  modes: [forw, backw]
