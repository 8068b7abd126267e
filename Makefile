# shadowcarve: `make demo` runs the main job, `make test` runs the tests.
# Both create .venv and install what is missing first (see scripts/setup.sh).
PYTHON ?= python3
VENV ?= .venv
STAMP := $(VENV)/.installed

.PHONY: demo test setup bench clean

demo: $(STAMP)
	$(VENV)/bin/shadowcarve demo --out out/demo

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q

setup: $(STAMP)

bench: $(STAMP)
	$(VENV)/bin/python benchmarks/bench_synth.py
	$(VENV)/bin/python benchmarks/bench_carve.py
	$(VENV)/bin/python benchmarks/bench_backproject.py

$(STAMP): pyproject.toml scripts/setup.sh
	sh scripts/setup.sh "$(PYTHON)" "$(VENV)"
	touch $(STAMP)

clean:
	rm -rf out .pytest_cache
