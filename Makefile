# Set-up and everyday commands. `make run` and `make test` are the README's two commands:
# each creates the virtual environment on first use, so a fresh clone needs nothing else.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
# CI and readers can pass FAST=1 to run notebooks and benchmarks in their quick mode.
FAST   ?=

.PHONY: setup run test lint book notebooks clean

$(BIN)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# Without an NVIDIA GPU install the CPU build of torch first, so that the unpinned
	# dependency in pyproject.toml is already satisfied and no multi-GB CUDA build is pulled.
	if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi >/dev/null 2>&1; then \
	    $(BIN)/python -m pip install -q torch && \
	    $(BIN)/python -m pip install -q -e ".[test,book,track,capture,cuda]"; \
	else \
	    ( $(BIN)/python -m pip install -q torch==2.13.0 || \
	      $(BIN)/python -m pip install -q torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu ) && \
	    $(BIN)/python -m pip install -q -e ".[test,book,track,capture]"; \
	fi
	# The viewer's browser test drives a headless Chromium (tests/test_view_browser.py). Where it
	# is missing and Debian's apt can install it (as root), install it; elsewhere say how.
	if ! command -v chromium >/dev/null 2>&1 && ! command -v chromium-browser >/dev/null 2>&1; then \
	    if command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
	        DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null 2>&1 || \
	        { apt-get update -q >/dev/null 2>&1 && \
	          DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium >/dev/null; } || \
	        echo "warning: could not install chromium; the viewer's browser test will be skipped"; \
	    else \
	        echo "note: install Chromium (e.g. apt-get install chromium) for the viewer's browser test"; \
	    fi; \
	fi
	# Compile the fused CPU kernels now rather than on first use (about 40 s; without a C++
	# compiler this prints one warning and everything runs on the pure-torch reference).
	$(BIN)/python -c "from nerf_edu import kernels; kernels.available()"
	touch $@

setup: $(BIN)/.installed

# The main job: the head avatar (Chapter 7) trained on the built-in procedural head, ending with
# test-frame PSNR/SSIM and renders in a new run folder. FAST=1 is the quick size CI runs.
RUN_DIR ?= runs/avatar-$(shell date +%Y%m%d-%H%M%S)
run: setup
	$(BIN)/nerf-edu train --out $(RUN_DIR) $(if $(FAST),--scene-size 32 --scene-frames 16 --steps 100)

test: setup
	$(BIN)/python -m pytest -q

lint: setup
	$(BIN)/ruff check nerf_edu tests

# Executes every chapter (timed; fails on an error, a cell that did not run, a figure without
# labelled axes, units or caption, an exercise check that passes a wrong answer: see
# .ci/execute_notebooks.py) and builds the HTML book offline; any Sphinx warning (a broken
# reference or citation) fails the build.
book: setup
	$(BIN)/python .ci/execute_notebooks.py $(if $(FAST),--fast) --out book/chapters
	$(BIN)/jupyter-book build book --warningiserror --keep-going

clean:
	rm -rf book/_build book/chapters .pytest_cache
