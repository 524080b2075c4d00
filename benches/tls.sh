#!/usr/bin/env bash
# What TLS costs a Localize call: the same server binary and fixture map, plaintext and TLS
# (rustls, ECDSA P-256 certificate made here with openssl), posegnn-load at concurrency 1 and
# 4 for 15 s each, two alternating rounds. Prints one line per run.
#
#   bash benches/tls.sh            (needs the shared fixture and Lite0 weights, openssl)
set -euo pipefail
cd "$(dirname "$0")/.."
SHARED="${POSEGNN_SHARED_DIR:-../shared}"
W="$SHARED/weights/efficientnet_lite0.safetensors"
IMG="$SHARED/data/fixtures/redkitchen-40"
OUT=target/bench-tls
B=target/release
mkdir -p "$OUT"
cargo build --release --bins --quiet
if [ ! -f "$OUT/maps/kitchen/manifest.json" ]; then
  "$B/posegnn-train" --dataset "$IMG" --weights "$W" --out "$OUT/maps/kitchen" \
    --k 5 --epochs 150 --ensemble 2 --quiet --cache-dir "$OUT/cache"
fi
if [ ! -f "$OUT/server.crt" ]; then
  openssl req -x509 -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
    -keyout "$OUT/ca.key" -out "$OUT/ca.crt" -days 2 -subj "/CN=bench CA" 2>/dev/null
  openssl req -newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes \
    -keyout "$OUT/server.key" -out "$OUT/server.csr" -subj "/CN=localhost" 2>/dev/null
  printf "subjectAltName=DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth\n" > "$OUT/ext.cnf"
  openssl x509 -req -in "$OUT/server.csr" -CA "$OUT/ca.crt" -CAkey "$OUT/ca.key" \
    -CAcreateserial -out "$OUT/server.crt" -days 2 -extfile "$OUT/ext.cnf" 2>/dev/null
fi
start() {
  RUST_LOG=warn "$B/posegnn-server" --maps "$OUT/maps" --weights "$W" --listen 127.0.0.1:0 \
    --metrics-listen 127.0.0.1:0 "$@" > "$OUT/server.out" 2>&1 &
  PID=$!
  for _ in $(seq 100); do grep -q "listening on" "$OUT/server.out" && break; sleep 0.1; done
  ADDR=$(sed -n 's/^listening on //p' "$OUT/server.out")
  # Load only once the maps are loaded: a call before that is a fast UNAVAILABLE, not a sample.
  for _ in $(seq 300); do
    "$B/posegnn-health" --addr "$ADDR" "${TLS[@]}" > /dev/null 2>&1 && break
    sleep 0.1
  done
}
for round in 1 2; do
  for mode in plain tls; do
    if [ "$mode" = plain ]; then
      TLS=(); start; TARGET="http://$ADDR"
    else
      TLS=(--tls-ca "$OUT/ca.crt" --tls-domain localhost)
      start --tls-cert "$OUT/server.crt" --tls-key "$OUT/server.key"; TARGET="https://$ADDR"
    fi
    for c in 1 4; do
      json="$OUT/$mode-c$c-r$round.json"
      "$B/posegnn-load" --target "$TARGET" "${TLS[@]}" --images "$IMG" --concurrency "$c" \
        --duration 15 --json "$json" > /dev/null
      python3 - "$json" "$round" "$mode" "$c" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
l = r["latency_ms"]
print(f"round {sys.argv[2]} {sys.argv[3]:5} concurrency {sys.argv[4]}: {r['ok']} ok, "
      f"{r['throughput_per_s']:.1f}/s, p50 {l['p50']:.1f} ms, p99 {l['p99']:.1f} ms, errors {r['errors']}")
PY
    done
    kill -TERM "$PID"; wait "$PID" || true
  done
done
