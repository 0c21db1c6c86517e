# `make demo` and `make test` create or update .venv/ from scratch when needed.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: venv test test-all test-browser test-e2e test-slow demo pretrained bench bench-demo clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check torch==2.13.0
	$(PY) -m pip install --quiet --disable-pip-version-check -e ".[dev]"
	touch $(STAMP)

# one worker per core (pytest-xdist), a test module's tests on one worker
test: $(STAMP)
	$(PY) -m pytest -q -n auto --dist loadscope

test-all: $(STAMP)
	$(PY) -m pytest -q -m ""

# `vertiadaptor demo --preset tiny` end to end (every stage on small worlds, about 2 min on 2 idle cores)
test-e2e: $(STAMP)
	$(PY) -m pytest -q -m slow tests/demo/test_demo_e2e.py

# report.html in headless Chromium (needs the Debian package chromium; .ci/run installs it)
test-browser: $(STAMP)
	$(PY) -m pytest -q -m slow tests/report/test_browser.py

# test-e2e and test-browser side by side, one pytest-xdist worker each (what .ci/run runs after make test)
test-slow: $(STAMP)
	$(PY) -m pytest -q -n 2 -m slow tests/demo/test_demo_e2e.py tests/report/test_browser.py

# the imported test worlds come from the Verti-Bench copy packaged with the project
demo: $(STAMP)
	$(VENV)/bin/vertiadaptor demo --preset demo

# the prior shipped in src/vertiadaptor/models/pretrained/ (hours on 2 cores; resumes in out/pretrained)
pretrained: $(STAMP)
	VERTIADAPTOR=$(VENV)/bin/vertiadaptor scripts/pretrained.sh out/pretrained src/vertiadaptor/models/pretrained

DATA_BENCHMARKS = benchmarks/streaming.py benchmarks/robot_sensitivity.py benchmarks/coefficient_spread.py
DEMO_OUT ?= out/demo
# needs the optional extra: pip install -e ".[ray]"
RAY_BENCHMARKS = benchmarks/navigate_ray_scaling.py

bench: $(STAMP)
	for b in $(filter-out $(DATA_BENCHMARKS) $(RAY_BENCHMARKS),$(wildcard benchmarks/*.py)); do $(PY) $$b || exit 1; done

bench-demo: $(STAMP)
	$(PY) benchmarks/streaming.py --run $(DEMO_OUT)/runs/va-s0 --data $(DEMO_OUT)/data.zarr
	$(VENV)/bin/vertiadaptor ceiling --runs $(DEMO_OUT)/runs/va-s0 --data $(DEMO_OUT)/data.zarr --out $(DEMO_OUT)/evaluation
	$(PY) benchmarks/robot_sensitivity.py --demo $(DEMO_OUT)
	$(PY) benchmarks/coefficient_spread.py --runs $(DEMO_OUT)/runs/va-s0 --data $(DEMO_OUT)/data.zarr --split test

clean:
	rm -rf $(VENV) build *.egg-info
