# make demo: environment + synthetic scenes + the whole pipeline; make test: the test suite.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
DEMO   ?= out/demo
SCENES ?= 4
SEED   ?= 0
# the learned model's weights the demo scores: what `make train-demo` trains (it says whether
# its checkpoint has the committed one's bytes)
DEMO_CHECKPOINT ?= fixtures/learned-train-demo.pt

.PHONY: setup build demo train-demo test test-fast lint docs golden bench clean

PACKETS := instrack/raster/_packets.so

setup: $(VENV)/.installed $(PACKETS)

build: $(PACKETS)

# the embree-packets ray caster: a small C++ kernel over Debian's Embree 3, loaded with ctypes
$(PACKETS): instrack/raster/_packets.cpp scripts/install-system-deps.sh
	bash scripts/install-system-deps.sh
	g++ -O3 -shared -fPIC -o $@ $< -lembree3

$(VENV)/.installed: pyproject.toml scripts/install-system-deps.sh
	bash scripts/install-system-deps.sh
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test,ray,viz,docs]'
	# the sam2 extra: a source distribution built against the torch installed above, without
	# its torchvision (PyPI's is a CUDA build that cannot load beside the CPU torch; the video
	# predictor does not import it)
	SAM2_BUILD_CUDA=0 $(BIN)/pip install -q --no-build-isolation --no-deps 'sam2==1.1.0'
	$(BIN)/pip install -q 'hydra-core==1.3.8' 'iopath==0.1.10'
	touch $@

demo: setup
	$(BIN)/instrack synth $(DEMO)/scannetpp --scenes $(SCENES) --seed $(SEED) --workers 2 \
	    --l3dd fixtures/l3dd_demo.json
	$(BIN)/instrack run --scannetpp $(DEMO)/scannetpp --out $(DEMO)/instrack --seed $(SEED) \
	    --workers 2 --l3dd fixtures/l3dd_demo.json
	$(BIN)/instrack bench run --model copy,flow,lift,learned --checkpoint $(DEMO_CHECKPOINT) \
	    --dataset $(DEMO)/instrack --split val --report $(DEMO)/bench --workers 2
	$(BIN)/instrack show --dataset $(DEMO)/instrack --split val --random 3 --out $(DEMO)/sheets
	$(BIN)/instrack show --dataset $(DEMO)/instrack --stats --out $(DEMO)/instrack/plots
	$(BIN)/instrack browse --dataset $(DEMO)/instrack --split val --out $(DEMO)/site \
	    --predictions $(DEMO)/bench/predictions/copy $(DEMO)/bench/predictions/flow \
	    $(DEMO)/bench/predictions/lift $(DEMO)/bench/predictions/learned --workers 2
	@echo "dataset: $(DEMO)/instrack (card: $(DEMO)/instrack/README.md); benchmark: $(DEMO)/bench;" \
	    "contact sheets: $(DEMO)/sheets; browse the validation split: $(DEMO)/site/index.html"

# the learned reference model: synthetic scenes to train on, training, the benchmark with it
TRAIN_DEMO ?= out/train-demo
train-demo: setup
	$(BIN)/instrack synth $(TRAIN_DEMO)/scannetpp --scenes 8 --seed $(SEED) --workers 2
	$(BIN)/instrack run --scannetpp $(TRAIN_DEMO)/scannetpp --out $(TRAIN_DEMO)/instrack \
	    --seed $(SEED) --workers 2
	$(BIN)/instrack bench train --dataset $(TRAIN_DEMO)/instrack --split train \
	    --out $(TRAIN_DEMO)/learned.pt --seed $(SEED) --workers 2
	@if cmp -s $(TRAIN_DEMO)/learned.pt $(DEMO_CHECKPOINT); then \
	    echo "$(TRAIN_DEMO)/learned.pt has the bytes of $(DEMO_CHECKPOINT) (what make demo scores)"; \
	else echo "$(TRAIN_DEMO)/learned.pt differs from $(DEMO_CHECKPOINT) (float rounding in" \
	    "full-size training, another CPU, torch or seed: docs/learned.md): make demo scores the committed one"; fi
	$(BIN)/python benchmarks/loader.py --dataset $(TRAIN_DEMO)/instrack
	$(BIN)/instrack bench run --model copy,flow,lift,learned --checkpoint $(TRAIN_DEMO)/learned.pt \
	    --dataset $(TRAIN_DEMO)/instrack --split val \
	    --report $(TRAIN_DEMO)/bench --workers 2

test: setup
	$(BIN)/python -m pytest -q

# the edit loop: every test that needs no synthesized scene or pipeline run (under a minute)
test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow"

# the documentation site (docs/, mkdocs.yml) into site/: --strict fails on a broken link or
# anchor and on a page left out of the navigation; CI builds it
docs: setup
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --quiet

# the linter (ruff, configured in pyproject.toml: pycodestyle, pyflakes, bugbear); CI runs it
lint: setup
	$(BIN)/ruff check .

# the golden hashes of tests/test_golden.py, recorded anew: only for a deliberate format change
golden: setup
	$(BIN)/python tests/golden.py --write

bench: setup
	$(BIN)/python benchmarks/raster.py
	$(BIN)/python benchmarks/isa.py
	$(BIN)/python benchmarks/subsample.py
	$(BIN)/python benchmarks/pipeline.py
	$(BIN)/python benchmarks/scale.py
	$(BIN)/python benchmarks/release.py
	$(BIN)/python benchmarks/bench.py

clean:
	rm -rf out .pytest_cache build instrack/raster/_packets*.so
