# shadowcarve: `make demo` runs the main job, `make test` runs the tests.
# Both create .venv and install what is missing first (see scripts/setup.sh).
PYTHON ?= python3
VENV ?= .venv
STAMP := $(VENV)/.installed
# y-tal (the `tal` extra) cannot share the main environment: it pins imageio==2.25.1
# (scikit-image needs >= 2.27) and its nptyping needs numpy < 2. `make test-tal` runs the
# interoperability tests against the real y-tal in an environment of its own.
TAL_VENV ?= $(VENV)/tal
TAL_STAMP := $(TAL_VENV)/.installed

.PHONY: demo test test-tal setup bench clean

demo: $(STAMP)
	$(VENV)/bin/shadowcarve demo --out out/demo

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q --durations=15

test-tal: $(TAL_STAMP)
	SHADOWCARVE_REQUIRE_TAL=1 PYTHONPATH="$(CURDIR)" $(TAL_VENV)/bin/python -m pytest -q \
		-p no:cacheprovider tests/test_interop.py

$(TAL_STAMP):
	"$(PYTHON)" -m venv "$(TAL_VENV)"
	"$(TAL_VENV)/bin/python" -m pip install -q --disable-pip-version-check \
		"y-tal>=0.20" "trimesh>=4.0" "pytest>=8.0" "hdf5plugin>=4" "threadpoolctl>=3.1"
	touch $(TAL_STAMP)

setup: $(STAMP)

bench: $(STAMP)
	$(VENV)/bin/python benchmarks/run.py

$(STAMP): pyproject.toml scripts/setup.sh
	sh scripts/setup.sh "$(PYTHON)" "$(VENV)"
	touch $(STAMP)

clean:
	rm -rf out .pytest_cache
