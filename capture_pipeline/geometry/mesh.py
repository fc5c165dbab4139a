"""Triangle-mesh operators: vertex normals, the cotangent Laplacian, ARAP deformation.

Meshes are ``vertices (V, 3)`` (mm) and ``faces (F, 3)`` vertex indices, counter-
clockwise seen from outside.  The Laplacian and ARAP go through libigl (``import igl``,
2.6): :func:`cotmatrix` is libigl's ``cotmatrix`` (Pinkall & Polthier 1993; Meyer et al.
2003), ARAP is Sorkine & Alexa, "As-rigid-as-possible surface modeling", SGP 2007
(libigl's ``arap_precomputation`` / ``arap_solve``, spokes-and-rims energy by default).
"""

from __future__ import annotations

import numpy as np


def _mesh(name: str, vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"{name}: expected vertices (V, 3) and faces (F, 3), got "
                         f"{v.shape} and {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"{name}: face indices must lie in [0, {len(v)}), found "
                         f"[{f.min()}, {f.max()}]")
    return v, f


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(V, 3)`` float32 (outward for CCW faces)."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"vertex_normals: expected vertices (V, 3) and faces (F, 3), got "
                         f"{v.shape} and {f.shape}")
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    return n.astype(np.float32)


def cotmatrix(vertices: np.ndarray, faces: np.ndarray):
    """Cotangent Laplacian, ``(V, V)`` scipy.sparse CSC float64:
    ``L[i, j] = (cot a_ij + cot b_ij) / 2`` for an edge ij (the angles opposite it),
    ``L[i, i] = -sum_j L[i, j]``; negative semi-definite, rows sum to 0, so
    ``L @ f`` is 0 at interior vertices of a flat mesh for a linear ``f`` (not
    area-normalised: divide by the mass matrix for the pointwise Laplace-Beltrami)."""
    import igl  # libigl loads a large extension: imported when used

    v, f = _mesh("cotmatrix", vertices, faces)
    return igl.cotmatrix(v, f)


class ARAP:
    """As-rigid-as-possible deformation of a rest mesh with vertices ``handles (b,)``
    constrained: ``ARAP(rest, faces, handles).solve(targets (b, 3), initial (V, 3))``
    -> ``(V, 3)`` deformed vertices.  The factorisation is done once here (about 1.3 s
    for an 11k-vertex face), each solve is a few local/global iterations
    (``max_iter``, libigl's default 10)."""

    def __init__(self, rest: np.ndarray, faces: np.ndarray, handles: np.ndarray, max_iter: int = 10):
        import igl

        self.rest, self.faces = _mesh("ARAP", rest, faces)
        h = np.asarray(handles)
        if h.ndim != 1 or not np.issubdtype(h.dtype, np.integer) or (h.size and (
                h.min() < 0 or h.max() >= len(self.rest))) or len(np.unique(h)) != h.size:
            raise ValueError(f"ARAP: handles must be distinct vertex indices (b,) in [0, {len(self.rest)}), "
                             f"got shape {h.shape} dtype {h.dtype}")
        self.handles = h.astype(np.int32)
        self._data = igl.ARAPData()
        self._data.max_iter = int(max_iter)
        igl.arap_precomputation(self.rest, self.faces, 3, self.handles, self._data)
        self._igl = igl

    def solve(self, targets: np.ndarray, initial: np.ndarray | None = None) -> np.ndarray:
        """``targets (b, 3)`` positions of the handles, ``initial (V, 3)`` the starting
        guess (the rest mesh when None) -> ``(V, 3)`` float64."""
        bc = np.ascontiguousarray(targets, dtype=np.float64)
        if bc.shape != (len(self.handles), 3):
            raise ValueError(f"ARAP.solve: targets must be ({len(self.handles)}, 3), got {bc.shape}")
        U = self.rest if initial is None else np.ascontiguousarray(initial, dtype=np.float64)
        if U.shape != self.rest.shape:
            raise ValueError(f"ARAP.solve: initial must be {self.rest.shape}, got {U.shape}")
        return self._igl.arap_solve(bc, self._data, U)
