"""Does the answer's distance to the map's nearest view (`view_m`) predict it going wrong, beyond
the verdict's inputs? consistency/analyse.py with `view_m` in place of `consistency_m`: the wrong
share (worse than 10 cm / 5 deg) by its quartile, its AUC, and the logistic verdict with and
without it, fitted on four blocks (answers and hard cases) at <= 2 % wrong and applied to the
fifth. Analysis only (numpy).
  python verdict_view_distance.py validation-cases.json   (a threshold run's, all kinds)
"""
import json
import math
import sys

import numpy as np

cases = json.load(open(sys.argv[1]))


def wrong(c):
    return not (c["t"] <= 0.1 and c["r"] <= 5.0)


def inputs(c, with_consistency, fill):
    x = [
        math.log(max(c["inliers"], 1)),
        math.log(max(c["first_inliers"], 1)),
        math.log(max(c["sigma_m"], 1e-6)),
        math.log(max(c["change_m"], 1e-4)),
        math.log(max(c["change_deg"], 1e-3)),
        c["ratio"],
        c["rms"],
    ]
    if with_consistency:
        x.append(math.log(max(c["view_m"], 1e-3)))
    return x


def fit(x, y, l2=1e-2, iters=4000):
    mu, sd = x.mean(0), x.std(0) + 1e-9
    z = np.hstack([np.ones((len(x), 1)), (x - mu) / sd])
    w = np.zeros(z.shape[1])
    for _ in range(iters):
        p = 1 / (1 + np.exp(-z @ w))
        w -= (z.T @ (p - y) / len(y) + l2 * np.r_[0, w[1:]])
    return lambda q: np.hstack([np.ones((len(q), 1)), (q - mu) / sd]) @ w


def auc(score, y):
    order = np.argsort(score)
    ranks = np.empty(len(score))
    ranks[order] = np.arange(1, len(score) + 1)
    npos, nneg = y.sum(), len(y) - y.sum()
    return (ranks[y].sum() - npos * (npos + 1) / 2) / (npos * nneg)


val = [c for c in cases if c["kind"] == "validation"]
known = val
f = np.array([c["view_m"] for c in known])
y = np.array([wrong(c) for c in known])
print(f"{len(val)} validation answers, {sum(map(wrong, val))} wrong; "
      f"{len(known)} with neighbours of other blocks")
q = np.quantile(f, [0.25, 0.5, 0.75])
print("quartiles of view distance (cm):", " / ".join(f"{v * 100:.1f}" for v in q))
bins = np.digitize(f, q)
for b in range(4):
    sel = bins == b
    print(f"  quartile {b + 1}: {sel.sum()} answers, {100 * y[sel].mean():.1f} % wrong")
print(f"AUC of the view distance alone: {auc(f, y):.3f}")

fill = float(np.median(f))
for with_c in (False, True):
    passed = bad = 0
    for block in range(5):
        fitting = [c for c in cases if c["fold"] != block]
        held = [c for c in val if c["fold"] == block]
        x = np.array([inputs(c, with_c, fill) for c in fitting])
        right = np.array([0.0 if wrong(c) else 1.0 for c in fitting])
        score = fit(x, right)
        s_fit = score(x)
        w_fit = np.array([wrong(c) for c in fitting])
        threshold = s_fit.max()
        for t in np.sort(s_fit):
            sel = s_fit >= t
            if w_fit[sel].mean() <= 0.02:
                threshold = t
                break
        s_held = score(np.array([inputs(c, with_c, fill) for c in held]))
        sel = s_held >= threshold
        passed += sel.sum()
        bad += sum(wrong(c) for c, s in zip(held, sel) if s)
    name = "the verdict's inputs + the view distance" if with_c else "the verdict's inputs"
    print(f"{name}: held out {100 * passed / len(val):.1f} % pass, "
          f"{100 * bad / max(passed, 1):.1f} % of them wrong")
