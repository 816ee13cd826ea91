# Two commands for a newcomer: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python

.PHONY: demo test lint install install-test clean

$(VENV)/.installed: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@echo "installing torquematch into $(VENV) (log: $(VENV)/install.log) ..."
	@$(PY) -m pip install --upgrade pip -e . > $(VENV)/install.log 2>&1 || (cat $(VENV)/install.log; exit 1)
	touch $@

$(VENV)/.installed-test: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@echo "installing torquematch with its test extras into $(VENV) (log: $(VENV)/install.log) ..."
	@$(PY) -m pip install --upgrade pip -e ".[test,reference,plot,cluster,fast]" > $(VENV)/install.log 2>&1 || (cat $(VENV)/install.log; exit 1)
	touch $(VENV)/.installed $@

install: $(VENV)/.installed
install-test: $(VENV)/.installed-test

demo: $(VENV)/.installed
	$(VENV)/bin/torquematch demo

test: $(VENV)/.installed-test
	$(PY) -m pytest -q

# ruff: the rules and line length are in pyproject.toml ([tool.ruff]).
lint: $(VENV)/.installed-test
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

clean:
	rm -rf $(VENV) build *.egg-info data/sample/*.tqm
