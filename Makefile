# Two commands do all the set-up on a fresh machine: `make demo` and `make test`.
# torch is installed only when absent, and only as the pinned CPU build (never an unpinned torch:
# on this machine that would pull a multi-GB CUDA build).
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(PY) -m pip
TORCH_PIN := torch==2.13.0
STAMP  := $(VENV)/.simfuse-installed

.PHONY: demo test test-slow test-all bench clean venv test-frameworks

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -c "import sys, torch; sys.exit(int(torch.__version__.split('.')[0]) < 2)" 2>/dev/null \
		|| $(PIP) install -q "$(TORCH_PIN)"
	$(PIP) install -q -e ".[test,viz,bench]"
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m simfuse demo --out out/demo

# Two tiers (D-27.2): `make test`, the suite every change runs (minutes), and `make test-slow`, the
# end-to-end runs marked `slow` (self-training, notebooks, multi-process ranks, world statistics).
# .ci/run runs both, so CI drops nothing; `make test-all` is the two in one pytest run.
test: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

test-all: $(STAMP)
	$(PY) -m pytest -q

# ---- the real-framework tier (issue 12): MMDetection3D 1.4.0, mmdet 3.3.0, mmengine 0.10.7, mmcv 2.1.0 --
# A second venv (.venv-frameworks); `make test` never needs it. mmcv has no wheel for this torch,
# so its CPU ops are compiled once (~15-35 min on two cores) into a cache outside the checkout,
# keyed by the torch version; later runs and fresh clones on the same machine reuse the wheel.
# The wheel is built in a temp dir and moved into place, so an interrupted build caches nothing.
SIMFUSE_CACHE  ?= $(HOME)/.cache/simfuse
FW_VENV        := .venv-frameworks
FW_PY          := $(FW_VENV)/bin/python
FW_PIP         := $(FW_PY) -m pip
FW_DIR         := tests_frameworks
FW_CONSTRAINTS := $(FW_DIR)/constraints.txt
FW_STAMP       := $(FW_VENV)/.simfuse-fw-installed
MMCV_VERSION   := 2.1.0
MMCV_WHEELS    := $(SIMFUSE_CACHE)/wheels/mmcv-$(MMCV_VERSION)-cpu-$(subst ==,-,$(TORCH_PIN))

$(FW_STAMP): pyproject.toml $(FW_DIR)/requirements.txt $(FW_CONSTRAINTS)
	test -x $(FW_PY) || $(PYTHON) -m venv $(FW_VENV)
	$(FW_PIP) install -q -c $(FW_CONSTRAINTS) "$(TORCH_PIN)" "setuptools>=77.0.3,<81" "numpy<2" wheel ninja
	@tag=$$($(FW_PY) -c 'import sys; print("cp%d%d" % sys.version_info[:2])'); \
	if ! ls $(MMCV_WHEELS)/mmcv-$(MMCV_VERSION)-$$tag-*.whl >/dev/null 2>&1; then \
		echo "building mmcv $(MMCV_VERSION) with CPU ops into $(MMCV_WHEELS) (once; ~15-35 min)"; \
		mkdir -p $(MMCV_WHEELS) && tmp=$$(mktemp -d $(MMCV_WHEELS)/.build-XXXXXX) && \
		MMCV_WITH_OPS=1 MAX_JOBS=2 FORCE_CUDA=0 nice -n 10 $(FW_PIP) wheel -q "mmcv==$(MMCV_VERSION)" \
			--no-build-isolation --no-deps -c $(FW_CONSTRAINTS) -w $$tmp && \
		mv $$tmp/mmcv-$(MMCV_VERSION)-*.whl $(MMCV_WHEELS)/ && rm -rf $$tmp || { rm -rf $$tmp; exit 1; }; \
	fi; \
	$(FW_PIP) install -q -c $(FW_CONSTRAINTS) $$(ls $(MMCV_WHEELS)/mmcv-$(MMCV_VERSION)-$$tag-*.whl | head -n 1)
	$(FW_PIP) install -q -c $(FW_CONSTRAINTS) -r $(FW_DIR)/requirements.txt
	$(FW_PIP) install -q --no-deps "mmdet3d==1.4.0"
	$(FW_PIP) install -q -c $(FW_CONSTRAINTS) --no-build-isolation -e .
	$(FW_PY) -c "import mmcv.ops, mmdet, mmdet3d, torch; print('frameworks:', 'mmcv', mmcv.__version__, \
		'mmdet', mmdet.__version__, 'mmdet3d', mmdet3d.__version__, 'torch', torch.__version__)"
	touch $(FW_STAMP)

test-frameworks: $(FW_STAMP)
	$(FW_PY) -m pytest -q $(FW_DIR)

bench: $(STAMP)
	for f in benchmarks/bench_*.py; do $(PY) $$f || exit 1; done

clean:
	rm -rf $(VENV) $(FW_VENV) out .pytest_cache .hypothesis
