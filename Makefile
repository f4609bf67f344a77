# User entry points. Every target builds .venv from the pinned requirements on first use.
SHELL := /bin/bash
PYTHON ?= python3.11
PY := .venv/bin/python
REQ_HASH := $(shell sha256sum requirements.txt 2>/dev/null | cut -c1-12)
VENV := .venv/.installed-$(REQ_HASH)
NAME ?= demo
STAGE ?=
SCENES ?=
EXECUTOR ?= local
PROFILE ?=
PROFILE_ARG := $(if $(PROFILE),--profile $(PROFILE),)

.PHONY: scene stage status explain batch compare test test-all bench bench-quick soak clean list venv check-name

venv: $(VENV)
$(VENV): requirements.txt
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found; install Python 3.11 or run make PYTHON=python3"; exit 1; }
	@test -x $(PY) || $(PYTHON) -m venv .venv
	$(PY) -m pip install -q --disable-pip-version-check -r requirements.txt
	@rm -f .venv/.installed-*; touch $@

check-name:
	@[[ "$(NAME)" =~ ^[A-Za-z0-9_-]+$$ ]] || { echo "error: NAME='$(NAME)' must be letters, digits, '-' or '_' (no '/' or '..')"; exit 2; }

scene: $(VENV) check-name          ## make scene NAME=demo: run every stale stage of a scene
	$(PY) -m runner run $(NAME) $(PROFILE_ARG) --executor $(EXECUTOR)

stage: $(VENV) check-name          ## make stage NAME=x STAGE=depth: force one stage (downstream reruns on next make scene)
	@[[ -n "$(STAGE)" ]] || { echo "error: give STAGE=<name>; see 'make list'"; exit 2; }
	$(PY) -m runner run $(NAME) --only $(STAGE) --force $(STAGE) $(PROFILE_ARG)

status: $(VENV) check-name
	$(PY) -m runner status $(NAME) $(PROFILE_ARG)

explain: $(VENV) check-name
	$(PY) -m runner explain $(NAME) $(STAGE)

list: $(VENV)
	$(PY) -m runner list

batch: $(VENV)                     ## make batch SCENES="a b c" EXECUTOR=dask
	@[[ -n "$(SCENES)" ]] || { echo "error: give SCENES=\"a b c\""; exit 2; }
	@for s in $(SCENES); do [[ "$$s" =~ ^[A-Za-z0-9_-]+$$ ]] || { echo "error: scene name '$$s' must be letters, digits, '-' or '_'"; exit 2; }; done
	$(PY) -m runner run $(SCENES) $(PROFILE_ARG) --executor $(EXECUTOR)

compare: $(VENV)                   ## make compare NAME=a,b: two runs' 3D views side by side (same camera, same error scale)
	@[[ "$(NAME)" =~ ^[A-Za-z0-9_-]+(,[A-Za-z0-9_-]+)+$$ ]] || { echo "error: give NAME=a,b (two or more run names, comma-separated)"; exit 2; }
	$(PY) -m stages.report.compare $(NAME)

test: $(VENV)                      ## the fast test suite (CPU only, two pytest-xdist workers)
	$(PY) -m pytest -q -x -n 2 --durations=15

test-all: $(VENV)                  ## including slow tests (real-data SfM, soak)
	$(PY) -m pytest -q -m "" --durations=25

BENCH_ARGS ?=

bench: $(VENV)                     ## make bench [BENCH_ARGS="--only peer --scenes demo"]
	$(PY) -m bench.run --suite full $(BENCH_ARGS)

bench-quick: $(VENV)
	$(PY) -m bench.run --suite quick $(BENCH_ARGS)

soak: $(VENV)
	$(PY) -m pytest -q -m slow tests/test_soak.py -s

clean: $(VENV) check-name
	$(PY) -m runner clean $(NAME) $(if $(STAGE),--stage $(STAGE),)
