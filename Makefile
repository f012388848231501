# bmmplace — the two commands a newcomer needs: `make reproduce` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install reproduce results stress test test-fast lint bench sample clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

reproduce: $(STAMP)
	$(BIN)/bmmplace run -c configs/sample.yaml -o runs/sample --combinations
	$(BIN)/bmmplace report runs/sample

# The results table over every dataset under ../shared/datasets (found by layout): bmmplace single
# view and with the sequence prior against the raw-data peers and SeqSLAM, and the fusion table (the
# single-view combination table: all blocks against the best block and cosine NN) -> runs/results.md, .csv.
SHARED ?= ../shared/datasets
results: $(STAMP)
	$(BIN)/python scripts/results.py --shared $(SHARED) --out runs

# The same table on harder copies of the walk (scripts/stress_images.py): its working frames at
# night and 640x360, at 640x360 alone, and both sides at 160x120 -> runs/stress/results.md; then
# the sequence prior on those runs at lower frame rates, cut and reversed (sequence_variants.py).
stress: $(STAMP)
	$(BIN)/python scripts/stress_images.py $(SHARED)/images/gardenspoint-day -o runs/stress-data
	$(BIN)/python scripts/results.py --shared runs/stress-data --out runs/stress --no-combinations
	$(BIN)/python scripts/sequence_variants.py --runs runs/stress --shared runs/stress-data

test: $(STAMP)
	$(BIN)/python -m pytest -q

test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow" -n auto --dist loadfile

# ruff settings in pyproject.toml ([tool.ruff]); `make lint` changes nothing, it only checks.
LINTED := bmmplace tests scripts
lint: $(STAMP)
	$(BIN)/ruff check $(LINTED)
	$(BIN)/ruff format --check $(LINTED)

bench: $(STAMP)
	$(BIN)/python -m pip install --quiet -e '.[test,bench]'
	$(BIN)/python scripts/bench_laser.py
	$(BIN)/python scripts/bench_em.py
	$(BIN)/python scripts/bench_train.py --shared $(SHARED)
	$(BIN)/python scripts/bench_vision.py
	$(BIN)/python scripts/bench_scale.py --e-step truncated
	$(BIN)/python scripts/bench_parallel.py
	$(BIN)/python scripts/bench_maps.py
	$(BIN)/python scripts/bench_sequence.py
	$(BIN)/python scripts/bench_verify.py

sample: $(STAMP)
	$(BIN)/python scripts/make_sample.py --out data_samples/floor

clean:
	rm -rf runs .pytest_cache
