"""The MuJoCo ray caster of self-occlusion: `ray_occlusion`, one ``mj_multiRay`` per frame.

The reference that `harsim.sensing.occlusion.BodyOcclusion` (analytic ray casts in
numba, what datasets and scenarios use) is tested and benchmarked against
(`tests/test_occlusion.py`, `bench/generate.py`'s per-frame loop); also a way to
check occlusion against any MuJoCo model.
"""

from __future__ import annotations

import numpy as np

from harsim.checks import check_real

__all__ = ["ray_occlusion"]

def _per_joint_sets(name: str, value, n_joints: int) -> list[frozenset[int]]:
    if value is None:
        return [frozenset() for _ in range(n_joints)]
    items = list(value)
    if len(items) != n_joints:
        raise ValueError(f"ray_occlusion: {name} must have one collection of ids per joint ({n_joints}), "
                         f"got {len(items)}")
    out = []
    for j, s in enumerate(items):
        if isinstance(s, (int, np.integer)):
            s = (s,)
        out.append(frozenset(int(v) for v in s))
    return out


def _contains(mujoco, model, data, g: int, p: np.ndarray, v: np.ndarray, tol: float = 0.0) -> bool:
    """Whether point p lies inside geom g: a ray from p hits g both forward and backward.

    Exact for convex geoms (every primitive; meshes are taken as given, so a point
    in a concavity of a non-convex mesh can count as inside). Planes and height
    fields never contain a joint. With ``tol`` > 0 the forward ray starts at
    ``p - tol v`` and the backward one at ``p + tol v`` (v a unit vector): a
    point within ``tol`` of the geom along the line counts as inside, so a point
    on the surface is inside whatever the rounding.
    """
    gtype = int(model.geom_type[g])
    if gtype in (int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_HFIELD)):
        return False
    pf, pb = (p, p) if tol <= 0 else (p - tol * v, p + tol * v)
    if gtype == int(mujoco.mjtGeom.mjGEOM_MESH):
        return (mujoco.mj_rayMesh(model, data, g, pf, v) >= 0) and (mujoco.mj_rayMesh(model, data, g, pb, -v) >= 0)
    pos, mat, size = data.geom_xpos[g], data.geom_xmat[g], model.geom_size[g]
    return (mujoco.mju_rayGeom(pos, mat, size, pf, v, gtype) >= 0) and \
        (mujoco.mju_rayGeom(pos, mat, size, pb, -v, gtype) >= 0)


def ray_occlusion(model, data, camera_pos_world, joints_world, *, body_exclude=None, geom_exclude=None,
                  margin: float = 0.03, auto_self: bool = True, camera_body: int = -1, geomgroup=None,
                  flg_static: bool = True, qpos: np.ndarray | None = None, max_hits: int = 16,
                  contain_tol: float = 0.0) -> np.ndarray:
    """Which joints the camera cannot see: a bool mask of shape (15,) or (T, 15).

    A joint at distance d from the camera is occluded when the segment from the
    camera to it crosses the surface of a geom before d - ``margin``, except:

    - geoms of the bodies in ``body_exclude[j]`` and the geoms in ``geom_exclude[j]``
      (per joint j: a sequence of 15 collections of MuJoCo body / geom ids), e.g.
      the limb a joint sits on;
    - with ``auto_self`` (default), any geom that contains the joint itself: a
      joint inside its own capsule (the elbow in the upper arm's end) is not
      hidden by it. This needs no per-joint table. A joint exactly on a surface
      is inside or outside by rounding; ``contain_tol`` (m, default 0) makes a
      joint within that distance of a geom (along the ray) count as inside
      (models/humanoid.xml puts NECK on the chest's top and the ankles on the
      shins' ends and the feet's tops; `harsim.sensing.occlusion` uses 1e-6).

    The ray walks past ignored geoms (entry and exit surfaces) with `mj_ray` and
    stops at the first other surface, so an ignored geom never hides a real
    occluder behind it. All 15 rays of a frame start with one `mj_multiRay` call.

    MuJoCo's ray rules apply: geoms with alpha 0 (rgba) are skipped, ``geomgroup``
    (6 flags) selects geom groups -- put the humanoid in its own group to test
    only scene occluders, or the scene in one to test only self-occlusion --
    ``flg_static`` includes world-body geoms, and ``camera_body`` is MuJoCo's
    ``bodyexclude`` for every ray (the body that carries the camera).

    The rays use the geom poses in ``data``: the caller must have run
    ``mujoco.mj_kinematics`` (or ``mj_forward``) for the frame's qpos. For a
    (T, 15, 3) input either pass ``qpos`` (T, nq), and this function sets
    ``data.qpos`` and runs ``mj_kinematics`` per frame (``data`` is left at the
    last frame), or the current ``data`` is used for every frame (a static scene).
    """
    import mujoco  # heavy: ~0.2 s (OpenGL); this module is MuJoCo-free otherwise

    J = np.asarray(joints_world, dtype=float)
    single = J.ndim == 2
    if single:
        J = J[None]
    if J.ndim != 3 or J.shape[2] != 3:
        raise ValueError(f"ray_occlusion: joints_world must have shape (n, 3) or (T, n, 3), got {J.shape}")
    T, nj, _ = J.shape
    cam = np.asarray(camera_pos_world, dtype=float).reshape(3)
    margin = check_real("ray_occlusion", "margin", margin, lo=0.0)
    contain_tol = check_real("ray_occlusion", "contain_tol", contain_tol, lo=0.0)
    if qpos is not None:
        qpos = np.asarray(qpos, dtype=float)
        if qpos.shape != (T, model.nq):
            raise ValueError(f"ray_occlusion: qpos must have shape ({T}, {model.nq}), got {qpos.shape}")
    ignore = _per_joint_sets("geom_exclude", geom_exclude, nj)
    if body_exclude is not None:
        geom_body = np.asarray(model.geom_bodyid)
        bodies = _per_joint_sets("body_exclude", body_exclude, nj)
        ignore = [g | frozenset(np.nonzero(np.isin(geom_body, sorted(b)))[0].tolist())
                  for g, b in zip(ignore, bodies)]
    gg = None if geomgroup is None else np.asarray(geomgroup, dtype=np.uint8).reshape(6)

    out = np.zeros((T, nj), dtype=bool)
    geomid = np.zeros(nj, dtype=np.int32)
    dist = np.zeros(nj, dtype=np.float64)
    one = np.zeros(1, dtype=np.int32)
    eps = 1e-6
    for t in range(T):
        if qpos is not None:
            data.qpos[:] = qpos[t]
            mujoco.mj_kinematics(model, data)
        vec = J[t] - cam
        d = np.linalg.norm(vec, axis=1)
        ok = d > 1e-9
        unit = np.where(ok[:, None], vec / np.where(ok, d, 1.0)[:, None], np.array([0.0, 0.0, 1.0]))
        unit = np.ascontiguousarray(unit)
        mujoco.mj_multiRay(model, data, cam, unit.ravel(), gg, int(flg_static), int(camera_body), geomid, dist,
                           None, nj, float(d.max()) + 1e-6)
        for j in np.nonzero(ok & (geomid >= 0) & (dist >= 0) & (dist < d - margin))[0]:
            limit = d[j] - margin
            g, h, travelled = int(geomid[j]), float(dist[j]), 0.0
            hit = False
            for _ in range(max_hits):
                if g < 0 or travelled + h >= limit:
                    break
                if g in ignore[j] or (auto_self and _contains(mujoco, model, data, g, J[t, j], unit[j],
                                                                     contain_tol)):
                    travelled += h + eps
                    start = cam + travelled * unit[j]
                    h = mujoco.mj_ray(model, data, start, unit[j], gg, int(flg_static), int(camera_body), one)
                    g = int(one[0])
                    continue
                hit = True
                break
            out[t, j] = hit
    return out[0] if single else out
