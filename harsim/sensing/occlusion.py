"""Self-occlusion of the 15 joints by the humanoid's own geoms, vectorised over frames.

`BodyOcclusion` answers the question `harsim.sensing.raycast.ray_occlusion` answers
with MuJoCo rays (``geomgroup=body_geomgroups(model), flg_static=False``:
self-occlusion only), for a whole clip at once and without `mujoco.MjData`:

    occ = BodyOcclusion(body).mask(motion.qpos, camera.position, world)   # (T, 15) bool

Per frame, numba forward kinematics over the body tree of `harsim.world.body`
(`harsim.world._fk_kernels.fk_bodies`, the tree walk behind `Body.joints_batch`)
gives the geom poses, and every camera -> joint segment is tested against
every geom analytically with MuJoCo's own ray-primitive formulas
(`harsim.sensing._occlusion_kernels`). The rule is `ray_occlusion`'s: a joint at
distance d from the camera is occluded when the segment crosses the surface
of a geom before d - ``margin``, geoms that contain the joint being ignored
(``auto_self``: the elbow inside the end of its upper arm is not hidden by
it).

Joints on a surface: models/humanoid.xml puts NECK exactly on the top of the
chest ellipsoid and each ankle (L/R_FOOT) exactly on the end of its shin
capsule and the top of its foot box. Whether such a joint is "inside" is then
decided by floating-point rounding, in MuJoCo as here, and the two round
differently: with ``contain_tol=0`` (``ray_occlusion``'s default) the masks
differ on those three joints in ~5 % of random joint-frames (and on no other
joint), and about half the time either one calls the ankle hidden by its own
shin. `CONTAIN_TOL` (1e-6 m, the default here; ``ray_occlusion(...,
contain_tol=1e-6)`` there) counts a joint within that distance of a geom as
inside it; with the same tolerance on both sides the masks were identical on
all 150,000 random joint-frames tried (4 body shapes, any orientation, camera
anywhere 0.8-4 m away; tests/test_occlusion.py checks >= 99.5 %).

The geoms on the bodies of the humanoid's kinematic tree are always cast
against; `BodyOcclusion.other_geoms` lists ray-visible geoms elsewhere in the
model (scene objects). Furniture is passed per call as `StaticGeoms`
(``mask(..., static=StaticGeoms.from_layout(layout))``: world-fixed boxes,
tested after the body's geoms with the same formulas and the same
auto_self rule), which equals ``ray_occlusion(..., flg_static=True)`` on a
scene model holding that furniture.
Blocks of frames run in Python threads over the GIL-free kernel (`recognizer.threads`; as many as
``numba.set_num_threads`` / ``NUMBA_NUM_THREADS`` say).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from recognizer.threads import run_blocks, thread_count

from harsim.sensing import _occlusion_kernels as _k
from harsim.world.body import SITE_NAMES, Body, GeomPoses, KinematicTree
from harsim.motion.physics import furniture_geoms

__all__ = ["BodyOcclusion", "StaticGeoms", "body_geomgroups", "BODY_CONTYPE", "CONTAIN_TOL", "SUPPORTED_GEOMS"]

#: Collision bit of the humanoid's geoms (models/humanoid.xml): the geoms of the body itself.
BODY_CONTYPE = 2

#: Default ``contain_tol`` (m): a joint this close to a geom's surface counts as inside it.
#: models/humanoid.xml puts NECK on the chest's top and each ankle on its shin's end
#: and its foot's top, where a zero tolerance decides "inside" by rounding.
CONTAIN_TOL = 1e-6

#: Geom types the caster handles (MuJoCo's primitives).
SUPPORTED_GEOMS = {
    int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere",
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID): "ellipsoid",
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
    int(mujoco.mjtGeom.mjGEOM_BOX): "box",
}


def body_geomgroups(model: mujoco.MjModel) -> np.ndarray:
    """The 6 geom-group flags that select the humanoid's collision geoms (contype bit 2) for rays.

    The same flags `harsim.datasets.synth` passes to `ray_occlusion` as ``geomgroup``.
    """
    groups = np.zeros(6, dtype=np.uint8)
    for g in range(model.ngeom):
        if model.geom_contype[g] & BODY_CONTYPE:
            groups[min(max(int(model.geom_group[g]), 0), 5)] = 1
    return groups


def _ray_visible(model: mujoco.MjModel, g: int, geomgroup: np.ndarray | None, flg_static: bool) -> bool:
    """Whether MuJoCo's rays see geom g (the rules of ray_eliminate in engine_ray.c, bodyexclude = -1)."""
    mat = int(model.geom_matid[g])
    if mat < 0 and model.geom_rgba[g, 3] == 0:
        return False
    if mat >= 0 and model.mat_rgba[mat, 3] == 0:
        return False
    if not flg_static and int(model.body_weldid[model.geom_bodyid[g]]) == 0:
        return False
    if geomgroup is None:
        return True
    return bool(geomgroup[min(max(int(model.geom_group[g]), 0), 5)])


def _nonneg(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not math.isfinite(float(value)) or float(value) < 0:
        raise ValueError(f"BodyOcclusion: {name} must be a finite number >= 0, got {value!r}")
    return float(value)


def _rbound(gtype: int, size: np.ndarray) -> float:
    """Radius of a sphere about the geom's centre that holds it (with a little slack)."""
    s0, s1, s2 = (float(v) for v in size[:3])
    if gtype == _k.SPHERE:
        r = s0
    elif gtype == _k.CAPSULE:
        r = s0 + s1
    elif gtype == _k.ELLIPSOID:
        r = max(s0, s1, s2)
    elif gtype == _k.CYLINDER:
        r = math.hypot(s0, s1)
    else:
        r = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
    return r * (1.0 + 1e-9) + 1e-9


class StaticGeoms:
    """Geoms fixed in the world (furniture) that `BodyOcclusion.mask` also casts against.

    Parameters
    ----------
    types : (S,) mjtGeom values (`SUPPORTED_GEOMS`)
    sizes : (S, 3) MuJoCo geom sizes
    pos : (S, 3) world positions
    mat : (S, 3, 3) world rotation matrices (MuJoCo's ``geom_xmat`` reshaped)

    `from_layout` builds them for a furniture layout (`harsim.motion.physics.place_furniture`);
    `from_model` reads them off a model and data after ``mj_kinematics``.
    """

    def __init__(self, types, sizes, pos, mat) -> None:
        t = np.ascontiguousarray(np.asarray(types, dtype=np.int64).reshape(-1))
        S = t.size
        sz = np.ascontiguousarray(np.asarray(sizes, dtype=np.float64).reshape(S, 3))
        ps = np.ascontiguousarray(np.asarray(pos, dtype=np.float64).reshape(S, 3))
        mt = np.ascontiguousarray(np.asarray(mat, dtype=np.float64).reshape(S, 3, 3))
        for g in t:
            if int(g) not in SUPPORTED_GEOMS:
                raise ValueError(f"StaticGeoms: geom type {int(g)} is not supported; "
                                 f"supported: {', '.join(SUPPORTED_GEOMS.values())}")
        if not (np.isfinite(sz).all() and np.isfinite(ps).all() and np.isfinite(mt).all()):
            raise ValueError("StaticGeoms: sizes, positions and rotations must be finite")
        self.types, self.sizes, self.pos, self.mat = t, sz, ps, mt
        self.rbound = np.array([_rbound(int(a), b) for a, b in zip(t, sz)], dtype=np.float64)
        self.kernel_geoms = _k.Geoms(self.types, self.pos, self.mat, self.sizes, self.rbound)  # for the kernel

    def __len__(self) -> int:
        return int(self.types.size)

    @classmethod
    def empty(cls) -> "StaticGeoms":
        return cls(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)))

    @classmethod
    def from_model(cls, model: mujoco.MjModel, data: mujoco.MjData, geom_ids) -> "StaticGeoms":
        ids = np.asarray(list(geom_ids), dtype=np.int64)
        return cls(model.geom_type[ids], model.geom_size[ids], data.geom_xpos[ids],
                   data.geom_xmat[ids].reshape(-1, 3, 3))

    @classmethod
    def from_layout(cls, layout) -> "StaticGeoms":
        """The geoms of the furniture pieces of ``layout`` (piece -> (x, y, yaw_deg) of its body)."""
        if not layout:
            return cls.empty()
        g = furniture_geoms(layout)
        return cls(g["type"], g["size"], g["pos"], g["mat"])


def _rows(a: np.ndarray, T: int, rows: slice) -> np.ndarray:
    """``a[rows]`` for a per-frame array of T rows; a shared one (1 or 0 rows) as it is."""
    return a[rows] if a.shape[0] == T else a


class BodyOcclusion:
    """Self-occlusion caster for one compiled humanoid (see the module docstring).

    Parameters
    ----------
    body_or_model : Body or mujoco.MjModel
        The person (its `Body.tree` is reused) or a compiled model with the
        15 OpenNI sites (`harsim.world.body.SITE_NAMES`).
    geoms : sequence of int, optional
        MuJoCo geom ids to cast against. Default: every geom on the bodies of
        the humanoid's kinematic tree that MuJoCo's rays see with
        ``geomgroup`` and ``flg_static``.
    geomgroup : (6,) flags, optional
        As in `ray_occlusion`; default `body_geomgroups(model)`.
    flg_static : bool, default False
        As in `ray_occlusion` (include geoms of bodies welded to the world).

    Attributes
    ----------
    model, geom_ids ((G,) MuJoCo ids), geom_names, geom_types ((G,) mjtGeom),
    other_geoms (ids of ray-visible geoms off the tree, not cast against).

    The object holds only arrays copied from the model: it is cheap to build
    (well under a millisecond), safe to share between threads, and never
    touches an `MjData`.
    """

    def __init__(self, body_or_model, *, geoms=None, geomgroup=None, flg_static: bool = False) -> None:
        if isinstance(body_or_model, Body):
            model = body_or_model.model
            site_ids = np.asarray(body_or_model.site_ids, dtype=np.int64)
            tree = body_or_model.tree
        elif isinstance(body_or_model, mujoco.MjModel):
            model = body_or_model
            site_ids = np.array([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, n) for n in SITE_NAMES],
                                dtype=np.int64)
            if (site_ids < 0).any():
                missing = [n for n, i in zip(SITE_NAMES, site_ids) if i < 0]
                raise ValueError(f"BodyOcclusion: the model has no sites {missing}")
            tree = KinematicTree(model, site_ids)
        else:
            raise TypeError(f"BodyOcclusion needs a harsim.world.body.Body or a mujoco.MjModel, "
                            f"got {type(body_or_model).__name__}")
        self.model = model
        self.nq = int(model.nq)
        self._tree = tree
        index = {int(b): k for k, b in enumerate(tree.bodies)}
        gg = body_geomgroups(model) if geomgroup is None else np.asarray(geomgroup, dtype=np.uint8).reshape(6)
        if geoms is None:
            visible = [g for g in range(model.ngeom) if _ray_visible(model, g, gg, bool(flg_static))]
            ids = [g for g in visible if int(model.geom_bodyid[g]) in index]
            self.other_geoms = np.array([g for g in visible if int(model.geom_bodyid[g]) not in index],
                                        dtype=np.int64)
        else:
            ids = sorted({int(g) for g in geoms})
            for g in ids:
                if not 0 <= g < model.ngeom:
                    raise ValueError(f"BodyOcclusion: geom id {g} is out of range (ngeom={model.ngeom})")
                if int(model.geom_bodyid[g]) not in index:
                    raise ValueError(f"BodyOcclusion: geom {model.geom(g).name or g!r} is not on a body of "
                                     "the humanoid's kinematic tree")
            self.other_geoms = np.zeros(0, dtype=np.int64)
        for g in ids:
            t = int(model.geom_type[g])
            if t not in SUPPORTED_GEOMS:
                raise ValueError(f"BodyOcclusion: geom {model.geom(g).name or g!r} has type "
                                 f"{mujoco.mjtGeom(t).name}; supported: {', '.join(SUPPORTED_GEOMS.values())}")
        self.geom_ids = np.array(ids, dtype=np.int64)
        self.geom_names = tuple(model.geom(int(g)).name for g in ids)
        self.geom_types = np.array([int(model.geom_type[g]) for g in ids], dtype=np.int64)
        self._geom_body = np.array([index[int(model.geom_bodyid[g])] for g in ids], dtype=np.int64)
        self._poses = GeomPoses(model, ids)     # `geom_poses`: the kinematics of the cast geoms' bodies only
        self._geom_pos, self._geom_mat = self._poses.geom_pos, self._poses.geom_mat   # in the body frame
        self._geom_size = np.ascontiguousarray(model.geom_size[ids].reshape(-1, 3), dtype=np.float64)
        self._geom_rbound = np.array([_rbound(int(t), s) for t, s in zip(self.geom_types, self._geom_size)])
        self._geoms = _k.Geoms(self.geom_types, self._geom_pos, self._geom_mat, self._geom_size, self._geom_rbound)
        self._own = self._own_limbs_mask()      # fixed by the tree: computed once, not per clip
        self._no_own = np.zeros((0, len(ids)), dtype=np.bool_)

    def __repr__(self) -> str:
        return f"BodyOcclusion({len(self.geom_ids)} geoms, nq={self.nq})"

    # ----- helpers
    def _check_qpos(self, qpos) -> tuple[np.ndarray, bool]:
        q = np.asarray(qpos, dtype=np.float64)
        single = q.ndim == 1
        if single:
            q = q[None]
        if q.ndim != 2 or q.shape[1] != self.nq or q.shape[0] == 0:
            raise ValueError(f"BodyOcclusion: qpos must have shape (T, nq) or (nq,) with nq={self.nq}, "
                             f"got {np.shape(qpos)}")
        if not np.isfinite(q).all():
            raise ValueError("BodyOcclusion: qpos must be finite")
        return np.ascontiguousarray(q), single

    @staticmethod
    def _cameras(camera_pos_world, T: int) -> np.ndarray:
        pos = getattr(camera_pos_world, "position", camera_pos_world)   # a CameraPose works too
        c = np.asarray(pos, dtype=np.float64)
        if c.shape == (3,):
            c = c[None]
        if c.ndim != 2 or c.shape[1] != 3 or c.shape[0] not in (1, T):
            raise ValueError(f"BodyOcclusion: camera_pos_world must have shape (3,) or ({T}, 3), got {c.shape}")
        if not np.isfinite(c).all():
            raise ValueError("BodyOcclusion: camera_pos_world must be finite")
        return np.ascontiguousarray(c)

    def own_limbs(self) -> np.ndarray:
        """(15, G) bool: the geoms each joint sits on, which ``own_limbs=True`` never lets hide it.

        See `_own_limbs_mask` for the rule."""
        return self._own.copy()

    def _own_limbs_mask(self) -> np.ndarray:
        """The `own_limbs` mask.

        A joint's own limbs are the geoms of the body its site is on and, for the distal
        joints (elbows, knees, hands, feet: a site whose parent body is a limb), of that
        parent limb too: a knee is not hidden by its own shin or thigh, a hand by its own
        forearm, the head by the head. The trunk (the torso site's body and its parent) is
        nobody's limb here: the far shoulder or hip stays hidden by the chest or the pelvis.
        """
        t = self._tree
        parent = np.asarray(t.parent)
        site_body = np.asarray(t.site_body)
        torso_body = int(site_body[SITE_NAMES.index("torso")])
        trunk = {torso_body, int(parent[torso_body])}
        own = np.zeros((len(site_body), len(self.geom_ids)), dtype=np.bool_)
        for j, b in enumerate(site_body):
            bodies = {int(b)}
            pb = int(parent[b])
            if pb >= 0 and pb not in trunk:
                bodies.add(pb)
            own[j] = [int(g) in bodies for g in self._geom_body]
        return own

    def _run(self, qpos, camera_pos_world, joints_world, margin, contain_tol, want_joints: bool, static=None,
             own_limbs: bool = False):
        if static is None:
            static = _NO_STATIC
        elif not isinstance(static, StaticGeoms):
            raise TypeError(f"BodyOcclusion: static must be StaticGeoms or None, got {type(static).__name__}")
        q, single = self._check_qpos(qpos)
        T = q.shape[0]
        cams = self._cameras(camera_pos_world, T)
        margin = _nonneg("margin", margin)
        contain_tol = _nonneg("contain_tol", contain_tol)
        ns = self._tree.site_body.shape[0]
        if joints_world is None:
            joints = np.zeros((1, ns, 3))
            have = False
        else:
            joints = np.asarray(joints_world, dtype=np.float64)
            if single and joints.ndim == 2:
                joints = joints[None]
            if joints.shape != (T, ns, 3):
                raise ValueError(f"BodyOcclusion: joints_world must have shape ({T}, {ns}, 3), "
                                 f"got {np.shape(joints_world)}")
            if not np.isfinite(joints).all():
                raise ValueError("BodyOcclusion: joints_world must be finite")
            joints = np.ascontiguousarray(joints)
            have = True
        out = np.zeros((T, ns), dtype=np.bool_)
        out_joints = np.empty((T, ns, 3)) if want_joints else np.empty((0, ns, 3))
        t = self._tree
        own = self._own if own_limbs else self._no_own
        def frames(t0: int, t1: int) -> None:     # per-frame arrays sliced; (1, ...) and (0, ...) ones shared
            rows = slice(t0, t1)
            _k.occlusion_mask(q[rows], t.fk_tree, t.site_body, t.site_pos, self._geom_body, self._geoms,
                              static.kernel_geoms, _rows(cams, T, rows),
                              _rows(joints, T, rows), have, margin, contain_tol, own, out[rows],
                              _rows(out_joints, T, rows))

        run_blocks(frames, T, thread_count(), min_block=_k.CHUNK)
        if want_joints and have:
            out_joints[:] = joints
        if single:
            return out[0], (out_joints[0] if want_joints else None)
        return out, (out_joints if want_joints else None)

    # ----- API
    def mask(self, qpos, camera_pos_world, joints_world=None, *, margin: float = 0.03,
             contain_tol: float = CONTAIN_TOL, static: StaticGeoms | None = None,
             own_limbs: bool = False) -> np.ndarray:
        """Which joints the body (and ``static`` geoms) hide from the camera: (T, 15) bool ((15,) for one qpos).

        Parameters
        ----------
        qpos : (T, nq) or (nq,)
            Configurations; the geom poses follow from them.
        camera_pos_world : (3,) or (T, 3), or a `CameraPose`
            Camera centre in world coordinates, one for all frames or one per frame.
        joints_world : (T, 15, 3), optional
            The ray targets, normally ``body.joints_batch(qpos)``; computed
            from ``qpos`` when omitted.
        margin : float, default 0.03
            A surface must be crossed before distance - margin to hide a joint
            (as in `ray_occlusion`).
        contain_tol : float, default `CONTAIN_TOL` (1e-6 m)
            A joint within this distance of a geom (along its ray) counts as
            inside that geom (``ray_occlusion(contain_tol=...)``):
            NECK and the ankles sit exactly on surfaces of the humanoid. 0
            gives ``ray_occlusion``'s default, rounding-dependent, rule.
        static : StaticGeoms, optional
            World-fixed geoms (furniture, `StaticGeoms.from_layout`) cast
            against as well, by the same rule (``ray_occlusion`` with
            ``flg_static=True`` on a model holding that furniture).
        own_limbs : bool, default False
            Never let a joint be hidden by the geoms it sits on (`own_limbs`;
            ``ray_occlusion(body_exclude=...)`` with those bodies): a bent knee
            whose centre lies just outside its shin's capsule is seen, as the
            Kinect sees the knee's surface. False: only containing geoms are
            ignored (``ray_occlusion``'s rule).
        """
        return self._run(qpos, camera_pos_world, joints_world, margin, contain_tol, False, static, own_limbs)[0]

    def joints_and_mask(self, qpos, camera_pos_world, *, margin: float = 0.03,
                        contain_tol: float = CONTAIN_TOL, static: StaticGeoms | None = None,
                        own_limbs: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """World joints (T, 15, 3) (the same bits as `Body.joints_batch`) and the occlusion mask (T, 15) in one
        pass of the kinematics (the arguments as in `mask`)."""
        occ, joints = self._run(qpos, camera_pos_world, None, margin, contain_tol, True, static, own_limbs)
        return joints, occ

    def geom_poses(self, qpos) -> tuple[np.ndarray, np.ndarray]:
        """World poses of the cast geoms: positions (T, G, 3) and rotation matrices (T, G, 3, 3).

        They match MuJoCo's ``data.geom_xpos[geom_ids]`` / ``geom_xmat`` after ``mj_kinematics``.
        """
        q, single = self._check_qpos(qpos)
        gpos, gmat = self._poses(q)
        return (gpos[0], gmat[0]) if single else (gpos, gmat)



_NO_STATIC = StaticGeoms.empty()
