# Two commands on a fresh machine:  make demo  (the main job)  and  make test.
# Each creates the virtual environment and installs bevgs into it on first use.
VENV ?= .venv
PY := $(VENV)/bin/python
# PyTorch is installed first and explicitly, so pip takes the build you name here
# (override e.g. TORCH="torch torchvision --index-url ..." for another build).
TORCH ?= torch==2.14.1 torchvision==0.29.1
DEMO_OUT ?= demo_out

.PHONY: demo test install bench clean

install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q $(TORCH)
	$(PY) -m pip install -q -e '.[dev]'
	touch $@

demo: install
	$(VENV)/bin/bevgs demo --out $(DEMO_OUT)

test: install
	$(PY) -m pytest

bench: install
	$(PY) bench/synth.py

clean:
	rm -rf $(VENV) $(DEMO_OUT) .pytest_cache
