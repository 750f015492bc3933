# The two set-up commands of the README are `make demo` and `make test`; each sets itself up.
VENV := .venv
PY := $(VENV)/bin/python
SETUP := bash scripts/setup.sh

.PHONY: setup demo test bench bench-accuracy model clean

setup:
	@$(SETUP)

demo: setup
	@$(PY) -m appliance.demo

# Unit tests on every core, then the real-time (hardware-in-the-loop, end-to-end) ones alone.
test: setup
	@bash scripts/test.sh $(PYTEST_ARGS)

bench: setup
	@$(PY) -m bench.run_all

bench-accuracy: setup
	@$(PY) -m bench.accuracy
	@$(PY) -m bench.accuracy_pair
	@$(PY) -m bench.rig_phases

# Training only: torch (CPU) from local disk; not part of make test.
model: setup
	@$(VENV)/bin/pip install -q -c constraints.txt -e '.[train]'
	@mkdir -p build
	@$(PY) -m training.train_detector --out build/ball_detector_stage1.onnx
	@$(PY) -m training.train_detector --init build/ball_detector_stage1.onnx --clips 240 --short-clips 240 \
		--minutes 20 --lr 5e-4 --out appliance/analysis/models/ball_detector.onnx
	@$(PY) -m training.train_centre --cache build/centre_patches.npz --out appliance/analysis/models/ball_centre.onnx

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
