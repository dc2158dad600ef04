# egoavatar — every install and build step lives here.
SHELL := /bin/bash
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
PIP := $(BIN)/pip --disable-pip-version-check -q
SUBJECT ?= s1
SUBJECTS := s1 s2 s3
# OpenMP pools (numba, torch) busy-wait by default, which costs 5-15x on a shared 2-core machine
export OMP_WAIT_POLICY := PASSIVE

# demo first: the README's first command
.PHONY: help demo system setup protos test chaos lint format characters character docs bench clean sample mocap textures datasets ik avatar gp-int8 paper paper-data prior-data motion-prior p2-data p2-generic p2-detector p2-paper

help:
	@echo "make demo         run the whole pipeline on the committed sample clip (installs what is missing)"
	@echo "make setup        create .venv and install egoavatar with pinned dependencies (+studio, dev)"
	@echo "make test         run the test suite (what CI runs)"
	@echo "make chaos        the reliability tests alone (kill -9 of gateways and Redis mid-job, API fuzzing)"
	@echo "make lint         ruff"
	@echo "make characters   rebuild the committed character files of s1, s2, s3 (needs anny)"
	@echo "make docs         regenerate generated docs (docs/SKELETON.md)"

# system packages the tests need: Chromium + ChromeDriver (browser test) and redis-server
system:
	@command -v chromium >/dev/null && command -v chromedriver >/dev/null && command -v redis-server >/dev/null || \
		(apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver redis-server)

$(BIN)/python: | system
	$(PY) -m venv $(VENV)
	$(PIP) install --upgrade pip==26.3

# torch first, from the pinned CPU wheel this machine carries, so nothing pulls a CUDA build.
$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(PIP) install torch==2.13.0
	$(PIP) install -e '.[studio,dev]'
	touch $@

# generated protobuf / gRPC code (egoavatar/v1/*_pb2*.py, git-ignored)
egoavatar/v1/egoavatar_pb2.py: protos/egoavatar/v1/egoavatar.proto protos/generate.py | $(VENV)/.installed
	$(BIN)/python protos/generate.py

protos: egoavatar/v1/egoavatar_pb2.py

DEMO_OUT := out/demo
demo: setup
	$(BIN)/egoavatar run assets/samples/s1_test_hmd/ego.mp4 --head-pose assets/samples/s1_test_hmd/head_pose.csv \
		--avatar s1 --views front,orbit --out $(DEMO_OUT)/s1_demo.mp4 --contact-sheet $(DEMO_OUT)/s1_demo.png
	@echo "demo: $(DEMO_OUT)/s1_demo.mp4 (egocentric input | front | orbit) and $(DEMO_OUT)/s1_demo.png"

# numba kernels compiled once and cached (__pycache__), so the first `make demo` runs at the warm rate
$(VENV)/.kernels: $(VENV)/.installed egoavatar/v1/egoavatar_pb2.py
	$(BIN)/python -m egoavatar.pipeline.warmup
	touch $@

setup: $(VENV)/.installed protos $(VENV)/.kernels
	@$(BIN)/egoavatar --help > /dev/null && echo "egoavatar installed in $(VENV)"

test: setup
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

# issue #26's reliability tests alone (make test runs them too): kill -9 of a gateway, of one of two replicas and of
# stack up's Redis mid-job, and the schemathesis run against /openapi.json
chaos: setup
	$(BIN)/python -m pytest -q tests/test_chaos.py tests/test_fuzz.py

lint: setup
	$(BIN)/ruff check .

format: setup
	$(BIN)/ruff format egoavatar tests

character: setup
	$(BIN)/egoavatar character build --subject $(SUBJECT)

ik: setup
	$(BIN)/egoavatar ik build --subject $(SUBJECT)

characters: setup
	for s in $(SUBJECTS); do $(BIN)/egoavatar character build --subject $$s || exit 1; done

docs: setup
	$(BIN)/egoavatar character dof-table --out docs/SKELETON.md

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache

bench: setup
	$(BIN)/python benchmarks/bench_character.py
	$(BIN)/python benchmarks/bench_studio.py
	$(BIN)/python benchmarks/bench_splatting.py --dense-pixels 0
	$(BIN)/python benchmarks/bench_pose_detector.py
	NUMBA_NUM_THREADS=1 $(BIN)/python benchmarks/bench_ik.py --json runs/bench/ik.json
	$(BIN)/python benchmarks/bench_geometry.py --dataset data/s1_test_hmd
	$(BIN)/python benchmarks/bench_run.py --json runs/bench/run.json
	$(BIN)/python benchmarks/bench_gateway.py
	$(BIN)/python benchmarks/bench_pipeline.py --json runs/bench/pipeline.json

# committed studio assets
sample: setup
	$(BIN)/egoavatar studio sample

mocap: setup
	$(BIN)/egoavatar studio import-mocap ../shared/mocap/cmu_mb ../shared/mocap/cmu_other

textures: setup
	$(BIN)/egoavatar studio textures

# the S1 training / evaluation datasets (generated, git-ignored under data/)
datasets: setup
	$(BIN)/egoavatar studio capture --subject $(SUBJECT) --sequence train_nohmd --views 8 --size 128 --stride 2 --out data/$(SUBJECT)_train_nohmd_geo --force
	$(BIN)/egoavatar studio capture --subject $(SUBJECT) --sequence test_hmd --views holdout --size 256 --out data/$(SUBJECT)_test_hmd --force
	$(BIN)/egoavatar studio capture --subject $(SUBJECT) --sequence train_hmd --views 0 --out data/$(SUBJECT)_train_hmd --force
	$(BIN)/egoavatar studio capture --subject $(SUBJECT) --sequence train_nohmd --views train --size 256 --stride 4 --out data/$(SUBJECT)_train_nohmd_256 --force
	$(BIN)/egoavatar studio capture --subject $(SUBJECT) --sequence train_hmd --views train --size 256 --stride 8 --out data/$(SUBJECT)_train_hmd_256 --force

# A whole avatar bundle for one subject (assets/avatars/$(SUBJECT)), every component registered in its
# manifest: `make avatar SUBJECT=s2`. CPU time on 2 cores: roughly 4-5 h (captures ~1 h, detector
# personalisation 20 min, MotionDeformer 55 min, GaussianPredictor 55 min on the 32 dome views at 256² of
# train_nohmd + 12 min body fine-tuning on train_hmd (the paper's scheme), texture baseline 10 min);
# the generic detector (assets/models) is shared by every subject: `make pose-detector`.
AVATAR_DATA := data/$(SUBJECT)
avatar: setup data/generic_pv/generic.json
	$(BIN)/egoavatar character build --subject $(SUBJECT)
	$(BIN)/egoavatar ik build --subject $(SUBJECT)
	$(BIN)/egoavatar studio capture --subject $(SUBJECT) --sequence train_nohmd --views 8 --size 128 --stride 2 --out $(AVATAR_DATA)_train_nohmd_geo
	$(BIN)/egoavatar studio capture --subject $(SUBJECT) --sequence train_hmd --views 0 --out $(AVATAR_DATA)_train_hmd
	$(BIN)/egoavatar studio capture --subject $(SUBJECT) --sequence test_hmd --views holdout --size 256 --out $(AVATAR_DATA)_test_hmd
	$(BIN)/egoavatar pose personalize --data $(AVATAR_DATA)_train_hmd --subject $(SUBJECT) --run runs/pose/default/$(SUBJECT) \
		--rehearsal data/generic_pv
	$(BIN)/egoavatar geometry train --dataset $(AVATAR_DATA)_train_nohmd_geo --out runs/motion_deformer/$(SUBJECT) --avatar $(SUBJECT) --export
	$(BIN)/egoavatar studio capture --subject $(SUBJECT) --sequence train_nohmd --views train --size 256 --stride 4 --out $(AVATAR_DATA)_train_nohmd_256
	$(BIN)/egoavatar studio capture --subject $(SUBJECT) --sequence train_hmd --views train --size 256 --stride 8 --out $(AVATAR_DATA)_train_hmd_256
	$(BIN)/egoavatar gaussians train --dataset $(AVATAR_DATA)_train_nohmd_256 --out runs/gp_$(SUBJECT) --avatar $(SUBJECT) --minutes 55
	$(BIN)/egoavatar gaussians finetune --init runs/gp_$(SUBJECT)/checkpoint.pt --dataset $(AVATAR_DATA)_train_hmd_256 --out runs/gp_$(SUBJECT)_body --avatar $(SUBJECT) --minutes 12
	$(BIN)/egoavatar gaussians export --checkpoint runs/gp_$(SUBJECT)_body/checkpoint.pt --avatar $(SUBJECT)
	$(MAKE) gp-int8 SUBJECT=$(SUBJECT)
	$(BIN)/egoavatar gaussians train --dataset $(AVATAR_DATA)_train_nohmd_256 --out runs/texture_$(SUBJECT) --avatar $(SUBJECT) --minutes 10 --width 0.125 --texture-only
	$(BIN)/egoavatar gaussians export --checkpoint runs/texture_$(SUBJECT)/checkpoint.pt --avatar $(SUBJECT)
	@du -sh assets/avatars/$(SUBJECT)

# the realtime preset's int8 GaussianPredictor (issue #25): calibrated on train_hmd's ground-truth meshes, kept only
# if its hold-out PSNR on the validation motions (prior_val) is within 0.05 dB of the float model's
gp-int8: setup
	test -f data/$(SUBJECT)_train_hmd_s10/dataset.json || $(BIN)/egoavatar studio capture --subject $(SUBJECT) \
		--sequence train_hmd --views 0 --stride 10 --out data/$(SUBJECT)_train_hmd_s10 --force
	test -f data/$(SUBJECT)_prior_val_hv8/dataset.json || $(BIN)/egoavatar studio capture --subject $(SUBJECT) \
		--sequence prior_val --views holdout --size 256 --stride 8 --out data/$(SUBJECT)_prior_val_hv8 --force
	$(BIN)/egoavatar gaussians quantize --calibration data/$(SUBJECT)_train_hmd_s10 --val data/$(SUBJECT)_prior_val_hv8 \
		--avatar $(SUBJECT)

# the paper's tables on the studio benchmark: `make paper-data` (the test captures, ~25 min) then `make paper`
# (~15 min): Tables 2 (s1, s2, s3), 3 and 1 (s1; s2/s3 once their bundles are trained) and the outdoor variant
paper-data: setup
	test -f data/s1_test_hmd/dataset.json || $(BIN)/egoavatar studio capture --subject s1 --sequence test_hmd --views holdout --size 256 --out data/s1_test_hmd --force
	test -f data/s2_test_hmd/dataset.json || $(BIN)/egoavatar studio capture --subject s2 --sequence test_hmd --views 0 --out data/s2_test_hmd --force
	test -f data/s3_test_hmd/dataset.json || $(BIN)/egoavatar studio capture --subject s3 --sequence test_hmd --views 0 --out data/s3_test_hmd --force
	test -f data/s1_test_hmd_outdoor/dataset.json || $(BIN)/egoavatar studio capture --subject s1 --sequence test_hmd --views holdout --size 256 --outdoor --out data/s1_test_hmd_outdoor --force

paper: setup
	$(BIN)/egoavatar eval paper --all-subjects --outdoor data/s1_test_hmd_outdoor --json runs/paper/paper_all.json \
		--markdown runs/paper/paper_all.md
	@echo "tables: runs/paper/paper_all.md; outdoor contact sheet: runs/paper/robustness_s1.png"

# the EgoPoseDetector: data, generic pretraining (two stages, 65 + 23 = 88 min), personalisation, evaluation.
# Stage 1: 40 random people doing the pool's clips (41 min to capture); stage 2 continues from it on 24
# other people doing new motions built from the clips (--pose-variety; two capture shards side by side, ~50 min).
pose-data: setup
	test -f data/s1_train_hmd/dataset.json || $(BIN)/egoavatar studio capture --subject s1 --sequence train_hmd --views 0 --out data/s1_train_hmd --force
	test -f data/s1_test_hmd_ego/dataset.json || $(BIN)/egoavatar studio capture --subject s1 --sequence test_hmd --views 0 --out data/s1_test_hmd_ego --force
	$(BIN)/egoavatar studio generic --out data/generic --people 40 --frames 240 --seed 0
	$(MAKE) data/generic_pv/generic.json
	$(MAKE) data/generic_mix/generic.json

# the pose-variety generic set (resumable): stage 2 of pretraining and S2/S3's rehearsal frames
GENERIC_PV := --out data/generic_pv --people 24 --frames 240 --seed 1 --pose-variety 0.1 --workers 1
data/generic_pv/generic.json: | $(VENV)/.installed
	$(BIN)/egoavatar studio generic $(GENERIC_PV) --shard 0/2 & pid=$$!; \
	$(BIN)/egoavatar studio generic $(GENERIC_PV) --shard 1/2 && wait $$pid

# the leg-variety set (session 8; resumable, ~21 min): 32 other people whose legs may come from another clip too
# (--leg-swap, feet kept on the floor): the rehearsal frames of S1's personalisation
GENERIC_MIX := --out data/generic_mix --people 32 --frames 150 --seed 2 --pose-variety 0.12 --leg-swap 0.4 --workers 1
data/generic_mix/generic.json: | $(VENV)/.installed
	$(BIN)/egoavatar studio generic $(GENERIC_MIX) --shard 0/2 & pid=$$!; \
	$(BIN)/egoavatar studio generic $(GENERIC_MIX) --shard 1/2 && wait $$pid

pose-detector: pose-data
	$(BIN)/egoavatar pose pretrain --data data/generic --minutes 65 --run runs/pose/generic --out runs/pose/generic/stage1.onnx --fresh
	$(BIN)/egoavatar pose pretrain --data data/generic_pv --init runs/pose/generic/stage1.safetensors --minutes 23 \
		--lr 3e-4 --warmup-steps 50 --run runs/pose/generic_pv
	$(BIN)/egoavatar pose personalize --data data/s1_train_hmd --subject s1 --minutes 20 --rehearsal data/generic_mix
	$(BIN)/egoavatar eval pose --dataset data/s1_test_hmd_ego --avatar s1 --json runs/pose/eval_s1.json

# Protocol 2 (issue #22, docs/STUDIO.md): per subject ~20,000 frames of the whole library but the test and prior
# clips, captured in parts by two shards side by side (resumable: rerun to continue; the first of the four
# interleaved phases of every chunk comes first), the protocol-2 test and the detector's validation motions
# (prior_val, every 3rd frame). Then the subject's detector chain: personalisation from the bundle's committed
# fp16 weights (else the generic), adopted only when its validation MPJPE is lower. P2_MINUTES per run.
P2_CAPTURE := --protocol 2 --subject $(SUBJECT) --views 0 --workers 1 --phases 4
P2_CAPTURE_HV := --protocol 2 --subject $(SUBJECT) --sequence test_hmd --views holdout --size 256 --workers 1 --phases 4
P2_MINUTES ?= 40
p2-data: setup
	$(BIN)/egoavatar studio capture $(P2_CAPTURE) --sequence train_hmd --out data/$(SUBJECT)_p2_train_hmd --shard 0/2 & pid=$$!; \
	$(BIN)/egoavatar studio capture $(P2_CAPTURE) --sequence train_hmd --out data/$(SUBJECT)_p2_train_hmd --shard 1/2 && wait $$pid
	$(BIN)/egoavatar studio capture $(P2_CAPTURE) --sequence test_hmd --out data/$(SUBJECT)_p2_test_hmd --shard 0/2 & pid=$$!; \
	$(BIN)/egoavatar studio capture $(P2_CAPTURE) --sequence test_hmd --out data/$(SUBJECT)_p2_test_hmd --shard 1/2 && wait $$pid
	test -f data/$(SUBJECT)_prior_val_s3/dataset.json || $(BIN)/egoavatar studio capture --subject $(SUBJECT) \
		--sequence prior_val --views 0 --stride 3 --out data/$(SUBJECT)_prior_val_s3 --force

# protocol 2's Tables 2, 3 and 1 (issue #22): its whole test with hold-out views (four phases, two shards), merged
# into one 25 fps dataset (studio merge-parts), then eval paper on it (about an hour of capture, 30 min of evaluation;
# P2SD on every 16th of its 4,588 frames)
p2-paper: setup
	$(BIN)/egoavatar studio capture $(P2_CAPTURE_HV) --out data/$(SUBJECT)_p2_test_hmd_hv --shard 0/2 & pid=$$!; \
	$(BIN)/egoavatar studio capture $(P2_CAPTURE_HV) --out data/$(SUBJECT)_p2_test_hmd_hv --shard 1/2 && wait $$pid
	test -f data/$(SUBJECT)_p2_test_hmd_full/dataset.json || $(BIN)/egoavatar studio merge-parts \
		data/$(SUBJECT)_p2_test_hmd_hv --out data/$(SUBJECT)_p2_test_hmd_full
	$(BIN)/egoavatar eval paper --subject $(SUBJECT) --dataset data/$(SUBJECT)_p2_test_hmd_full --every 16 \
		--json runs/paper/paper_$(SUBJECT)_p2.json --markdown runs/paper/paper_$(SUBJECT)_p2.md

# The generic detector on protocol 2's pool (issue #22): 48 random people doing its 67 training clips (16-s windows,
# pose variety and leg swaps; ~50 min of one core, two shards side by side, resumable), then a run of the generic's
# chain from the committed weights, adopted only when its validation (S1's and S2's prior_val, every 3rd frame) is lower
P2_GENERIC := --protocol 2 --out data/generic_p2 --people 48 --frames 200 --seed 5 --pose-variety 0.1 --leg-swap 0.3 \
	--clip-seconds 16 --workers 1
p2-generic: setup
	test -f data/generic_p2/generic.json || { $(BIN)/egoavatar studio generic $(P2_GENERIC) --shard 0/2 & pid=$$!; \
		$(BIN)/egoavatar studio generic $(P2_GENERIC) --shard 1/2 && wait $$pid; }
	for s in s1 s2; do test -f data/$${s}_prior_val_s3/dataset.json || $(BIN)/egoavatar studio capture --subject $$s \
		--sequence prior_val --views 0 --stride 3 --out data/$${s}_prior_val_s3 --force || exit 1; done
	$(BIN)/egoavatar pose pretrain --data data/generic_p2 --val data/s1_prior_val_s3 --val data/s2_prior_val_s3 \
		--minutes 42 --lr 3e-4 --warmup-steps 50 --run runs/pose/generic_p2

p2-detector: p2-data
	$(BIN)/egoavatar pose personalize --data data/$(SUBJECT)_p2_train_hmd --val data/$(SUBJECT)_prior_val_s3 \
		--subject $(SUBJECT) --minutes $(P2_MINUTES) --run runs/pose/p2_$(SUBJECT)
	$(BIN)/egoavatar eval pose --avatar $(SUBJECT) --dataset data/$(SUBJECT)_p2_test_hmd --json runs/pose/eval_p2_$(SUBJECT).json

# issue #20: the Docker image built offline from a wheelhouse and the compose stack tested for real (render and
# pose scaled to 2, a REST job through a `docker kill`); installs and starts the engine if needed (root; no bridge
# networks: deploy/compose/compose-test.sh). Caches outside the clone: EGOAVATAR_COMPOSE_CACHE.
.PHONY: compose-test compose-images
compose-test: setup
	bash deploy/compose/compose-test.sh

compose-images: setup
	bash deploy/compose/compose-test.sh images

# The MotionPrior (issue #23): the three subjects with the headset doing the prior's own clips (PRIOR_SPLIT: the
# current detectors' real errors; ~6 min a subject to capture) and S1's validation clips, then the causal and the
# windowed prior. A new run directory starts from the committed ONNX prior (its weights, steps, runs, curves) and
# scores it on the run's validation first; export replaces it only when the run's validation is better.
PRIOR_PAIRS := --pairs data/s1_prior_pairs --pairs data/s2_prior_pairs --pairs data/s3_prior_pairs --val data/s1_prior_val
prior-data: setup
	for s in s1 s2 s3; do test -f data/$${s}_prior_pairs/dataset.json || $(BIN)/egoavatar studio capture --subject $$s \
		--sequence prior_pairs --views 0 --out data/$${s}_prior_pairs --force || exit 1; done
	test -f data/s1_prior_val/dataset.json || $(BIN)/egoavatar studio capture --subject s1 --sequence prior_val --views 0 --out data/s1_prior_val --force

PRIOR_MINUTES ?= 20
PRIOR_BLEND_CAUSAL ?= 0.6  # chosen on validation: benchmarks/prior_ablation.py (docs/BENCHMARKS.md, MotionPrior)
PRIOR_BLEND_LEGS_CAUSAL ?= 0.85  # the knees', ankles' and toes' blend, chosen the same way
PRIOR_BLEND_WINDOWED ?= 0.5
PRIOR_BLEND_LEGS_WINDOWED ?= 0.85
PRIOR_SMOOTH_WINDOWED ?= 0.8  # the windowed prior's temporal filter (σ, frames), chosen the same way
PRIOR_SMOOTH_SLOW_WINDOWED ?= 2  # its width where a joint rests (adaptive_smooth), chosen the same way
PRIOR_SMOOTH_SPEED_WINDOWED ?= 1  # the speed (cm/frame) between the two widths
motion-prior: prior-data
	$(BIN)/egoavatar prior train --mode causal --causal-conv --dense 0.5 --minutes $(PRIOR_MINUTES) --run runs/prior/causal_tcn_cc $(PRIOR_PAIRS)
	-$(BIN)/egoavatar prior export --checkpoint runs/prior/causal_tcn_cc/best.pt --blend $(PRIOR_BLEND_CAUSAL) \
		--blend-legs $(PRIOR_BLEND_LEGS_CAUSAL)
	$(BIN)/egoavatar prior train --mode windowed --window 41 --dense 0.5 --minutes $(PRIOR_MINUTES) --run runs/prior/windowed_tcn $(PRIOR_PAIRS)
	-$(BIN)/egoavatar prior export --checkpoint runs/prior/windowed_tcn/best.pt --blend $(PRIOR_BLEND_WINDOWED) \
		--blend-legs $(PRIOR_BLEND_LEGS_WINDOWED) --smooth $(PRIOR_SMOOTH_WINDOWED) \
		--smooth-slow $(PRIOR_SMOOTH_SLOW_WINDOWED) --smooth-speed $(PRIOR_SMOOTH_SPEED_WINDOWED)
	cp runs/prior/causal_tcn_cc/curves.png docs/media/motion_prior_causal_curves.png
	cp runs/prior/windowed_tcn/curves.png docs/media/motion_prior_windowed_curves.png
