import json
import sys

import numpy as np


def _load(path: str) -> dict:
    with open(path) as f:
        return json.load(f)


a, b = (_load(p) for p in sys.argv[1:3])
same = [bool(np.array_equal(np.array(x), np.array(y))) for x, y in zip(a["traj"], b["traj"], strict=True)]
first = []
for x, y in zip(a["traj"], b["traj"], strict=True):
    x, y = np.array(x), np.array(y)
    m = min(len(x), len(y))
    d = np.nonzero(np.abs(x[:m] - y[:m]).max(-1) > 0)[0]
    first.append(int(d[0]) if d.size else None)
print(
    f"{sys.argv[1]} vs {sys.argv[2]}: bit-equal episodes {sum(same)}/{len(same)};"
    f" first differing state per episode {first}"
)
print(
    "  max |cost diff|",
    max(abs(p - q) for p, q in zip(a["costs"], b["costs"], strict=True)),
    "safe",
    sum(a["safe"]),
    sum(b["safe"]),
)
