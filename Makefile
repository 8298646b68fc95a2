# dpcgjax: every user-facing job is a make target. Variables: CONFIG, DATA, WORKDIR, ED_WORKDIR, OUT.
PY ?= .venv/bin/python
CONFIG ?= cpu
DATA ?=
WORKDIR ?= runs/ed-$(CONFIG)
GAN_WORKDIR ?= runs/gan-$(CONFIG)
ED_WORKDIR ?= runs/ed-$(CONFIG)
DATA_ARG = $(if $(DATA),--data $(DATA),)
# The scoring budget of the committed results/: 8 test shapes per category, exact EMD on
# 1024-point subsets. `make reproduce REPRO_ARGS=` scores every test shape on 2048 points.
REPRO_ARGS ?= --per-category 8 --eval-points 1024
# train-gan's WORKDIR is the GAN run's when given on the command line, else runs/gan-<config>.
GAN_DIR = $(if $(findstring command line,$(origin WORKDIR)),$(WORKDIR),$(GAN_WORKDIR))

.PHONY: setup test test-fast lint bench data data-wide train-ed train-gan sweep demo reproduce train-all plan

setup:
	python3 -m venv .venv
	.venv/bin/pip install -q --upgrade pip
	.venv/bin/pip install -q -e '.[dev,bench]'

# Two workers, one per core; a file's tests stay in one worker so its module fixtures build once.
test:
	$(PY) -m pytest -n 2 --dist loadfile

# For development: the same without the tests marked slow (the longest end-to-end runs).
test-fast:
	$(PY) -m pytest -n 2 --dist loadfile -m "not slow"

lint:
	.venv/bin/ruff check .
	.venv/bin/ruff format --check .
	.venv/bin/lint-imports

bench:
	$(PY) -m benchmarks.bench_losses
	$(PY) -m benchmarks.bench_train
	$(PY) -m benchmarks.bench_vs_commit

data:
	$(PY) -m dpcgjax.data build

data-wide:
	$(PY) -m dpcgjax.data build --variety wide

train-ed:
	$(PY) -m dpcgjax.train.ed --config $(CONFIG) --workdir $(WORKDIR) $(DATA_ARG)

train-gan:
	$(PY) -m dpcgjax.train.gan --config $(CONFIG) --ed-workdir $(ED_WORKDIR) --workdir $(GAN_DIR) $(DATA_ARG)

sweep:
	$(PY) -m experiments.masking_sweep --config $(CONFIG) $(DATA_ARG) $(REPRO_ARGS)

demo:
	$(PY) -m dpcgjax demo

reproduce:
	$(PY) -m experiments.reproduce --config $(CONFIG) $(DATA_ARG) $(if $(OUT),--out $(OUT),) $(REPRO_ARGS)

# Every run a preset's tables read, in order, skipping finished ones; a SIGTERM stops it with
# the checkpoint saved and the same command goes on (docs/experiments.md).
train-all:
	$(PY) -m experiments.train_all --config $(CONFIG) $(DATA_ARG)

# A few steps of each encoder-decoder and of the GAN, timed here, and the preset's estimate.
plan:
	$(PY) -m experiments.plan --config $(CONFIG) $(DATA_ARG) --gan

# One call on a GPU machine (docs/gpu.md): every stage within BUDGET seconds, default 480
# (ARGS=--dry-run: the tiny preset on this CPU). The GPU image has no .venv: python3 runs it.
.PHONY: device-run wheelhouse
DEVICE_PY ?= $(if $(wildcard .venv/bin/python),.venv/bin/python,python3)
device-run:
	$(DEVICE_PY) -m benchmarks.device_run $(if $(BUDGET),--budget $(BUDGET),) $(ARGS)

# The wheels the GPU image lacks, into wheelhouse/ (git ignores it; the call carries it).
wheelhouse:
	$(PY) -m benchmarks.device_run --make-wheelhouse $(if $(WHEELS),--wheels $(WHEELS),)
