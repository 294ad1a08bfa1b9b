# Commands a new user needs: `make demo`, `make notebooks` and `make test`. Each installs into .venv first
# if needed (JupyterLab included, for the notebooks).
PY ?= python3
VENV := .venv
VPY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install demo notebooks test bench-speed bench-accuracy bench-train bench-recovery clean

$(STAMP): pyproject.toml
	test -x $(VPY) || $(PY) -m venv $(VENV)
	$(VPY) -m pip install -q --upgrade pip
	# torch first and pinned: the CPU wheel is on disk; an unpinned torch pulls a multi-GB CUDA build.
	$(VPY) -m pip install -q torch==2.13.0
	$(VPY) -m pip install -q -e '.[test,notebook]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	OMP_NUM_THREADS=1 $(VPY) -m inference.svi --budget demo

# JupyterLab on notebooks/, pointed (BNSP_RUN) at the newest run under runs/ that holds a posterior.nc
# (an explicit BNSP_RUN=<run dir> wins). Stop it with Ctrl-C. As root (a container) it needs --allow-root.
notebooks: $(STAMP)
	@run="$${BNSP_RUN:-}"; \
	if [ -z "$$run" ]; then \
	  nc=$$(ls -t runs/*/posterior.nc 2>/dev/null | head -n 1); \
	  newest=$$(ls -td runs/*/ 2>/dev/null | head -n 1); \
	  if [ -n "$$nc" ]; then run=$$(dirname "$$nc"); \
	  elif [ -n "$$newest" ]; then \
	    echo "error: no run under runs/ holds a posterior.nc: run '$(VPY) -m inference.predict --run $${newest%/}' first" >&2; exit 1; \
	  else echo "error: no run under runs/: run 'make demo' first" >&2; exit 1; fi; \
	fi; \
	echo "notebooks on the run $$run (BNSP_RUN)"; \
	root=; [ "$$(id -u)" = 0 ] && root=--allow-root; \
	BNSP_RUN="$$run" exec $(VENV)/bin/jupyter lab $$root notebooks/

# -n auto: one pytest worker per core (each test runs one torch thread); --dist loadfile keeps a file's
# tests, and so its module fixtures (small trained runs), on one worker.
test: $(STAMP)
	$(VPY) -m pytest -q -n auto --dist loadfile tests

bench-train: $(STAMP)
	$(VPY) -m benchmarks.train_throughput

bench-recovery: $(STAMP)
	$(VPY) -m benchmarks.recovery

bench-speed: $(STAMP)
	$(VPY) -m benchmarks.speed

bench-accuracy: $(STAMP)
	$(VPY) -m benchmarks.accuracy

clean:
	rm -rf $(VENV) runs .pytest_cache

# The paper's experiments (benchmarks/experiments/); BUDGET=smoke|quick|default (default quick).
BUDGET ?= quick
.PHONY: exp-cross-scene exp-simulation exp-data-efficiency exp-ablations

exp-cross-scene: $(STAMP)
	OMP_NUM_THREADS=1 $(VPY) -m benchmarks.experiments.cross_scene --budget $(BUDGET)

exp-simulation: $(STAMP)
	OMP_NUM_THREADS=1 $(VPY) -m benchmarks.experiments.simulation --budget $(BUDGET)

exp-data-efficiency: $(STAMP)
	OMP_NUM_THREADS=1 $(VPY) -m benchmarks.experiments.data_efficiency --budget $(BUDGET)

exp-ablations: $(STAMP)
	OMP_NUM_THREADS=1 $(VPY) -m benchmarks.experiments.ablations --budget $(BUDGET)
