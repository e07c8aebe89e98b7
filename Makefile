# make restore   : create .venv, then put the committed run's datasets, models and training state from the
#                  artifact store (data/store, tracked by git) into data/ (dvc pull; no network)
# make reproduce : create .venv from environment.lock, install cfb_lib, register the `cfb` kernel, restore, dvc repro
# make store     : copy new stage outputs and tracked checkpoints into the store, drop superseded objects
# make test      : the same set-up, then the test suite (unit tests, notebooks and the smoke pipeline)
# make repro STAGE=fb@0 : the same set-up, then dvc repro of one stage (and what it needs)
# make sweep     : the same set-up, then the out-of-date stages side by side on Ray (RAY_ADDRESS joins a cluster)
# make profile PROFILE=smoke|paper|distance|reward_dense04 : write params.yaml for a profile (`git checkout params.yaml` = default)
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
# The stamp is named after a hash of environment.lock and pyproject.toml: when their content changes (not
# just their dates), the stamp is missing and .venv is brought back in line with the lock.
LOCK_HASH := $(shell $(PYTHON) -c 'import hashlib; print(hashlib.sha256(open("environment.lock", "rb").read() + b"\0" + open("pyproject.toml", "rb").read()).hexdigest()[:16])')
STAMP := $(VENV)/.installed-$(LOCK_HASH)
export PATH := $(CURDIR)/$(VENV)/bin:$(PATH)
export DVC_NO_ANALYTICS := 1
export MUJOCO_GL := disable

.PHONY: setup test restore store reproduce repro sweep profile clean-venv

$(STAMP):
	$(PYTHON) -c 'import sys; assert sys.version_info[:2] == (3, 11), "Python 3.11 is required"'
	test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install -q -r environment.lock
	$(VENV)/bin/python -m pip install -q -e . --no-deps
	$(VENV)/bin/python -m ipykernel install --sys-prefix --name cfb --display-name "Python (cfb)" >/dev/null
	rm -f $(VENV)/.installed $(VENV)/.installed-*
	echo "$(LOCK_HASH)" > $(STAMP)

setup: $(STAMP)

test: setup
	$(VENV)/bin/python -m pytest -q -n 2 --dist loadfile --durations=15

restore: setup
	$(VENV)/bin/python -m cfb_lib.store restore

store: setup
	$(VENV)/bin/python -m cfb_lib.store push

reproduce: restore
	$(VENV)/bin/dvc repro

repro: setup
	$(VENV)/bin/dvc repro $(STAGE)

sweep: setup
	$(VENV)/bin/python -m cfb_lib.sweep

profile: setup
	$(VENV)/bin/python -m cfb_lib.config $(PROFILE)

clean-venv:
	rm -rf $(VENV)
