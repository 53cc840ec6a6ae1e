# `make run`: set up .venv from the project's own files and run a short benchmark
# that ends in a leaderboard. `make test`: set up .venv and run the default tests.
PYTHON ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
DB ?= results/suite.db
OUT ?= results/leaderboard
STAMP := $(VENV)/.installed

.PHONY: setup run test test-all test-other-kernels bench boards clean

setup: $(STAMP)

# Everything, the optional engines included: PyBullet, and Safety-Gymnasium in its
# two-step recipe (its own stale pins skipped with --no-deps; requirements-safety-gym.txt).
$(STAMP): pyproject.toml constraints.txt requirements-safety-gym.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet -c constraints.txt -e '.[dev,bullet,ray,render]'
	$(BIN)/pip install --quiet -c constraints.txt -r requirements-safety-gym.txt
	$(BIN)/pip install --quiet --no-deps gymnasium-robotics==1.2.2 safety-gymnasium==1.0.0
	touch $(STAMP)

# A short benchmark: SAC and DS-AHP-SAC on nav2d, 2 seeds, 100 episodes (a few minutes
# on 2 cores; the full study budget is 500 episodes, 5 seeds: drop --episodes and --seeds).
run: $(STAMP)
	$(BIN)/suite run --task nav2d --algo sac,ds-ahp-sac --seeds 0-1 --episodes 100 --db $(DB)
	$(BIN)/suite leaderboard --db $(DB) --out $(OUT)

# The tests run on every core (pytest-xdist; TEST_WORKERS=0 runs them in this process):
# on 2 cores the default suite took 8 minutes here, where one at a time it is 14 of CPU time.
TEST_WORKERS ?= auto
PYTEST := $(BIN)/python -m pytest -q -n $(TEST_WORKERS)

test: $(STAMP)
	$(PYTEST)

test-all: $(STAMP)
	$(PYTEST) -m ''

# The tests that compare two float paths, on the kernels of another CPU (ATen's default
# ones, the pins of suite/numerics.py off): a tolerance that holds on one CPU only fails
# here. The golden runs skip themselves (they hold for the pinned kernels).
FLOAT_PATH_TESTS := tests/algos tests/envs/test_nav2d.py tests/envs/test_geometry.py \
	tests/suite/test_batched_training.py tests/golden
test-other-kernels: $(STAMP)
	SUITE_NUMERICS=native ATEN_CPU_CAPABILITY=default $(PYTEST) $(FLOAT_PATH_TESTS)

# Env, update and training throughput in one run, as ratios to a baseline measured in it
# (a few minutes); writes leaderboard/bench/bench.csv and bench.md. The code is suite/bench/,
# with the one-question scripts (python -m suite.bench.NAME): docs/benchmarks.md.
bench: $(STAMP)
	$(BIN)/suite bench

# Every committed board from scratch: every protocol's grid as one (each job once) into
# $(BOARDS_DB), then every board into leaderboard/results/ (the protocols' boards, the
# all-runs board, the cross-engine view). Resumable: run it again after an interrupt, and
# finished runs are kept, interrupted ones resume from their checkpoints. The progress
# line gives the whole grid's ETA. Many hours on 2 cores (the closing notes of issues 14
# and 15 give the measured wall times).
BOARDS_DB ?= results/boards.db
boards: $(STAMP)
	$(BIN)/suite run --protocol all --db $(BOARDS_DB)
	$(BIN)/suite leaderboard --protocol all --db $(BOARDS_DB) --out leaderboard/results

clean:
	rm -rf $(VENV) results
