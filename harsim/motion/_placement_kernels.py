"""Numba kernels of clip placement (`harsim.motion.motions`): the lowest point of the body's geoms and the
seated legs' bisection, over whole clips.

`lowest_z` bounds each geom from below given its world pose (the numpy
formulas it replaced, in the same order of operations: the same values bit
for bit, as tests/test_placement_kernels.py checks); `seat_bisect` is
``motions._seat_legs``'s search for the smallest change of one leg that
brings its sole to the floor, every selected frame at once, on the forward
kinematics of that leg's bodies from the moved joint's body down
(`harsim.world._fk_kernels.fk_frame_from`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from harsim.world import _fk_kernels as fk

# mjtGeom values (the types the humanoid uses, and the cylinder).
SPHERE = 2
CAPSULE = 3
ELLIPSOID = 4
CYLINDER = 5
BOX = 6


@njit(cache=True)
def geom_bottom(gtype, sz, pz, r0, r1, r2):
    """Lowest world z of one geom at height ``pz`` whose local axes have world z ``r0, r1, r2``; nan for a
    type without a bound here (the caller rejects those before)."""
    if gtype == CAPSULE:
        e = abs(r2) * sz[1] + sz[0]
    elif gtype == SPHERE:
        e = sz[0]
    elif gtype == ELLIPSOID:
        a, b, c = r0 * sz[0], r1 * sz[1], r2 * sz[2]
        e = math.sqrt(a * a + b * b + c * c)       # numpy's sum over 3: left to right
    elif gtype == BOX:
        e = abs(r0) * sz[0] + abs(r1) * sz[1] + abs(r2) * sz[2]
    elif gtype == CYLINDER:
        e = abs(r2) * sz[1] + math.sqrt(max(0.0, 1 - r2 * r2)) * sz[0]
    else:
        e = np.nan
    return pz - e


@njit(cache=True)
def lowest_z(gtype, size, which, xpos, xmat, out):
    """out (T, len(which)): lowest world z of the geoms ``which`` (indices into the G geoms); gtype (G,) int64,
    size (G, 3), xpos (T, G, 3), xmat (T, G, 3, 3)."""
    for t in range(xpos.shape[0]):
        for k in range(which.shape[0]):
            g = which[k]
            out[t, k] = geom_bottom(gtype[g], size[g], xpos[t, g, 2], xmat[t, g, 2, 0], xmat[t, g, 2, 1],
                                    xmat[t, g, 2, 2])


@njit(cache=True)
def seat_bisect(qs, sel, raise_knee, hip, knee, ankle, lo, hi, top, steps, tree, foot_body, foot_pos, foot_mat,
                foot_type, foot_size, out):
    """out (len(sel),): the smallest change of one leg, found by ``steps`` bisections in [0, top], that
    brings the sole of frames ``qs[sel]`` to the floor: with ``raise_knee`` hip and knee flex together
    while the sole is below the floor, else the ankle flexes (toes down) while it is above it.

    ``tree`` (`harsim.world._fk_kernels.FKTree`) is the foot geom's `harsim.world.body.GeomPoses` tree;
    ``foot_*`` its one geom.
    """
    nb = tree.parent.shape[0]
    nq = qs.shape[1]
    row = np.empty(nq)
    xpos = np.empty((nb, 3))
    xmat = np.empty((nb, 3, 3))
    rloc = np.empty((3, 3))
    tmp = np.empty((3, 3))
    anchor = np.empty(3)
    gpos = np.empty((1, 3))
    gmat = np.empty((1, 3, 3))
    # the first body that the search moves (the hip's, or the ankle's): the bodies before it keep their
    # poses from the one whole-tree pass of each frame (the same values: the same operations on the same inputs)
    moved = hip if raise_knee else ankle
    root = np.int64(0)      # not the literal 0: one compilation of fk_frame_from for both of its calls
    b0 = nb
    for b in range(nb):
        for j in range(tree.jnt_start[b], tree.jnt_start[b] + tree.jnt_count[b]):
            if tree.jnt_qadr[j] == moved:
                b0 = min(b0, b)
    for k in range(sel.shape[0]):
        src = qs[sel[k]]
        for i in range(nq):
            row[i] = src[i]
        fk.fk_frame_from(row, root, tree, xpos, xmat, rloc, tmp, anchor)
        a, b = 0.0, top
        for _ in range(steps):
            mid = 0.5 * (a + b)
            if raise_knee:
                row[hip] = min(max(src[hip] + mid, lo[hip]), hi[hip])
                row[knee] = min(max(src[knee] + mid, lo[knee]), hi[knee])
            else:
                row[ankle] = min(max(src[ankle] - mid, lo[ankle]), hi[ankle])
            fk.fk_frame_from(row, b0, tree, xpos, xmat, rloc, tmp, anchor)
            fk.geoms_world(xpos, xmat, foot_body, foot_pos, foot_mat, gpos, gmat)
            h = geom_bottom(foot_type, foot_size, gpos[0, 2], gmat[0, 2, 0], gmat[0, 2, 1], gmat[0, 2, 2])
            more = (h < 0.0) if raise_knee else (h > 0.0)
            if more:
                a = mid
            else:
                b = mid
        out[k] = b
