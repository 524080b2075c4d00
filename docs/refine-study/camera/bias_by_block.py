"""The validation answers' median error in their own axes, block by block: sideways (x) and
pan (rotation about the camera's y), from refine_study runs' validation-cases.json.

Usage: ROOT=<dir holding out-<run>/validation-cases.json> python3 bias_by_block.py RUN...
"""
import json, os, statistics, sys

ROOT = os.environ.get("ROOT", "/tmp/cam")
for run in sys.argv[1:]:
    cases = json.load(open(os.path.join(ROOT, f"out-{run}", "validation-cases.json")))
    cases = [c for c in cases if c["kind"] == "validation" and c.get("local")]
    blocks = sorted({c["fold"] for c in cases})
    parts = []
    for b in blocks:
        local = [c["local"] for c in cases if c["fold"] == b]
        x = statistics.median(v[0] for v in local) * 100
        pan = statistics.median(v[4] for v in local) * 180 / 3.141592653589793
        parts.append(f"block {b}: {x:+.1f} cm, {pan:+.2f} deg")
    print(f"{run}: " + "; ".join(parts))
