#!/usr/bin/env bash
# train/gpu_pack.sh: make and check what travels to the GPU machine, before it is touched.
#
# The device tool copies the checkout (tracked files and untracked ones git does not ignore)
# plus the ignored paths named in its `carry`, 64 MiB in all. The GPU machine has no Rust
# toolchain, so the render runs on a stripped release `x2c` carried in `.gpu/` (ignored by git).
# This script builds it, lists what the binary needs of that machine (its dynamic libraries:
# only glibc's, and the newest glibc symbol version it uses), sums what travels and refuses (exit 1) above the limit. Its output is the
# packing record: `.gpu/PACKED` keeps it beside the binary.
#
#   bash train/gpu_pack.sh            then: run(carry=[".gpu"], command="OUT=$OUT bash train/gpu_run.sh")
set -euo pipefail
cd "$(dirname "$0")/.."
LIMIT=$(( 64 * 1024 * 1024 ))
CARGO=${CARGO:-cargo}

$CARGO build --release -p x2c --bin x2c
mkdir -p .gpu
strip --strip-all -o .gpu/x2c target/release/x2c
{
    echo "commit: $(git rev-parse HEAD)$(git diff --quiet HEAD -- . ':!.gpu' || echo ' (with uncommitted changes)')"
    echo "binary: .gpu/x2c $(stat -c %s .gpu/x2c) bytes (target/release/x2c $(stat -c %s target/release/x2c) before strip), sha256 $(sha256sum .gpu/x2c | cut -c1-16)"
    echo "needs of the machine: glibc >= $(objdump -T .gpu/x2c | grep -o 'GLIBC_[0-9.]*' | sort -uV | tail -n 1 | cut -d_ -f2) (Debian 12 has 2.36, Ubuntu 22.04 2.35), and (ldd):"
    ldd .gpu/x2c | sed 's/^/    /'
    tree=$(git ls-files -co --exclude-standard -z | xargs -0 stat -c %s | awk '{s += $1} END {print s}')
    files=$(git ls-files -co --exclude-standard | wc -l)
    carried=$(du -sb .gpu | cut -f1)
    total=$(( tree + carried ))
    echo "travels: checkout $tree bytes ($files files) + .gpu $carried bytes = $total bytes ($(( total * 100 / LIMIT )) % of 64 MiB)"
    if (( total > LIMIT )); then
        echo "REFUSED: $total bytes is over the 64 MiB the device tool carries"
        exit 1
    fi
    echo "ok: $(( (LIMIT - total) / 1024 / 1024 )) MiB to spare"
} | tee .gpu/PACKED.tmp
mv .gpu/PACKED.tmp .gpu/PACKED
