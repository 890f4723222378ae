# The two commands of the README do all set-up: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-stamp
OUT ?= out

.PHONY: demo offline test bench lint clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/sitl-sim fleet run configs/paper_v5.yaml --out $(OUT)/paper_v5 --speedup 4
	@echo "report: $(OUT)/paper_v5/report.md (metrics.json, trajectories.csv, fig3_trajectories.png, fig4_displacements.png)"

offline: $(STAMP)
	$(VENV)/bin/companion simulate configs/paper_v5.yaml --out $(OUT)/paper_v5_offline

test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) bench/nmpc.py
	$(PY) bench/sitl.py
	$(PY) bench/loop.py

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(OUT) .pytest_cache
