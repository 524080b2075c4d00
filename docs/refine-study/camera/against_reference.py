"""Ours against the issue's reference second pass, query by query, on the test split.

    python docs/refine-study/camera/against_reference.py OURS.json REFERENCE.json [PLOT.png]

OURS.json: `posegnn-eval --per-query`; REFERENCE.json: `benches/peers/reference_pipeline.py
--second-pass --json` (its second result is the second pass). Prints who is within
5 cm / 5 deg on which queries, and medians and shares per stretch of 20 test frames; with
PLOT.png (needs matplotlib) also both errors along the test frames, the 5 cm line drawn.
"""
import json, statistics, sys

ours = json.load(open(sys.argv[1]))
ref = {r["query"]: r for r in json.load(open(sys.argv[2]))["results"][1]["frames"]}
rows = [(o["frame"], o["served_m"], o["served_deg"], *ref[o["frame"]]["error"]) for o in ours]
ok = lambda m, d: m <= 0.05 and d <= 5.0
both = sum(ok(a, b) and ok(c, d) for _, a, b, c, d in rows)
mine = sum(ok(a, b) and not ok(c, d) for _, a, b, c, d in rows)
theirs = sum(ok(c, d) and not ok(a, b) for _, a, b, c, d in rows)
print(f"{len(rows)} queries within 5 cm / 5 deg: both {both}, ours only {mine}, "
      f"the reference only {theirs}, neither {len(rows) - both - mine - theirs}")
print("| test frames | ours within 5 cm / 5 deg | reference | ours median cm / deg | reference |")
print("| --- | --- | --- | --- | --- |")
for i in range(0, len(rows), 20):
    s = rows[i:i + 20]
    med = lambda k: statistics.median(r[k] for r in s)
    print(f"| {s[0][0].split('-')[-1]}-{s[-1][0].split('-')[-1]} | "
          f"{sum(ok(r[1], r[2]) for r in s)} of {len(s)} | {sum(ok(r[3], r[4]) for r in s)} | "
          f"{100 * med(1):.1f} / {med(2):.2f} | {100 * med(3):.1f} / {med(4):.2f} |")

if len(sys.argv) > 3:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    frames = [int(r[0].split("-")[-1]) for r in rows]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    top.plot(frames, [100 * r[1] for r in rows], color="#d62728", label="posegnn (served)")
    top.plot(frames, [100 * r[3] for r in rows], color="#1f77b4", label="reference second pass")
    top.axhline(5, color="gray", ls="--", lw=0.8)
    top.set_ylabel("position error (cm)")
    top.legend(loc="upper left")
    bottom.plot(frames, [r[2] for r in rows], color="#d62728")
    bottom.plot(frames, [r[4] for r in rows], color="#1f77b4")
    bottom.axhline(5, color="gray", ls="--", lw=0.8)
    bottom.set_ylabel("rotation error (deg)")
    bottom.set_xlabel("test frame")
    top.set_title("redkitchen test split: each query, ours against the reference")
    fig.tight_layout()
    fig.savefig(sys.argv[3], dpi=100)
