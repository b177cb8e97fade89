#!/usr/bin/env bash
# Runs every fuzz target for a bounded time (not in CI: it needs nightly and minutes).
#   bash scripts/fuzz.sh [SECONDS_PER_TARGET=60] [TARGET ...]
# Installs cargo-fuzz from crates.io when missing. Each target starts from its corpus, seeded
# from fuzz/seeds/<target>/ (valid inputs written by hand); a crash stops the run and its input
# is left in fuzz/artifacts/<target>/: keep it in fuzz/regressions/<target>/ once fixed, where
# `cargo test --test fuzz_regressions` replays every kept input through the same code.
set -euo pipefail
cd "$(dirname "$0")/.."
seconds="${1:-60}"
shift || true
if ! command -v cargo-fuzz >/dev/null; then
    cargo install cargo-fuzz --locked
fi
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
    mapfile -t targets < <(cd fuzz && cargo +nightly fuzz list)
fi
for target in "${targets[@]}"; do
    corpus="fuzz/corpus/$target"
    mkdir -p "$corpus"
    if [ -d "fuzz/seeds/$target" ]; then
        cp -n "fuzz/seeds/$target"/* "$corpus"/ 2>/dev/null || true
    fi
    echo "== fuzz $target for ${seconds}s"
    (cd fuzz && cargo +nightly fuzz run "$target" "corpus/$target" -- \
        -max_total_time="$seconds" -rss_limit_mb=2048 -timeout=10 -max_len=65536)
done
echo "fuzzed ${#targets[@]} target(s) for ${seconds}s each, no crash"
