"""Does the map's own ground truth, where an answer lies, predict that answer going wrong?

Reads a `refine_study --only threshold --folds 5` run's validation-cases.json, whose cases carry
`consistency_m`: the median position error of the other blocks' validation answers whose true
camera is within 0.5 m of this answer's camera (viewing within 45 deg). Reports the share of
wrong answers (worse than 10 cm / 5 deg) by quartile of it, its AUC, and a logistic regression
over the verdict's inputs with and without it, fitted on four blocks' validation answers and
hard cases and thresholded where at most 2 % of those passing are wrong, applied to the fifth,
each block in turn. Analysis only (numpy); not part of the product.
  python analyse.py validation-cases.json [FEATURE]
FEATURE: another per-case field in its place (default consistency_m), e.g. view_m, the
answer's distance to the map's nearest view (covariance/verdict_view_distance.txt).
"""
import json
import math
import sys

import numpy as np

cases = json.load(open(sys.argv[1]))
feature = sys.argv[2] if len(sys.argv) > 2 else "consistency_m"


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
        x.append(math.log(max(c.get(feature, fill), 1e-3)))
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
known = [c for c in val if feature in c]
f = np.array([c[feature] for c in known])
y = np.array([wrong(c) for c in known])
print(f"{len(val)} validation answers, {sum(map(wrong, val))} wrong; "
      f"{len(known)} with " + ("neighbours of other blocks" if feature == "consistency_m" else feature))
q = np.quantile(f, [0.25, 0.5, 0.75])
print(f"quartiles of {feature} (cm):", " / ".join(f"{v * 100:.1f}" for v in q))
bins = np.digitize(f, q)
for b in range(4):
    sel = bins == b
    print(f"  quartile {b + 1}: {sel.sum()} answers, {100 * y[sel].mean():.1f} % wrong")
print(f"AUC of {feature} alone: {auc(f, y):.3f}")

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
    name = f"the verdict's inputs + {feature}" if with_c else "the verdict's inputs"
    print(f"{name}: held out {100 * passed / len(val):.1f} % pass, "
          f"{100 * bad / max(passed, 1):.1f} % of them wrong")
