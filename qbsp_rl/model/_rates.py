"""Which split rate a forest uses (``QBSPForest(split_rate=...)``, docs/algorithm.md §8.4), in one place for the
forest and the file checks."""

#: split_rate="auto": thinned rates above this many feature pairs (from 12 cut features on)
AUTO_THINNED_PAIRS = 55


def thinned_rates(split_rate: str, n_cut_features: int) -> bool:
    """True if ``split_rate`` resolves to thinned rates for this many cut features (raw and derived).

    >>> thinned_rates("auto", 11), thinned_rates("auto", 12), thinned_rates("thinned", 2)
    (False, True, True)
    """
    c = int(n_cut_features)
    if split_rate == "auto":
        return c * (c - 1) // 2 > AUTO_THINNED_PAIRS
    return split_rate == "thinned"
