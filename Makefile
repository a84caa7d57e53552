# The two commands a newcomer runs: `make test` and (once it works) `make demo`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: test test-slow test-all lint venv clean demo demo-quick bench netns

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip

# The native HPIPM (BLASFEO built for AVX2; dfav_fc/hpipm_native.py): the MPC's QP in
# under half the time. Optional: without it (no network, another CPU) the MPC runs
# CasADi's HPIPM.
$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/python -m pip install -q -e '.[dev]'
	$(BIN)/dfav-fc hpipm install --optional
	touch $(STAMP)

venv: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .

# CI's suite (under 15 minutes on 2 cores); the long end-to-end tests (marked slow: Ray
# cluster, fleet, the identification and learning studies, long fault runs) are
# `make test-slow`, `make test-all` runs both. Two pytest workers, a test file per worker
# at a time (its module fixtures stay in one process): most tests wait on subprocesses
# and sockets, so one worker leaves a core idle (13:34 serial, 9:09 in two, this machine).
TEST_WORKERS ?= 2
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -m "not slow" -n $(TEST_WORKERS) --dist loadfile

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

test-all: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

# The whole system on loopback: virtual vehicle (Case 3, wing fault), daemon + learner,
# Rerun viewer (window with a display, results/demo/demo.rrd without); flies the helix.
demo: $(STAMP)
	$(BIN)/dfav-gcs demo

demo-quick: $(STAMP)
	$(BIN)/dfav-gcs demo --quick

# The four benches in one run: every figure into docs/results/bench.json, and the README's
# figures table regenerated from it (ground_tools/bench_results.py).
bench: $(STAMP)
	$(BIN)/python -m ground_tools.bench_results

clean:
	rm -rf $(VENV) build *.egg-info

# Long runs, not in CI (docs/reliability.md): every decoder fuzzed for FUZZ_MINUTES, and the
# real-time Case 3 stack soaked for SOAK_SECONDS.
FUZZ_MINUTES ?= 10
SOAK_SECONDS ?= 600

.PHONY: fuzz soak fence-idle relay

fuzz: $(STAMP)
	$(BIN)/python -m ground_tools.fuzz --minutes $(FUZZ_MINUTES)

soak: $(STAMP)
	$(BIN)/python -m ground_tools.soak --duration $(SOAK_SECONDS)

# MAVProxy against a realtime stack for 60 s of wall time on the ground: no fence message
# (CI runs the same check in lockstep, 60 s of vehicle time).
fence-idle: $(STAMP)
	DFAV_FENCE_IDLE_REALTIME=1 $(BIN)/python -m pytest -q tests/test_mavproxy_fence.py -k idle

# Links that lie (docs/reliability.md): the realtime hold over a vehicle link with 2 % loss
# (RELAY_HOLD_SECONDS of hold), plus the short relay cases of the CI suite.
RELAY_HOLD_SECONDS ?= 60

relay: $(STAMP)
	DFAV_LONG_RELAY=1 DFAV_RELAY_HOLD_S=$(RELAY_HOLD_SECONDS) $(BIN)/python -m pytest -q -s tests/test_link_faults.py

# The compose topology from Linux network namespaces (needs root; also part of make test).
netns: $(STAMP)
	$(BIN)/python -m pytest -q tests/test_netns_topology.py
