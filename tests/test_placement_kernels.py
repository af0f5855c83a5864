"""harsim.motion._placement_kernels: the placement kernels give the numpy formulas' values bit for bit."""


import mujoco
import numpy as np
import pytest

from harsim.motion import _placement_kernels as pk
from harsim.motion.motions import _geometry
from harsim.world.body import GeomPoses, shared_body


def _numpy_lowest(geom_type, sz, xpos, Rz):
    """The bound as numpy writes it (the reference the kernel follows operation by operation)."""
    if geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE:
        e = np.abs(Rz[:, 2]) * sz[1] + sz[0]
    elif geom_type == mujoco.mjtGeom.mjGEOM_SPHERE:
        e = np.full(xpos.shape[0], sz[0])
    elif geom_type == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        e = np.sqrt(((Rz * sz[:3]) ** 2).sum(axis=1))
    elif geom_type == mujoco.mjtGeom.mjGEOM_BOX:
        e = (np.abs(Rz) * sz[:3]).sum(axis=1)
    else:
        assert geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER
        e = np.abs(Rz[:, 2]) * sz[1] + np.sqrt(np.maximum(0.0, 1 - Rz[:, 2] ** 2)) * sz[0]
    return xpos[:, 2] - e


def test_kernel_constants_are_mujocos_geom_types():
    g = mujoco.mjtGeom
    assert (pk.SPHERE, pk.CAPSULE, pk.ELLIPSOID, pk.CYLINDER, pk.BOX) == (
        g.mjGEOM_SPHERE, g.mjGEOM_CAPSULE, g.mjGEOM_ELLIPSOID, g.mjGEOM_CYLINDER, g.mjGEOM_BOX)


def test_lowest_z_equals_the_numpy_bound_for_every_type():
    rng = np.random.default_rng(3)
    T = 500
    types = np.array([pk.SPHERE, pk.CAPSULE, pk.ELLIPSOID, pk.CYLINDER, pk.BOX], dtype=np.int64)
    size = rng.uniform(0.01, 0.3, size=(types.size, 3))
    xpos = rng.normal(size=(T, types.size, 3))
    q = rng.normal(size=(T, types.size, 4))
    q /= np.linalg.norm(q, axis=2, keepdims=True)
    xmat = np.empty((T, types.size, 3, 3))
    for t in range(T):
        for g in range(types.size):
            m = np.zeros(9)
            mujoco.mju_quat2Mat(m, q[t, g])
            xmat[t, g] = m.reshape(3, 3)
    which = np.array([4, 0, 2], dtype=np.int64)          # a subset, in any order
    out = np.empty((T, which.size))
    pk.lowest_z(types, size, which, xpos, xmat, out)
    for k, g in enumerate(which):
        ref = _numpy_lowest(int(types[g]), size[g], xpos[:, g], xmat[:, g, 2, :])
        assert np.array_equal(out[:, k], ref), f"type {types[g]}"


def _numpy_sole_change(geo, qs, sel, f, joints, raise_knee, top, lo, hi, steps):
    """``motions._seat_legs``'s bisection as numpy wrote it before the kernel."""
    hip, knee, ankle = joints
    g = geo.foot[f]
    poses = GeomPoses(geo.m, geo.ids[[g]])
    a, b = np.zeros(sel.size), np.full(sel.size, top)
    for _ in range(steps):
        mid = 0.5 * (a + b)
        qq = qs[sel].copy()
        if raise_knee:
            qq[:, hip] = np.clip(qq[:, hip] + mid, lo[hip], hi[hip])
            qq[:, knee] = np.clip(qq[:, knee] + mid, lo[knee], hi[knee])
        else:
            qq[:, ankle] = np.clip(qq[:, ankle] - mid, lo[ankle], hi[ankle])
        xpos, xmat = poses(qq)
        h = _numpy_lowest(int(geo.type[g]), geo.size[g], xpos[:, 0], xmat[:, 0, 2, :])
        more = (h < 0.0) if raise_knee else (h > 0.0)
        a, b = np.where(more, mid, a), np.where(more, b, mid)
    return b


def test_seat_bisection_equals_the_numpy_bisection(monkeypatch):
    from harsim.motion import clips, motions

    seated = [n for names in clips.list_clips().values() for n in names
              if clips.get_clip(n).posture == "sitting" and clips.get_clip(n).furniture != "none"]
    assert seated, "the built-in library has seated clips"
    calls = []
    real = motions._Geometry.sole_change

    def spy(self, qs, sel, f, joints, raise_knee, top, lo, hi, steps):
        out = real(self, qs, sel, f, joints, raise_knee, top, lo, hi, steps)
        calls.append((self, qs.copy(), sel.copy(), f, joints, raise_knee, top, lo, hi, steps, out))
        return out

    monkeypatch.setattr(motions._Geometry, "sole_change", spy)
    for k, name in enumerate(seated[:4]):
        motions.play(name, None, 6.0, np.random.default_rng(k))
    assert {c[5] for c in calls} == {True, False}, "both searches ran (knee raised, toes down)"
    for geo, qs, sel, f, joints, raise_knee, top, lo, hi, steps, out in calls:
        assert np.array_equal(out, _numpy_sole_change(geo, qs, sel, f, joints, raise_knee, top, lo, hi, steps))
    assert sum(np.unique(c[-1]).size for c in calls) > 10     # the frames needed different changes


def test_an_unbounded_geom_type_is_refused_when_the_geometry_is_built(monkeypatch):
    from harsim.motion import motions

    monkeypatch.setattr(motions, "_BOUNDED", (pk.CAPSULE,))
    with pytest.raises(ValueError, match="cannot bound geom type"):
        motions._Geometry(shared_body(None))
