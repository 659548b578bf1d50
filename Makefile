VENV ?= .venv
PYTHON ?= python3
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test demo bench lint clean mutate

$(PY):
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(PY)
	@echo "Installing uwb2mav and its dependencies (numpy, scipy, pymavlink, pygatt, ruckig, matplotlib, bumble,"
	@echo "pytest) into $(VENV); the first run only, about a minute..."
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile

demo: $(STAMP)
	$(VENV)/bin/uwb2mav demo

bench: $(STAMP)
	$(PY) -m benchmarks

# Mutation testing (mutmut, [tool.mutmut] in pyproject.toml): not part of `make test` or CI.
# About 25 minutes on 2 cores; prints the mutation score and the surviving mutants.
mutate: $(STAMP)
	$(PY) -m pip install --quiet -e '.[dev,mutate]'
	rm -rf mutants
	nice -n 15 $(VENV)/bin/mutmut run --max-children 2 > mutants.log 2>&1 || (tail -20 mutants.log; exit 1)
	$(PY) tools/mutation_score.py

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis mutants mutants.log
