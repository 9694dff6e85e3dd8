# `make test` and `make demo` are all a user or CI needs; each builds its venv on first use.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
# The player's venv holds the base install only (`pip install .`): no torch, as on a user's CPU box.
PLAY_VENV ?= .venv-play
PLAY_STAMP := $(PLAY_VENV)/.installed

.PHONY: test demo bench clean

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first and pinned: the CPU wheel on disk; an unpinned torch would download a CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

$(PLAY_STAMP): pyproject.toml
	python3 -m venv $(PLAY_VENV)
	$(PLAY_VENV)/bin/python -m pip install -q .
	touch $@

test: $(STAMP)
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 $(PY) -m pytest -q

demo: $(PLAY_STAMP)
	mkdir -p out
	$(PLAY_VENV)/bin/dwg-play --sample -o out/demo.mp4

bench: $(STAMP)
	for b in benchmarks/*.py; do $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) $(PLAY_VENV) build dist *.egg-info out
