# WorldDiT: one target per stage; every variable can be overridden (make cache SUITE=libero_10 RAW=...).
PYTHON   ?= python
WORLDDIT ?= worlddit
SUITE    ?= libero_90
RAW      ?= data/libero/$(SUITE)
CACHE    ?= cache/$(SUITE)
RUN      ?= runs/$(SUITE)
CKPT     ?= $(RUN)/checkpoints/last
EVAL_OUT ?= $(RUN)/eval
PRETRAIN_CKPT ?= runs/libero_90/checkpoints/last
export MUJOCO_GL ?= egl

.PHONY: install test cache inspect train pretrain finetune eval params demo demo-ci bench

# robosuite and LIBERO pull in opencv-python beside opencv-python-headless; both install into cv2/, so keep
# exactly one (headless) to know which cv2 runs.
install:
	$(PYTHON) -m pip install -e ".[dev]"
	$(PYTHON) -m pip uninstall -y opencv-python opencv-python-headless
	$(PYTHON) -m pip install --no-deps opencv-python-headless

test:
	$(PYTHON) -m pytest -q

cache:
	$(WORLDDIT) cache $(RAW) --suite $(SUITE) --out $(CACHE)

inspect:
	$(WORLDDIT) inspect $(CACHE)

train:
	$(WORLDDIT) train --cache $(CACHE) --out $(RUN) --preset paper

pretrain:
	$(WORLDDIT) train --cache cache/libero_90 --out runs/libero_90 --preset paper

finetune:
	$(WORLDDIT) train --cache $(CACHE) --out runs/$(SUITE)-finetune --preset paper-finetune --init $(PRETRAIN_CKPT)

eval:
	$(WORLDDIT) eval $(CKPT) --suite $(SUITE) --out $(EVAL_OUT)

params:
	$(WORLDDIT) params --preset paper

# ---- the embedded end-to-end demo (CPU, no downloads) -------------------------------------------------------
# (demo targets: see below)

bench:
	$(PYTHON) bench/cache_build.py
	$(PYTHON) bench/sampler.py
	$(PYTHON) bench/train_throughput.py
	$(PYTHON) bench/eval_throughput.py
