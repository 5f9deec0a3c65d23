# Every target sets up .venv first. torch is pinned and installed first so that
# pip takes the CPU wheel and never resolves a multi-GB CUDA build.
PY      := .venv/bin/python
STAMP   := .venv/.installed
TORCH   := torch==2.13.0
# extras installed into the venv (setup.cfg [options.extras_require])
EXTRAS  := test,docs,distributed

.PHONY: demo test test-slow venv clean api-docs results browser

venv: $(STAMP)

$(STAMP): setup.cfg pyproject.toml setup.py momentba_plugin/covariance/_fastpeaks.c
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

# API reference from the docstrings (pdoc, the docs extra) into build/api/ (git-ignored)
api-docs: $(STAMP)
	$(PY) docs/build_api.py --out build/api

# re-run the shared-clips and synthetic-suite experiments; rewrite docs/results.md and the
# README's headline table (eval/write_results.py)
results: $(STAMP)
	$(PY) eval/write_results.py --workers 2 --force

clean:
	rm -rf .venv demo_out .pytest_cache
