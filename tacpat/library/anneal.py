"""Simulated annealing of triangle placements on the grid to a target connectivity (paper §III-B).

For each candidate pattern:
  * N is drawn uniformly from [n_min, n_max] and the target connectivity uniformly from
    [N - 2, N] (at least 1);
  * N distinct grid triangles are placed at random;
  * connectivity C = the number of triangles in the largest group of triangles joined through
    shared edges (a graph search over the edge-adjacency graph; triangles touching only at a
    corner are not connected);
  * a move takes one placed triangle to a free grid triangle; with energy E = |C - target| a move
    is accepted if it does not raise E, else with probability exp(-dE / T_k), under linear
    multiplicative cooling T_k = T0 / (1 + a k) (a > 0);
  * annealing stops as soon as C == target, or fails after ``max_steps`` moves.

Every candidate has its own seed and draws all its randomness from ``numpy.random.default_rng(seed)``
up front, so a candidate is reproducible from its seed alone, while the annealing itself runs
vectorised over a batch of candidates (numpy + scipy.sparse.csgraph for the graph search).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from tacpat.library.grid import TriangleGrid

T0 = 2.0          # initial temperature, in units of E (triangles)
COOLING_A = 0.1   # T_k = T0 / (1 + COOLING_A * k)
MAX_STEPS = 400   # moves before a candidate is given up


@dataclass(frozen=True)
class AnnealResult:
    """A batch of annealed candidates (B of them)."""

    selected: np.ndarray        # (B, T) bool: grid triangles in each pattern
    n_triangles: np.ndarray     # (B,) int
    target: np.ndarray          # (B,) int target connectivity
    achieved: np.ndarray        # (B,) int connectivity reached
    steps: np.ndarray           # (B,) int moves made

    @property
    def converged(self) -> np.ndarray:
        return self.achieved == self.target


def largest_component_sizes(grid: TriangleGrid, selected: np.ndarray) -> np.ndarray:
    """Connectivity of each pattern: size of its largest edge-connected group of triangles.

    Parameters
    ----------
    selected : (B, T) bool array

    Returns
    -------
    (B,) int array
    """
    selected = np.asarray(selected, dtype=bool)
    B, T = selected.shape
    if B == 0:
        return np.zeros(0, dtype=np.int64)
    e0, e1 = grid.edge_pairs[:, 0], grid.edge_pairs[:, 1]
    live = selected[:, e0] & selected[:, e1]                     # (B, E)
    b_idx, e_idx = np.nonzero(live)
    rows = b_idx * T + e0[e_idx]
    cols = b_idx * T + e1[e_idx]
    n = B * T
    graph = coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    sel_flat = selected.ravel()
    sizes = np.bincount(labels[sel_flat], minlength=labels.max() + 1)
    comp_size = np.where(sel_flat, sizes[labels], 0).reshape(B, T)
    return comp_size.max(axis=1)


def _nth_true(mask: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Column index of the k-th (0-based) True in each row of ``mask``."""
    csum = np.cumsum(mask, axis=1)
    return np.argmax(csum > k[:, None], axis=1)


def anneal_candidates(grid: TriangleGrid, seeds: np.ndarray, n_min: int, n_max: int,
                      t0: float = T0, cooling_a: float = COOLING_A,
                      max_steps: int = MAX_STEPS) -> AnnealResult:
    """Anneal one candidate pattern per seed (see the module docstring).

    Parameters
    ----------
    grid : TriangleGrid
    seeds : (B,) int array
        One seed per candidate (non-negative, < 2**63).
    n_min, n_max : int
        Range of the number of triangles N (inclusive), 1 <= n_min <= n_max <= grid.n_triangles.
    t0, cooling_a : float
        Cooling schedule T_k = t0 / (1 + cooling_a k), both > 0.
    max_steps : int
        Moves before a candidate is given up (its achieved connectivity then differs from target).
    """
    seeds = np.asarray(seeds, dtype=np.int64)
    B, T = len(seeds), grid.n_triangles
    n_tri = np.empty(B, dtype=np.int64)
    target = np.empty(B, dtype=np.int64)
    selected = np.zeros((B, T), dtype=bool)
    # Per step: which placed triangle, which free triangle, acceptance draw.
    draws = np.empty((B, max_steps, 3))
    for i, s in enumerate(seeds):
        rng = np.random.default_rng(int(s))
        n = int(rng.integers(n_min, n_max + 1))
        n_tri[i] = n
        target[i] = int(rng.integers(max(1, n - 2), n + 1))
        selected[i, rng.choice(T, size=n, replace=False)] = True
        draws[i] = rng.random((max_steps, 3))
    conn = largest_component_sizes(grid, selected)
    energy = np.abs(conn - target)
    steps = np.zeros(B, dtype=np.int64)
    active = np.nonzero(energy > 0)[0]
    n_free = T - n_tri
    for k in range(max_steps):
        if active.size == 0:
            break
        temp = t0 / (1.0 + cooling_a * k)
        u = draws[active, k]
        sel = selected[active]
        src = _nth_true(sel, np.minimum((u[:, 0] * n_tri[active]).astype(np.int64),
                                        n_tri[active] - 1))
        dst = _nth_true(~sel, np.minimum((u[:, 1] * n_free[active]).astype(np.int64),
                                         n_free[active] - 1))
        rows = np.arange(active.size)
        trial = sel.copy()
        trial[rows, src] = False
        trial[rows, dst] = True
        new_conn = largest_component_sizes(grid, trial)
        new_e = np.abs(new_conn - target[active])
        d_e = new_e - energy[active]
        accept = (d_e <= 0) | (u[:, 2] < np.exp(-np.maximum(d_e, 0) / temp))
        acc_rows = active[accept]
        selected[acc_rows] = trial[accept]
        conn[acc_rows] = new_conn[accept]
        energy[acc_rows] = new_e[accept]
        steps[active] += 1
        active = active[energy[active] > 0]
    return AnnealResult(selected, n_tri, target, conn, steps)
