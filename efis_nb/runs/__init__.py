"""Headless runs: YAML configs, run folders that resume, morph and edit runs, collections, the CLI.

config (run and edit configs), folder (the run folder: manifest, lock, resume), jobs (morph and edit runs),
outputs (meshes, filmstrips, metrics files), collection (many flows on Dask), cli (``python -m efis_nb``).
"""
