"""Problem 6 of Heller, Havlena, Pajdla (PAMI 2016), Sect. 6: the L2 polish of a feasible cube's t'.

It only serves the upper bound (a better candidate for eps_min), never the pruning.
"""

from __future__ import annotations

import numpy as np

REFINE_ITERATIONS = 8  # Levenberg-Marquardt steps of Problem 6


def refine_translations(
    motion: np.ndarray, bounds: np.ndarray, g: np.ndarray, h: np.ndarray, c_hat: np.ndarray, t_prime: np.ndarray
) -> np.ndarray:
    """Problem 6 for K cubes at once: min over t' of sum asin(c_hat . t_hat)^2 at each centre rotation.

    Levenberg-Marquardt with one damping per cube; t_A_i = G_i t' + h_i with
    G_i = R_bar (R_B_i - I), h_i = R_bar t_B_i; ``motion`` (M,) each correspondence's motion,
    sorted, ``bounds`` (n + 1,) where each motion's correspondences start.  Shapes: g (K, n, 3, 3),
    h (K, n, 3), c_hat (K, M, 3), t_prime (K, 3).
    """

    def evaluate(tp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        t = (np.einsum("knij,kj->kni", g, tp) + h)[:, motion]
        norm = np.linalg.norm(t, axis=2, keepdims=True)
        t_hat = t / np.maximum(norm, 1e-300)
        s = np.clip(np.sum(c_hat * t_hat, axis=2), -1 + 1e-12, 1 - 1e-12)
        r = np.arcsin(s)
        return r, t_hat, norm[..., 0] * np.sqrt(1 - s * s), np.sum(r * r, axis=1)

    damping = np.full(len(t_prime), 1e-3)
    r, t_hat, scale, cost = evaluate(t_prime)
    active = np.ones(len(t_prime), bool)
    jac = np.empty_like(c_hat)
    for _ in range(REFINE_ITERATIONS):
        grad_t = (c_hat - np.sum(c_hat * t_hat, axis=2, keepdims=True) * t_hat) / np.maximum(scale, 1e-300)[..., None]
        for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
            jac[:, a:b] = grad_t[:, a:b] @ g[:, i]  # rows grad_t^T G_i of motion i
        jtj = jac.transpose(0, 2, 1) @ jac
        jtr = (jac.transpose(0, 2, 1) @ r[..., None])[..., 0]
        diag = np.einsum("kii->ki", jtj) + 1e-12
        system = jtj + damping[:, None, None] * np.einsum("ki,ij->kij", diag, np.eye(3))
        step = -np.linalg.solve(system, jtr[..., None])[..., 0]
        r_new, t_hat_new, scale_new, cost_new = evaluate(t_prime + step)
        better = active & (cost_new < cost)
        t_prime = np.where(better[:, None], t_prime + step, t_prime)
        r = np.where(better[:, None], r_new, r)
        t_hat = np.where(better[:, None, None], t_hat_new, t_hat)
        scale = np.where(better[:, None], scale_new, scale)
        active &= ~better | (cost - cost_new > 1e-10 * cost)
        cost = np.where(better, cost_new, cost)
        damping = np.where(better, np.maximum(damping / 10, 1e-9), damping * 10)
        active &= damping < 1e8
        if not np.any(active):
            break
    return t_prime
