"""Mesh facts the scene edits and the renderer share: which geom groups are drawn, and the decimation of
visual-only meshes (scene.py's `render_faces` edit, and the distractor objects of scene_distractors.py)."""
from __future__ import annotations

import mujoco
import numpy as np

# robosuite renders geom groups 1 (visual) and 2; group 0 holds the collision geoms.
VISUAL_GROUPS = (1, 2)


# ---------------------------------------------------------------------------------------------
# Mesh decimation (vertex clustering: robust on the unwelded scanned meshes, keeps texture coords)
# ---------------------------------------------------------------------------------------------

def _cluster(v: np.ndarray, f: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    cells = np.floor((v - v.min(0)) / cell).astype(np.int64)
    dims = cells.max(0) + 1
    keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]  # 1-D keys: np.unique(axis=0) is slow
    _, inv = np.unique(keys, return_inverse=True)
    inv = inv.reshape(-1)
    nc = int(inv.max()) + 1
    centers = np.zeros((nc, 3))
    np.add.at(centers, inv, v)
    centers /= np.bincount(inv, minlength=nc)[:, None]
    g = inv[f]
    ok = (g[:, 0] != g[:, 1]) & (g[:, 1] != g[:, 2]) & (g[:, 0] != g[:, 2])
    idx = np.flatnonzero(ok)
    tri = np.sort(g[idx], axis=1).astype(np.int64)
    _, first = np.unique((tri[:, 0] * nc + tri[:, 1]) * nc + tri[:, 2], return_index=True)
    keep = idx[np.sort(first)]
    return centers, g[keep], keep


def decimate(v: np.ndarray, f: np.ndarray, target_faces: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertex clustering with the grid cell found by bisection: (vertices, faces, kept face indices)."""
    if len(f) <= target_faces:
        return v, f, np.arange(len(f))
    lo, hi = 0.0, float(np.ptp(v, axis=0).max())
    best = None
    for _ in range(24):
        cell = 0.5 * (lo + hi)
        out = _cluster(v, f, cell)
        if len(out[1]) > target_faces:
            lo = cell
        else:
            hi, best = cell, out
    if best is None:
        best = _cluster(v, f, hi)
    # Drop vertices that no face uses any more.
    centers, faces, keep = best
    used, remap = np.unique(faces, return_inverse=True)
    return centers[used], remap.reshape(faces.shape).astype(np.int32), keep


def _visual_only_meshes(m: mujoco.MjModel) -> set[int]:
    col, vis = set(), set()
    for g in range(m.ngeom):
        if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        (col if (m.geom_contype[g] or m.geom_conaffinity[g]) else vis).add(int(m.geom_dataid[g]))
    return vis - col


def decimate_meshes(spec: mujoco.MjSpec, m: mujoco.MjModel, target: int) -> None:
    for mid in sorted(_visual_only_meshes(m)):
        nf = int(m.mesh_facenum[mid])
        if nf <= target:
            continue
        va, nv, fa = m.mesh_vertadr[mid], m.mesh_vertnum[mid], m.mesh_faceadr[mid]
        v = m.mesh_vert[va:va + nv].astype(np.float64)
        f = m.mesh_face[fa:fa + nf]
        # Compiled vertices live in the mesh's inertial frame; the spec wants the asset's own frame.
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, m.mesh_quat[mid])
        v = v @ rot.reshape(3, 3).T + m.mesh_pos[mid]
        v2, f2, keep = decimate(v, f, target)
        mesh = spec.mesh(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_MESH, mid))
        mesh.file = ""
        mesh.scale = [1.0, 1.0, 1.0]
        mesh.uservert = v2.astype(np.float32).ravel().tolist()
        mesh.userface = f2.ravel().tolist()
        mesh.usernormal = []
        mesh.userfacenormal = []
        ta, tn = m.mesh_texcoordadr[mid], m.mesh_texcoordnum[mid]
        if ta >= 0 and tn > 0:
            ftc = m.mesh_facetexcoord[fa:fa + nf][keep]
            used, remap = np.unique(ftc, return_inverse=True)
            mesh.usertexcoord = m.mesh_texcoord[ta:ta + tn][used].ravel().tolist()
            mesh.userfacetexcoord = remap.reshape(ftc.shape).ravel().tolist()
        else:
            mesh.usertexcoord = []
            mesh.userfacetexcoord = []
