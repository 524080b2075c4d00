#!/usr/bin/env bash
# End-to-end benchmarks of the service (BENCHMARKS.md), in one sitting on one machine:
#   1. the backbone alone: criterion, EfficientNet-Lite0 batch 1 and 8;
#   2. Localize at concurrency 1 against that forward pass: what the whole RPC adds;
#   3. throughput at concurrency 1, 4, 16, 64, batching on (--max-batch 8) and off (1);
#   4. server memory against map size (the fixture map, synthetic maps of 10^3..2x10^4 images).
# The load generator runs on the same machine as the server. Synthetic maps stop at 2x10^4:
# building one computes every training node's exact kNN (N^2, ~3 min at 2x10^4). Needs the
# shared folder (fixture frames and Lite0 weights). Writes target/e2e/*.json, prints markdown.
#   bash benches/e2e.sh            # everything (~15 min on 2 cores)
#   STEPS="memory" bash benches/e2e.sh
set -euo pipefail
cd "$(dirname "$0")/.."
shared="${POSEGNN_SHARED_DIR:-../shared}"
weights="$shared/weights/efficientnet_lite0.safetensors"
frames="$shared/data/fixtures/redkitchen-40"
steps="${STEPS:-backbone overhead throughput memory}"
seconds="${SECONDS_PER_RUN:-10}"
out=target/e2e
bin=target/release
mkdir -p "$out"
cargo build --release --quiet --bins --examples

fixture="$out/maps-fixture"
if [[ ! -f "$fixture/kitchen/manifest.json" ]]; then
    "$bin/posegnn-train" --dataset "$frames" --weights "$weights" --out "$fixture/kitchen" \
        --k 5 --epochs 150 --ensemble 2 --quiet --cache-dir "$out/cache" >/dev/null
fi

# shellcheck source=benches/server.sh
source benches/server.sh
mib() { awk -v k="$1" '$1 == k":" {printf "%.0f", $2 / 1024}' "/proc/$pid/status"; }
load() { # name, flags...
    "$bin/posegnn-load" --target "http://$addr" --images "$frames" --json "$out/$1.json" \
        "${@:2}" >/dev/null
}
field() { python3 -c "import json,sys; d=json.load(open(sys.argv[1])); print(eval(sys.argv[2], {}, d))" "$@"; }

date -u +"sitting: %Y-%m-%d %H:%M UTC"
grep -m1 "model name" /proc/cpuinfo | sed 's/.*: /cpu: /'

if [[ " $steps " == *" backbone "* ]]; then
    cargo bench --quiet --bench backbone -- 'efficientnet_lite0/' 2>/dev/null |
        grep -E "^efficientnet_lite0|time:" | tee "$out/backbone.txt"
fi

if [[ " $steps " == *" overhead "* ]]; then
    start_server --maps "$fixture" --weights "$weights" --max-batch 1
    load warm --requests 20
    load overhead --concurrency 1 --duration "$((seconds * 2))"
    stop_server
    echo "| Localize at concurrency 1 | p50 $(field "$out/overhead.json" 'latency_ms["p50"]') ms | p90 $(field "$out/overhead.json" 'latency_ms["p90"]') ms | $(field "$out/overhead.json" 'round(throughput_per_s, 1)')/s |"
fi

if [[ " $steps " == *" throughput "* ]]; then
    echo "| concurrency | batching | answers/s | p50 ms | p99 ms | errors |"
    for batch in 8 1; do
        start_server --maps "$fixture" --weights "$weights" --max-batch "$batch" --queue-capacity 128
        load warm --requests 20
        for c in 1 4 16 64; do
            load "c$c-b$batch" --concurrency "$c" --duration "$seconds"
            j="$out/c$c-b$batch.json"
            echo "| $c | $([[ $batch == 8 ]] && echo on || echo off) | $(field "$j" 'round(throughput_per_s, 1)') | $(field "$j" 'latency_ms["p50"]') | $(field "$j" 'latency_ms["p99"]') | $(field "$j" 'sum(errors.values())') |"
        done
        stop_server
    done
fi

if [[ " $steps " == *" memory "* ]]; then
    echo "| map images | features MiB | map files MiB | RSS serving MiB | peak RSS after load MiB |"
    for n in fixture 1000 10000 20000; do
        if [[ "$n" == fixture ]]; then
            maps="$fixture"
            images=30
        else
            maps="$out/maps-$n"
            images=$n
            [[ -f "$maps/m/manifest.json" ]] ||
                "$bin/examples/synthetic_map" --n "$n" --weights "$weights" --out "$maps/m" >/dev/null
        fi
        # Exact search for all sizes (HNSW's build at 10^5 takes ~10 min; its memory is in the
        # index table).
        start_server --maps "$maps" --weights "$weights" --hnsw-threshold 1000000
        serving="$(mib VmRSS)"
        load mem --concurrency 8 --requests 64
        echo "| $images | $(awk -v n="$images" 'BEGIN {printf "%.1f", n * 1280 * 4 / 1048576}') | $(du -sm "$maps" | cut -f1) | $serving | $(mib VmHWM) |"
        stop_server
    done
fi
