"""Numba kernels of `harsim.sensing.occlusion`: occlusion of the 15 joints by the body's own geoms and furniture.

Per frame: the body poses come from `harsim.world._fk_kernels.fk_bodies` (the same
tree walk as `Body.joints_batch`), the geom poses from the bodies' poses and
each geom's fixed offset, then every camera -> joint segment is tested
against every geom with MuJoCo's own ray-primitive formulas (`mju_rayGeom`
of engine_ray.c: sphere, capsule, ellipsoid, cylinder, box, in the geom's
local frame), after a bounding-sphere cull against the segment. Static geoms
(furniture, world poses fixed for all frames) are tested the same way after
the body's own geoms.

The rule is that of `harsim.sensing.raycast.ray_occlusion`: a joint at distance d is
occluded when the ray from the camera crosses the surface of a geom at a
distance < d - margin, geoms that contain the joint (``auto_self``) being
ignored. Small free functions with explicit loops, ``cache=True``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from harsim.world._fk_kernels import CHUNK, fk_bodies, geoms_world

# mjtGeom values.
SPHERE = 2
CAPSULE = 3
ELLIPSOID = 4
CYLINDER = 5
BOX = 6

#: MuJoCo's mjMINVAL: a quadratic with a smaller discriminant is a miss (tangent ray).
MINVAL = 1e-15


class Geoms(NamedTuple):
    """G geoms the rays are cast against (contiguous arrays): the body's own, posed in their bodies' frames
    (their bodies are a separate (G,) array of tree indices), or static ones (furniture), posed in the world."""

    type: np.ndarray     #: (G,) int64 mjtGeom
    pos: np.ndarray      #: (G, 3) position
    mat: np.ndarray      #: (G, 3, 3) rotation
    size: np.ndarray     #: (G, 3) MuJoCo geom size
    rbound: np.ndarray   #: (G,) bounding-sphere radius


@njit(cache=True)
def _quad(a, b, c):
    """Roots of a x^2 + 2 b x + c = 0, (-1, -1) when the discriminant is below MINVAL (MuJoCo's ray_quad)."""
    det = b * b - a * c
    if det < MINVAL:
        return -1.0, -1.0
    det = np.sqrt(det)
    return (-b - det) / a, (-b + det) / a


@njit(cache=True)
def _first(x0, x1):
    """The smaller non-negative root, -1 if none."""
    if x0 >= 0.0:
        return x0
    if x1 >= 0.0:
        return x1
    return -1.0


@njit(cache=True)
def ray_geom(gtype, s0, s1, s2, px, py, pz, vx, vy, vz):
    """Distance along (vx, vy, vz) from (px, py, pz) to the nearest surface crossing, -1 if none.

    Geom-local frame, ``s0 .. s2`` the geom's MuJoCo size; the distance is in
    units of the direction's length. A point inside the geom gives the exit
    distance, as MuJoCo's rays do. Unknown types return -1.
    """
    if gtype == SPHERE:
        a = vx * vx + vy * vy + vz * vz
        b = vx * px + vy * py + vz * pz
        c = px * px + py * py + pz * pz - s0 * s0
        x0, x1 = _quad(a, b, c)
        return _first(x0, x1)
    if gtype == ELLIPSOID:
        i0 = 1.0 / (s0 * s0)
        i1 = 1.0 / (s1 * s1)
        i2 = 1.0 / (s2 * s2)
        a = i0 * vx * vx + i1 * vy * vy + i2 * vz * vz
        b = i0 * vx * px + i1 * vy * py + i2 * vz * pz
        c = i0 * px * px + i1 * py * py + i2 * pz * pz - 1.0
        x0, x1 = _quad(a, b, c)
        return _first(x0, x1)
    if gtype == CAPSULE:
        x = -1.0
        # round side: first root of the infinite cylinder, kept between the flat ends
        a = vx * vx + vy * vy
        b = vx * px + vy * py
        c = px * px + py * py - s0 * s0
        x0, x1 = _quad(a, b, c)
        sol = _first(x0, x1)
        if sol >= 0.0 and abs(pz + sol * vz) <= s1:
            x = sol
        # caps: both roots of each end sphere, on its outer half
        a = vx * vx + vy * vy + vz * vz
        for side in (-1.0, 1.0):
            dz = pz - side * s1
            b = vx * px + vy * py + vz * dz
            c = px * px + py * py + dz * dz - s0 * s0
            x0, x1 = _quad(a, b, c)
            for xx in (x0, x1):
                if xx >= 0.0 and side * (pz + xx * vz) >= s1:
                    if x < 0.0 or xx < x:
                        x = xx
        return x
    if gtype == CYLINDER:
        x = -1.0
        if abs(vz) > MINVAL:
            for side in (-1.0, 1.0):
                sol = (side * s1 - pz) / vz
                if sol >= 0.0:
                    qx = px + sol * vx
                    qy = py + sol * vy
                    if qx * qx + qy * qy <= s0 * s0:
                        if x < 0.0 or sol < x:
                            x = sol
        a = vx * vx + vy * vy
        b = vx * px + vy * py
        c = px * px + py * py - s0 * s0
        x0, x1 = _quad(a, b, c)
        sol = _first(x0, x1)
        if sol >= 0.0 and abs(pz + sol * vz) <= s1:
            if x < 0.0 or sol < x:
                x = sol
        return x
    if gtype == BOX:
        x = -1.0
        for i in range(3):
            if i == 0:
                pi, vi, si, pa, va, sa, pb, vb, sb = px, vx, s0, py, vy, s1, pz, vz, s2
            elif i == 1:
                pi, vi, si, pa, va, sa, pb, vb, sb = py, vy, s1, px, vx, s0, pz, vz, s2
            else:
                pi, vi, si, pa, va, sa, pb, vb, sb = pz, vz, s2, px, vx, s0, py, vy, s1
            if abs(vi) > MINVAL:
                for side in (-1.0, 1.0):
                    sol = (side * si - pi) / vi
                    if sol >= 0.0:
                        if abs(pa + sol * va) <= sa and abs(pb + sol * vb) <= sb:
                            if x < 0.0 or sol < x:
                                x = sol
        return x
    return -1.0


@njit(cache=True)
def contains(gtype, s0, s1, s2, px, py, pz, vx, vy, vz, tol):
    """Whether the geom-local point (px, py, pz) lies in the geom: the ray rule of `ray_occlusion`.

    Inside when a ray along the unit vector (vx, vy, vz) from ``p - tol v``
    and one along -v from ``p + tol v`` both meet the surface: exact for these
    convex primitives when tol = 0; with tol > 0 a point within tol of the geom
    along the line counts as inside, so a point on the surface is inside
    whatever the rounding.
    """
    fwd = ray_geom(gtype, s0, s1, s2, px - tol * vx, py - tol * vy, pz - tol * vz, vx, vy, vz)
    if fwd < 0.0:
        return False
    bwd = ray_geom(gtype, s0, s1, s2, px + tol * vx, py + tol * vy, pz + tol * vz, -vx, -vy, -vz)
    return bwd >= 0.0


@njit(cache=True, inline="always")
def _prepare(gpos, gmat, cx, cy, cz, w, w2, lp):
    """Per geom: centre - camera (w), its squared length (w2) and the camera in the geom's frame (lp)."""
    for g in range(gpos.shape[0]):
        wx = gpos[g, 0] - cx
        wy = gpos[g, 1] - cy
        wz = gpos[g, 2] - cz
        w[g, 0] = wx
        w[g, 1] = wy
        w[g, 2] = wz
        w2[g] = wx * wx + wy * wy + wz * wz
        for i in range(3):
            lp[g, i] = -(gmat[g, 0, i] * wx + gmat[g, 1, i] * wy + gmat[g, 2, i] * wz)


@njit(cache=True, inline="always")
def _segment_hits(ux, uy, uz, d, limit, gmat, w, w2, lp, geom_type, geom_size, geom_rbound, contain_tol, skip):
    """Whether the unit ray (ux, uy, uz) from the camera crosses a geom's surface before ``limit``.

    ``d`` is the joint's distance; a geom that contains the joint is ignored (auto_self), and so is
    every geom g with ``skip[g]`` (the joint's own limbs; ``skip`` may be empty: none).
    """
    has_skip = skip.shape[0] > 0
    for g in range(geom_type.shape[0]):
        if has_skip and skip[g]:
            continue
        # cull: the segment [0, limit) must reach the geom's bounding sphere
        rb = geom_rbound[g]
        tp = w[g, 0] * ux + w[g, 1] * uy + w[g, 2] * uz
        if tp < -rb or tp > limit + rb:
            continue
        if tp < 0.0:
            dist2 = w2[g]
        elif tp > limit:
            ex = w[g, 0] - limit * ux
            ey = w[g, 1] - limit * uy
            ez = w[g, 2] - limit * uz
            dist2 = ex * ex + ey * ey + ez * ez
        else:
            dist2 = w2[g] - tp * tp
        if dist2 > rb * rb:
            continue
        lvx = gmat[g, 0, 0] * ux + gmat[g, 1, 0] * uy + gmat[g, 2, 0] * uz
        lvy = gmat[g, 0, 1] * ux + gmat[g, 1, 1] * uy + gmat[g, 2, 1] * uz
        lvz = gmat[g, 0, 2] * ux + gmat[g, 1, 2] * uy + gmat[g, 2, 2] * uz
        gt = geom_type[g]
        s0, s1, s2 = geom_size[g, 0], geom_size[g, 1], geom_size[g, 2]
        x = ray_geom(gt, s0, s1, s2, lp[g, 0], lp[g, 1], lp[g, 2], lvx, lvy, lvz)
        if x < 0.0 or x >= limit:
            continue
        # auto_self: a geom that contains the joint does not hide it
        if contains(gt, s0, s1, s2, lp[g, 0] + d * lvx, lp[g, 1] + d * lvy, lp[g, 2] + d * lvz,
                    lvx, lvy, lvz, contain_tol):
            continue
        return True
    return False


@njit(cache=True)
def _mask_frames(t0, t1, qpos, tree, site_body, site_pos, geom_body, geoms, static, cams, joints, have_joints,
                 margin, contain_tol, own, out, out_joints):
    """Frames t0 .. t1 - 1 (at most CHUNK) of `occlusion_mask`."""
    geom_type, geom_pos, geom_mat, geom_size, geom_rbound = geoms.type, geoms.pos, geoms.mat, geoms.size, geoms.rbound
    st_type, st_pos, st_mat, st_size, st_rbound = static.type, static.pos, static.mat, static.size, static.rbound
    nb = tree.parent.shape[0]
    ns = site_body.shape[0]
    ng = geom_body.shape[0]
    nst = st_type.shape[0]
    xpos = np.empty((CHUNK, nb, 3))
    xmat = np.empty((CHUNK, nb, 3, 3))
    gpos = np.empty((ng, 3))
    gmat = np.empty((ng, 3, 3))
    w = np.empty((ng, 3))       # geom centre - camera (world)
    w2 = np.empty(ng)
    lp = np.empty((ng, 3))      # camera in the geom's frame
    sw = np.empty((nst, 3))     # the same for the static geoms (furniture)
    sw2 = np.empty(nst)
    slp = np.empty((nst, 3))
    J = np.empty((ns, 3))
    no_skip = np.zeros(0, dtype=np.bool_)
    fk_bodies(qpos, t0, t1, tree, xpos, xmat)
    write_joints = out_joints.shape[0] == qpos.shape[0]
    for t in range(t0, t1):
        k = t - t0
        tc = t if cams.shape[0] > 1 else 0
        cx, cy, cz = cams[tc, 0], cams[tc, 1], cams[tc, 2]
        for s in range(ns):
            if have_joints:
                for i in range(3):
                    J[s, i] = joints[t, s, i]
            else:
                b = site_body[s]
                for i in range(3):
                    J[s, i] = (xpos[k, b, i] + xmat[k, b, i, 0] * site_pos[s, 0]
                               + xmat[k, b, i, 1] * site_pos[s, 1] + xmat[k, b, i, 2] * site_pos[s, 2])
            if write_joints:
                for i in range(3):
                    out_joints[t, s, i] = J[s, i]
        geoms_world(xpos[k], xmat[k], geom_body, geom_pos, geom_mat, gpos, gmat)
        _prepare(gpos, gmat, cx, cy, cz, w, w2, lp)
        if nst > 0 and (t == t0 or cams.shape[0] > 1):
            _prepare(st_pos, st_mat, cx, cy, cz, sw, sw2, slp)
        for j in range(ns):
            vx = J[j, 0] - cx
            vy = J[j, 1] - cy
            vz = J[j, 2] - cz
            d = np.sqrt(vx * vx + vy * vy + vz * vz)
            limit = d - margin
            hit = False
            if d > 1e-9 and limit > 0.0:
                ux = vx / d
                uy = vy / d
                uz = vz / d
                hit = _segment_hits(ux, uy, uz, d, limit, gmat, w, w2, lp, geom_type, geom_size, geom_rbound,
                                    contain_tol, own[j] if own.shape[0] > 0 else no_skip)
                if not hit and nst > 0:
                    hit = _segment_hits(ux, uy, uz, d, limit, st_mat, sw, sw2, slp, st_type, st_size,
                                        st_rbound, contain_tol, no_skip)
            out[t, j] = hit


@njit(cache=True, nogil=True)
def occlusion_mask(qpos, tree, site_body, site_pos, geom_body, geoms, static, cams, joints, have_joints, margin,
                   contain_tol, own, out, out_joints):
    """Self-occlusion mask of every frame of `qpos`, in place.

    qpos (T, nq), tree (`harsim.world._fk_kernels.FKTree`), site_body / site_pos as in
    `harsim.world._fk_kernels.fk_sites`; geom_body (G,) tree index of each geom of ``geoms``
    (`Geoms`, posed in their bodies' frames); ``static`` the `Geoms` of S static geoms (furniture)
    posed in the world (S may be 0); cams (T, 3) or (1, 3) camera
    positions; joints (T, ns, 3) the ray targets when ``have_joints`` (else the
    sites from this kernel's forward kinematics, also written to out_joints
    when it has T rows); margin >= 0; contain_tol >= 0 (see `contains`);
    own (ns, G) bool: joint j never hidden by geom g (its own limbs), or (0, G): no such rule;
    out (T, ns) bool.
    Frames run in chunks of CHUNK; every frame is computed apart, so the caller may run slices of the
    frames in threads (`recognizer.threads`).
    """
    T = qpos.shape[0]
    n = (T + CHUNK - 1) // CHUNK
    for c in range(n):
        t0 = c * CHUNK
        t1 = min(T, t0 + CHUNK)
        _mask_frames(t0, t1, qpos, tree, site_body, site_pos, geom_body, geoms, static, cams, joints, have_joints,
                     margin, contain_tol, own, out, out_joints)
