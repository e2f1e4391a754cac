"""How sure a success rate is: Wilson intervals for one method, paired intervals for two on the same seeds.

Benchmarks run every method on the same seeds, so two methods' successes are paired per episode.
The paired difference d = mean(a_e − b_e) over episodes e has far less spread than the two
rates' own intervals suggest (the episodes both solve, or both fail, cancel); its 95 % interval
is a percentile bootstrap over episodes (seeded: the same numbers on every run).

    Wilson:   (p̂ + z²/2n ± z √(p̂(1 − p̂)/n + z²/4n²)) / (1 + z²/n)

Both are a few lines of NumPy rather than SciPy's ``binomtest(...).proportion_ci("wilson")`` and
``bootstrap(..., method="percentile")`` (the same estimators): SciPy is not a dependency of the core
package or of the PushT benchmark, whose JSON reports these intervals.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile
BOOTSTRAP_SAMPLES = 10_000


def wilson_interval(successes: int, trials: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval (lo, hi) of a success rate, 95 % by default."""
    if trials < 1 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials and trials >= 1, got {successes} of {trials}")
    p, n = successes / trials, trials
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    lo = 0.0 if successes == 0 else max(0.0, centre - half)  # exact ends where the closed form rounds (5e−17)
    hi = 1.0 if successes == trials else min(1.0, centre + half)
    return lo, hi


def paired_difference(a: Sequence[float], b: Sequence[float], samples: int = BOOTSTRAP_SAMPLES, seed: int = 0,
                      level: float = 0.95) -> dict[str, float]:
    """mean(a − b) over paired episodes and its percentile-bootstrap interval: {"difference", "lo", "hi"}.

    a, b: one value per episode (success as 0/1, coverage, …), episode e of both on the same seed.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.ndim != 1 or a.shape != b.shape or len(a) == 0:
        raise ValueError(f"paired values must be two 1-D arrays of the same non-zero length, got {a.shape} and {b.shape}")
    if not np.isfinite(a).all() or not np.isfinite(b).all():
        raise ValueError("paired values must be finite")
    d = a - b
    index = np.random.default_rng(seed).integers(0, len(d), size=(samples, len(d)))
    means = d[index].mean(axis=1)
    tail = 100 * (1 - level) / 2
    lo, hi = np.percentile(means, [tail, 100 - tail])
    return {"difference": float(d.mean()), "lo": float(lo), "hi": float(hi)}


def paired_comparisons(per_episode: Mapping[str, Mapping[str, Sequence]], methods: Sequence[str], baselines: Sequence[str],
                       keys: Sequence[str]) -> list[dict]:
    """Every method in ``methods`` against every baseline, both present in ``per_episode``, on the same seeds.

    per_episode: name -> {"seed": [...], key: [one value per episode], ...} (a benchmark row's
    ``per_episode``). Returns rows {"method", "against", "episodes", "<key>_difference",
    "<key>_difference_ci95"} with :func:`paired_difference` per key.
    """
    out = []
    for method in (m for m in methods if m in per_episode):
        for baseline in (b for b in baselines if b in per_episode and b != method):
            a, b = per_episode[method], per_episode[baseline]
            if list(a["seed"]) != list(b["seed"]):
                raise ValueError(f"{method} and {baseline} ran on different seeds: no paired comparison")
            row = {"method": method, "against": baseline, "episodes": len(a["seed"])}
            for key in keys:
                d = paired_difference(a[key], b[key])
                row[f"{key}_difference"], row[f"{key}_difference_ci95"] = d["difference"], [d["lo"], d["hi"]]
            out.append(row)
    return out


def format_paired(pairs: Sequence[dict]) -> str:
    """One line per comparison of :func:`paired_comparisons`: each key's mean paired difference and its 95 % interval."""
    lines = ["paired on the same seeds (method − baseline, mean and 95 % bootstrap interval):"]
    for p in pairs:
        keys = [k.removesuffix("_difference") for k in p if k.endswith("_difference")]
        cells = "   ".join(f"{k} {p[f'{k}_difference']:+.3f} [{p[f'{k}_difference_ci95'][0]:+.3f}, {p[f'{k}_difference_ci95'][1]:+.3f}]"
                           for k in keys)
        lines.append(f"  {p['method']:>17} − {p['against']:<16} {cells}")
    return "\n".join(lines)
