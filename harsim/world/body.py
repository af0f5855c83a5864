"""The simulated person: body shape, MuJoCo model per shape, forward kinematics.

Conventions (see also the header of models/humanoid.xml)
--------------------------------------------------------
* MuJoCo world coordinates, metres, z up. The conversion to OpenNI's sensor
  frame belongs to the camera pose (`harsim.sensing.sensor`), not to this module.
* At ``qpos0`` (root quaternion = identity) the person stands upright at the
  world origin **facing +x**, so the person's own **left is +y**; the soles
  touch z = 0 and the arms hang at the sides. `Body.set_root` places and turns
  the person (yaw about world z, 0 = facing +x, positive = counterclockwise
  seen from above).
* ``qpos = [root x, y, z, root quaternion w, x, y, z, hinge angles...]``
  (radians); the hinges are listed in `Body.joint_names`. Every hinge is
  positive in the same anatomical direction on both sides (right-side axes
  are the mirror images of the left ones), so `Body.mirror_qpos` is a
  permutation plus sign flips of the central side/turn joints.
* The 15 sites are named after the OpenNI joints (``JOINTS`` of
  `recognizer.skeleton`, lower-cased) and every function here returns them in
  that order. All 14 bone lengths are constant over every pose.

Body shape
----------
A `BodyShape` is a height and eight segment factors. Every length of the
1.70 m reference model is multiplied by ``height / 1.70`` (girth, feet and
hands included) and the length of each segment additionally by its factor:
``trunk`` (hips -> TORSO -> NECK / shoulder height), ``neck_head`` (NECK ->
HEAD and the head's size), ``upper_arm``, ``forearm`` (elbow -> wrist ->
hand site, and the hand), ``thigh``, ``shin``, ``shoulder_width`` (NECK ->
shoulder) and ``hip_width`` (between the hips). With all factors 1 the
standing height is ``height``; in general it is `BodyShape.standing_height`.
`BodyShape.from_bone_lengths` fits a shape to measured OpenNI bone lengths.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass

import mujoco
import numpy as np

from recognizer.skeleton import BONES, JOINTS, MIRROR, N_JOINTS

from harsim.world import _fk_kernels
from harsim.paths import MODELS_DIR

__all__ = [
    "BodyShape", "Body", "build_model", "MODELS_DIR", "HUMANOID_XML", "SCENE_XML",
    "SITE_NAMES", "REF_HEIGHT", "FACTORS", "ROOT_BODY", "BODY_AXES", "mirror_points", "KinematicTree",
    "shared_body",
]

HUMANOID_XML = MODELS_DIR / "humanoid.xml"
SCENE_XML = MODELS_DIR / "scene.xml"

#: Standing height of models/humanoid.xml as written (m).
REF_HEIGHT = 1.70
#: The body carrying the free joint.
ROOT_BODY = "pelvis"
#: Site names in OpenNI joint order (HEAD, NECK, TORSO, L_SHOULDER, ...).
SITE_NAMES: tuple[str, ...] = tuple(name.lower() for name in JOINTS)

#: Segment factors of `BodyShape`, in the column order of the linear geometry.
FACTORS: tuple[str, ...] = (
    "trunk", "neck_head", "upper_arm", "forearm", "thigh", "shin", "shoulder_width", "hip_width",
)
HEIGHT_LIMITS = (0.5, 2.6)     # m
FACTOR_LIMITS = (0.4, 2.5)     # relative to the reference proportions

# Which factor scales each body-frame axis (x, y, z) of each body, on top of
# height / REF_HEIGHT (None = the height scale alone). Capsule/sphere radii
# follow the x factor (girth). Positions of child bodies, geoms, sites and
# joints are expressed in the parent body's frame and scaled by its entry.
_SIDE_BODIES = {
    "upper_arm": (None, None, "upper_arm"),
    "forearm": (None, None, "forearm"),
    "hand": (None, None, "forearm"),
    "thigh": (None, None, "thigh"),
    "shin": (None, None, "shin"),
    "foot": (None, None, None),
}
BODY_AXES: dict[str, tuple[str | None, str | None, str | None]] = {
    "pelvis": (None, "hip_width", "trunk"),
    "torso": (None, "shoulder_width", "trunk"),
    "head": ("neck_head", "neck_head", "neck_head"),
    **{f"{side}_{part}": axes for side in "lr" for part, axes in _SIDE_BODIES.items()},
}


# --------------------------------------------------------------------------- shape
@dataclass(frozen=True)
class BodyShape:
    """Height (m) and segment proportions of the simulated person.

    Every field is validated at construction (a `ValueError` names the field).
    Instances are hashable and are the cache key of `build_model`.
    """

    height: float = REF_HEIGHT
    trunk: float = 1.0
    neck_head: float = 1.0
    upper_arm: float = 1.0
    forearm: float = 1.0
    thigh: float = 1.0
    shin: float = 1.0
    shoulder_width: float = 1.0
    hip_width: float = 1.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ValueError(f"BodyShape.{f.name} must be a number, got {value!r}")
            value = float(value)
            lo, hi = HEIGHT_LIMITS if f.name == "height" else FACTOR_LIMITS
            unit = " m" if f.name == "height" else ""
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"BodyShape.{f.name} must be positive and finite, got {value!r}")
            if not lo <= value <= hi:
                raise ValueError(f"BodyShape.{f.name}={value:g}{unit} is outside the plausible range "
                                 f"[{lo:g}, {hi:g}]{unit}")
            object.__setattr__(self, f.name, value)

    @property
    def scale(self) -> float:
        """height / REF_HEIGHT: the factor applied to every length before the segment factors."""
        return self.height / REF_HEIGHT

    def factors(self) -> dict[str, float]:
        """The eight segment factors by name."""
        return {name: getattr(self, name) for name in FACTORS}

    def replace(self, **changes: float) -> "BodyShape":
        """A copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)

    def _phi(self) -> np.ndarray:
        return np.array([1.0] + [getattr(self, name) for name in FACTORS])

    @property
    def standing_height(self) -> float:
        """Top of the head above the soles in the standing pose (m); = height when all factors are 1."""
        return self.scale * _reference_geometry().standing_height(self._phi())

    def bone_lengths(self) -> dict[tuple[int, int], float]:
        """Lengths (m) of the OpenNI bones (`recognizer.skeleton.BONES`), computed without compiling."""
        geo = _reference_geometry()
        phi = self._phi()
        return {bone: float(self.scale * np.linalg.norm(geo.bone(bone) @ phi)) for bone in BONES}

    @classmethod
    def from_bone_lengths(cls, lengths: Mapping[tuple[int, int], float], *,
                          height: float | None = None) -> "BodyShape":
        """The shape whose OpenNI bone lengths best match ``lengths`` (least squares on log lengths).

        Parameters
        ----------
        lengths : mapping (parent, child) -> metres
            Keys are bones of `recognizer.skeleton.BONES` (0-based joint
            indices, either order); any subset. Left and right bones are fitted
            together (the model is symmetric), e.g. averaged per-frame lengths
            of a recording. A segment no bone measures keeps factor 1.
        height : float, optional
            The `height` (overall scale: girth, feet, hands) of the result.
            When omitted it is chosen so that the fitted body's standing height
            equals its ``height``: the factors then describe the proportions
            of a person of that height.

        Bone lengths of a shape are matched exactly when they are consistent
        (to ~1e-9 relative: the effect of the weak pull of unmeasured
        factors toward 1). Raises ValueError naming the bone or the field when
        a length is invalid or implies an implausible shape.
        """
        geo = _reference_geometry()
        if not isinstance(lengths, Mapping) or not lengths:
            raise ValueError("from_bone_lengths: lengths must be a non-empty mapping (parent, child) -> metres")
        rows, targets = [], []
        bones = set(BONES)
        for key, value in lengths.items():
            try:
                i, j = (int(k) for k in key)
            except (TypeError, ValueError):
                raise ValueError(f"from_bone_lengths: bone key {key!r} is not a pair of joint indices") from None
            if (i, j) not in bones:
                if (j, i) not in bones:
                    raise ValueError(f"from_bone_lengths: ({i}, {j}) is not a bone of recognizer.skeleton.BONES")
                i, j = j, i
            try:
                value = float(value)
            except (TypeError, ValueError):
                raise ValueError(f"from_bone_lengths: length of bone {JOINTS[i]}-{JOINTS[j]} "
                                 f"is not a number: {value!r}") from None
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"from_bone_lengths: length of bone {JOINTS[i]}-{JOINTS[j]} must be "
                                 f"positive and finite, got {value!r}")
            rows.append(geo.bone((i, j)))
            targets.append(math.log(value))
        D = np.array(rows)               # (nb, 3, 9)
        logL = np.array(targets)
        nf = len(FACTORS)
        eps = 1e-6                       # weak pull of each factor toward 1
        fixed_scale = None
        if height is not None:
            fixed_scale = cls(height=height).scale    # validates height
        # unknowns y = [log scale, log f_1 .. log f_8]
        y = np.zeros(1 + nf)
        if fixed_scale is not None:
            y[0] = math.log(fixed_scale)
        for _ in range(100):
            s, f = math.exp(y[0]), np.exp(y[1:])
            phi = np.concatenate([[1.0], f])
            v = D @ phi                                      # (nb, 3), bone vectors / scale
            n2 = np.einsum("bi,bi->b", v, v)
            res = [np.log(s * np.sqrt(n2)) - logL]
            jac_bones = np.zeros((len(logL), 1 + nf))
            jac_bones[:, 0] = 1.0
            jac_bones[:, 1:] = np.einsum("bi,bik->bk", v, D[:, :, 1:]) * f / n2[:, None]
            jacs = [jac_bones]
            if fixed_scale is None:                          # gauge: standing height = height
                H, dH = geo.standing_height(phi, grad=True)
                res.append(np.array([math.log(H / REF_HEIGHT)]))
                g = np.zeros((1, 1 + nf))
                g[0, 1:] = dH[1:] * f / H
                jacs.append(g)
            res.append(eps * y[1:])
            jacs.append(np.hstack([np.zeros((nf, 1)), eps * np.eye(nf)]))
            r, Jm = np.concatenate(res), np.vstack(jacs)
            if fixed_scale is not None:
                Jm = Jm[:, 1:]
            step = np.linalg.lstsq(Jm, -r, rcond=None)[0]
            step = np.clip(step, -0.5, 0.5)
            if fixed_scale is not None:
                y[1:] += step
            else:
                y += step
            if np.max(np.abs(step)) < 1e-13:
                break
        values = {"height": REF_HEIGHT * math.exp(y[0])}
        values.update({name: float(math.exp(y[1 + k])) for k, name in enumerate(FACTORS)})
        if fixed_scale is not None:
            values["height"] = float(height)
        try:
            return cls(**values)
        except ValueError as exc:
            raise ValueError(f"from_bone_lengths: the bone lengths imply an implausible shape: {exc}") from None


# --------------------------------------------------------------------------- reference geometry
class _LinearGeometry:
    """Positions at qpos0 of the reference humanoid as linear functions of the shape.

    Every body frame is axis-aligned at qpos0, so a site position relative to
    the pelvis origin is ``scale * A @ phi`` with ``phi = [1, trunk, ...,
    hip_width]`` (A: 3 x 9); the same holds for the top and bottom of every
    geom. This lets `BodyShape` compute bone lengths and standing height
    without compiling, and `build_model` put the soles on z = 0.
    """

    def __init__(self, spec: mujoco.MjSpec) -> None:
        ncol = 1 + len(FACTORS)
        self.sites: dict[str, np.ndarray] = {}
        tops, bottoms = [], []

        def cols(body_name: str) -> np.ndarray:
            if body_name not in BODY_AXES:
                raise ValueError(f"{HUMANOID_XML.name}: body {body_name!r} has no entry in "
                                 "harsim.world.body.BODY_AXES (which factor scales it)")
            return np.array([0 if a is None else 1 + FACTORS.index(a) for a in BODY_AXES[body_name]])

        def offset(c: np.ndarray, vec) -> np.ndarray:
            A = np.zeros((3, ncol))
            for axis in range(3):
                A[axis, c[axis]] += vec[axis]
            return A

        def visit(body, origin: np.ndarray) -> None:
            c = cols(body.name)
            for site in body.sites:
                self.sites[site.name] = origin + offset(c, site.pos)
            for geom in body.geoms:
                top, bottom = _geom_vertical_extent(geom, origin[2], c, ncol)
                tops.append(top)
                bottoms.append(bottom)
            for child in body.bodies:
                visit(child, origin + offset(c, child.pos))

        visit(spec.body(ROOT_BODY), np.zeros((3, ncol)))
        missing = [n for n in SITE_NAMES if n not in self.sites]
        if missing:
            raise ValueError(f"{HUMANOID_XML.name}: missing OpenNI sites {missing}")
        self.tops = np.array(tops)
        self.bottoms = np.array(bottoms)

    def bone(self, bone: tuple[int, int]) -> np.ndarray:
        i, j = bone
        return self.sites[SITE_NAMES[j]] - self.sites[SITE_NAMES[i]]

    def sole(self, phi: np.ndarray) -> float:
        """Lowest point of the body relative to the pelvis origin, in units of `scale`."""
        return float(np.min(self.bottoms @ phi))

    def standing_height(self, phi: np.ndarray, grad: bool = False):
        t, b = self.tops @ phi, self.bottoms @ phi
        it, ib = int(np.argmax(t)), int(np.argmin(b))
        H = float(t[it] - b[ib])
        return (H, self.tops[it] - self.bottoms[ib]) if grad else H


def _geom_vertical_extent(geom, origin_z: np.ndarray, c: np.ndarray, ncol: int):
    """Rows (ncol,) giving the highest and lowest z of an axis-aligned geom at qpos0."""
    _check_axis_aligned(geom)
    ez = np.zeros(ncol)
    ez[c[2]] = 1.0
    er = np.zeros(ncol)
    er[c[0]] = 1.0
    t = geom.type
    if not np.isnan(geom.fromto[0]):
        z1, z2 = sorted((geom.fromto[2], geom.fromto[5]))
        # a capsule's caps, and the side of a horizontal cylinder, reach one radius past the axis
        reach = er * geom.size[0] if (t == mujoco.mjtGeom.mjGEOM_CAPSULE or z1 == z2) else 0.0 * er
        return origin_z + ez * z2 + reach, origin_z + ez * z1 - reach
    center = origin_z + ez * geom.pos[2]
    if t == mujoco.mjtGeom.mjGEOM_SPHERE:
        return center + er * geom.size[0], center - er * geom.size[0]
    if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        ext = ez * geom.size[1] + er * geom.size[0]
        return center + ext, center - ext
    if t == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return center + ez * geom.size[1], center - ez * geom.size[1]
    if t in (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_ELLIPSOID):
        return center + ez * geom.size[2], center - ez * geom.size[2]
    raise ValueError(f"{HUMANOID_XML.name}: geom {geom.name!r} has a type ({t}) harsim.world.body cannot scale")


_IDENTITY_QUAT = (1.0, 0.0, 0.0, 0.0)


def _check_axis_aligned(element) -> None:
    alt = getattr(element, "alt", None)
    # np.allclose's test (rtol 1e-5, atol 1e-8) on the 4 numbers, in plain Python: a Body is built per
    # new shape (every fresh scenario), and np.allclose on 4 numbers took a quarter of that
    if (alt is not None and alt.type != mujoco.mjtOrientation.mjORIENTATION_QUAT) or \
            not all(abs(float(a) - b) <= 1e-8 + 1e-5 * abs(b) for a, b in zip(element.quat, _IDENTITY_QUAT)):
        raise ValueError(f"{HUMANOID_XML.name}: {element.name!r} is rotated; harsim.world.body scales the "
                         "humanoid along body axes and needs every body and geom axis-aligned")


@functools.lru_cache(maxsize=1)
def _reference_geometry() -> _LinearGeometry:
    return _LinearGeometry(mujoco.MjSpec.from_file(str(HUMANOID_XML)))


# --------------------------------------------------------------------------- model building
def _geom_volume(geom) -> float:
    t, size = geom.type, geom.size
    if not np.isnan(geom.fromto[0]):
        half = 0.5 * float(np.linalg.norm(np.asarray(geom.fromto[3:]) - np.asarray(geom.fromto[:3])))
    else:
        half = size[1]
    if t == mujoco.mjtGeom.mjGEOM_SPHERE:
        return 4.0 / 3.0 * math.pi * size[0] ** 3
    if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return math.pi * size[0] ** 2 * 2.0 * half + 4.0 / 3.0 * math.pi * size[0] ** 3
    if t == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return math.pi * size[0] ** 2 * 2.0 * half
    if t == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        return 4.0 / 3.0 * math.pi * size[0] * size[1] * size[2]
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        return 8.0 * size[0] * size[1] * size[2]
    raise ValueError(f"{HUMANOID_XML.name}: geom {geom.name!r} has a type ({t}) harsim.world.body cannot scale")


def _scale_geom(geom, S: np.ndarray) -> None:
    """Scale one geom of a body whose axes are scaled by S; its mass follows its volume."""
    v0 = _geom_volume(geom)
    size = np.array(geom.size, dtype=float)
    t = geom.type
    if not np.isnan(geom.fromto[0]):
        ft = np.array(geom.fromto, dtype=float)
        geom.fromto = np.concatenate([ft[:3] * S, ft[3:] * S])
        size[0] *= S[0]
    else:
        geom.pos = np.asarray(geom.pos) * S
        if t == mujoco.mjtGeom.mjGEOM_SPHERE:
            size[0] *= S[0]
        elif t in (mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER):
            size[0] *= S[0]
            size[1] *= S[2]
        else:
            size[:3] *= S
    geom.size = size
    if not np.isnan(geom.mass):
        geom.mass = geom.mass * _geom_volume(geom) / v0


def _scale_humanoid(spec: mujoco.MjSpec, shape: BodyShape) -> None:
    """Scale the humanoid subtree of ``spec`` in place and stand it on z = 0."""
    phi = shape._phi()
    geo = _reference_geometry()

    def visit(body) -> None:
        axes = BODY_AXES.get(body.name)
        if axes is None:
            raise ValueError(f"{HUMANOID_XML.name}: body {body.name!r} has no entry in harsim.world.body.BODY_AXES")
        _check_axis_aligned(body)
        S = shape.scale * np.array([1.0 if a is None else getattr(shape, a) for a in axes])
        for geom in body.geoms:
            _check_axis_aligned(geom)
            _scale_geom(geom, S)
        for element in (*body.sites, *body.joints, *body.cameras, *body.lights):
            element.pos = np.asarray(element.pos) * S
        for child in body.bodies:
            child.pos = np.asarray(child.pos) * S
            visit(child)

    root = spec.body(ROOT_BODY)
    mass_ref = _subtree_mass(root)
    visit(root)
    pos = np.array(root.pos, dtype=float)
    pos[2] = -shape.scale * geo.sole(phi)
    root.pos = pos

    # Actuators: gravity torques scale with mass x length, so scale the servo
    # gains (kp, kv) and torque limits by that ratio; the standing pose then
    # holds equally well for every shape.
    joints = {j.name for j in _subtree_joints(root)}
    strength = (_subtree_mass(root) / mass_ref) * (shape.standing_height / REF_HEIGHT)
    for act in spec.actuators:
        if act.target not in joints:
            continue
        act.gainprm = np.asarray(act.gainprm) * strength
        act.biasprm = np.asarray(act.biasprm) * strength
        act.forcerange = np.asarray(act.forcerange) * strength


def _subtree_mass(body) -> float:
    total = sum(float(g.mass) for g in body.geoms if not np.isnan(g.mass))
    return total + sum(_subtree_mass(child) for child in body.bodies)


def _subtree_joints(body) -> list:
    return [*body.joints, *(j for child in body.bodies for j in _subtree_joints(child))]


@functools.lru_cache(maxsize=2)
def _parsed(path: str) -> mujoco.MjSpec:
    """The spec of a model file, parsed once: `_build_cached` scales a copy (the same compiled bytes as a
    spec read from the file, a quarter of the time)."""
    return mujoco.MjSpec.from_file(path)


@functools.lru_cache(maxsize=64)
def _build_cached(shape: BodyShape, scene: bool) -> mujoco.MjModel:
    path = SCENE_XML if scene else HUMANOID_XML
    spec = _parsed(str(path)).copy()
    _scale_humanoid(spec, shape)
    try:
        return spec.compile()
    except Exception as exc:  # mujoco raises ValueError with the compiler's message
        raise ValueError(f"{path.name}: compiling for {shape} failed: {exc}") from exc


def build_model(shape: BodyShape | None = None, *, scene: bool = False) -> mujoco.MjModel:
    """The humanoid (``scene=False``) or the whole room (``scene=True``) compiled for ``shape``.

    Loads models/humanoid.xml (or models/scene.xml, which includes it) into
    `mujoco.MjSpec`, scales body positions, geom sizes / fromto, site and joint
    positions per segment, scales each geom's mass with its volume and the
    actuators' gains and torque limits with mass x height, sets the pelvis
    height so the soles touch z = 0 and compiles.

    Compiled models are cached per (shape, scene): the same `MjModel` object is
    returned for equal shapes, so do not modify it in place (copy it with
    ``copy.copy(model)`` first, e.g. to change ``opt.timestep``).
    """
    if shape is None:
        shape = BodyShape()
    if not isinstance(shape, BodyShape):
        raise TypeError(f"build_model: shape must be a BodyShape, got {type(shape).__name__}")
    return _build_cached(shape, bool(scene))


# --------------------------------------------------------------------------- kinematics
class KinematicTree:
    """Flat arrays of the bodies that carry the given sites (and ``bodies``) and their ancestors,
    for `_fk_kernels`. A body's pose depends on its ancestors only, so any tree holding a body
    gives it bit for bit the same pose."""

    def __init__(self, model: mujoco.MjModel, site_ids: np.ndarray, bodies=()) -> None:
        needed: set[int] = set()
        for b in [int(model.site_bodyid[sid]) for sid in site_ids] + [int(b) for b in bodies]:
            while b > 0 and b not in needed:
                needed.add(b)
                b = int(model.body_parentid[b])
        bodies = sorted(needed)                  # MuJoCo numbers parents before children
        self.bodies = np.array(bodies, dtype=np.int64)     # MuJoCo body id of each tree index
        index = {b: k for k, b in enumerate(bodies)}
        nb = len(bodies)
        self.parent = np.array([index.get(int(model.body_parentid[b]), -1) for b in bodies], dtype=np.int64)
        self.body_pos = np.ascontiguousarray(model.body_pos[bodies], dtype=np.float64)
        self.body_mat = np.zeros((nb, 3, 3))
        for k, b in enumerate(bodies):
            mat = np.zeros(9)
            mujoco.mju_quat2Mat(mat, model.body_quat[b])
            self.body_mat[k] = mat.reshape(3, 3)
        jnt = [[j for j in range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b])]
               for b in bodies]
        self.jnt_count = np.array([len(js) for js in jnt], dtype=np.int64)
        self.jnt_start = np.concatenate([[0], np.cumsum(self.jnt_count)[:-1]]).astype(np.int64)
        flat = [j for js in jnt for j in js]
        self.jnt_type = np.array([int(model.jnt_type[j]) for j in flat], dtype=np.int64)
        self.jnt_axis = np.ascontiguousarray(model.jnt_axis[flat].reshape(-1, 3), dtype=np.float64)
        self.jnt_pos = np.ascontiguousarray(model.jnt_pos[flat].reshape(-1, 3), dtype=np.float64)
        self.jnt_qadr = np.array([int(model.jnt_qposadr[j]) for j in flat], dtype=np.int64)
        self.qpos0 = np.ascontiguousarray(model.qpos0, dtype=np.float64)
        self.site_body = np.array([index[int(model.site_bodyid[s])] for s in site_ids], dtype=np.int64)
        self.site_pos = np.ascontiguousarray(model.site_pos[site_ids], dtype=np.float64)
        for b in bodies:
            if int(model.body_mocapid[b]) >= 0:
                raise ValueError("a site hangs on a mocap body; batch kinematics does not model mocap")
        #: the tree as the `_fk_kernels` take it (one structure of the arrays above)
        self.fk_tree = _fk_kernels.FKTree(self.parent, self.body_pos, self.body_mat, self.jnt_start,
                                          self.jnt_count, self.jnt_type, self.jnt_axis, self.jnt_pos,
                                          self.jnt_qadr, self.qpos0)

    def sites(self, qpos: np.ndarray) -> np.ndarray:
        out = np.empty((qpos.shape[0], self.site_body.shape[0], 3))
        _fk_kernels.fk_sites(qpos, self.fk_tree, self.site_body, self.site_pos, out)
        return out


class GeomPoses:
    """World poses of some geoms of a model over a batch of qpos: numba forward kinematics of the
    geoms' bodies and their ancestors only (`KinematicTree` with ``bodies``), equal to MuJoCo's
    ``data.geom_xpos[geom_ids]`` / ``geom_xmat`` after ``mj_kinematics``.

    Holds only arrays copied from the model: cheap to build, safe to share between threads.
    """

    def __init__(self, model: mujoco.MjModel, geom_ids) -> None:
        ids = [int(g) for g in geom_ids]
        for g in ids:
            if not 0 <= g < model.ngeom:
                raise ValueError(f"GeomPoses: geom id {g} is out of range (ngeom={model.ngeom})")
        self.geom_ids = np.array(ids, dtype=np.int64)
        self.nq = int(model.nq)
        self.tree = KinematicTree(model, np.zeros(0, dtype=np.int64), bodies=[int(model.geom_bodyid[g]) for g in ids])
        index = {int(b): k for k, b in enumerate(self.tree.bodies)}
        self.geom_body = np.array([index[int(model.geom_bodyid[g])] for g in ids], dtype=np.int64)
        self.geom_pos = np.ascontiguousarray(model.geom_pos[ids].reshape(-1, 3), dtype=np.float64)
        self.geom_mat = np.zeros((len(ids), 3, 3))
        for k, g in enumerate(ids):
            mat = np.zeros(9)
            mujoco.mju_quat2Mat(mat, model.geom_quat[g])
            self.geom_mat[k] = mat.reshape(3, 3)

    def __call__(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (T, G, 3) and rotation matrices (T, G, 3, 3) for qpos (T, nq) (float64, contiguous)."""
        q = np.ascontiguousarray(qpos, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != self.nq:
            raise ValueError(f"GeomPoses: qpos must have shape (T, nq) with nq={self.nq}, got {np.shape(qpos)}")
        gpos = np.empty((q.shape[0], self.geom_ids.size, 3))
        gmat = np.empty((q.shape[0], self.geom_ids.size, 3, 3))
        _fk_kernels.geom_poses(q, self.tree.fk_tree, self.geom_body, self.geom_pos, self.geom_mat, gpos, gmat)
        return gpos, gmat


_CENTRAL_MIRROR_AXES = np.array([-1.0, 1.0, -1.0])   # a -> -M a for the mirror y -> -y


def _mirror_name(name: str) -> str:
    if name.startswith("l_"):
        return "r_" + name[2:]
    if name.startswith("r_"):
        return "l_" + name[2:]
    return name


class Body:
    """One person of one shape: the compiled model plus forward kinematics and helpers.

    Parameters
    ----------
    shape : BodyShape, optional (default: 1.70 m, average proportions)
    scene : bool
        Build the whole room (models/scene.xml) instead of the humanoid alone.
        The joints and sites are the same either way.

    Attributes
    ----------
    shape, model, data (an `MjData` used by the MuJoCo-based methods; a Body is
    not thread-safe), nq, nv, qpos0 (standing at the origin facing +x),
    joint_names (the hinges, in qpos order), joint_ranges ((n, 2) radians),
    joint_qpos_adr / joint_dof_adr (their indices in qpos / qvel),
    qpos_lower / qpos_upper ((nq,) limits, infinite for the root),
    site_ids ((15,) MuJoCo site ids in OpenNI joint order), root_joint.
    """

    def __init__(self, shape: BodyShape | None = None, *, scene: bool = False) -> None:
        self.shape = BodyShape() if shape is None else shape
        self.scene = bool(scene)
        self.model = build_model(self.shape, scene=self.scene)
        m = self.model
        self.data = mujoco.MjData(m)
        self.nq, self.nv = int(m.nq), int(m.nv)
        self.qpos0 = np.array(m.qpos0, dtype=np.float64)
        self.site_ids = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n) for n in SITE_NAMES],
                                 dtype=np.int64)
        if (self.site_ids < 0).any():
            missing = [n for n, i in zip(SITE_NAMES, self.site_ids) if i < 0]
            raise ValueError(f"the model has no sites {missing}")
        free = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
        if len(free) != 1 or m.jnt_qposadr[free[0]] != 0:
            raise ValueError("the humanoid must have exactly one free joint, first in qpos")
        self.root_joint = m.joint(free[0]).name
        hinges = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
        if len(hinges) != m.njnt - 1:
            raise ValueError("the humanoid may only have hinge joints besides the root")
        self.joint_names: tuple[str, ...] = tuple(m.joint(j).name for j in hinges)
        self.joint_ids = np.array(hinges, dtype=np.int64)
        self.joint_qpos_adr = np.array([m.jnt_qposadr[j] for j in hinges], dtype=np.int64)
        self.joint_dof_adr = np.array([m.jnt_dofadr[j] for j in hinges], dtype=np.int64)
        self.joint_ranges = np.array(m.jnt_range[hinges], dtype=np.float64)
        self.qpos_lower = np.full(self.nq, -np.inf)
        self.qpos_upper = np.full(self.nq, np.inf)
        self.qpos_lower[self.joint_qpos_adr] = self.joint_ranges[:, 0]
        self.qpos_upper[self.joint_qpos_adr] = self.joint_ranges[:, 1]
        self._tree = KinematicTree(m, self.site_ids)
        self._mirror_perm, self._mirror_sign = self._mirror_map()

    @property
    def tree(self) -> KinematicTree:
        """The body's kinematic tree: the arrays the numba forward kinematics reads (shared by
        `harsim.sensing.occlusion` and `harsim.motion.retarget`, which build on it)."""
        return self._tree

    def __repr__(self) -> str:
        return f"Body({self.shape!r}, scene={self.scene})"

    # ----- indices
    def qpos_index(self, joint: str) -> int:
        """Index in qpos of hinge ``joint`` (e.g. "l_elbow")."""
        try:
            return int(self.joint_qpos_adr[self.joint_names.index(joint)])
        except ValueError:
            raise KeyError(f"no hinge named {joint!r}; hinges: {', '.join(self.joint_names)}") from None

    @property
    def standing_height(self) -> float:
        """Top of the head above the soles at qpos0 (m)."""
        return self.shape.standing_height

    # ----- kinematics
    def _check_qpos(self, qpos, batch: bool) -> np.ndarray:
        q = np.asarray(qpos, dtype=np.float64)
        want = "(T, nq)" if batch else "(nq,)"
        if (q.ndim != (2 if batch else 1)) or q.shape[-1] != self.nq:
            raise ValueError(f"qpos must have shape {want} with nq={self.nq}, got {q.shape}")
        return q

    def joints(self, qpos) -> np.ndarray:
        """World positions (15, 3) of the OpenNI joints for one qpos, through `mujoco.mj_kinematics`."""
        q = self._check_qpos(qpos, batch=False)
        self.data.qpos[:] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.site_ids].copy()

    def joints_batch(self, qpos) -> np.ndarray:
        """World positions (T, 15, 3) of the OpenNI joints for qpos of shape (T, nq) (numba kernel)."""
        q = np.ascontiguousarray(self._check_qpos(qpos, batch=True))
        return self._tree.sites(q)

    def site_jacobians(self, qpos) -> np.ndarray:
        """Translational Jacobians (15, 3, nv) of the OpenNI joints w.r.t. qvel at ``qpos``.

        Columns are velocity coordinates (nv = nq - 1: the root's angular
        velocity is 3-D, in the body frame as MuJoCo defines it); step qpos
        with `mujoco.mj_integratePos`.
        """
        q = self._check_qpos(qpos, batch=False)
        m, d = self.model, self.data
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        out = np.zeros((N_JOINTS, 3, self.nv))
        for k, sid in enumerate(self.site_ids):
            mujoco.mj_jacSite(m, d, out[k], None, int(sid))
        return out

    def bone_lengths(self) -> dict[tuple[int, int], float]:
        """Lengths (m) of the OpenNI bones of `recognizer.skeleton.BONES` (constant over poses)."""
        p = self.joints(self.qpos0)
        return {(i, j): float(np.linalg.norm(p[j] - p[i])) for i, j in BONES}

    # ----- qpos helpers
    def clip(self, qpos) -> np.ndarray:
        """A copy of qpos ((nq,) or (T, nq)) with the hinges clipped to their ranges."""
        q = np.array(qpos, dtype=np.float64)
        if q.shape[-1] != self.nq:
            raise ValueError(f"qpos must end with nq={self.nq}, got shape {q.shape}")
        return np.clip(q, self.qpos_lower, self.qpos_upper)

    def set_root(self, qpos, xyz, yaw) -> np.ndarray:
        """A copy of qpos with the root (pelvis) at ``xyz`` and turned by ``yaw`` about world z.

        qpos : (nq,) or (T, nq). xyz : (3,) or (T, 3) world position of the
        pelvis origin (mid-hip); (2,) or (T, 2) sets x, y and keeps the height
        in qpos (e.g. the standing height of qpos0). yaw : radians, scalar or
        (T,); 0 faces +x, pi / 2 faces +y (toward the person's original left).
        The root orientation is replaced by the pure yaw rotation.
        """
        q = np.array(qpos, dtype=np.float64)
        if q.ndim not in (1, 2) or q.shape[-1] != self.nq:
            raise ValueError(f"qpos must have shape (nq,) or (T, nq) with nq={self.nq}, got {q.shape}")
        p = np.asarray(xyz, dtype=np.float64)
        if p.shape[-1] not in (2, 3):
            raise ValueError(f"xyz must have 2 or 3 coordinates, got shape {p.shape}")
        yaw = np.asarray(yaw, dtype=np.float64)
        if not (np.isfinite(p).all() and np.isfinite(yaw).all()):
            raise ValueError("set_root: xyz and yaw must be finite")
        n = p.shape[-1]
        q[..., :n] = p
        q[..., 3] = np.cos(0.5 * yaw)
        q[..., 4] = 0.0
        q[..., 5] = 0.0
        q[..., 6] = np.sin(0.5 * yaw)
        return q

    def _mirror_map(self) -> tuple[np.ndarray, np.ndarray]:
        m = self.model
        perm = np.arange(self.nq)
        sign = np.ones(self.nq)
        for k, name in enumerate(self.joint_names):
            partner = _mirror_name(name)
            if partner not in self.joint_names:
                raise ValueError(f"hinge {name!r} has no mirror partner {partner!r}")
            kp = self.joint_names.index(partner)
            a = m.jnt_axis[self.joint_ids[k]] * _CENTRAL_MIRROR_AXES
            b = m.jnt_axis[self.joint_ids[kp]]
            s = float(a @ b)
            if abs(abs(s) - 1.0) > 1e-9:
                raise ValueError(f"hinges {name!r} and {partner!r} do not have mirrored axes")
            perm[self.joint_qpos_adr[k]] = self.joint_qpos_adr[kp]
            sign[self.joint_qpos_adr[k]] = np.sign(s)
        # root: position y -> -y; quaternion (w, x, y, z) -> (w, -x, y, -z)
        sign[:7] = [1.0, -1.0, 1.0, 1.0, -1.0, 1.0, -1.0]
        return perm, sign

    def mirror_qpos(self, qpos) -> np.ndarray:
        """The left/right mirror image (through the world plane y = 0) of qpos ((nq,) or (T, nq)).

        ``joints(mirror_qpos(q))`` equals ``joints(q)`` with y negated and
        the joints permuted by `recognizer.skeleton.MIRROR`.
        """
        q = np.asarray(qpos, dtype=np.float64)
        if q.shape[-1] != self.nq:
            raise ValueError(f"qpos must end with nq={self.nq}, got shape {q.shape}")
        return q[..., self._mirror_perm] * self._mirror_sign


def mirror_points(points: np.ndarray) -> np.ndarray:
    """World-frame joint positions (..., 15, 3) mirrored through y = 0, joints relabelled left <-> right."""
    p = np.array(points, dtype=np.float64)[..., MIRROR, :]
    p[..., 1] *= -1.0
    return p


def shared_body(shape: BodyShape | None = None) -> Body:
    """One `Body` per shape (humanoid only) for the process, built on first use: clip playback,
    perturbation and synthesis of the same person share it instead of building one each (about
    5 ms). Like any Body it is not thread-safe; its MuJoCo-based methods set the state they read."""
    return _shared_body(BodyShape() if shape is None else shape)


@functools.lru_cache(maxsize=32)
def _shared_body(shape: BodyShape) -> Body:
    return Body(shape)
