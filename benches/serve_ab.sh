#!/usr/bin/env bash
# Two server configurations side by side in one sitting (BENCHMARKS.md): for each round and arm,
# a fresh `posegnn-server` on MAP_DIR with the arm's flags, 20 warm-up requests, then refined
# Localize at concurrency 1 (C1_REQUESTS) and 4 (C4_REQUESTS) from `posegnn-load` on the same
# machine, and the mean of every `posegnn_stage_seconds` stage over each run from /metrics.
# Arms alternate within each round. Needs built binaries (cargo build --release --bins); to
# set two builds side by side, BIN_A and BIN_B name each arm's binaries' directory (default
# target/release: the same build, two sets of flags); LOAD_FLAGS go to every posegnn-load run
# (e.g. --skip-refinement, to time the coarse path); CONCURRENCY lists the concurrencies (default
# "1 4"; every one but 1 runs C4_REQUESTS requests).
#   bash benches/serve_ab.sh MAP_DIR OUT_DIR "A flags" "B flags" [rounds]
#   e.g. bash benches/serve_ab.sh /tmp/maps target/ab "--max-wait-us 1000" "--max-wait-us 0" 2
#   BIN_A=/tmp/before bash benches/serve_ab.sh /tmp/maps target/ab "" "" 2
set -euo pipefail
cd "$(dirname "$0")/.."
maps="$1"
out="$2"
arms=("$3" "$4")
rounds="${5:-2}"
shared="${POSEGNN_SHARED_DIR:-../shared}"
dataset="${DATASET:-$shared/data/7scenes/redkitchen}"
weights="$shared/weights/efficientnet_lite0.safetensors"
c1="${C1_REQUESTS:-120}"
c4="${C4_REQUESTS:-200}"
bins=("${BIN_A:-target/release}" "${BIN_B:-target/release}")
mkdir -p "$out"

# shellcheck source=benches/server.sh
source benches/server.sh
# Stage sums and counts from /metrics, one "stage sum count" line each.
stages() {
    curl -s "$metrics" | awk '
        /^posegnn_stage_seconds_sum/ { match($0, /stage="[^"]*"/); s = substr($0, RSTART + 7, RLENGTH - 8); sum[s] = $NF }
        /^posegnn_stage_seconds_count/ { match($0, /stage="[^"]*"/); s = substr($0, RSTART + 7, RLENGTH - 8); n[s] = $NF }
        END { for (s in sum) print s, sum[s], n[s] }' | sort
}
# Mean ms per stage over a run: the difference of two `stages` snapshots.
stage_means() { # before after
    join "$1" "$2" | awk '{ n = $5 - $3; if (n > 0) printf "%s %.1fms(n=%d); ", $1, 1000 * ($4 - $2) / n, n }'
}
load() { # name, flags...
    # shellcheck disable=SC2086
    "$bin/posegnn-load" --target "http://$addr" --images "$dataset" --json "$out/$1.json" "${@:2}" ${LOAD_FLAGS:-}
}

date -u +"sitting: %Y-%m-%d %H:%M UTC" | tee "$out/summary.txt"
echo "binaries: arm0 ${bins[0]}, arm1 ${bins[1]}; load flags: ${LOAD_FLAGS:-none}" | tee -a "$out/summary.txt"
grep -m1 "model name" /proc/cpuinfo | sed 's/.*: /cpu: /' | tee -a "$out/summary.txt"
# "AMD EPYC" alone does not say which generation: the family and model do (26 = Zen 5).
awk -F": " '/^cpu family/ { f = $2 } /^model\t/ { m = $2 } END { print "cpu family " f ", model " m }' /proc/cpuinfo | tee -a "$out/summary.txt"
for r in $(seq "$rounds"); do
    for a in 0 1; do
        name="arm$a"
        bin="${bins[$a]}"
        # shellcheck disable=SC2086
        start_server --maps "$maps" --weights "$weights" --weights-dir "$shared/weights" ${arms[$a]}
        load "$name-warmup-r$r" --requests 20 >/dev/null
        # shellcheck disable=SC2086 # the list splits into its words on purpose
        for c in ${CONCURRENCY:-1 4}; do
            n=$c4
            [[ $c == 1 ]] && n=$c1
            stages >"$out/before"
            line="$(load "$name-c$c-r$r" --concurrency "$c" --requests "$n" | grep -A1 "requests in" | tr "\n" " ")"
            stages >"$out/after"
            echo "$name (${arms[$a]}) c$c r$r: $line" | tee -a "$out/summary.txt"
            echo "   stages: $(stage_means "$out/before" "$out/after")" | tee -a "$out/summary.txt"
        done
        stop_server
    done
done
rm -f "$out/before" "$out/after"
