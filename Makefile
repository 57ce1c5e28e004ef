# Front door. Everything installs into .venv/ at the repo root; `.venv/bin/kbr` is the CLI.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
JOBS   ?= 2
ROOT   ?= data
CURATE ?=

.PHONY: setup demo test test-learning dataset cribstv import train eval bench lint clean-demo

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade --quiet pip
	$(BIN)/pip install --quiet -c constraints.txt -e ".[all,dev]"
	$(BIN)/pip install --quiet --no-deps -c constraints.txt "scenedetect>=0.7,<0.8"
	$(BIN)/python -c "import av, cv2, scenedetect, yt_dlp, pyarrow, pycolmap, torch, torchvision, timm, kornia, scipy, h5py, ray, tensorboard; \
		print('kbr: environment ok, OpenCV', cv2.__version__, 'PySceneDetect', scenedetect.__version__)"
	touch $@

# The bundled demo (no network needed): renders three clips and a tour and curates them, scores a table on
# rendered frames with exact depth, then renders a corridor with depth, curates it, trains `tiny` on it and scores
# the trained model on its held-out frames beside a constant depth and a row prior (red, exit 1, if it learned nothing).
demo: setup
	$(BIN)/python -m kbr.eval.synth clips demo/videos
	$(BIN)/kbr curate all demo/videos/demo.csv --root demo/data --jobs $(JOBS) --split-gap 10
	$(BIN)/kbr curate all demo/videos/cribstv_demo.csv --root demo/data --jobs $(JOBS)
	$(BIN)/python -m kbr.eval.demo demo/eval --index demo/data/demo/index/frames.parquet
	$(BIN)/python -m kbr.eval.synth corridor demo/videos/corridor
	$(BIN)/kbr curate all demo/videos/corridor/corridor.csv --root demo/data --trim-s 0 --keep 50 --every 50 \
		--split-gap 5
	$(BIN)/kbr train fit --config tiny --data demo/data/corridor --out demo/runs/tiny --max-steps 300
	$(BIN)/python -m kbr.eval.demo_trained demo/eval_trained --data demo/data/corridor --run demo/runs/tiny

# The everyday tier: ruff, the docs check and every test but the learning checks, on $(JOBS) pytest workers
# (pytest-xdist; about 10 minutes on 2 cores).
test: setup
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -m "not learning" -n $(JOBS)

# The learning checks: tiny trained on rendered scenes with exact depth, held to bounds on held-out AbsRel.
test-learning: setup
	$(BIN)/python -m pytest -q -m learning

# The real SlowTV: 40 YouTube videos (~1.7M frames at 1280x720, about 200 GB of JPEGs).
dataset: setup
	$(BIN)/kbr curate all manifests/slowtv.csv --root $(ROOT) --jobs $(JOBS) $(CURATE)

# KBR's mixture (cfg/kbr/default.yaml): SlowTV + KITTI raw + the Mannequin Challenge, + CribsTV when curated.
train: setup
	$(BIN)/kbr train fit --config kbr --data $(ROOT)/slowtv --data $(ROOT)/kitti --data $(ROOT)/mannequin \
		$(if $(wildcard $(ROOT)/cribstv/index/frames.parquet),--data $(ROOT)/cribstv) --out runs/kbr

# KITTI raw (sync) and the Mannequin Challenge indexed in place, with the authors' split files.
KITTI_RAW ?= /data/kitti_raw_sync
KITTI_SPLITS ?= $(KITTI_RAW)/splits/eigen_benchmark
MC ?= /data/MannequinChallenge
MC_SPLITS ?= $(MC)/splits
import: setup
	$(BIN)/kbr curate import kitti $(KITTI_RAW) --splits $(KITTI_SPLITS) --root $(ROOT) --jobs $(JOBS)
	$(BIN)/kbr curate import mannequin $(MC) --splits $(MC_SPLITS) --root $(ROOT) --jobs $(JOBS)

# CribsTV from your own tour list (manifests/cribstv.csv ships the schema only, see README).
cribstv: setup
	$(BIN)/kbr curate all manifests/cribstv.csv --root $(ROOT) --jobs $(JOBS) $(CURATE)

# Zero-shot suite: every targets NPZ converted into $(EVAL)/targets -> predict -> score -> table over all models.
# PROTOCOL=kbr (the published pipeline) or corrected: convert the targets with the same --protocol. FORCE=1: replace
# the results of another checkpoint in results/$(MODEL) (refused otherwise: one folder is one model's column).
MODEL ?= kbr
CKPT  ?= runs/$(MODEL)/best.pt
EVAL  ?= $(ROOT)/eval
REF   ?= $(MODEL)
PROTOCOL ?= kbr
eval: setup
	$(BIN)/kbr eval suite $(CKPT) $(EVAL)/targets --out $(EVAL)/results/$(MODEL) --protocol $(PROTOCOL) \
		$(if $(filter 1,$(FORCE)),--force)
	$(BIN)/kbr eval table $(EVAL)/results/* --ref $(REF) --out $(EVAL)/tables --protocol $(PROTOCOL)

bench: setup
	$(BIN)/python bench/extract.py
	$(BIN)/python bench/scenes.py
	$(BIN)/python bench/eval_score.py
	$(BIN)/python bench/colmap.py
	$(BIN)/python bench/train_step.py --config tiny
	$(BIN)/python bench/executor.py

lint: setup
	$(BIN)/ruff check .

clean-demo:
	rm -rf demo
