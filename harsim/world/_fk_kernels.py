"""Numba kernels for batch forward kinematics (used by `harsim.world.body.Body.joints_batch`).

`fk_bodies` computes the world poses of the tree's bodies over a range of
frames: the one tree walk, which `fk_sites` (site positions, for
`Body.joints_batch`), `geom_poses` (geom poses, for `harsim.world.body.GeomPoses`)
and `harsim.sensing._occlusion_kernels` build on.

The kinematic tree reaches the kernels as one structure, an `FKTree` (a NamedTuple of flat
arrays extracted from a compiled `mujoco.MjModel`, built by `harsim.world.body.KinematicTree`;
numba compiles a NamedTuple of arrays as plain arguments); the arithmetic follows
MuJoCo's `mj_kinematics` step by step (free joint: position and normalised
quaternion straight from qpos; otherwise parent frame * body offset, then each
joint of the body in order, rotating about its anchor), with rotation matrices
in place of quaternions.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

# mjtJoint values.
FREE = 0
BALL = 1
SLIDE = 2
HINGE = 3


class FKTree(NamedTuple):
    """A kinematic tree as the kernels take it (nb bodies in topological order, parents first; nj joints;
    int arrays int64, float arrays float64, all contiguous)."""

    parent: np.ndarray      #: (nb,) index of the parent in this tree, -1 for the world
    body_pos: np.ndarray    #: (nb, 3) offset from the parent (the model's body_pos)
    body_mat: np.ndarray    #: (nb, 3, 3) rotation from the parent (the model's body_quat)
    jnt_start: np.ndarray   #: (nb,) first joint of the body: its joints are jnt_start[b] .. + jnt_count[b]
    jnt_count: np.ndarray   #: (nb,) number of joints of the body
    jnt_type: np.ndarray    #: (nj,) mjtJoint
    jnt_axis: np.ndarray    #: (nj, 3) axis in the body's frame
    jnt_pos: np.ndarray     #: (nj, 3) anchor in the body's frame
    jnt_qadr: np.ndarray    #: (nj,) first qpos index
    qpos0: np.ndarray       #: (nq,) the reference configuration (hinge and slide angles are relative to it)


@njit(cache=True)
def quat_to_mat(w, x, y, z, out):
    """Unit rotation matrix of quaternion (w, x, y, z), normalised first."""
    n = np.sqrt(w * w + x * x + y * y + z * z)
    if n < 1e-15:
        w, x, y, z = 1.0, 0.0, 0.0, 0.0
    else:
        w /= n
        x /= n
        y /= n
        z /= n
    out[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    out[0, 1] = 2.0 * (x * y - w * z)
    out[0, 2] = 2.0 * (x * z + w * y)
    out[1, 0] = 2.0 * (x * y + w * z)
    out[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    out[1, 2] = 2.0 * (y * z - w * x)
    out[2, 0] = 2.0 * (x * z - w * y)
    out[2, 1] = 2.0 * (y * z + w * x)
    out[2, 2] = 1.0 - 2.0 * (x * x + y * y)


@njit(cache=True)
def axis_angle_to_mat(ax, ay, az, angle, out):
    """Rotation matrix of `angle` about the unit axis (ax, ay, az) (Rodrigues)."""
    c = np.cos(angle)
    s = np.sin(angle)
    t = 1.0 - c
    out[0, 0] = c + t * ax * ax
    out[0, 1] = t * ax * ay - s * az
    out[0, 2] = t * ax * az + s * ay
    out[1, 0] = t * ay * ax + s * az
    out[1, 1] = c + t * ay * ay
    out[1, 2] = t * ay * az - s * ax
    out[2, 0] = t * az * ax - s * ay
    out[2, 1] = t * az * ay + s * ax
    out[2, 2] = c + t * az * az


@njit(cache=True)
def matmul_inplace(a, b, tmp):
    """a <- a @ b for 3x3 matrices (tmp is scratch)."""
    for i in range(3):
        for j in range(3):
            tmp[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]
    for i in range(3):
        for j in range(3):
            a[i, j] = tmp[i, j]


@njit(cache=True)
def place_body(b, p, body_pos, body_mat, xpos, xmat):
    """Body ``b``'s frame before its joints: its parent ``p``'s pose composed with
    the body's fixed offset (the world frame when ``p < 0``); written to xpos[b], xmat[b]."""
    if p < 0:
        for i in range(3):
            xpos[b, i] = body_pos[b, i]
            for k in range(3):
                xmat[b, i, k] = body_mat[b, i, k]
    else:
        for i in range(3):
            xpos[b, i] = (xpos[p, i] + xmat[p, i, 0] * body_pos[b, 0]
                          + xmat[p, i, 1] * body_pos[b, 1] + xmat[p, i, 2] * body_pos[b, 2])
        for i in range(3):
            for k in range(3):
                xmat[b, i, k] = (xmat[p, i, 0] * body_mat[b, 0, k] + xmat[p, i, 1] * body_mat[b, 1, k]
                                 + xmat[p, i, 2] * body_mat[b, 2, k])


@njit(cache=True)
def fk_bodies(qpos, t0, t1, tree, xpos_out, xmat_out):
    """World poses of the bodies of ``tree`` (an `FKTree`) for frames ``t0 .. t1 - 1`` of `qpos`.

    xpos_out : (>= t1 - t0, nb, 3), xmat_out : (>= t1 - t0, nb, 3, 3) float64: row ``t - t0`` receives
    frame t (body origins and orientations), written in place. Callers that need
    poses per frame (`fk_sites`, `harsim.sensing._occlusion_kernels`) run it over chunks
    of frames, which keeps the scratch small and the call overhead negligible.
    """
    rloc = np.zeros((3, 3))
    tmp = np.zeros((3, 3))
    anchor = np.zeros(3)
    root = np.int64(0)      # not the literal 0: fk_frame_from is compiled once, for every caller
    for t in range(t0, t1):
        fk_frame_from(qpos[t], root, tree, xpos_out[t - t0], xmat_out[t - t0], rloc, tmp, anchor)


@njit(cache=True)
def fk_frame_from(q, b0, tree, xpos, xmat, rloc, tmp, anchor):
    """One frame's body poses of ``tree`` (an `FKTree`) from body ``b0`` on (xpos (nb, 3), xmat (nb, 3, 3),
    in place); the bodies
    before ``b0`` must hold this frame's poses already (parents come first). ``rloc``, ``tmp`` (3, 3) and
    ``anchor`` (3,) are scratch. With ``b0 = 0`` the whole tree (`fk_bodies`)."""
    parent, body_pos, body_mat = tree.parent, tree.body_pos, tree.body_mat
    jnt_start, jnt_count, jnt_type, jnt_axis = tree.jnt_start, tree.jnt_count, tree.jnt_type, tree.jnt_axis
    jnt_pos, jnt_qadr, qpos0 = tree.jnt_pos, tree.jnt_qadr, tree.qpos0
    nb = parent.shape[0]
    for b in range(b0, nb):
        j0 = jnt_start[b]
        nj = jnt_count[b]
        if nj == 1 and jnt_type[j0] == FREE:
            a = jnt_qadr[j0]
            xpos[b, 0] = q[a]
            xpos[b, 1] = q[a + 1]
            xpos[b, 2] = q[a + 2]
            quat_to_mat(q[a + 3], q[a + 4], q[a + 5], q[a + 6], xmat[b])
            continue
        place_body(b, parent[b], body_pos, body_mat, xpos, xmat)
        for j in range(j0, j0 + nj):
            jt = jnt_type[j]
            a = jnt_qadr[j]
            if jt == SLIDE:
                d = q[a] - qpos0[a]
                for i in range(3):
                    xpos[b, i] += d * (xmat[b, i, 0] * jnt_axis[j, 0] + xmat[b, i, 1] * jnt_axis[j, 1]
                                       + xmat[b, i, 2] * jnt_axis[j, 2])
                continue
            # hinge or ball: rotate about the joint anchor
            for i in range(3):
                anchor[i] = (xpos[b, i] + xmat[b, i, 0] * jnt_pos[j, 0] + xmat[b, i, 1] * jnt_pos[j, 1]
                             + xmat[b, i, 2] * jnt_pos[j, 2])
            if jt == HINGE:
                axis_angle_to_mat(jnt_axis[j, 0], jnt_axis[j, 1], jnt_axis[j, 2], q[a] - qpos0[a], rloc)
            else:
                quat_to_mat(q[a], q[a + 1], q[a + 2], q[a + 3], rloc)
            matmul_inplace(xmat[b], rloc, tmp)
            for i in range(3):
                xpos[b, i] = anchor[i] - (xmat[b, i, 0] * jnt_pos[j, 0] + xmat[b, i, 1] * jnt_pos[j, 1]
                                          + xmat[b, i, 2] * jnt_pos[j, 2])


#: Frames per `fk_bodies` call in the batch kernels.
CHUNK = 64


@njit(cache=True)
def fk_sites(qpos, tree, site_body, site_pos, out):
    """World positions of sites for every frame of `qpos`.

    Parameters (all contiguous)
    ----------
    qpos : (T, nq) float64
    tree : `FKTree`
    site_body : (ns,) int64 (index into this tree), site_pos : (ns, 3)
    out : (T, ns, 3) float64, written in place
    """
    nb = tree.parent.shape[0]
    ns = site_body.shape[0]
    T = qpos.shape[0]
    xpos = np.zeros((CHUNK, nb, 3))
    xmat = np.zeros((CHUNK, nb, 3, 3))
    for t0 in range(0, T, CHUNK):
        t1 = min(T, t0 + CHUNK)
        fk_bodies(qpos, t0, t1, tree, xpos, xmat)
        for t in range(t0, t1):
            k = t - t0
            for s in range(ns):
                b = site_body[s]
                for i in range(3):
                    out[t, s, i] = (xpos[k, b, i] + xmat[k, b, i, 0] * site_pos[s, 0]
                                    + xmat[k, b, i, 1] * site_pos[s, 1] + xmat[k, b, i, 2] * site_pos[s, 2])


@njit(cache=True)
def geoms_world(xpos, xmat, geom_body, geom_pos, geom_mat, gpos, gmat):
    """World poses of the geoms from their bodies' poses (one frame)."""
    for g in range(geom_body.shape[0]):
        b = geom_body[g]
        for i in range(3):
            gpos[g, i] = (xpos[b, i] + xmat[b, i, 0] * geom_pos[g, 0] + xmat[b, i, 1] * geom_pos[g, 1]
                          + xmat[b, i, 2] * geom_pos[g, 2])
            for k in range(3):
                gmat[g, i, k] = (xmat[b, i, 0] * geom_mat[g, 0, k] + xmat[b, i, 1] * geom_mat[g, 1, k]
                                 + xmat[b, i, 2] * geom_mat[g, 2, k])


@njit(cache=True)
def geom_poses(qpos, tree, geom_body, geom_pos, geom_mat, gpos_out, gmat_out):
    """World poses of the geoms for every frame: gpos_out (T, G, 3), gmat_out (T, G, 3, 3), in place."""
    T = qpos.shape[0]
    nb = tree.parent.shape[0]
    xpos = np.empty((CHUNK, nb, 3))
    xmat = np.empty((CHUNK, nb, 3, 3))
    for t0 in range(0, T, CHUNK):
        t1 = min(T, t0 + CHUNK)
        fk_bodies(qpos, t0, t1, tree, xpos, xmat)
        for t in range(t0, t1):
            geoms_world(xpos[t - t0], xmat[t - t0], geom_body, geom_pos, geom_mat, gpos_out[t], gmat_out[t])
