"""Independent references shared by the tests (not part of the package)."""
from __future__ import annotations


def tum_associate(first, second, offset: float = 0.0, max_difference: float = 0.02) -> list[tuple[float, float]]:
    """TUM's associate.py (Sturm et al.), transcribed: every pair closer than
    ``max_difference`` is a candidate, closest first, each timestamp used once; the
    matched (first, second) timestamp pairs, sorted."""
    first_keys, second_keys = list(first), list(second)
    potential = [(abs(a - (b + offset)), a, b) for a in first_keys for b in second_keys
                 if abs(a - (b + offset)) < max_difference]
    potential.sort()
    matches = []
    for _, a, b in potential:
        if a in first_keys and b in second_keys:
            first_keys.remove(a)
            second_keys.remove(b)
            matches.append((a, b))
    matches.sort()
    return matches
