"""Paired per-query comparison of refine_study threshold runs (validation answers within 5 cm / 5 deg etc.), with an exact two-sided sign test.

Usage: ROOT=<dir holding out-<run>/validation-cases.json> python3 paired.py BASE RUN...
"""
import json, math, os, sys
ROOT = os.environ.get("ROOT", "/tmp/cam")
def load(n):
    d = json.load(open(os.path.join(ROOT, f"out-{n}", "validation-cases.json")))
    v = [c for c in d if c["kind"] == "validation"]
    return v
base = load(sys.argv[1])
def ok(c, t, r): return c["t"] is not None and c["t"] <= t and c["r"] <= r
for n in sys.argv[2:]:
    o = load(n)
    assert len(o) == len(base), (len(o), len(base))
    out = [n]
    for t, r in [(0.05, 5), (0.10, 10), (0.02, 2)]:
        a = [ok(c, t, r) for c in base]; b = [ok(c, t, r) for c in o]
        up = sum(1 for x, y in zip(a, b) if y and not x); dn = sum(1 for x, y in zip(a, b) if x and not y)
        # exact two-sided sign test
        m = up + dn; k = min(up, dn)
        p = min(1.0, 2 * sum(math.comb(m, i) for i in range(k + 1)) / 2**m) if m else 1.0
        out.append(f"{int(t*100)}cm/{r}deg {sum(b)/len(b)*100:.1f}% (+{up}/-{dn}, p={p:.2f})")
    ts = sorted(c["t"] for c in o); out.append(f"median {ts[len(ts)//2]*100:.2f} cm")
    print(" | ".join(out))
