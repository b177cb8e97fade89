#!/usr/bin/env bash
# Instructions per transition of each stage of the ingest hot path (docs/capacity.md, "Ingest hot
# path (callgrind)"), from two callgrind runs of examples/ingest_profile that differ only in
# `--batches`: the difference of a function's inclusive count between the runs, divided by the
# extra transitions, so start-up, the input's generation and the warm-up cancel.
#
#   scripts/callgrind_stages.sh SHORT.out LONG.out ROWS EXTRA_BATCHES
#
# e.g. `scripts/callgrind_stages.sh pb-20.out pb-40.out 4096 20`.
set -euo pipefail
short=$1 long=$2 rows=$3 extra=$4

# Run from a neutral directory: inside the source tree callgrind_annotate shortens some file
# names and splits a function's inclusive count over two entries.
short=$(realpath "$short") long=$(realpath "$long")
cd /
inclusive() { callgrind_annotate --inclusive=yes --threshold=100 "$1" 2>/dev/null; }
total() { callgrind_annotate "$1" 2>/dev/null | awk '/PROGRAM TOTALS/ {gsub(",", "", $1); print $1; exit}'; }
# The first line naming the function (its own entry, not an inlined-into entry).
count() { { grep -E -m1 "$2 \[" "$1" || true; } | awk '{gsub(",", "", $1); print $1}'; }

a=$(mktemp) b=$(mktemp)
trap 'rm -f "$a" "$b"' EXIT
inclusive "$short" >"$a"
inclusive "$long" >"$b"
per() { awk -v x="$1" -v y="$2" -v n="$((rows * extra))" 'BEGIN { printf "%7.1f", (y - x) / n }'; }

printf '%-44s %s\n' "whole run" "$(per "$(total "$short")" "$(total "$long")")"
for stage in \
    "decode (prost)|prost::message::Message::decode" \
    "decode + conversion (packed fast path)|htsched::wire::decode_packed_batch" \
    "decode (JSON, straight into the domain)|htsched::json::from_slice" \
    "domain ingest (validation + apply)|htsched::online::session::Session::ingest" \
    "  validation|htsched::online::batch::prepare" \
    "  apply|htsched::online::session::Session::apply" \
    "    append to the ring (row by row)|htsched::online::window::Windows::push_tabular" \
    "    append to the ring (runs between ticks)|htsched::online::window::Windows::push_tabular_rows" \
    "    tick work|htsched::online::session::Session::timed_tick" \
    "      windows advance|htsched::online::window::Windows::advance"; do
    name=${stage%%|*} fn=${stage#*|}
    x=$(count "$a" "$fn") y=$(count "$b" "$fn")
    if [[ -n $x && -n $y ]]; then
        printf '%-44s %s\n' "$name" "$(per "$x" "$y")"
    fi
done
