# Single entry point. `make demo` = the main job, `make test` = the test suite.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup demo test bench clean

$(STAMP): pyproject.toml client/pyproject.toml
	@ldconfig -p | grep -q libusb-1.0 || (apt-get install -y libusb-1.0-0 >/dev/null 2>&1 || \
		(apt-get update >/dev/null && apt-get install -y libusb-1.0-0 >/dev/null)) || \
		echo "warning: could not install libusb-1.0-0 (open3d's .ply/.pcd reading needs it)"
	$(PYTHON) -m venv $(VENV)
	@# -qq: errors only (this keeps ~100 lines of per-package notes out of the log; failures still print and stop make)
	$(PY) -m pip install -qq --upgrade pip
	$(PY) -m pip install -qq torch==2.13.0
	$(PY) -m pip install -qq -e ./client -e '.[service,sim,pointcloud,recordings,test]'
	@# the compiled CPU kernels (lgbnd/model/fused.py): built once here (about a minute), not in a first step
	$(PY) -c "from lgbnd.model.fused import cpu_kernels; print('compiled CPU kernels:', 'built' if cpu_kernels() else 'off, the eager GNN runs')"
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/lgbnd demo

test: $(STAMP)
	$(PY) -m pytest

bench: $(STAMP)
	$(PY) bench/bench_step.py --threads 1

clean:
	rm -rf $(VENV) demo_plan.png sessions
