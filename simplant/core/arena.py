"""The arena: the compiled period's fixed arrays as views of one float64 buffer.

The period kernel (:func:`simplant.core.kernels.control_period`) is called once per control period; each
array argument costs the numba dispatcher time, so its fixed arrays (``VehicleCore._<name>`` for each name
of :data:`ARENA_SLOTS`) live in one buffer described by an int64 (slot, 3) table of [offset, rows, cols]
(cols 0: one dimension), and the kernel takes views of it by slot index (``A_*``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

ARENA_SLOTS = (
    "sig", "dv", "pc_base", "pc", "ob", "sp", "u_direct", "sc", "ac", "rc", "mix", "bn", "cf_gains", "cf_signs",
    "st", "cf_s", "u_out", "work", "tel_par", "tel_buf",
)
A_SIG, A_DV, A_PC_BASE, A_PC, A_OB, A_SP, A_U_DIRECT, A_SC, A_AC, A_RC, A_MIX, A_BN, A_CF_GAINS, A_CF_SIGNS, \
    A_ST, A_CF_S, A_U_OUT, A_WORK, A_TEL_PAR, A_TEL_BUF = range(len(ARENA_SLOTS))


def pack_arena(arrays: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """(arena, layout, views): the arrays' values copied into one buffer and a view of it per array (the
    same shape) to use in their place."""
    if len(arrays) != len(ARENA_SLOTS):
        raise ValueError(f"arena: {len(arrays)} arrays for {len(ARENA_SLOTS)} slots")
    total = sum(a.size for a in arrays)
    arena = np.empty(total)
    lay = np.zeros((len(arrays), 3), dtype=np.int64)
    views = []
    o = 0
    for k, a in enumerate(arrays):
        if a.dtype != np.float64 or a.ndim not in (1, 2):
            raise TypeError(f"arena slot {ARENA_SLOTS[k]}: {a.dtype} array of {a.ndim} dims")
        v = arena[o : o + a.size]
        v[:] = a.reshape(-1)
        lay[k] = (o, a.shape[0], a.shape[1] if a.ndim == 2 else 0)
        views.append(v.reshape(a.shape))
        o += a.size
    return arena, lay, views


@njit(cache=True)
def slot1(arena: np.ndarray, lay: np.ndarray, k: int) -> np.ndarray:
    o = lay[k, 0]
    return arena[o : o + lay[k, 1]]


@njit(cache=True)
def slot2(arena: np.ndarray, lay: np.ndarray, k: int) -> np.ndarray:
    o = lay[k, 0]
    r = lay[k, 1]
    c = lay[k, 2]
    return arena[o : o + r * c].reshape((r, c))
