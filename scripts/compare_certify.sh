#!/usr/bin/env bash
# Time `htsched certify` against the numpy/scipy reference, side by side in one invocation, on
# the solver workloads of issue 2 and print the ratios:
#   dense    S=1000, A=4, 11 knots, default refine (16), and the same path at refine 1 (the
#            81 grid points the reference solves, plus the interior knots' one-sided twins);
#   sparse   S=20,000, 10 non-zeros per row (ring-structured), 5 knots;
#   kinky    S=20,000, 8 non-zeros per row, 11 knots: 30 kinks, so ~3,600 solves (bisection and
#            Φ windows) where the reference does 81.
#   dense-bin, sparse-bin: the dense and sparse paths again as binary paths (.htspath: a JSON
#            header and raw float64 arrays, docs/certificates.md), for htsched and the reference.
# Usage: scripts/compare_certify.sh [WORKDIR]   (needs `pip install -r scripts/requirements.txt`)
#
# For each path: htsched's wall time end to end (reading and parsing the input included), the
# time the CLI reports for reading, parsing and validating it, and the engine's own meta.wall_ms;
# the reference's load and its per-point compute. Three ratios:
# reference total / htsched total, reference compute / engine, and the most conservative,
# reference compute / htsched total.
#
# OPENBLAS_CORETYPE / OPENBLAS_L2_SIZE are set on the development machine and slow numpy; they
# are unset here, for the reference run only, and the BLAS kernel that runs is recorded
# (threadpoolctl). Nothing else changes them.
set -euo pipefail
cd "$(dirname "$0")/.."
work="${1:-$(mktemp -d)}"
mkdir -p "$work"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target}"

cargo build --release --quiet --bin htsched --example make_path
bin="$CARGO_TARGET_DIR/release/htsched"
make_path="$CARGO_TARGET_DIR/release/examples/make_path"

"$make_path" dense 1 1000 4 11 > "$work/dense.json"
"$make_path" dense 1 1000 4 11 1 > "$work/dense-r1.json"
"$make_path" sparse 1 20000 10 5 > "$work/sparse.json"
"$make_path" sparse 1 20000 8 11 > "$work/kinky.json"
"$make_path" dense 1 1000 4 11 --binary > "$work/dense-bin.htspath"
"$make_path" sparse 1 20000 10 5 --binary > "$work/sparse-bin.htspath"
ls -l "$work"/dense.json "$work"/dense-bin.htspath "$work"/sparse.json "$work"/sparse-bin.htspath

now() { python3 -c 'import time; print(time.perf_counter())'; }

input() { # case → its file (.json, or .htspath for the binary cases)
  if [ -e "$work/$1.htspath" ]; then echo "$work/$1.htspath"; else echo "$work/$1.json"; fi
}

reference() {
  env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE \
    python3 scripts/certify_reference.py "$(input "$1")" --out "$work/$1.ref.json"
}

compare() { # case, reference case
  local t0 t1
  t0=$(now)
  "$bin" certify "$(input "$1")" --out "$work/$1.cert.json" 2> "$work/$1.stderr"
  t1=$(now)
  read_line=$(grep -m1 'read, parsed and validated' "$work/$1.stderr" || true)
  python3 - "$1" "$work/$1.cert.json" "$work/$2.ref.json" "$t0" "$t1" "$read_line" <<'PY'
import json, sys
case, cert, ref, t0, t1 = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4]), float(sys.argv[5])
print(f"{case}: {sys.argv[6]}")
c, r = json.load(open(cert)), json.load(open(ref))
total, engine = t1 - t0, c["meta"]["wall_ms"] / 1e3
load, compute = r["load_seconds"], r["compute_seconds"]
b = r["blas"]
blas = ",".join(f"{x.get('internal_api')}:{x.get('architecture')}x{x.get('num_threads')}" for x in b) if isinstance(b, list) else b
print(f"{case}: htsched {total:.2f} s end to end, engine {engine:.2f} s "
      f"({c['meta']['solver']['solves']} solves, refine {c['meta']['refine']}, {c['summary']['n_kinks']} kinks) | "
      f"reference {load:.2f} s load + {compute:.2f} s for {len(r['points'])} points [BLAS {blas}] | "
      f"ratios: total {(load + compute) / total:.2f}, compute/engine {compute / engine:.2f}, "
      f"compute/total {compute / total:.2f}")
PY
}

reference dense
compare dense dense
compare dense-r1 dense
reference sparse
compare sparse sparse
reference kinky
compare kinky kinky
reference dense-bin
compare dense-bin dense-bin
reference sparse-bin
compare sparse-bin sparse-bin
# the binary and JSON inputs must give the same certificate (timings aside)
python3 - "$work" <<'PY'
import json, sys
w = sys.argv[1]
def untimed(name):
    c = json.load(open(f"{w}/{name}.cert.json"))
    for k in ("wall_ms", "phases_ms"):
        c["meta"].pop(k, None)
    return c
for a, b in (("dense", "dense-bin"), ("sparse", "sparse-bin")):
    print(f"{a} vs {b}: certificates {'identical' if untimed(a) == untimed(b) else 'DIFFER'}")
PY
echo "files in $work"
