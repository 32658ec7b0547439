# Two commands on a fresh machine:  make demo  (the main job)  and  make test.
# Each creates the virtual environment and installs bevgs into it on first use.
VENV ?= .venv
PY := $(VENV)/bin/python
# The whole environment, dev tools included, pinned by pip-compile (make lock).
# pip installs it through this machine's own pip configuration, which is where the
# PyTorch wheel comes from. LOCK= installs unpinned instead, PyTorch first as TORCH.
LOCK ?= requirements/lock.txt
PIP_VERSION ?= 26.3.1
TORCH ?= torch==2.14.1 torchvision==0.29.1
DEMO_OUT ?= demo_out
# The suite runs on TEST_WORKERS processes (pytest-xdist), one file to a worker, one thread
# each: 6.5-7.5 min on 2 cores against 14 min on one process. TEST_WORKERS=0 runs it in one.
TEST_WORKERS ?= 2
PARALLEL = $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)
# What `make test-fast` leaves out (the markers are declared in pyproject.toml).
FAST_MARKERS ?= not slow and not browser and not ddp and not gpu

.PHONY: demo test test-fast install lock bench clean

install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml $(LOCK)
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q pip==$(PIP_VERSION)
ifeq ($(LOCK),)
	$(PY) -m pip install -q $(TORCH)
	$(PY) -m pip install -q -e '.[dev]'
else
	$(PY) -m pip install -q -r $(LOCK)
	$(PY) -m pip install -q --no-deps -e .
endif
	touch $@

# Re-resolve every pin from pyproject.toml (and PyTorch's from requirements/torch.in).
lock: install
	rm -f requirements/lock.txt.new
	CUSTOM_COMPILE_COMMAND="make lock" $(VENV)/bin/pip-compile --quiet --extra dev --strip-extras --allow-unsafe --no-emit-index-url \
	    --no-emit-find-links -o requirements/lock.txt.new pyproject.toml requirements/torch.in
	mv requirements/lock.txt.new requirements/lock.txt

demo: install
	$(VENV)/bin/bevgs demo --out $(DEMO_OUT)

test: install
	OMP_NUM_THREADS=1 $(PY) -m pytest $(PARALLEL)

test-fast: install
	OMP_NUM_THREADS=1 $(PY) -m pytest $(PARALLEL) -m "$(FAST_MARKERS)"

bench: install
	$(PY) bench/synth.py

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache
