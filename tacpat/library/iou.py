"""Optional IoU separation check for library growth (an improvement on §III-B, off by default).

Hu dispersion alone lets two patterns that differ by one or two triangles into the library
(d is large when a small moment changes sign), yet identification (paper eq. 1) compares masks
by IoU loss. With ``min_iou_loss`` > 0 a candidate is also refused when the IoU loss of its mask
against any library pattern's mask, both aligned on their area centroids, is at most
``min_iou_loss``. Masks are rasterised at ``MASK_MM_PER_PX`` on a square canvas of
2 x pattern_size_mm (every point of a pattern is within pattern_size_mm of its centroid in x and
y) and packed into bits, so one comparison is an AND + popcount over ~160 64-bit words.
The cost is linear in the library size (measured 0.46 ms per candidate at 1k patterns, 5.5 ms
at 10k; see docs/library.md).
"""

from __future__ import annotations

import numpy as np

from tacpat.pattern import rasterize_mask

MASK_MM_PER_PX = 0.1


def packed_masks(triangles_list, size_mm: float, mm_per_px: float = MASK_MM_PER_PX) -> np.ndarray:
    """Centroid-frame masks of patterns, packed: (n, words) uint64.

    Parameters
    ----------
    triangles_list : sequence of (N, 3, 2) arrays in the pattern frame, mm
    size_mm : float
        The grid square side, mm (the canvas is 2 x size_mm across).
    """
    side = int(np.ceil(2 * size_mm / mm_per_px)) | 1
    n_bits = side * side
    n_words = (n_bits + 63) // 64
    out = np.zeros((len(triangles_list), n_words), dtype=np.uint64)
    for k, tri in enumerate(triangles_list):
        bits = np.packbits(rasterize_mask(tri, mm_per_px, (side, side)).ravel())
        padded = np.zeros(n_words * 8, dtype=np.uint8)
        padded[:bits.size] = bits
        out[k] = padded.view(np.uint64)
    return out


class IoUIndex:
    """Packed masks of a growing library with the min IoU loss test."""

    def __init__(self, masks: np.ndarray):
        masks = np.asarray(masks, dtype=np.uint64)
        self._M = np.zeros((max(1024, 2 * len(masks)), masks.shape[1]), dtype=np.uint64)
        self._M[:len(masks)] = masks
        self._area = np.zeros(len(self._M), dtype=np.int64)
        self._area[:len(masks)] = np.bitwise_count(masks).sum(axis=1)
        self.n = len(masks)

    def min_loss(self, mask: np.ndarray) -> float:
        """Smallest IoU loss of ``mask`` (words,) against every indexed mask; inf if empty."""
        if self.n == 0:
            return np.inf
        inter = np.bitwise_count(self._M[:self.n] & mask).sum(axis=1)
        area = int(np.bitwise_count(mask).sum())
        union = self._area[:self.n] + area - inter
        return float((1.0 - inter / union).min())

    def add(self, mask: np.ndarray) -> None:
        if self.n == len(self._M):
            grown = np.zeros((2 * len(self._M), self._M.shape[1]), dtype=np.uint64)
            grown[:self.n] = self._M[:self.n]
            self._M = grown
            self._area = np.concatenate([self._area, np.zeros(len(grown) - len(self._area),
                                                              dtype=np.int64)])
        self._M[self.n] = mask
        self._area[self.n] = int(np.bitwise_count(mask).sum())
        self.n += 1
