"""Space-filling-curve codes for ordering tokens (``token_order: zorder | hilbert``).

Points are quantised to a ``2^bits`` grid over their own bounding box (per cloud), then mapped to a
Z-order (Morton: bits of x, y, z interleaved) or Hilbert code; sorting by the code puts tokens that are
close on the curve next to each other in the sequence the SSM scans. Consecutive Hilbert cells are always
face neighbours (the property the tests check); Z-order cells are not.
"""

from __future__ import annotations

import torch


def quantize(points: torch.Tensor, bits: int = 10) -> torch.Tensor:
    """points (B, S, 3) -> integer cells (B, S, 3) int64 in [0, 2^bits) over each cloud's bounding box."""
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"quantize: points must be (B, S, 3), got {tuple(points.shape)}")
    lo = points.amin(dim=1, keepdim=True)
    extent = (points.amax(dim=1, keepdim=True) - lo).amax(dim=-1, keepdim=True).clamp_min(1e-12)
    cells = torch.floor((points - lo) / extent * (1 << bits)).long()
    return cells.clamp_(0, (1 << bits) - 1)


def morton_code(cells: torch.Tensor, bits: int = 10) -> torch.Tensor:
    """cells (..., 3) int64 in [0, 2^bits) -> (...) int64 Z-order codes (bit b of x goes to bit 3b + 2)."""
    _check_cells(cells, bits)
    code = torch.zeros(cells.shape[:-1], dtype=torch.long, device=cells.device)
    for b in range(bits):
        for axis in range(3):
            code |= ((cells[..., axis] >> b) & 1) << (3 * b + 2 - axis)
    return code


def hilbert_code(cells: torch.Tensor, bits: int = 10) -> torch.Tensor:
    """cells (..., 3) int64 in [0, 2^bits) -> (...) int64 Hilbert codes (Skilling's axes-to-transpose
    algorithm, 'Programming the Hilbert curve', 2004, vectorised over points)."""
    _check_cells(cells, bits)
    X = [cells[..., i].clone() for i in range(3)]
    # Inverse undo excess work
    q = 1 << (bits - 1)
    while q > 1:
        p = q - 1
        for i in range(3):
            on = (X[i] & q) != 0
            if i == 0:                       # "off" would swap X[0] with itself: a no-op
                X[0] = torch.where(on, X[0] ^ p, X[0])
            else:
                swap = (X[0] ^ X[i]) & p
                X[0], X[i] = torch.where(on, X[0] ^ p, X[0] ^ swap), torch.where(on, X[i], X[i] ^ swap)
        q >>= 1
    # Gray encode
    for i in range(1, 3):
        X[i] = X[i] ^ X[i - 1]
    t = torch.zeros_like(X[0])
    q = 1 << (bits - 1)
    while q > 1:
        t = torch.where((X[2] & q) != 0, t ^ (q - 1), t)
        q >>= 1
    X = [x ^ t for x in X]
    # Interleave the transposed bits: most significant first, axis 0 first.
    code = torch.zeros_like(X[0])
    for b in range(bits - 1, -1, -1):
        for i in range(3):
            code = (code << 1) | ((X[i] >> b) & 1)
    return code


def curve_order(points: torch.Tensor, curve: str, bits: int = 10) -> torch.Tensor:
    """Permutation (B, S) int64 that sorts each cloud's points along ``curve`` ("zorder" | "hilbert")."""
    cells = quantize(points, bits)
    if curve == "zorder":
        code = morton_code(cells, bits)
    elif curve == "hilbert":
        code = hilbert_code(cells, bits)
    else:
        raise ValueError(f"curve_order: curve must be 'zorder' or 'hilbert', got {curve!r}")
    return torch.sort(code, dim=1, stable=True).indices


def _check_cells(cells: torch.Tensor, bits: int) -> None:
    if cells.shape[-1] != 3 or cells.dtype != torch.long:
        raise ValueError(f"curve codes: cells must be (..., 3) int64, got {tuple(cells.shape)} {cells.dtype}")
    if not 1 <= bits <= 20:
        raise ValueError(f"curve codes: bits must be in [1, 20] (3 * bits < 63), got {bits}")
