# gamead: `make demo` and `make test` set up .venv on first use (CPU torch from the pinned wheel) and run.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.installed-$(shell cat pyproject.toml | sha1sum | cut -c1-12)

.PHONY: venv demo test test-fast bench lint format clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "make: $(PYTHON) not found (gamead needs Python 3.11); set PYTHON=..." >&2; exit 1; }
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@# torch first and pinned: anything unpinned would make pip fetch a multi-GB CUDA build
	$(PIP) install --quiet torch==2.13.0
	$(PIP) install --quiet -e ".[dev]"
	$(PIP) check
	@rm -f $(VENV)/.installed-* && touch $@

demo: venv
	$(VENV)/bin/gamead demo --out runs/demo

test: venv
	$(PY) -m pytest -q -n 2 --dist loadfile

test-fast: venv
	$(PY) -m pytest -q -n 2 --dist loadfile -m "not slow"

# Speed benchmarks, each with its in-run baseline and the ratio printed. (bench/device_check.sh is the GPU check,
# run by hand on a GPU machine; experiments/ holds the investigations, each with its README.)
BENCHES := metrics_speed render_speed deformable_speed planner_latency model_latency camera_profile export_speed \
	regulation_speed camera_keyframe

bench: venv
	@for name in $(BENCHES); do echo "== bench/$$name.py"; $(PY) bench/$$name.py || exit 1; done

lint: venv
	$(VENV)/bin/ruff check gamead tests bench experiments
	$(VENV)/bin/ruff format --check gamead tests bench experiments
	$(VENV)/bin/lint-imports --no-cache
	$(VENV)/bin/mypy

format: venv
	$(VENV)/bin/ruff format gamead tests bench experiments
	$(VENV)/bin/ruff check --fix gamead tests bench experiments

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache .hypothesis
