# Set-up is part of every target: a .venv in the checkout, installed from pyproject.toml
# with the tested pins in constraints/dev.txt (a local CPU torch, never a CUDA download).
# The stamp file makes a second run skip the install.

PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
EXTRAS := sim,train,server,client,dev
export MUJOCO_GL ?= egl
export PYTHONUNBUFFERED := 1

.PHONY: setup test test-fast lint demo demo-vision bench paper-table mutation clean

$(STAMP): pyproject.toml setup.py constraints/dev.txt protos/csp/v1/policy.proto
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (set PYTHON=...)" >&2; exit 1; }
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints/dev.txt -e ".[$(EXTRAS)]"
	@# openpi-client declares numpy<2 but runs with numpy 2: the openpi WebSocket tests use it as is
	$(PY) -m pip install --quiet --no-deps -c constraints/dev.txt openpi-client
	@# Triton: the gateway's client, and the wheel that ships a real tritonserver for the tests
	@# (it declares numpy<2, which only the Python-backend stub's own environment needs)
	$(PY) -m pip install --quiet --no-deps -c constraints/dev.txt tritonclient python-rapidjson nvidia-pytriton
	@touch $(STAMP)

setup: $(STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: $(STAMP) lint
	$(PY) -m pytest

test-fast: $(STAMP)
	$(PY) -m pytest -m "not slow"

# Mutation testing of the critical modules (slow, not in CI; docs/testing.md): one mutant at a time.
mutation: $(STAMP)
	$(PY) tools/mutation.py

# The main job, from demonstrations to a robot: record noisy expert demos of a precision task,
# pick the frequency split, train a CSP policy (about a minute on 2 CPU cores), export it to
# an ONNX bundle, serve it with csp-server, and drive the sim Panda over gRPC from csp-client.
# Each step is a file target: a second run reuses data, checkpoint and bundle.
DEMO      := demo_out
DEMO_TASK := peg_insert
BIN       := $(VENV)/bin

$(DEMO)/$(DEMO_TASK).hdf5: | $(STAMP)
	@mkdir -p $(DEMO)
	$(BIN)/csp-sim record --task $(DEMO_TASK) --episodes 100 --noise low --seed 0 --out $@ --workers 2
	$(BIN)/csp-sim spectrum --dataset $@ --chunk 16 --plot $(DEMO)/spectrum.png

$(DEMO)/checkpoint/checkpoint.json: $(DEMO)/$(DEMO_TASK).hdf5
	$(BIN)/csp-train --dataset $< --method csp --chunk 16 --split auto --config table_cpu \
		--out $(DEMO)/checkpoint --seed 0 --threads 1

$(DEMO)/bundle/manifest.json: $(DEMO)/checkpoint/checkpoint.json
	$(BIN)/csp-export --checkpoint $(DEMO)/checkpoint --out $(DEMO)/bundle

demo: $(DEMO)/bundle/manifest.json
	$(PY) -m csp_client.demo --bundle $(DEMO)/bundle --task $(DEMO_TASK) --episodes 5 --out $(DEMO)

# The main job from pixels: demos with two 64 px cameras (agentview, wrist), a CSP policy
# trained on cameras + proprioception only (no object pose; table_cpu_vision, ~10-15 min on
# 2 CPU cores), exported with uint8 image inputs, served, and driven over gRPC with JPEG
# frames. Same file targets as demo: a second run reuses data, checkpoint and bundle.
VDEMO := demo_vision_out

$(VDEMO)/$(DEMO_TASK).hdf5: | $(STAMP)
	@mkdir -p $(VDEMO)
	$(BIN)/csp-sim record --task $(DEMO_TASK) --episodes 200 --noise low --seed 0 --out $@ --workers 2 \
		--cameras agentview,eye_in_hand --image-size 64

$(VDEMO)/checkpoint/checkpoint.json: $(VDEMO)/$(DEMO_TASK).hdf5
	$(BIN)/csp-train --dataset $< --method csp --chunk 16 --split auto --config table_cpu_vision --obs vision \
		--out $(VDEMO)/checkpoint --seed 0 --threads 1

$(VDEMO)/bundle/manifest.json: $(VDEMO)/checkpoint/checkpoint.json
	$(BIN)/csp-export --checkpoint $(VDEMO)/checkpoint --out $(VDEMO)/bundle

demo-vision: $(VDEMO)/bundle/manifest.json
	$(PY) -m csp_client.demo --bundle $(VDEMO)/bundle --task $(DEMO_TASK) --episodes 5 --out $(VDEMO)

bench: $(STAMP)
	$(PY) bench/bench_spectral.py
	$(PY) bench/bench_sim.py
	$(PY) bench/bench_server.py
	$(PY) bench/bench_train.py
	$(PY) bench/bench_client.py

# The paper's table in miniature (CPU: ~20 min); PAPER_TABLE_ARGS="--scale paper" on a GPU host.
paper-table: $(STAMP)
	$(PY) -m csp_training.paper_table --out paper_table $(PAPER_TABLE_ARGS)

clean:
	rm -rf $(VENV) demo_out demo_vision_out .pytest_cache .ruff_cache

# Containers (docker/README.md). docker-up: the CPU server + Zenoh router on demo_out/bundle
# (`make demo`; CSP_BUNDLE_DIR=/abs/path for another). docker-down: everything the project
# started, the exited sim client too. docker-test: opt-in, never part of `make test` or CI: it
# installs what is missing (root, Debian), builds the images and runs the stack for real.
.PHONY: docker-up docker-down docker-test
docker-up:
	@test -f "$${CSP_BUNDLE_DIR:-$(DEMO)/bundle}/manifest.json" || { \
		echo "error: no bundle at $${CSP_BUNDLE_DIR:-$(DEMO)/bundle} (no manifest.json): run 'make demo'," \
		     "or csp-export --checkpoint CKPT --out DIR and CSP_BUNDLE_DIR=/abs/DIR" >&2; exit 1; }
	docker compose up -d --wait

docker-down:
	docker compose --profile '*' down

docker-test: | $(STAMP)
	$(PY) tools/docker_test.py $(DOCKER_TEST_ARGS)
