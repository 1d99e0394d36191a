"""How far a success rate measured on n episodes can be trusted: the Wilson score interval of a rate, Newcombe's
interval of a difference of two rates, Fisher's exact test of two rates, McNemar's exact test of two evaluations
of the same episodes, an exact permutation test of two groups of runs, and Holm's correction over many tests.

Pure Python (exact integer arithmetic for Fisher's test), so the evaluator needs no statistics package.
"""

from __future__ import annotations

import math
from typing import Optional

Z95 = 1.959963984540054  # the standard normal's 97.5% quantile: a two-sided 95% interval
ALPHA = 0.05  # the level at which a difference is called beyond noise


def wilson_interval(successes: int, n: int, z: float = Z95) -> Optional[tuple[float, float]]:
    """The Wilson score interval of successes / n (None for n = 0). Unlike the normal approximation it stays
    inside [0, 1] and does not collapse to a point at 0/n or n/n, where policy evaluations often are."""
    if n == 0:
        return None
    p, z2 = successes / n, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z / (1 + z2 / n) * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def difference_interval(successes_a: int, n_a: int, successes_b: int, n_b: int,
                        z: float = Z95) -> Optional[tuple[float, float]]:
    """Newcombe's hybrid score interval of rate_b - rate_a, built from the two Wilson intervals."""
    if not n_a or not n_b:
        return None
    pa, pb = successes_a / n_a, successes_b / n_b
    (la, ua), (lb, ub) = wilson_interval(successes_a, n_a, z), wilson_interval(successes_b, n_b, z)
    d = pb - pa
    return d - math.hypot(pb - lb, ua - pa), d + math.hypot(ub - pb, pa - la)


def fisher_exact(successes_a: int, n_a: int, successes_b: int, n_b: int) -> float:
    """Two-sided p-value of Fisher's exact test on the 2x2 table [[s_a, n_a - s_a], [s_b, n_b - s_b]]: given the
    margins, the number of A's successes is hypergeometric, and p sums the probabilities of every table no more
    likely than the observed one. Exact at any count (integer arithmetic, no tolerance), so it is right for the
    small per-task counts where a normal approximation is not."""
    if not (0 <= successes_a <= n_a and 0 <= successes_b <= n_b):
        raise ValueError(f"successes outside 0..n: {successes_a}/{n_a}, {successes_b}/{n_b}")
    total, successes = n_a + n_b, successes_a + successes_b

    def weight(x: int) -> int:  # C(n_a, x) C(n_b, successes - x): proportional to P(A has x successes)
        return math.comb(n_a, x) * math.comb(n_b, successes - x)

    observed = weight(successes_a)
    support = range(max(0, successes - n_b), min(n_a, successes) + 1)
    return min(1.0, sum(w for w in map(weight, support) if w <= observed) / math.comb(total, successes))


def mcnemar_exact(only_a: int, only_b: int) -> float:
    """Two-sided p-value of McNemar's exact test for paired outcomes: of the episodes both evaluations ran, `only_a`
    succeeded in A alone and `only_b` in B alone. Episodes with the same outcome carry no evidence of a difference;
    under none, each discordant one is A's or B's with probability 1/2, so the count is binomial(n, 1/2). Where the
    two ran the same init states this is stronger than Fisher's test, which treats them as independent samples."""
    if only_a < 0 or only_b < 0:
        raise ValueError(f"negative discordant counts: {only_a}, {only_b}")
    n = only_a + only_b
    tail = sum(math.comb(n, k) for k in range(min(only_a, only_b) + 1))
    return min(1.0, 2 * tail / 2 ** n)


def permutation_test(values_a: list[float], values_b: list[float]) -> tuple[float, float]:
    """Two-sided exact permutation test of mean(values_b) - mean(values_a), each value one run (a training
    seed's rate): under no difference every split of the pooled runs into groups of these sizes is equally likely,
    and p is the share of splits whose difference is at least as far from 0 as the observed one. Also returns the
    smallest p that any values could give with these group sizes (one split in C(n_a + n_b, n_a), two where the
    groups are the same size and the mirror split is as extreme): a few seeds have so few splits that no result
    can fall below ALPHA."""
    if not values_a or not values_b:
        raise ValueError("a permutation test needs at least one value per group")
    n_a, n_b = len(values_a), len(values_b)
    total = sum(values_a) + sum(values_b)

    def gap(sum_a: float) -> float:
        return abs((total - sum_a) / n_b - sum_a / n_a)

    # Splits counted by group A's sum rather than listed one by one: the rates of runs on the same episodes take
    # few distinct values, so the count stays small however many seeds the arms hold.
    splits_by_sum = [{0.0: 1}] + [{} for _ in range(n_a)]  # [k][sum of k values]: how many ways
    for value in (*values_a, *values_b):
        for k in range(n_a, 0, -1):
            for partial, ways in splits_by_sum[k - 1].items():
                key = round(partial + value, 9)  # the same sum reached in another order is the same split sum
                splits_by_sum[k][key] = splits_by_sum[k].get(key, 0) + ways
    observed = gap(sum(values_a))
    tolerance = 1e-9 * max(1.0, observed)
    splits = math.comb(n_a + n_b, n_a)
    extreme = sum(ways for sum_a, ways in splits_by_sum[n_a].items() if gap(sum_a) >= observed - tolerance)
    return extreme / splits, min(1.0, (2 if n_a == n_b else 1) / splits)


def holm(pvalues: list[float]) -> list[float]:
    """Holm's step-down adjustment: p-values that may each be compared with ALPHA while the chance of calling any
    true null beyond noise stays at most ALPHA (unadjusted, ten per-task tests at 0.05 would flag some task in up to
    1 - 0.95^10 = 40% of comparisons of two identical policies)."""
    order = sorted(range(len(pvalues)), key=pvalues.__getitem__)
    adjusted, running = [0.0] * len(pvalues), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(pvalues) - rank) * pvalues[i]))
        adjusted[i] = running
    return adjusted
