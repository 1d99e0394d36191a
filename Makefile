# WorldDiT: one target per stage; every variable can be overridden (make cache SUITE=libero_10 RAW=...).
PYTHON   ?= python
WORLDDIT ?= worlddit
# $(comma): a comma inside a function call, where a bare one separates the arguments.
comma    := ,
SUITE    ?= libero_90
RAW      ?= data/libero/$(SUITE)
CACHE    ?= cache/$(SUITE)
RUN      ?= runs/$(SUITE)
CKPT     ?= $(RUN)/checkpoints/last
EVAL_OUT ?= $(RUN)/eval
PRETRAIN_CKPT ?= runs/libero_90/checkpoints/last
export MUJOCO_GL ?= egl

.PHONY: install test lint cache inspect train pretrain finetune eval params demo demo-data demo-robustness demo-ablation \
        demo-lerobot demo-language demo-language-probe demo-language-ablation bench gpu-check

# robosuite and LIBERO pull in opencv-python beside opencv-python-headless; both install into cv2/, so keep
# exactly one (headless) to know which cv2 runs.
install:
	$(PYTHON) -m pip install -e ".[dev]"
	$(PYTHON) -m pip uninstall -y opencv-python opencv-python-headless
	$(PYTHON) -m pip install --no-deps opencv-python-headless

test:
	$(PYTHON) -m pytest -q

lint:
	$(PYTHON) -m ruff check .

cache:
	$(WORLDDIT) cache $(RAW) --suite $(SUITE) --out $(CACHE)

inspect:
	$(WORLDDIT) inspect $(CACHE)

train:
	$(WORLDDIT) train --cache $(CACHE) --out $(RUN) --preset paper --resume

pretrain:
	$(WORLDDIT) train --cache cache/libero_90 --out runs/libero_90 --preset paper --resume

finetune:
	$(WORLDDIT) train --cache $(CACHE) --out runs/$(SUITE)-finetune --preset paper-finetune --init $(PRETRAIN_CKPT) --resume

# Evaluates $(RUN) (`make train`); after `make finetune`: CKPT=runs/$(SUITE)-finetune/checkpoints/last.
eval:
	$(WORLDDIT) eval $(CKPT) --suite $(SUITE) --out $(EVAL_OUT)

params:
	$(WORLDDIT) params --preset paper

# Several GPUs: torchrun --nproc-per-node 8 -m cli train ... (the presets' global batch stays the paper's).

# ---- the embedded end-to-end demo (CPU, no downloads) -------------------------------------------------------
# Scripted demonstrations of one libero_spatial task recorded in the simulator (init states 0 .. N-1), once clean
# and once with noise injection (noisy actions executed, clean expert labels), a small image encoder pretrained
# as an MAE on the clean frames, stage one, stage two and stage three on init states never demonstrated.
# DEMO_CLEAN=0: no clean recording; the MAE learns from frames of the clean expert rendered every
# DEMO_FRAME_STRIDE-th state (`worlddit demo-frames`, much faster than a clean recording); docs/DEMO_RESULTS.md.
# Real runs use the pretrained MAE ViT-B/16 and CLIP encoders instead of these tiny ones.
DEMO            ?= demo_out
DEMO_SUITE      ?= libero_spatial
DEMO_TASK       ?= 0
DEMO_EPISODES   ?= 40
DEMO_CLEAN      ?= 1
DEMO_NOISE      ?= 0.2
DEMO_NOISE_SEEDS ?= 0
# Tasks (comma-separated) recorded once more, with noise seed DEMO_EXTRA_SEED, into $(DEMO)/raw_extra and trained on
# with the rest: their demonstrations doubled. Empty: none.
DEMO_EXTRA_TASKS ?=
DEMO_EXTRA_SEED ?= 1
DEMO_FRAME_STRIDE ?= 4
DEMO_MAE_STEPS  ?= 1200
DEMO_MAE_SEED   ?= 0
ifeq ($(DEMO_CLEAN),1)
DEMO_SETS       = clean $(foreach s,$(DEMO_NOISE_SEEDS),noise$(s)) $(if $(DEMO_EXTRA_TASKS),extra)
DEMO_MAE_FRAMES = $(DEMO)/raw_clean
else
DEMO_SETS       = $(foreach s,$(DEMO_NOISE_SEEDS),noise$(s)) $(if $(DEMO_EXTRA_TASKS),extra)
DEMO_MAE_FRAMES = $(DEMO)/frames
endif
# Training length and batch: empty keeps the `demo` training preset's (training/config.py), the one place they are set.
DEMO_STEPS      ?=
DEMO_BATCH      ?=
DEMO_SEED       ?= 0
# Further options of stage one and stage two, e.g. DEMO_CACHE_FLAGS="--token-dtype int8" or
# DEMO_TRAIN_FLAGS="--loss-reduction sum" (the runs of docs/DEMO_RESULTS.md's ablation tables).
DEMO_CACHE_FLAGS ?=
DEMO_TRAIN_FLAGS ?=
# DEMO_OBJECTIVE=action-only: the world objective's ablation (the RGB loss weighted 0; `worlddit train --objective`),
# in its own DEMO folder, e.g. `make demo DEMO=demo_action_only DEMO_OBJECTIVE=action-only DEMO_SEED=1`.
DEMO_OBJECTIVE  ?=
# Recording workers and evaluation environments: one per core of this machine (training uses the GPU if any);
# GNU nproc would count OMP_NUM_THREADS instead, which users set to 1 for other reasons.
DEMO_CORES      := $(shell env -u OMP_NUM_THREADS -u OMP_THREAD_LIMIT nproc 2>/dev/null || echo 2)
DEMO_WORKERS    ?= $(DEMO_CORES)
DEMO_EVAL_ENVS  ?= $(DEMO_CORES)
DEMO_SEEN       ?= 5
DEMO_HELDOUT    ?= 10
# 0: no time estimate at the start (a chain that calls `make demo` prints its own).
DEMO_PLAN       ?= 1
# For the estimates: 1 where torch sees a GPU (training runs there), else 0; a shell expression.
DEMO_GPU        = $$($(PYTHON) -c "import torch; print(int(torch.cuda.is_available()))" 2>/dev/null || echo 0)
# Held-out evaluation: the last DEMO_HELDOUT of a task's 50 init states, none of them demonstrated.
DEMO_HELDOUT_FIRST := $(shell echo $$((50 - $(DEMO_HELDOUT))))
DEMO_ENC        = --image-encoder vit_micro_patch16_224 --image-weights $(DEMO)/encoders/mae.safetensors \
                  --text-encoder $(DEMO)/encoders/text
# Stage two on the demo's caches (a run's --out and --seed follow), and stage three of a run folder ($(1)) on the
# held-out or the demonstrated init states (its --out follows): `demo` and `demo-ablation` share them.
DEMO_TRAIN      = $(WORLDDIT) train $(foreach s,$(DEMO_SETS),--cache $(DEMO)/cache_$(s)) --preset demo \
                  $(if $(DEMO_STEPS),--max-steps $(DEMO_STEPS)) $(if $(DEMO_BATCH),--batch-size $(DEMO_BATCH)) \
                  $(DEMO_TRAIN_FLAGS) --resume
demo_eval       = $(WORLDDIT) eval $(1)/checkpoints/last --suite $(DEMO_SUITE) --tasks $(DEMO_TASK) \
                  --num-envs $(DEMO_EVAL_ENVS) --video --resume
DEMO_HELDOUT_INITS = --first-init $(DEMO_HELDOUT_FIRST) --episodes-per-task $(DEMO_HELDOUT)
DEMO_SEEN_INITS    = --first-init 0 --episodes-per-task $(DEMO_SEEN)

# Steps 1-3 of `make demo` alone: the recordings, the encoders and the caches that `demo` and `demo-ablation`
# train on.
demo-data:
	@test $(DEMO_EPISODES) -le $(DEMO_HELDOUT_FIRST) || \
	    { echo "DEMO_EPISODES + DEMO_HELDOUT must be <= 50 (init states per task)"; exit 2; }
	$(if $(and $(DEMO_EXTRA_TASKS),$(filter $(DEMO_EXTRA_SEED),$(DEMO_NOISE_SEEDS))),@echo "DEMO_EXTRA_SEED \
	    $(DEMO_EXTRA_SEED) is one of DEMO_NOISE_SEEDS: it would record the same demonstrations again"; exit 2)
	@echo "== 1/6 record $(DEMO_EPISODES) scripted demonstrations: $(DEMO_SETS) (noise $(DEMO_NOISE); init states 0..$$(($(DEMO_EPISODES)-1)))"
	$(if $(filter 1,$(DEMO_CLEAN)),$(WORLDDIT) demo-data --suite $(DEMO_SUITE) --tasks $(DEMO_TASK) \
	    --episodes $(DEMO_EPISODES) --workers $(DEMO_WORKERS) --out $(DEMO)/raw_clean)
	for seed in $(DEMO_NOISE_SEEDS); do $(WORLDDIT) demo-data --suite $(DEMO_SUITE) --tasks $(DEMO_TASK) \
	    --episodes $(DEMO_EPISODES) --workers $(DEMO_WORKERS) --noise $(DEMO_NOISE) --seed $$seed --out $(DEMO)/raw_noise$$seed \
	    || exit 1; done
	$(if $(DEMO_EXTRA_TASKS),$(WORLDDIT) demo-data --suite $(DEMO_SUITE) --tasks $(DEMO_EXTRA_TASKS) \
	    --episodes $(DEMO_EPISODES) --workers $(DEMO_WORKERS) --noise $(DEMO_NOISE) --seed $(DEMO_EXTRA_SEED) \
	    --out $(DEMO)/raw_extra)
	$(if $(filter 1,$(DEMO_CLEAN)),,$(WORLDDIT) demo-frames --suite $(DEMO_SUITE) --tasks $(DEMO_TASK) \
	    --episodes $(DEMO_EPISODES) --workers $(DEMO_WORKERS) --stride $(DEMO_FRAME_STRIDE) --out $(DEMO)/frames)
	@echo "== 2/6 TINY encoders (not the paper's): a 64-wide ViT pretrained as an MAE on clean frames, a random CLIP text tower"
	$(WORLDDIT) tiny-encoders $(DEMO)/encoders
	$(WORLDDIT) pretrain-encoder $(DEMO_MAE_FRAMES) --out $(DEMO)/encoders/mae.safetensors --steps $(DEMO_MAE_STEPS) \
	    --seed $(DEMO_MAE_SEED)
	@echo "== 3/6 stage one: cache"
	for set in $(DEMO_SETS); do $(WORLDDIT) cache $(DEMO)/raw_$$set --suite $(DEMO_SUITE) \
	    --out $(DEMO)/cache_$$set $(DEMO_ENC) --val-fraction 0.05 --overwrite $(DEMO_CACHE_FLAGS) || exit 1; done

demo:
	@test "$(DEMO_PLAN)" = 0 || { \
	 gpu=$(DEMO_GPU); \
	 echo "== make demo: $(DEMO_WORKERS) recording workers, $(DEMO_EVAL_ENVS) evaluation environments, training" \
	      "on $$([ $$gpu = 1 ] && echo the GPU || echo the CPU); roughly" \
	      "$$(( 60 / $(DEMO_CORES) + ($$gpu ? 10 : 50) + 20 / $(DEMO_CORES) )) minutes" \
	      "(about 90 on 2 CPU cores: rendering scales with the cores, training with the GPU)"; }
	$(MAKE) --no-print-directory demo-data
	@echo "== 4/6 stage two: train"
	$(DEMO_TRAIN) --out $(DEMO)/run --seed $(DEMO_SEED) $(if $(DEMO_OBJECTIVE),--objective $(DEMO_OBJECTIVE))
	@echo "== 5/6 stage three: held-out init states $(DEMO_HELDOUT_FIRST)..49"
	$(call demo_eval,$(DEMO)/run) $(DEMO_HELDOUT_INITS) --out $(DEMO)/eval_heldout
	@echo "== 6/6 stage three: demonstrated init states 0..$$(($(DEMO_SEEN)-1))"
	$(call demo_eval,$(DEMO)/run) $(DEMO_SEEN_INITS) --out $(DEMO)/eval_seen
	@echo "videos: $(DEMO)/eval_heldout/videos/"

# After `make demo`: its policy on the LIBERO-PRO perturbations of its own task (changed words, swapped positions,
# another bowl, a distractor on the table), the same held-out init states of each, one folder per perturbation.
DEMO_PERTURBATIONS ?= lan swap object with_mug with_yellow_book
demo-robustness:
	for p in $(DEMO_PERTURBATIONS); do $(WORLDDIT) eval $(DEMO)/run/checkpoints/last --suite $(DEMO_SUITE)_$$p \
	    --tasks $(DEMO_TASK) --num-envs $(DEMO_EVAL_ENVS) --first-init $(DEMO_HELDOUT_FIRST) \
	    --episodes-per-task $(DEMO_HELDOUT) --resume --out $(DEMO)/robust_$$p || exit 1; done

# After `make demo-data` (or `make demo`): the world objective's ablation on the demo's caches. For every seed of
# ABLATION_SEEDS, both objectives (the default, and action-only: the RGB loss weighted 0, its tokens and head built
# but not trained) trained and evaluated like the demo's run, in $(DEMO)/ablation/OBJECTIVE-seedS/, so that an
# interrupted ablation leaves matched pairs; then `worlddit compare-seeds` on the held-out and the demonstrated init
# states (docs/DEMO_RESULTS.md), over all the tasks and, where DEMO_TASK has several, on each. Without a GPU a
# seed's two trainings run side by side at one torch thread each, which on 2 cores gives 1.4x the throughput of one
# at a time (the action-only one's progress goes to its log).
# Six trainings: about 4 hours on 2 CPU cores, about 1.5 on a GPU node. Every run resumes.
ABLATION_SEEDS  ?= 0 1 2
ABLATION        = $(DEMO)/ablation
# DEMO_TASK's tasks as words where it lists several (each gets its own comparison), else nothing.
ablation_tasks  = $(if $(findstring $(comma),$(DEMO_TASK)),$(subst $(comma), ,$(DEMO_TASK)))
# One training of the ablation ($(1): its objective, or a shell expression for it) for the shell's $$seed.
ablation_train  = $(DEMO_TRAIN) --out $(ABLATION)/$(1)-seed$$seed --seed $$seed --objective $(1)
demo-ablation:
	gpu=$(DEMO_GPU); for seed in $(ABLATION_SEEDS); do \
	    if [ $$gpu = 0 ]; then side=$(ABLATION)/action-only-seed$$seed; mkdir -p $$side; \
	        echo "== seed $$seed: world and action-only trained side by side (action-only: $$side/train.log)"; \
	        OMP_NUM_THREADS=1 $(call ablation_train,action-only) > $$side/train.log 2>&1 & pid=$$!; \
	        OMP_NUM_THREADS=1 $(call ablation_train,world) || { kill $$pid; exit 1; }; \
	        wait $$pid || { echo "action-only seed $$seed failed: see $$side/train.log"; exit 1; }; fi; \
	    for objective in world action-only; do run=$(ABLATION)/$$objective-seed$$seed; \
	    { [ $$gpu = 0 ] || $(call ablation_train,$$objective); } && \
	    $(call demo_eval,$$run) $(DEMO_HELDOUT_INITS) --out $$run/eval_heldout && \
	    $(call demo_eval,$$run) $(DEMO_SEEN_INITS) --out $$run/eval_seen || exit 1; done; done
	for inits in heldout seen; do for task in "" $(ablation_tasks); do \
	    $(WORLDDIT) compare-seeds "$(ABLATION)/world-seed*/eval_$$inits" "$(ABLATION)/action-only-seed*/eval_$$inits" \
	        $${task:+--task $$task} || exit 1; done; done

# After `make demo`: its policy judged by a second evaluator, LeRobot's `lerobot-eval` through the plugin
# (docs/LEROBOT.md; LEROBOT_VENV from integrations/lerobot/install.sh), on the same init states 0..N-1 with the
# matched protocol and the same seed as `worlddit eval`, then the two compared episode by episode.
LEROBOT_VENV       ?= $(HOME)/lerobot-venv
DEMO_CROSS_EPISODES ?= 10
demo-lerobot:
	$(WORLDDIT) eval $(DEMO)/run/checkpoints/last --suite $(DEMO_SUITE) --tasks $(DEMO_TASK) --seed 0 \
	    --num-envs $(DEMO_EVAL_ENVS) --first-init 0 --episodes-per-task $(DEMO_CROSS_EPISODES) --resume \
	    --out $(DEMO)/cross_worlddit
	test -d $(DEMO)/exported || $(WORLDDIT) export-lerobot $(DEMO)/run --out $(DEMO)/exported
	test -d $(DEMO)/libero_config || $(WORLDDIT) lerobot-libero-config $(DEMO)/libero_config --suites $(DEMO_SUITE)
	test -f $(DEMO)/cross_lerobot/eval_info.json || LIBERO_CONFIG_PATH=$(DEMO)/libero_config \
	    $(LEROBOT_VENV)/bin/lerobot-eval --policy.path=$(DEMO)/exported --policy.suite=$(DEMO_SUITE) --policy.seed=0 \
	    --env.type=libero --env.task=$(DEMO_SUITE) '--env.task_ids=[$(DEMO_TASK)]' \
	    $$($(PYTHON) -c "from simulator.protocol import CAMERA_SIZE as c; from simulator.tasks import suite_info; \
	    print(f'--env.observation_height={c} --env.observation_width={c} \
	    --env.episode_length={suite_info(\"$(DEMO_SUITE)\").max_steps}')") \
	    --eval.n_episodes=$(DEMO_CROSS_EPISODES) --eval.batch_size=1 --seed=0 --output_dir=$(DEMO)/cross_lerobot
	$(WORLDDIT) compare $(DEMO)/cross_worlddit $(DEMO)/cross_lerobot

# ---- the language demo: one policy, three goals in one scene, chosen by the words alone ------------------------
# libero_goal's ten tasks share one scene; tasks 1, 4 and 8 move the same bowl to the stove, the cabinet top and the
# plate. `make demo` with other defaults: the three tasks recorded, cached and trained together into one policy,
# each evaluated on its held-out init states (eval_heldout/summary.json, per task). `make demo-language-probe` then
# measures on that policy what the instruction does (docs/DEMO_RESULTS.md): every task's held-out init states with
# each other task's instruction, with the text tokens zeroed, with an unrelated instruction and with LIBERO-PRO's
# paraphrases (libero_goal_lan), each episode scored by all three tasks' goals (language_summary.json in each probe
# folder); and libero_goal_lan's own init states with the training words, which tell what the paraphrases cost
# from what that suite's other layouts do. Every step resumes.
# LANGUAGE_CLEAN=0 (`make demo DEMO_CLEAN=0`): the noise-injected recording only, the MAE on clean expert frames;
# it halves the recording, the chain's longest part (the single-task demo's two variants score alike:
# docs/DEMO_RESULTS.md); LANGUAGE_CLEAN=1 records the clean set too.
LANGUAGE_DEMO      ?= demo_language_out
LANGUAGE_TASKS     ?= 1,4,8
LANGUAGE_CLEAN     ?= 0
# The plate's demonstrations doubled (`make demo DEMO_EXTRA_TASKS`): with 40 the policy let go of the bowl about 3 cm
# past the plate, whose goal allows 3 (docs/DEMO_RESULTS.md, "Where the plate's failures leave the bowl").
LANGUAGE_EXTRA_TASKS ?= 8
LANGUAGE_UNRELATED ?= pick up the alphabet soup and place it in the basket
LANGUAGE_ABLATION_SEEDS ?= 0 1
# `make demo`'s variables that make it the language demo, and the number of its tasks recorded twice.
language_extra     = $(words $(subst $(comma), ,$(LANGUAGE_EXTRA_TASKS)))
language_demo_vars = DEMO=$(LANGUAGE_DEMO) DEMO_SUITE=libero_goal DEMO_TASK=$(LANGUAGE_TASKS) DEMO_CLEAN=$(LANGUAGE_CLEAN)
# The policy's held-out init states in a suite ($(1)); the encoders named from $(LANGUAGE_DEMO) so that a policy
# copied elsewhere with them (its checkpoint and encoders/) runs the probe (their checksums are checked).
language_eval      = $(WORLDDIT) eval $(LANGUAGE_DEMO)/run/checkpoints/last --suite $(1) \
                     --image-weights $(LANGUAGE_DEMO)/encoders/mae.safetensors --text-encoder $(LANGUAGE_DEMO)/encoders/text \
                     --num-envs $(DEMO_EVAL_ENVS) --first-init $(DEMO_HELDOUT_FIRST) --episodes-per-task $(DEMO_HELDOUT) \
                     --score-tasks $(LANGUAGE_TASKS) --resume

demo-language:
	@gpu=$(DEMO_GPU); \
	 echo "== make demo-language: libero_goal tasks $(LANGUAGE_TASKS), one policy, in $(LANGUAGE_DEMO)/; roughly" \
	      "$$(( (($(LANGUAGE_CLEAN) ? 240 : 166) + 25 * $(language_extra)) / $(DEMO_CORES) + ($$gpu ? 12 : 62) \
	            + 60 / $(DEMO_CORES) )) minutes" \
	      "(about $$(( ($(LANGUAGE_CLEAN) ? 210 : 175) + 13 * $(language_extra) )) on 2 CPU cores;" \
	      "demo-language-probe about $$(( 290 / $(DEMO_CORES) )) minutes more)"
	$(MAKE) demo $(language_demo_vars) DEMO_EXTRA_TASKS=$(LANGUAGE_EXTRA_TASKS) DEMO_PLAN=0

demo-language-probe:
	for b in $(subst $(comma), ,$(LANGUAGE_TASKS)); do \
	    others=$$(echo $(LANGUAGE_TASKS) | tr , '\n' | grep -vx $$b | paste -sd, -); \
	    $(call language_eval,libero_goal) --tasks $$others --instruct-as $$b \
	    --out $(LANGUAGE_DEMO)/probe_instructed_as_$$b || exit 1; done
	$(call language_eval,libero_goal) --tasks $(LANGUAGE_TASKS) --zero-text --out $(LANGUAGE_DEMO)/probe_zero_text
	$(call language_eval,libero_goal) --tasks $(LANGUAGE_TASKS) --instruction "$(LANGUAGE_UNRELATED)" \
	    --out $(LANGUAGE_DEMO)/probe_unrelated
	$(call language_eval,libero_goal_lan) --tasks $(LANGUAGE_TASKS) --out $(LANGUAGE_DEMO)/probe_paraphrased
	$(call language_eval,libero_goal_lan) --tasks $(LANGUAGE_TASKS) --trained-words \
	    --out $(LANGUAGE_DEMO)/probe_lan_trained_words
	@echo "language probe: $(LANGUAGE_DEMO)/probe_*/language_summary.json"

# `make demo-ablation` on the language demo's 40 demonstrations per task (recorded first where `make demo-language`
# has not; without the plate's second recording, so that new runs compare with those in results/): both objectives
# for each of LANGUAGE_ABLATION_SEEDS, every run evaluated per task on the held-out and the demonstrated init
# states, in $(LANGUAGE_DEMO)/ablation/. Four trainings and their 180 episodes: about 3.5 hours on 2 CPU cores, and
# 1.5 more for the data.
demo-language-ablation:
	$(MAKE) demo-data demo-ablation $(language_demo_vars) ABLATION_SEEDS="$(LANGUAGE_ABLATION_SEEDS)"

# BENCH_FRAMES=DIR: rendered LIBERO frames (`worlddit demo-frames`) for the cache format's compression figures.
bench:
	$(PYTHON) bench/cache_build.py
	$(PYTHON) bench/sampler.py
	$(PYTHON) bench/train_throughput.py
	$(PYTHON) bench/eval_throughput.py
	$(PYTHON) bench/decode.py
	$(PYTHON) bench/cache_format.py $(if $(BENCH_FRAMES),--frames $(BENCH_FRAMES))

# Every stage on one GPU against its baselines, under 8 minutes (docs/GPU_RESULTS.md); GPU_CHECK_FLAGS="--cpu" or
# "--parts smoke_compile --out FILE".
gpu-check:
	$(PYTHON) bench/gpu_check.py $(GPU_CHECK_FLAGS)
