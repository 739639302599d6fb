# efis-notebooks: two commands do all the set-up.
#   make lab    creates .venv, installs the package with its notebook dependencies, opens JupyterLab
#   make test   creates the same .venv and runs every test, the notebooks (nbval, ci preset) included
# Both are idempotent: the venv is rebuilt only when pyproject.toml changes.

PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
# torch==2.13.0 is the CPU wheel on this kind of machine; elsewhere set TORCH_SPEC (e.g. TORCH_SPEC=torch)
# to get your usual build. pyproject.toml only asks for a lower bound.
TORCH_SPEC ?= torch==2.13.0
# Preset of the notebooks under `make test`: ci (small, fast). `make lab` leaves the notebooks' default.
TEST_PRESET ?= ci
# Test files run in parallel, one file per worker at a time (a notebook's cells stay in one kernel): "auto" is
# one worker per CPU core. The 15 slowest tests are listed at the end of every run.
TEST_WORKERS ?= auto
PYTEST_PARALLEL := -n $(TEST_WORKERS) --dist loadfile --durations=15
PYTEST_ARGS ?=

.PHONY: lab test test-fast demo bench notebooks clean-venv help

help:
	@echo "make lab    - set up .venv and open JupyterLab on notebooks/"
	@echo "make test   - set up .venv and run every test, notebooks included"
	@echo "make demo   - train the built-in sphere -> rounded box morph (laptop preset) into out/"
	@echo "make bench  - run the side-by-side benchmarks (writes benchmarks/results/)"
	@echo "make notebooks - re-run every notebook in place with the laptop preset (the committed outputs)"

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install "$(TORCH_SPEC)"
	$(BIN)/python -m pip install -e ".[test,lab]"
	touch $(STAMP)

# (--allow-root only when run as root, e.g. in a container, where JupyterLab refuses to start without it)
lab: $(STAMP)
	$(BIN)/python -m jupyter lab notebooks/ $(if $(filter 0,$(shell id -u)),--allow-root)

test: $(STAMP)
	EFIS_PRESET=$(TEST_PRESET) $(BIN)/python -m pytest -p no:cacheprovider tests notebooks \
		--nbval-lax --nbval-current-env --nbval-sanitize-with notebooks/sanitize.cfg $(PYTEST_PARALLEL) $(PYTEST_ARGS)

# The quick loop while editing efis_nb/: library tests without the notebooks, the browser and the tests
# marked slow (whole runs through the CLI, kills and resumes, collections on Dask; `make test` runs them).
test-fast: $(STAMP)
	EFIS_PRESET=$(TEST_PRESET) $(BIN)/python -m pytest -p no:cacheprovider tests -m "not browser and not slow" \
		$(PYTEST_PARALLEL) $(PYTEST_ARGS)

demo: $(STAMP)
	$(BIN)/python -m efis_nb morph configs/sphere_to_roundedbox.yaml --preset laptop --out out/sphere_to_roundedbox

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_flow.py
	$(BIN)/python benchmarks/bench_train_step.py
	$(BIN)/python benchmarks/bench_morph_quality.py
	$(BIN)/python benchmarks/bench_sdf_fit.py --siren-steps 100
	$(BIN)/python benchmarks/bench_editing.py
	$(BIN)/python benchmarks/bench_peers.py --preset ci --steps 150

# Re-execute the notebooks in place with the laptop preset and strip widget state (what is committed).
notebooks: $(STAMP)
	$(BIN)/python notebooks/run_notebooks.py --preset laptop notebooks/[0-9]*.ipynb

clean-venv:
	rm -rf $(VENV)
