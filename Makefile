# Two entry points for a fresh machine: `make demo` (the quickstart pipeline into
# the local lake ./lake-data) and `make test` (the test suite). Each creates or
# refreshes the virtual environment .venv itself.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
# The CPU build of torch; an unpinned torch would pull a multi-GB CUDA build.
TORCH_SPEC ?= torch==2.13.0
STAMP := $(VENV)/.installed

.PHONY: venv demo test lint docs typecheck-tree report browser clean

$(STAMP): pyproject.toml Makefile
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/pldmm run pipelines/quickstart.toml

# the quality gates first (seconds), then the suite
test: lint docs browser
	$(BIN)/python -m pytest -q

# The docs site (MkDocs, strict: a broken link or reference fails), with the API reference
# generated from the docstrings, into build/site.
docs: $(STAMP) typecheck-tree
	$(BIN)/mkdocs build --quiet

# The report's browser test opens the page in a real headless Chromium (Debian's package).
browser:
	@command -v chromium >/dev/null 2>&1 || { \
	  echo "installing Debian's chromium for the report's browser test"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; }

# The report of the quickstart's lake (run `make demo` first): report/index.html and more.
report: $(STAMP)
	$(BIN)/pldmm report pipelines/quickstart.toml --lake lake-data --out report

# ruff, and mypy as configured in pyproject.toml (the method package strict, the rest lenient)
lint: $(STAMP) typecheck-tree
	$(BIN)/ruff check .
	$(BIN)/mypy

# The installed layout as links, for mypy (pyproject.toml's [tool.setuptools.package-dir]
# maps lake/ and cli/ to pldmm.lake and pldmm.cli; mypy does not follow that map).
TYPECHECK := build/typecheck
typecheck-tree:
	rm -rf $(TYPECHECK) && mkdir -p $(TYPECHECK)/pldmm
	ln -s $(CURDIR)/pldmm/* $(TYPECHECK)/pldmm/
	ln -s $(CURDIR)/lake $(TYPECHECK)/pldmm/lake
	ln -s $(CURDIR)/cli $(TYPECHECK)/pldmm/cli
	ln -s $(CURDIR)/pldmm_offline $(TYPECHECK)/pldmm_offline

clean:
	rm -rf $(VENV) lake-data report
