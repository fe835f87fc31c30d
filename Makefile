# tsid: set-up-and-go targets. Each creates .venv itself on a fresh clone.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
WORK   ?= tsid-work
# pytest-xdist processes for `make test` (each runs whole test files)
TEST_WORKERS ?= auto

.PHONY: demo test bench lint clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/tsid run pipelines/transall --work $(WORK)
	@echo "Results are in $(WORK)/, one folder per stage, each with manifest.json:"
	@echo "  sensor errors      $(WORK)/calibrate/compatibility.json, figures in $(WORK)/calibrate/figures/"
	@echo "  manoeuvre table    $(WORK)/trim/segments.parquet"
	@echo "  local derivatives  $(WORK)/point-identify/estimates.parquet, figures in $(WORK)/point-identify/figures/"
	@echo "  global model       $(WORK)/multipoint-identify/database.toml, figures in $(WORK)/multipoint-identify/figures/"
	@echo "  increments         $(WORK)/increment-identify/database.toml, figures in $(WORK)/increment-identify/figures/"
	@echo "The whole report on one page (open it in a browser): $(WORK)/report.html"

test: $(STAMP)
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadfile

bench: $(STAMP)
	$(BIN)/python -m pytest -m slow
	for b in benchmarks/*.py; do $(BIN)/python $$b || exit 1; done

lint: $(STAMP)
	$(BIN)/ruff check tsid_cli tests benchmarks

clean:
	rm -rf $(WORK)
