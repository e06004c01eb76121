# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
# torch is installed only when absent, and only as the pinned CPU build (never an unpinned torch:
# on this machine that would pull a multi-GB CUDA build).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
TORCH_PIN := torch==2.13.0
STAMP  := $(VENV)/.simfuse-installed

.PHONY: demo test bench clean venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -c "import sys, torch; sys.exit(int(torch.__version__.split('.')[0]) < 2)" 2>/dev/null \
		|| $(PIP) install -q "$(TORCH_PIN)"
	$(PIP) install -q -e ".[test,viz,bench]"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m simfuse demo --out out/demo

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	for f in benchmarks/bench_*.py; do $(PY) $$f || exit 1; done

clean:
	rm -rf $(VENV) out .pytest_cache .hypothesis
