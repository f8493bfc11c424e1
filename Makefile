# csr_ros: one-command setup and test. `make test` sets up whatever is missing, then runs the tests.
# Setup is idempotent: each step leaves a stamp in .venv/ and reruns only when its inputs change.

PYTHON ?= python3.11
VENV := $(CURDIR)/.venv
BIN := $(VENV)/bin
MSG_BUILD := $(CURDIR)/build/csr_msgs
CMAKE_GENERATOR := $(if $(shell command -v ninja 2>/dev/null),Ninja,Unix Makefiles)

MSG_SOURCES := msg_defs/CMakeLists.txt msg_defs/package.xml $(wildcard msg_defs/msg/*.msg msg_defs/srv/*.srv)
PKG_SOURCES := setup.py setup.cfg package.xml resource/csr_ros $(wildcard launch/*.py) $(shell find config -name '*.yaml') $(wildcard bags/room*/*/*) \
	$(shell find csr_ros -name '*.py' 2>/dev/null) $(wildcard csr_ros/model/weights/*)

.PHONY: setup test demo eval eval-full weights weights-per-pair lint bench bench-sim bench-pipeline bags clean help
# The suite runs on every core (pytest-xdist), a test file per worker so that a file's module fixtures run once,
# the longest files first (test/conftest.py); at most 4 workers, since the end-to-end tests start whole node
# graphs. TEST_WORKERS=0 runs it in one process.
TEST_WORKERS ?= auto
BAG_SEED := 200000
BAG_EPISODES := 2
.DEFAULT_GOAL := help

help:
	@echo "make setup   create .venv, install pinned requirements, build csr_msgs, install csr_ros"
	@echo "make test    setup (if needed), then run the test suite (on every core, at most 4; TEST_WORKERS=0: one process)"
	@echo "make demo    setup (if needed), then replay the shipped episode through the node graph (runs/demo/)"
	@echo "make eval    setup (if needed), then the evaluation suite at its reduced size (results/; 6 val + 12 test episodes)"
	@echo "make eval-full  the evaluation suite at full size (100 val + 100 test episodes; hours)"
	@echo "make weights regenerate the shipped checkpoints from seeds (data/, runs/shared/; about 2.3 h on 2 CPU cores)"
	@echo "make weights-per-pair  the per-pair encoders shipped before, the baseline rows (runs/scene/, runs/object/; about 7.5 h)"
	@echo "make lint    ruff check"
	@echo "make bench   graph-update benchmark (time and memory as the CSR grows)"
	@echo "make bench-sim  simulator benchmark (render frames/s, episode time, memory)"
	@echo "make bench-pipeline  the node graph through ROS against the same work in-process"
	@echo "make bags    regenerate the sample episodes in bags/ (seed $(BAG_SEED), $(BAG_EPISODES) episodes)"
	@echo "make clean   remove .venv and build/"

setup: $(VENV)/.stamp-csr_ros

$(VENV)/.stamp-prereqs:
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "ERROR: $(PYTHON) not found. csr_ros needs Python 3.11 (the ROS 2 Jazzy wheels are cp311); install it or pass PYTHON=/path/to/python3.11." >&2; exit 1; }
	@test "$$($(PYTHON) -c 'import sys; print("%d.%d" % sys.version_info[:2])' 2>/dev/null)" = 3.11 || { echo "ERROR: $(PYTHON) is not Python 3.11 ($$($(PYTHON) --version 2>&1 | head -1)); pass PYTHON=/path/to/python3.11." >&2; exit 1; }
	@test "$$($(PYTHON) -c 'import venv, ensurepip; print(1)' 2>/dev/null)" = 1 || { echo "ERROR: $(PYTHON) lacks the venv/ensurepip modules (Debian: apt-get install python3.11-venv)." >&2; exit 1; }
	@command -v cmake >/dev/null 2>&1 || { echo "ERROR: cmake not found; it builds the csr_msgs interfaces (Debian: apt-get install cmake)." >&2; exit 1; }
	@command -v cc >/dev/null 2>&1 && command -v c++ >/dev/null 2>&1 || { echo "ERROR: a C and C++ compiler (cc, c++) are needed to build csr_msgs (Debian: apt-get install build-essential)." >&2; exit 1; }
	@test -f $(CURDIR)/requirements.txt || { echo "ERROR: requirements.txt missing; run make from the repository root." >&2; exit 1; }
	@echo "[setup] prerequisites ok: $$($(PYTHON) --version), $$(cmake --version | head -1), generator $(CMAKE_GENERATOR)"
	@$(PYTHON) -m venv $(VENV) && test -x $(BIN)/python || { echo "ERROR: could not create a venv in $(VENV)." >&2; exit 1; }
	@touch $@

$(VENV)/.stamp-requirements: requirements.txt $(VENV)/.stamp-prereqs
	@echo "[setup] installing pinned requirements into .venv (first time: about 2 minutes)"
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -r requirements.txt
	@touch $@

$(VENV)/.stamp-csr_msgs: $(MSG_SOURCES) $(VENV)/.stamp-requirements
	@echo "[setup] building csr_msgs into .venv"
	PATH="$(BIN):$$PATH" AMENT_PREFIX_PATH="$(VENV)" CMAKE_PREFIX_PATH="$(VENV)" \
		cmake -S msg_defs -B $(MSG_BUILD) -G "$(CMAKE_GENERATOR)" -DCMAKE_INSTALL_PREFIX="$(VENV)" \
		-DPython3_EXECUTABLE="$(BIN)/python" -DBUILD_TESTING=OFF -DCMAKE_BUILD_TYPE=Release --log-level=WARNING
	PATH="$(BIN):$$PATH" cmake --build $(MSG_BUILD) --parallel
	cmake --install $(MSG_BUILD) > $(MSG_BUILD)/install.log
	@env -i HOME="$$HOME" PATH=/usr/bin:/bin $(BIN)/python -c 'import csr_msgs.msg, csr_msgs.srv' \
		|| { echo "ERROR: csr_msgs was built but does not import from .venv" >&2; exit 1; }
	@touch $@

$(VENV)/.stamp-csr_ros: $(PKG_SOURCES) $(VENV)/.stamp-csr_msgs
	@echo "[setup] installing csr_ros into .venv"
	$(BIN)/python -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation .
	@rm -rf build/lib build/bdist.* csr_ros.egg-info
	@touch $@
	@echo "[setup] done: executables are in .venv/bin (on a native ROS install: ros2 run csr_ros <exe>)"

test: setup
	$(BIN)/python -m pytest test -n $(TEST_WORKERS) --maxprocesses 4 --dist loadfile --no-loadscope-reorder

demo: setup
	ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST OPENBLAS_NUM_THREADS=1 $(BIN)/csr_demo --episode bags/room200000 --out runs/demo

# The evaluation suite (docs/results.md): every table, results/report.md, results/report.json.
eval: setup
	ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST OPENBLAS_NUM_THREADS=1 $(BIN)/csr_eval --out results

eval-full: setup
	ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST OPENBLAS_NUM_THREADS=1 $(BIN)/csr_eval --out results-full --full

# The shipped checkpoints, from seeds (csr_ros/model/weights/MODEL_CARD.md): the training sets, the three
# stages of the shared-trunk scene encoder (shared32c, one thread each, each from the one before), the object
# encoder from its last stage, the detector; the float16 exports are the shipped files. About 2.9 h here.
WEIGHTS := csr_ros/model/weights
SHARED := config/training/shared
weights: setup
	$(BIN)/build_dataset --rooms 120 --out data/train.npz --min-box-fraction 0.004
	$(BIN)/build_dataset --rooms 40 --out data/train_small.npz --min-box-fraction 0.004
	$(BIN)/build_dataset --rooms 80 --out data/train_80.npz --min-box-fraction 0.004
	$(BIN)/build_retrieval_set --split train --rooms 60 --per-room 40 --seed 1 --out data/train_triplets_60.npz
	OPENBLAS_NUM_THREADS=1 $(BIN)/train_encoder --config $(SHARED)/scene_colour_rooms4.yaml \
		--data data/train_small.npz --out runs/shared/scene_colour_rooms4 --threads 1
	OPENBLAS_NUM_THREADS=1 $(BIN)/train_encoder --config $(SHARED)/scene_colour_rooms4_long.yaml \
		--data data/train_small.npz --out runs/shared/scene_colour_rooms4_long --threads 1
	OPENBLAS_NUM_THREADS=1 $(BIN)/train_encoder --config $(SHARED)/scene_colour_rooms4_03_80rooms.yaml \
		--data data/train_80.npz --out runs/shared/scene_colour_rooms4_03_80rooms --threads 1
	OPENBLAS_NUM_THREADS=1 $(BIN)/train_encoder --config $(SHARED)/object_colour.yaml \
		--data data/train_80.npz --out runs/shared/object_colour --threads 1
	$(BIN)/train_detector --data data/train.npz --out runs/detector --steps 15000 --batch-size 16 --seed 0
	$(BIN)/export_encoder runs/shared/scene_colour_rooms4_03_80rooms/encoder.pt --out $(WEIGHTS)/scene.pt --half
	$(BIN)/export_encoder runs/shared/object_colour/encoder.pt --out $(WEIGHTS)/object.pt --half
	cp runs/detector/detector.pt $(WEIGHTS)/detector.pt

# The per-pair encoders shipped until stop 31 (fast192 scene, fast object; the baseline rows of
# docs/encoders.md), from seeds: the training set and triplets, the eight scene stages in the order of their
# names (config/training/scene/NN_*.yaml; each names in init_from the stage it starts from), each with its
# float16 export, then the object encoder (from the fifth stage). About 7.5 h here; they stay in runs/.
SCENE_STAGES := $(sort $(wildcard config/training/scene/*.yaml))
weights-per-pair: setup
	$(BIN)/build_dataset --rooms 120 --out data/train.npz --min-box-fraction 0.004
	$(BIN)/build_retrieval_set --split train --rooms 120 --per-room 40 --seed 1 --out data/train_triplets.npz
	$(BIN)/build_retrieval_set --split train --rooms 360 --per-room 40 --seed 1 --out data/train_triplets_360.npz
	$(BIN)/build_retrieval_set --split train --rooms 360 --first-seed 360 --per-room 40 --seed 5 \
		--out data/train_triplets_360_719.npz
	$(BIN)/build_retrieval_set --split train --rooms 360 --first-seed 720 --per-room 40 --seed 6 \
		--out data/train_triplets_720_1079.npz
	$(BIN)/build_retrieval_set --split train --rooms 180 --first-seed 1300 --per-room 40 --seed 8 --moved-query \
		--out data/train_triplets_1300_1479_mq.npz
	$(BIN)/build_retrieval_set --split train --rooms 180 --first-seed 1480 --per-room 40 --seed 9 --poses 60 \
		--out data/train_triplets_1480_1659_p60.npz
	@set -e; for config in $(SCENE_STAGES); do stage=runs/scene/$$(basename $$config .yaml); \
		echo "[weights] scene stage $$config -> $$stage"; \
		$(BIN)/train_encoder --config $$config --data data/train.npz --out $$stage; \
		$(BIN)/export_encoder $$stage/encoder.pt --out $$stage/encoder_half.pt --half; \
	done
	$(BIN)/train_encoder --config config/training/object.yaml --data data/train.npz --out runs/object
	$(BIN)/export_encoder runs/object/encoder.pt --out runs/object/encoder_half.pt --half

lint: setup
	$(BIN)/ruff check .

bench: setup
	$(BIN)/bench_graph_update

bench-sim: setup
	$(BIN)/bench_sim

bench-pipeline: setup
	ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST OPENBLAS_NUM_THREADS=1 $(BIN)/bench_pipeline --pace 2

bags: setup
	$(BIN)/record --seed $(BAG_SEED) --episodes $(BAG_EPISODES) --out bags --overwrite
	for d in bags/room*/; do $(BIN)/draw_episode $$d --out $$d/topdown.png; done

clean:
	rm -rf $(VENV) build
