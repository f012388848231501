# bmmplace — the two commands a newcomer needs: `make reproduce` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install reproduce results test test-fast lint bench sample clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

reproduce: $(STAMP)
	$(BIN)/bmmplace run -c configs/sample.yaml -o runs/sample --combinations
	$(BIN)/bmmplace report runs/sample

# The README's results on the shared real data (../shared/datasets): every combination and a report each.
SHARED ?= ../shared/datasets
results: $(STAMP)
	$(BIN)/bmmplace run -q -c configs/laser-log.yaml --set dataset.path=$(SHARED)/laser/intel-corrected.log.gz -o runs/intel --combinations
	$(BIN)/bmmplace run -q -c configs/laser-log.yaml --set dataset.path=$(SHARED)/laser/aces-corrected.log.gz -o runs/aces --combinations
	$(BIN)/bmmplace run -q -c configs/laser-log.yaml --set dataset.path=$(SHARED)/laser/killian.g2o.gz -o runs/killian --combinations
	$(BIN)/bmmplace run -q -c configs/image-folders.yaml --set dataset.reference=$(SHARED)/images/campus --set dataset.working=$(SHARED)/images/campus/holdout --set dataset.ground_truth=$(SHARED)/images/campus/ground_truth.csv -o runs/campus --combinations
	for r in intel aces killian campus; do $(BIN)/bmmplace report -q runs/$$r; done

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

# ruff settings in pyproject.toml ([tool.ruff]); `make lint` changes nothing, it only checks.
LINTED := bmmplace tests scripts
lint: $(STAMP)
	$(BIN)/ruff check $(LINTED)
	$(BIN)/ruff format --check $(LINTED)

bench: $(STAMP)
	$(BIN)/python scripts/bench_laser.py
	$(BIN)/python scripts/bench_em.py
	$(BIN)/python scripts/bench_vision.py

sample: $(STAMP)
	$(BIN)/python scripts/make_sample.py --out data_samples/floor

clean:
	rm -rf runs .pytest_cache
