"""The reduced camera system of the projective bundle adjustment (points eliminated).

The damped normal equations [[U, W], [W^T, V]] (cameras, points) with the 3x3 point
blocks V eliminated leave S = U - W V^-1 W^T over the cameras (Triggs et al. 2000,
Sect. 6.1).  S is block-sparse: cameras a and b share a block when some point is seen by
both.  :class:`CameraPairs` forms it from camera-pair blocks; :func:`solve_reduced`
factors it (dense Cholesky while small, SuperLU on its symmetric pattern above).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg

CAMERA_DOF = 11
POINT_DOF = 3

# Unknowns of the reduced camera system up to which it is factored dense (Cholesky, about
# 0.1 s at 1000 on one core); above, it is sparse for a COLMAP model (each image shares
# points with a few neighbours) and SuperLU's fill-reducing factorization is far cheaper
# (4400 unknowns of a 400-image orbit: 4.5 s dense, under 1 s sparse).
DENSE_SOLVE_LIMIT = 1_000


@dataclass(frozen=True)
class CameraPairs:
    """The camera-pair blocks of the reduced camera system and the observation pairs that fill them.

    S = U - sum_j W_j V_j^-1 W_j^T (Triggs et al. 2000, Sect. 6.1): point j adds
    Y_aj W_bj^T (Y = W V^-1, 11x3 blocks) to block (a, b) for every pair of cameras a, b
    of its track.  Only the upper triangle a <= b is formed (S is symmetric); the pairs
    are sorted by block, so that block (a, b) is one GEMM over the stacked 3x11 blocks of
    its common points, (11 x 3c) @ (3c x 11): the cost is sum over points of the track
    length squared / 2, at BLAS speed, never the dense (11 m) x (3 n) size.  Built once
    per BA: the structure does not change.
    """

    first: np.ndarray  # (q,) free observation of camera a of each pair (a <= b), by block
    second: np.ndarray  # (q,) free observation of camera b
    starts: np.ndarray  # (nb + 1,) pairs of block t at starts[t]:starts[t+1]
    block_row: np.ndarray  # (nb,) camera a of each upper block
    block_col: np.ndarray  # (nb,) camera b
    full_order: np.ndarray  # (2 nb - m',) upper blocks then mirrored strict ones, into BSR order
    full_indices: np.ndarray  # BSR column block of each block of the full matrix
    full_indptr: np.ndarray  # (m' + 1,) BSR row pointers
    num_cameras: int

    @staticmethod
    def of(camera: np.ndarray, point: np.ndarray, num_cameras: int, num_points: int) -> CameraPairs:
        """From the free observations' cameras (k',) and points (k',), sorted by (camera, point)."""
        by_point = np.lexsort((camera, point))
        starts = np.searchsorted(point[by_point], np.arange(num_points + 1))
        lengths = np.diff(starts)
        first, second = [], []
        for i in range(int(lengths.max(initial=0))):
            for j in range(i, int(lengths.max(initial=0))):
                long_enough = starts[:-1][lengths > j]
                first.append(by_point[long_enough + i])
                second.append(by_point[long_enough + j])
        first = np.concatenate(first) if first else np.zeros(0, np.int64)
        second = np.concatenate(second) if second else np.zeros(0, np.int64)
        block = camera[first] * num_cameras + camera[second]
        order = np.argsort(block, kind="stable")
        first, second, block = first[order], second[order], block[order]
        heads = np.flatnonzero(np.r_[True, block[1:] != block[:-1]]) if len(block) else np.zeros(0, np.int64)
        rows, cols = block[heads] // num_cameras, block[heads] % num_cameras
        strict = np.flatnonzero(rows != cols)
        full_rows, full_cols = np.r_[rows, cols[strict]], np.r_[cols, rows[strict]]
        full_order = np.lexsort((full_cols, full_rows))
        return CameraPairs(
            first=first, second=second, starts=np.r_[heads, len(first)], block_row=rows, block_col=cols,
            full_order=full_order, full_indices=full_cols[full_order],
            full_indptr=np.searchsorted(full_rows[full_order], np.arange(num_cameras + 1)),
            num_cameras=num_cameras,
        )

    def products(self, Y_t: np.ndarray, W_t: np.ndarray) -> np.ndarray:
        """(nb, d, d) sum over common points of Y_aj W_bj^T per upper block; Y^T, W^T (k', 3, d) contiguous.

        d is the camera's unknowns: 11 for a projective camera, 6 for a metric pose
        (stratified/least_squares.py).
        """
        dof = Y_t.shape[-1]
        blocks = np.empty((len(self.block_row), dof, dof))
        # Gathered block by block: the copies stay in cache (a chunked gather of 10^5 pairs
        # at once was slower, bound by memory traffic), and no (pairs, 3, 11) copy is held.
        for t, (s0, s1) in enumerate(zip(self.starts[:-1], self.starts[1:])):
            A = Y_t[self.first[s0:s1]].reshape(-1, dof)  # (3 c, d)
            np.dot(A.T, W_t[self.second[s0:s1]].reshape(-1, dof), out=blocks[t])
        return blocks

    def reduced_matrix(self, U: np.ndarray, blocks: np.ndarray) -> scipy.sparse.bsr_matrix:
        """(d m', d m') BSR matrix U - (the upper blocks, mirrored below the diagonal); U (m', d, d)."""
        S = -blocks
        diagonal = self.block_row == self.block_col
        S[diagonal] += U[self.block_row[diagonal]]
        full = np.concatenate([S, S[~diagonal].transpose(0, 2, 1)])[self.full_order]
        shape = (blocks.shape[-1] * self.num_cameras,) * 2
        return scipy.sparse.bsr_matrix((full, self.full_indices, self.full_indptr), shape=shape)


def factorize_reduced(S: scipy.sparse.spmatrix) -> Callable[[np.ndarray], np.ndarray]:
    """rhs -> S^-1 rhs (rhs (s,) or (s, r)) for a symmetric positive definite reduced system, factored once.

    LinAlgError if S is singular (dense: not positive definite).
    """
    if S.shape[0] == 0:
        return lambda rhs: np.zeros_like(rhs)
    if S.shape[0] <= DENSE_SOLVE_LIMIT:
        cholesky = scipy.linalg.cho_factor(S.toarray())
        return lambda rhs: scipy.linalg.cho_solve(cholesky, rhs)
    try:
        # Minimum degree on S's (symmetric) pattern: little fill for banded or clustered views.
        factor = scipy.sparse.linalg.splu(S.tocsc(), permc_spec="MMD_AT_PLUS_A")
    except RuntimeError as error:  # SuperLU: "Factor is exactly singular"
        raise np.linalg.LinAlgError(str(error)) from error
    return factor.solve


def solve_reduced(S: scipy.sparse.spmatrix, rhs: np.ndarray) -> np.ndarray:
    """S^-1 rhs for the (symmetric positive definite) reduced camera system; LinAlgError if singular."""
    return factorize_reduced(S)(rhs)


def group_by(index: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Order, starts of the non-empty segments and mask of the seen ids, to sum blocks by ``index``."""
    order = np.argsort(index, kind="stable")
    starts = np.searchsorted(index[order], np.arange(count))
    present = np.diff(np.append(starts, len(order))) > 0
    return order, starts[present], present


def sum_by(blocks: np.ndarray, grouping: tuple[np.ndarray, np.ndarray, np.ndarray], count: int) -> np.ndarray:
    """(count, ...) sums of the per-observation ``blocks`` per camera or point (zeros if unseen)."""
    order, starts, present = grouping
    out = np.zeros((count,) + blocks.shape[1:])
    out[present] = np.add.reduceat(blocks[order], starts, axis=0)
    return out


def sum_rows(blocks: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """(len(rows) - 1, ...) sums of the contiguous segments rows[c]:rows[c+1] of ``blocks``, raveled."""
    out = np.zeros((len(rows) - 1,) + blocks.shape[1:])
    present = np.diff(rows) > 0
    if present.any():
        out[present] = np.add.reduceat(blocks, rows[:-1][present], axis=0)
    return out.ravel()
