# The validation answers' errors by their distance to the map's nearest view (view_m:
# metres + degrees / 100), with the harder validation (0.3) and without it (0).
import json, numpy as np
for h in ['0.3', '0']:
    d = [c for c in json.load(open(f'near-far/cases-hard{h}.json')) if c['kind'] == 'validation']
    v = np.array([c['view_m'] for c in d]); t = np.array([c['t'] for c in d]); r = np.array([c['r'] for c in d])
    print(f'hard validation {h}: {len(d)} answers, view distance p10/25/50/75/90', np.percentile(v, [10, 25, 50, 75, 90]).round(3))
    qs = np.percentile(v, [0, 20, 40, 60, 80, 100])
    for a, b in zip(qs[:-1], qs[1:]):
        m = (v >= a) & (v <= b)
        print(f'  view {a:.2f}-{b:.2f} m: n {m.sum()}, median {np.median(t[m])*100:.1f} cm, '
              f'5 cm / 5 deg {np.mean((t[m] < .05) & (r[m] < 5))*100:.0f} %, 10 cm / 5 deg {np.mean((t[m] < .1) & (r[m] < 5))*100:.0f} %')
