# The two commands of the README:
#   make demo   - set up, build, run the embedded default pipeline
#   make test   - set up, build once, run the whole test suite
# scripts/setup.sh is idempotent: it installs the Debian/Python packages and the ONNX Runtime
# library (from the pinned PyPI wheel) that the build and the tests need.

CARGO ?= cargo

.PHONY: setup build demo test bench fmt lint models gpu-pack gpu-rehearsal

setup:
	bash scripts/setup.sh

# Sessions (MCAP: `x2c record --mcap`, `x2c session`) are the x2c command's `session` feature:
# in everything but the demo's build (the writer, zstd and the reader are not the demo's).
FEATURES = --features x2c/session,x2c-actuate/session,x2c-capture/session

# Everything: the command, the four stages and the bridge (multi-host sets), release.
build: setup
	$(CARGO) build --release --workspace --bins $(FEATURES)

# The demo is a one-host set: the command and the four stages, not the bridge (Zenoh, tokio
# and rustls are most of a release build). `x2c up` with [hosts] says how to build the bridge.
DEMO_PACKAGES = -p x2c -p x2c-capture -p x2c-warp -p x2c-regress -p x2c-actuate
demo: setup
	$(CARGO) build --release $(DEMO_PACKAGES) --bins
	./target/release/x2c demo

# The stage binaries must exist before the integration tests start them; `cargo test` alone
# builds only the x2c binary for its integration tests. `--tests` in the same build: the
# binaries are then built with the dev-dependencies' features too (Cargo unifies them per
# build), exactly as `cargo test` wants them, so it rebuilds nothing (a `--bins`-only build
# made it recompile Zenoh and everything above it a second time).
test: setup
	$(CARGO) build --workspace --bins --tests $(FEATURES)
	PYTHONPATH=train .x2c/venv/bin/python -m unittest discover -s train/tests
	$(CARGO) test --workspace $(FEATURES)

bench: build
	./target/release/x2c bench bus
	./target/release/x2c bench overhead --runs 3 --frames 3000 --fps 30

fmt:
	$(CARGO) fmt --all

lint:
	$(CARGO) clippy --workspace --all-targets $(FEATURES) -- -D warnings

# Regenerates the shipped untrained model and the test fixture models.
models: setup
	.x2c/venv/bin/python scripts/make_models.py --verify

# The GPU run (train/gpu_run.sh) prepared: the stripped binary that travels, checked against the
# device tool's 64 MiB.
gpu-pack: setup
	bash train/gpu_pack.sh

# The whole GPU run on this CPU at a tiny budget (a few hundred images, about a minute of
# training, torch without torchvision as the GPU machine may be), then what comes back made a
# model here and evaluated: the rehearsal the GPU run depends on. About 4 minutes after the build.
REHEARSAL = .x2c/gpu-rehearsal
gpu-rehearsal: gpu-pack
	rm -rf $(REHEARSAL)
	OUT=$(REHEARSAL)/out X2C_GPU_DEVICE=cpu X2C_GPU_WORK_S=110 X2C_GPU_RENDER_S=20 \
	  X2C_GPU_MAX_IMAGES=600 X2C_GPU_EXPORT_S=30 X2C_GPU_BATCH=64 \
	  X2C_GPU_SCRATCH=$(REHEARSAL)/scratch X2C_GPU_PYTHON=.x2c/venv/bin/python \
	  X2C_TRAIN_NO_TORCHVISION=1 bash train/gpu_run.sh
	X2C_GPU_TEST_FRAMES=500 bash train/gpu_import.sh $(REHEARSAL)/out $(REHEARSAL)/test \
	  $(REHEARSAL)/scratch/train
