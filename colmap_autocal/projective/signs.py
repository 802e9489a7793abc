"""Signs of cameras and points that make projective depths positive (Hartley 1998).

P_i X_j = w_ij x_ij holds for every sign of P_i and X_j; a reconstruction of a scene in
front of its cameras has signs s_i, t_j with s_i t_j w_ij > 0 for every observation.
"""

from __future__ import annotations

import numpy as np


def projective_depths(cameras: np.ndarray, points: np.ndarray, obs_image: np.ndarray, obs_point: np.ndarray) -> np.ndarray:
    """(k,) w_ij = (P_i X_j)_3 of every observation; ``cameras`` (m, 3, 4), ``points`` (n, 4), x = (u, v, 1)."""
    return np.einsum("kj,kj->k", cameras[obs_image, 2, :], points[obs_point])


def majority_signs(
    depths: np.ndarray, obs_image: np.ndarray, obs_point: np.ndarray, num_images: int, num_points: int
) -> tuple[np.ndarray, np.ndarray]:
    """Signs s (m,), t (n,) in {-1, 0, +1} with s_0 = +1 that agree with most depths (k,).

    Propagated through the visibility graph by majority vote, so a single wrong depth
    cannot flip a whole component.  0 marks an image or point not reached from the first
    image, or whose votes tie.
    """
    w = np.sign(depths)
    s, t = np.zeros(num_images), np.zeros(num_points)
    s[0] = 1.0
    while True:
        known = s[obs_image] != 0
        votes = np.zeros(num_points)
        np.add.at(votes, obs_point[known], s[obs_image[known]] * w[known])
        new_t = (t == 0) & (votes != 0)
        t[new_t] = np.sign(votes[new_t])
        known = t[obs_point] != 0
        votes = np.zeros(num_images)
        np.add.at(votes, obs_image[known], t[obs_point[known]] * w[known])
        new_s = (s == 0) & (votes != 0)
        s[new_s] = np.sign(votes[new_s])
        if not (new_t.any() or new_s.any()):
            return s, t


def wrong_side(
    depths: np.ndarray, obs_image: np.ndarray, obs_point: np.ndarray, num_images: int, num_points: int
) -> np.ndarray:
    """(k,) mask of the observations no sign choice puts in front: against the majority, tied or unreached."""
    s, t = majority_signs(depths, obs_image, obs_point, num_images, num_points)
    return s[obs_image] * t[obs_point] * np.sign(depths) <= 0
