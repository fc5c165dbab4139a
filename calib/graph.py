"""The camera graph of a calibration session and the initial rig poses it gives.

Cameras are nodes ``0..n-1``; two cameras are linked by as many board poses as both
saw (weight ``W[a, b]``, an ``(n, n)`` int array).  A maximum-weight spanning tree
rooted at camera 0 chains per-camera board poses (camera-from-board ``(R (3, 3),
t (3,) mm)``) into world-to-camera poses with camera 0 at the origin, and every board
pose into a world-from-board pose.
"""

from __future__ import annotations

import numpy as np

from capture_pipeline.geometry.rotation import rotation_mean


def camera_graph(n_cams: int, seen: dict[int, set]) -> np.ndarray:
    """``seen[c]`` = board pose ids camera ``c`` detected -> ``(n, n)`` shared-pose counts."""
    W = np.zeros((n_cams, n_cams), dtype=np.int64)
    for a in range(n_cams):
        for b in range(a + 1, n_cams):
            W[a, b] = W[b, a] = len(seen.get(a, set()) & seen.get(b, set()))
    return W


def spanning_tree(W: np.ndarray, root: int = 0) -> tuple[np.ndarray, list[int]]:
    """Maximum-weight spanning tree (Prim).  Returns ``parent (n,)`` (-1 for the root and
    for unreachable cameras) and the list of cameras not connected to ``root``."""
    n = len(W)
    parent = -np.ones(n, dtype=np.int64)
    best = np.full(n, -1, dtype=np.int64)
    in_tree = np.zeros(n, dtype=bool)
    in_tree[root] = True
    best[:] = np.where(W[root] > 0, W[root], -1)
    parent[W[root] > 0] = root
    parent[root] = -1
    while True:
        cand = np.where(~in_tree & (best > 0))[0]
        if not len(cand):
            break
        k = cand[np.argmax(best[cand])]
        in_tree[k] = True
        better = ~in_tree & (W[k] > best)
        best[better] = W[k][better]
        parent[better] = k
    missing = [int(i) for i in np.where(~in_tree)[0]]
    parent[~in_tree] = -1
    return parent, missing


def relative_pose(poses_a: dict, poses_b: dict) -> tuple[np.ndarray, np.ndarray]:
    """Camera-b-from-camera-a from board poses both saw (``{pose: (R, t)}`` each):
    ``T_ba = T_b,p  T_a,p^-1``, averaged (rotation mean, median translation)."""
    Rs, ts = [], []
    for p in sorted(set(poses_a) & set(poses_b)):
        Ra, ta = poses_a[p]
        Rb, tb = poses_b[p]
        R = Rb @ Ra.T
        Rs.append(R)
        ts.append(tb - R @ ta)
    R = rotation_mean(Rs)
    return R, np.median(np.array(ts), axis=0)


def chain_extrinsics(parent: np.ndarray, board_poses: dict[int, dict], root: int = 0
                     ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """World-to-camera ``(R, t)`` of every tree camera, the world being camera ``root``'s
    frame, by composing relative poses from the root down the tree."""
    out = {root: (np.eye(3), np.zeros(3))}
    children: dict[int, list[int]] = {}
    for c, p in enumerate(parent):
        if p >= 0:
            children.setdefault(int(p), []).append(c)
    stack = [root]
    while stack:
        a = stack.pop()
        Ra, ta = out[a]
        for b in children.get(a, []):
            Rba, tba = relative_pose(board_poses[a], board_poses[b])
            out[b] = (Rba @ Ra, Rba @ ta + tba)
            stack.append(b)
    return out


def board_world_poses(extr: dict[int, tuple], board_poses: dict[int, dict]
                      ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """World-from-board ``(R, t)`` per board pose, averaged over the cameras that saw it."""
    acc: dict[int, tuple[list, list]] = {}
    for c, poses in board_poses.items():
        if c not in extr:
            continue
        Rc, tc = extr[c]
        for p, (Rcp, tcp) in poses.items():
            R = Rc.T @ Rcp
            t = Rc.T @ (tcp - tc)
            acc.setdefault(p, ([], []))
            acc[p][0].append(R)
            acc[p][1].append(t)
    return {p: (rotation_mean(Rs), np.median(np.array(ts), axis=0)) for p, (Rs, ts) in acc.items()}
