"""Index tables of the subsets of ≤ n of m rows (the candidate active sets), cached per device.

By Carathéodory an optimal multiplier supported on at most n linearly
independent rows always exists, so the subsets of ≤ n rows contain an
optimal active set: the enumeration path searches them, and so does the
qpth backend's multiplier recovery.  There are Σ_{k≤n} C(m, k) of them
(:func:`_n_subsets`), each padded to n slots.
"""

from __future__ import annotations

import itertools
import math

import torch


#: Upper bound on elements per enumeration chunk (bounds memory for large m).
_ENUM_CHUNK_ELEMS = 1 << 21


_COMBO_CACHE: dict = {}


def _combos(m: int, n: int, device: torch.device):
    """All subsets of ≤ n of m rows, padded to n slots: (rows [K, n], mask [K, n]).

    Built once per (m, n, device) and cached on the device.
    """
    key = (m, n, str(device))
    hit = _COMBO_CACHE.get(key)
    if hit is None:
        rows, mask = [], []
        for k in range(min(n, m) + 1):
            for c in itertools.combinations(range(m), k):
                rows.append(list(c) + [0] * (n - k))
                mask.append([True] * k + [False] * (n - k))
        hit = (
            torch.tensor(rows, dtype=torch.long, device=device).reshape(-1, n),
            torch.tensor(mask, dtype=torch.bool, device=device).reshape(-1, n),
        )
        _COMBO_CACHE[key] = hit
    return hit


def _n_subsets(m: int, n: int) -> int:
    return sum(math.comb(m, k) for k in range(min(n, m) + 1))


_TABLE_CACHE: dict = {}


def _subset_tables(m: int, n: int, device, dtype):
    """Index tables for all subsets of ≤ n rows, padded to n slots (cached).

    rows [K, n] (row of each slot, 0 if empty), mask [K, n] (slot used),
    flat [K, n·n] (index of (rows_i, rows_j) in a flattened [m, m] Gram),
    pair [K, n, n] (1 where both slots are used), fill [K, n, n] (identity on
    empty slots, so that padded Gram blocks stay positive definite).
    """
    key = (m, n, str(device), dtype)
    hit = _TABLE_CACHE.get(key)
    if hit is None:
        rows, mask = _combos(m, n, device)
        maskf = mask.to(dtype)
        pair = maskf.unsqueeze(-1) * maskf.unsqueeze(-2)
        fill = torch.diag_embed(1.0 - maskf)
        flat = (rows.unsqueeze(-1) * m + rows.unsqueeze(-2)).reshape(-1, n * n)
        hit = (rows, maskf, flat, pair, fill)
        _TABLE_CACHE[key] = hit
    return hit
