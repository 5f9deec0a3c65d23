# Every target sets up .venv first. torch is pinned and installed first so that
# pip takes the CPU wheel and never resolves a multi-GB CUDA build.
PY      := .venv/bin/python
STAMP   := .venv/.installed
TORCH   := torch==2.13.0
# extras installed into the venv (setup.cfg [options.extras_require])
EXTRAS  := test,docs,distributed

.PHONY: demo test test-slow test-isa test-pyslam venv clean api-docs results browser

venv: $(STAMP)

$(STAMP): setup.cfg pyproject.toml setup.py momentba_plugin/covariance/_fastpeaks.c momentba_plugin/frontend/_fastcorr.c momentba_plugin/ba/_fastba.c
	test -x $(PY) || python3 -m venv .venv
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet $(TORCH)
	$(PY) -m pip install --quiet -e ".[$(EXTRAS)]"
	touch $(STAMP)

demo: $(STAMP)
	.venv/bin/momentba demo --out demo_out

# Debian's Chromium, for the headless-browser test of report.html (tests/test_report.py): nothing to
# do where a Chromium is on PATH; where apt-get cannot install it (no root, no network) it says so
# and that test skips with the reason
BROWSER_APT := apt-get install -y --no-install-recommends chromium
browser:
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || \
	  { SUDO=$$([ "$$(id -u)" = 0 ] || echo sudo); command -v apt-get >/dev/null 2>&1 && \
	    { $$SUDO $(BROWSER_APT) || { $$SUDO apt-get update && $$SUDO $(BROWSER_APT); }; }; } || \
	  echo "make browser: could not install chromium; the report's browser test will skip"

test: $(STAMP)
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

# the numerics-sensitive tests (marker `numerics`) again on the code paths of a CPU without AVX2 on
# this one: oneDNN limited to SSE4.1, torch's own kernels and MKL without AVX, the compiled covariance
# kernel's SSE2 instance; then on the torch path instead of that kernel
ISA_LOW := ONEDNN_MAX_CPU_ISA=SSE41 ATEN_CPU_CAPABILITY=default MKL_ENABLE_INSTRUCTIONS=SSE4_2 MOMENTBA_FASTPATH_ISA=sse2
test-isa: $(STAMP)
	env $(ISA_LOW) $(PY) -m pytest -q -p no:cacheprovider -m "numerics and not slow"
	env MOMENTBA_NO_FASTPATH=1 $(PY) -m pytest -q -p no:cacheprovider -m "numerics and not slow"

# the adapters inside the real pyslam (8a7b88b): build it from ../shared/pyslam into a per-machine cache
# outside the clone (PYSLAM_HOME overrides; about 19 min on 2 cores the first time, then a re-run skips
# what is built), run the adapter tests on its modules and short end-to-end runs on the shared KITTI clip
PYSLAM_HOME ?= $(HOME)/.cache/momentba/pyslam-8a7b88b
PYSLAM_KIT  ?= ../shared/pyslam
PYSLAM_DATA ?= $(or $(MOMENTBA_DATA),../shared/data)
IN_PYSLAM   := . $(PYSLAM_HOME)/env.sh && MOMENTBA_REQUIRE_PYSLAM=1
test-pyslam:
	PYSLAM_HOME=$(PYSLAM_HOME) bash $(PYSLAM_KIT)/build.sh $(CURDIR)
	$(PYSLAM_HOME)/venv/bin/python -m pip install --quiet -c $(PYSLAM_HOME)/constraints.txt pytest hypothesis threadpoolctl
	bash -c '$(IN_PYSLAM) python -m pytest -q -p no:cacheprovider tests/test_pyslam_real.py \
	  tests/test_pyslam_adapter_install.py tests/test_pyslam_adapter_tracker.py tests/test_pyslam_adapter_ba.py'
	bash -c '$(IN_PYSLAM) python eval/pyslam_e2e.py --dataset $(PYSLAM_DATA)/kitti_odometry \
	  --out build/pyslam_e2e --frontends orb2 ncc learned'
	bash -c '$(IN_PYSLAM) python eval/pyslam_e2e.py --dataset $(PYSLAM_DATA)/tartanair_hospital_P000 \
	  --out build/pyslam_e2e_tartanair --frontends ncc learned --config adapters/pyslam/weak_texture.yaml \
	  --max-frames 50 --max-first-frame 40'

# API reference from the docstrings (pdoc, the docs extra) into build/api/ (git-ignored)
api-docs: $(STAMP)
	$(PY) docs/build_api.py --out build/api

# re-run the shared-clips and synthetic-suite experiments; rewrite docs/results.md and the
# README's headline table (eval/write_results.py)
results: $(STAMP)
	$(PY) eval/write_results.py --workers 2 --force

clean:
	rm -rf .venv demo_out .pytest_cache
