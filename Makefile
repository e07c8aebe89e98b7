# make reproduce : create .venv from environment.lock, install cfb_lib, register the `cfb` kernel, dvc repro
# make test      : the same set-up, then the test suite (unit tests, notebooks and the smoke pipeline)
# make profile PROFILE=smoke|paper : write params.yaml for a profile (`git checkout params.yaml` = default)
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
STAMP := $(VENV)/.installed
export PATH := $(CURDIR)/$(VENV)/bin:$(PATH)
export DVC_NO_ANALYTICS := 1
export MUJOCO_GL := disable

.PHONY: setup test reproduce profile clean-venv

$(STAMP): environment.lock pyproject.toml
	$(PYTHON) -c 'import sys; assert sys.version_info[:2] == (3, 11), "Python 3.11 is required"'
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q -r environment.lock
	$(VENV)/bin/python -m pip install -q -e . --no-deps
	$(VENV)/bin/python -m ipykernel install --sys-prefix --name cfb --display-name "Python (cfb)" >/dev/null
	touch $(STAMP)

setup: $(STAMP)

test: setup
	$(VENV)/bin/python -m pytest -q

reproduce: setup
	$(VENV)/bin/dvc repro

profile: setup
	$(VENV)/bin/python -m cfb_lib.config $(PROFILE)

clean-venv:
	rm -rf $(VENV)
