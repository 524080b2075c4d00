#!/usr/bin/env bash
# The fleet issue's scale test (issue 31), outside the default test run: a map of N x 600 real
# redkitchen images (examples/scale_map.rs), served beside the 600-image map it came from, one
# at a time on this machine. Per map and residency: load time (start -> grpc health SERVING),
# resident memory after load and after the queries (anonymous and file-backed, from
# /proc/<pid>/smaps_rollup), and Localize latency at concurrency 1 on the test split.
#
#   benches/scale/run.sh <600-image map dir> <work dir> [copies=167] [requests=200]
#
# The binaries come from target/release (cargo build --release --bins --examples first).
# SCALE_RUNS="small:mapped big:mapped ..." picks the servers (and their order); results are
# appended to <work dir>/results.jsonl.
set -euo pipefail
cd "$(dirname "$0")/../.."
small="$1"
work="$2"
copies="${3:-167}"
requests="${4:-200}"
shared="${POSEGNN_SHARED:-../shared}"
weights="$shared/weights/efficientnet_lite0.safetensors,$shared/weights/xfeat.safetensors"
bin=target/release
mkdir -p "$work/small" "$work/big"
[[ -e "$work/small/redkitchen" ]] || cp -r "$small" "$work/small/redkitchen"
if [[ ! -e "$work/big/redkitchen-x$copies/manifest.json" ]]; then
    echo "scale: building the map of $copies copies" >&2
    /usr/bin/time -v "$bin/examples/scale_map" --map "$small" --copies "$copies" \
        --out "$work/big/redkitchen-x$copies" --hnsw >"$work/build.json" 2>"$work/build.time"
    grep -E 'Maximum resident|Elapsed' "$work/build.time" >&2
    cat "$work/build.json" >&2
fi

rss() { # anonymous and file-backed resident KiB of a process
    awk '/^Rss:/{r=$2} /^Anonymous:/{a=$2} END{printf "{\"rss_kib\": %d, \"anonymous_kib\": %d, \"file_kib\": %d}", r, a, r-a}' "/proc/$1/smaps_rollup"
}

port=50071
results="$work/results.jsonl"
touch "$results"
for spec in ${SCALE_RUNS:-small:mapped big:mapped big:memory}; do
    which="${spec%%:*}"
    residency="${spec##*:}"
    port=$((port + 1))
    # Cold: the map's pages come from the disk, as on a fresh node (needs root; skipped else).
    sync
    echo 1 2>/dev/null >/proc/sys/vm/drop_caches || echo "scale: page cache not dropped" >&2
    start=$(date +%s.%N)
    POSEGNN_MAP_RESIDENCY="$residency" POSEGNN_WATCH_INTERVAL_SECONDS=0 \
        "$bin/posegnn-server" --maps "$work/$which" --weights "$weights" \
        --listen "127.0.0.1:$port" --metrics-listen "127.0.0.1:$((port + 1000))" \
        >"$work/server-$which-$residency.log" 2>&1 &
    pid=$!
    until "$bin/posegnn-health" --addr "127.0.0.1:$port" >/dev/null 2>&1; do
        kill -0 "$pid" 2>/dev/null || { echo "scale: the server died" >&2; tail "$work/server-$which-$residency.log" >&2; exit 1; }
        sleep 0.2
    done
    loaded=$(date +%s.%N)
    after_load=$(rss "$pid")
    # First touch: the first queries page in what they read of a mapped map.
    "$bin/posegnn-load" --target "http://127.0.0.1:$port" --images "$shared/data/7scenes/redkitchen" \
        --requests 10 --concurrency 1 --json "$work/first-$which-$residency.json" >/dev/null 2>&1
    "$bin/posegnn-load" --target "http://127.0.0.1:$port" --images "$shared/data/7scenes/redkitchen" \
        --requests "$requests" --concurrency 1 --json "$work/load-$which-$residency.json" >/dev/null 2>&1
    after_queries=$(rss "$pid")
    kill "$pid"
    wait "$pid" || true
    python3 - "$which" "$residency" "$start" "$loaded" "$after_load" "$after_queries" \
        "$work/load-$which-$residency.json" "$work/first-$which-$residency.json" >>"$results" <<'PY'
import json, sys
which, residency, start, loaded, after_load, after_queries, load, first = sys.argv[1:]
report = json.load(open(load))
print(json.dumps({
    "map": which, "residency": residency,
    "load_seconds": round(float(loaded) - float(start), 2),
    "after_load": json.loads(after_load), "after_queries": json.loads(after_queries),
    "first_10": json.load(open(first)),
    "report": report,
}))
PY
    tail -1 "$results" >&2
done
