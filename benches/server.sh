# Sourced by the service benchmarks: start and stop one `posegnn-server` in the background.
# Needs `bin` (the binaries' directory) and `out` (where server.out / server.err go).
#   start_server FLAGS...   sets pid, addr (host:port) and metrics (the /metrics URL)
#   stop_server
pid=""
start_server() {
    "$bin/posegnn-server" --listen 127.0.0.1:0 --metrics-listen 127.0.0.1:0 "$@" \
        >"$out/server.out" 2>"$out/server.err" &
    pid=$!
    addr=""
    metrics=""
    for _ in $(seq 600); do
        addr="$(sed -n 's/^listening on //p' "$out/server.out")"
        metrics="$(sed -n 's/^metrics on //p' "$out/server.out")"
        [[ -n "$addr" && -n "$metrics" ]] && break
        sleep 0.1
    done
    [[ -n "$addr" ]] || { cat "$out/server.err" >&2; exit 1; }
    until "$bin/posegnn-health" --addr "$addr" >/dev/null 2>&1; do
        kill -0 "$pid" 2>/dev/null || { cat "$out/server.err" >&2; exit 1; }
        sleep 0.2
    done
}
stop_server() {
    kill -TERM "$pid"
    wait "$pid" || true
}
