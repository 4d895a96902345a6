# The two commands of the README:
#   make demo   - set up, build, run the embedded default pipeline
#   make test   - set up, build once, run the whole test suite
# scripts/setup.sh is idempotent: it installs the Debian/Python packages and the ONNX Runtime
# library (from the pinned PyPI wheel) that the build and the tests need.

CARGO ?= cargo

.PHONY: setup build demo test bench fmt lint models

setup:
	bash scripts/setup.sh

# Everything: the command, the four stages and the bridge (multi-host sets), release.
build: setup
	$(CARGO) build --release --workspace --bins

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
	$(CARGO) build --workspace --bins --tests
	PYTHONPATH=train .x2c/venv/bin/python -m unittest discover -s train/tests
	$(CARGO) test --workspace

bench: build
	./target/release/x2c bench bus
	./target/release/x2c bench overhead --runs 3 --frames 3000 --fps 30

fmt:
	$(CARGO) fmt --all

lint:
	$(CARGO) clippy --workspace --all-targets -- -D warnings

# Regenerates the shipped untrained model and the test fixture models.
models: setup
	.x2c/venv/bin/python scripts/make_models.py --verify
