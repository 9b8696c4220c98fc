# cpn: `make demo` runs the pipeline on the built-in default, `make test` runs the tests.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
PIP    := $(VENV)/bin/pip
CPN    := $(VENV)/bin/cpn
DEMO   := out/demo
# torch first, from pip's configured index: on Linux x86_64 plain PyPI gives the CUDA build
# (several GB with its nvidia-* wheels); TORCH_INDEX=https://download.pytorch.org/whl/cpu gives the CPU build.
TORCH  := torch==2.13.0
TORCH_INDEX ?=
# CONSTRAINTS=constraints.txt: the exact versions of the README's latest figures (after `make clean`)
CONSTRAINTS ?=
PINS   := $(if $(CONSTRAINTS),-c $(CONSTRAINTS))

.PHONY: install demo test bench clean

install: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	$(PIP) install --quiet $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX)) $(PINS) $(TORCH)
	$(PIP) install --quiet $(PINS) -e '.[test]'
	touch $@

# The whole chain on the built-in primitives, sized for a 2-core CPU (a few minutes):
# label the objects, make a handful of scenes, train briefly, detect grasps on one scene
# (with the shipped assets/cpn.pt; the demo's own two-epoch run is in out/demo/run), then
# two rounds of clutter removal with the Panda arm and the shipped model (redone where an older
# out/demo/eval was made with other settings).
demo: install
	$(CPN) label-meshes --objects primitives --out $(DEMO) --workers 2
	$(CPN) make-scenes --objects primitives --labels $(DEMO)/labels --out $(DEMO) --num-scenes 12 --workers 2
	$(CPN) train --data $(DEMO) --run $(DEMO)/run --epochs 2 --resume
	scene=$$(ls $(DEMO)/scenes/*.h5 | head -n 1) && \
	$(CPN) show-scene $$scene --out $(DEMO)/png && \
	$(CPN) detect $$scene --scorer cpn --out $(DEMO)/grasps.json --png $(DEMO)/grasps.png
	$(CPN) eval-clutter --objects primitives --out $(DEMO)/eval --rounds 2 --workers 2 --overwrite

test: install
	$(PY) -m pytest

bench: install
	@for f in bench/bench_*.py; do echo "== $$f"; $(PY) $$f || exit 1; done

clean:
	rm -rf $(VENV) out *.egg-info
