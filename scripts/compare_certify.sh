#!/usr/bin/env bash
# Time `htsched certify` against the numpy/scipy reference on the two solver workloads:
# dense S=1000, A=4, 11 knots and sparse S=20000 (ring-structured rows), and print the ratios.
# Usage: scripts/compare_certify.sh [WORKDIR]   (needs `pip install -r scripts/requirements.txt`)
#
# OPENBLAS_CORETYPE / OPENBLAS_L2_SIZE are set on the development machine and slow numpy; they
# are unset here, for the reference run only, and the BLAS kernel that runs is recorded
# (threadpoolctl). Nothing else changes them.
set -euo pipefail
cd "$(dirname "$0")/.."
work="${1:-$(mktemp -d)}"
mkdir -p "$work"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target}"
SPARSE_NNZ="${SPARSE_NNZ:-8}"

cargo build --release --quiet --bin htsched --example make_path
bin="$CARGO_TARGET_DIR/release/htsched"
make_path="$CARGO_TARGET_DIR/release/examples/make_path"

"$make_path" dense 1 1000 4 11 > "$work/dense.json"
"$make_path" sparse 1 20000 "$SPARSE_NNZ" 11 > "$work/sparse.json"

now() { python3 -c 'import time; print(time.perf_counter())'; }
elapsed() { python3 -c "print(f'{$2 - $1:.3f}')"; }

for case in dense sparse; do
  t0=$(now)
  "$bin" certify "$work/$case.json" --out "$work/$case.cert.json"
  t1=$(now)
  rust_s=$(elapsed "$t0" "$t1")
  env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE \
    python3 scripts/certify_reference.py "$work/$case.json" --out "$work/$case.ref.json"
  read -r ref_load ref_compute blas < <(python3 - "$work/$case.ref.json" <<'PY'
import json, sys
d = json.load(open(sys.argv[1]))
b = d["blas"]
kern = ",".join(f"{x.get('internal_api')}:{x.get('architecture')}x{x.get('num_threads')}" for x in b) if isinstance(b, list) else b
print(f"{d['load_seconds']:.3f} {d['compute_seconds']:.3f} {kern}")
PY
)
  ratio=$(python3 -c "print(f'{($ref_load + $ref_compute) / $rust_s:.2f}')")
  ratio_c=$(python3 -c "print(f'{$ref_compute / $rust_s:.2f}')")
  echo "$case: htsched certify ${rust_s}s (whole certificate, incl. parsing) | reference load ${ref_load}s + per-point solves ${ref_compute}s [BLAS $blas] | ratio reference/htsched: ${ratio} total, ${ratio_c} compute-only"
done
echo "files in $work"
