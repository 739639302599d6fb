# Conda environment equivalent to `pip install -e ".[test,lab]"` (conda-forge names).
#   conda env create -f environment.yml && conda activate efis-notebooks && pip install -e . --no-deps
# tests/test_environment.py checks that this lists the same dependencies as pyproject.toml.
name: efis-notebooks
channels:
  - conda-forge
dependencies:
  - python>=3.10
  - pytorch>=2.1
  - numpy>=1.24
  - scipy>=1.10
  - trimesh>=4.0
  - point_cloud_utils>=0.30
  - libigl>=2.5
  - rtree>=1.0
  - scikit-image>=0.21
  - matplotlib>=3.7
  - tqdm>=4.65
  - pyyaml>=6.0
  - torchdiffeq>=0.2.3
  - pooch>=1.7
  - ipywidgets>=8.0
  - k3d>=2.16
  - pillow>=9.0
  - distributed>=2024.1
  - jupyterlab>=4.0
  - ipykernel>=6.0
  - pytest>=7.4
  - pytest-xdist>=3.5
  - nbval>=0.11
  - playwright>=1.40
  - nbconvert>=7.0
  - pip
