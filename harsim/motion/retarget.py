"""Replay of recorded skeletons on the humanoid: body shape fit and per-frame inverse kinematics.

A recording (`recognizer.skeleton.Sequence`, OpenNI sensor frame) becomes a
`harsim.motion.trajectory.Motion` (qpos over time) in three steps:

1. Body shape (`fit_shape`): the median length of every OpenNI bone over the
   frames where both its joints are tracked (confidence > 0.5), fitted with
   `harsim.world.body.BodyShape.from_bone_lengths` (left and right together: the
   model is symmetric), then the trunk refined from the hip distance (see
   `fit_shape`). Bones with fewer than ``min_frames`` such frames are left out
   and reported (`measure_bones`, a `RetargetWarning`, and
   ``meta["retarget"]["bones_too_few_frames"]``).
2. Sensor -> world (`estimate_camera`): CAD-60 gives neither the camera's
   height nor its tilt. The camera is taken as the scene's Kinect
   (models/scene.xml: at x = y = 0 looking horizontally along +x, so the
   person stands at x = depth and faces -x when facing the camera) with its
   height estimated from the recording: the median over frames of the lower
   tracked FOOT's sensor height is put at the fitted body's ankle height, so
   the soles of the replay touch z = 0. Tilt and roll are taken as zero (a
   level camera), not estimated: the one cue in the data, the trunk
   direction, mixes the camera's tilt with the person's lean (up to 50 degrees
   on the couch, 45 sideways over the kitchen counter), while the median trunk
   direction of CAD-60's standing activities lies within about 5 degrees of
   the sensor's y axis. Whatever tilt the camera had goes into the free root
   (the person leans by that much). Without tracked feet the height falls back
   to the scene's 0.8 m. Pass ``camera=`` to use a known pose instead; the
   same pose takes the replay back to the sensor (`RetargetResult.to_sequence`).
3. Inverse kinematics (`retarget`): per frame, Levenberg-Marquardt on the 15
   site residuals (stacked 45 x nv site Jacobians, nv = 32 with the free
   root), each joint weighted by its confidence (1 tracked,
   ``inferred_weight`` for 0 < c < 1, ``untracked_weight`` = 0 for c = 0: an
   untracked joint does not pull), plus a small penalty (``smooth``) on the
   hinges' change from the previous frame, which steadies angles the joints
   barely determine (the twist of a nearly straight limb). Each frame is warm
   started from the previous one; every step is projected onto the hinge
   limits, so all hinges stay in range. Frame 0 starts from a closed-form pose
   of its own joints (root = mid-hip and the trunk frame of hips and neck,
   limb swing / lift / bend / twist pointing the segments at the joints); a
   later frame whose warm-started solution misses a joint by more than
   ``reseed_above`` is solved again from that closed form and the better
   solution kept (this gets the solver out of wrong arm branches, e.g. after
   a hand comes back from an untracked stretch). The solver is the numba
   kernel `harsim.motion._ik_kernels.solve_sequence`: its own forward kinematics and
   analytic Jacobian over the tree of `harsim.world.body`, and a sparse LDL solve
   that follows the kinematic tree (MuJoCo's mj_factorM order). The kernels
   take that tree as one structure, an `_ik_kernels.IKModel` (NamedTuples of
   flat arrays), which `IKTree` builds.

Residuals are reported per joint and frame (`RetargetResult.residual`, metres,
**NaN where the confidence is 0**) and summarised in ``motion.meta["retarget"]``.
`retarget_cached` keeps results in ``harsim.paths.cache_dir("retarget")``
(``$HARSIM_CACHE/retarget`` or the user cache folder's) so a dataset build solves
each recording once.

On CAD-60 (all 60 sequences, default settings; ``bench/retarget.py``): mean
residual 11.1 mm, p95 34.7 mm over the joints with confidence > 0.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from recognizer.files import atomic_savez as _atomic_savez
from recognizer.skeleton import BONES, JOINTS, J, N_JOINTS, Sequence

from harsim.world import _fk_kernels
from harsim.motion import _ik_kernels
from harsim.world.body import Body, BodyShape
from harsim.motion.trajectory import Motion
from harsim.paths import cache_dir
from harsim.world.camera import CameraPose

__all__ = [
    "RETARGET_VERSION", "DEFAULT_CAMERA_HEIGHT", "BoneMeasurement", "RetargetResult", "RetargetWarning",
    "SolverSettings", "measure_bones", "fit_shape", "estimate_camera", "initial_qpos", "retarget",
    "retarget_cached", "cache_key", "default_cache_dir", "IKTree",
]

#: Bump when a change of the solver changes its results: old cache entries are then not used.
RETARGET_VERSION = 1
#: Height (m) of the scene's Kinect (models/scene.xml, body "kinect_mount").
DEFAULT_CAMERA_HEIGHT = 0.8
#: A joint is "tracked" for the shape fit above this confidence (OpenNI: 1 tracked, 0.5 inferred).
TRACKED_ABOVE = 0.5



class RetargetWarning(UserWarning):
    """A shape could not be measured fully from a recording (some bones have too few tracked frames)."""


# --------------------------------------------------------------------------- shape
@dataclass(frozen=True)
class BoneMeasurement:
    """Bone lengths measured on a recording.

    lengths : {(parent, child): median length (m)} for bones with at least ``min_frames`` tracked frames.
    frames : {(parent, child): number of frames with both joints tracked}, every bone of `BONES`.
    too_few : names ("L_SHOULDER-L_ELBOW", ...) of the bones left out.
    """

    lengths: dict
    frames: dict
    too_few: tuple[str, ...]


def _bone_name(bone: tuple[int, int]) -> str:
    return f"{JOINTS[bone[0]]}-{JOINTS[bone[1]]}"


def measure_bones(seq: Sequence, *, min_frames: int = 30) -> BoneMeasurement:
    """Median length of every bone over the frames where both of its joints have confidence > 0.5."""
    P, C = seq.positions, seq.confidence
    ok = C > TRACKED_ABOVE
    lengths, frames, too_few = {}, {}, []
    for a, b in BONES:
        m = ok[:, a] & ok[:, b]
        n = int(m.sum())
        frames[(a, b)] = n
        if n >= max(1, min(int(min_frames), seq.n_frames)):
            lengths[(a, b)] = float(np.median(np.linalg.norm(P[m, b] - P[m, a], axis=1)))
        else:
            too_few.append(_bone_name((a, b)))
    return BoneMeasurement(lengths, frames, tuple(too_few))


def fit_shape(seq: Sequence, *, min_frames: int = 30, warn: bool = True) -> BodyShape:
    """The `BodyShape` whose bones best match the recording's median bone lengths.

    The bones go through `BodyShape.from_bone_lengths`; then the trunk is
    refined (`_refine_trunk`), because the 14 bones leave the pelvis width to a
    compromise the data does not support: OpenNI's trunk is rigid, with TORSO
    exactly halfway between NECK and mid-hip, whereas the model's TORSO (the
    waist pivot) sits at 0.25 : 0.24 of that span, so matching NECK-TORSO and
    TORSO-HIP exactly shrinks the hips by ~2 cm a side. The refinement sets
    ``hip_width`` from the measured L_HIP-R_HIP distance and ``trunk`` from
    NECK-TORSO and TORSO-mid-hip together (least squares on log lengths).

    Parameters
    ----------
    seq : Sequence
    min_frames : int, default=30
        A bone (or trunk distance) needs this many frames with both joints
        tracked (confidence > 0.5) to be measured; the others are left out (a
        segment no bone measures keeps factor 1, a side measured on one side
        only takes it).
    warn : bool, default=True
        Emit a `RetargetWarning` naming the bones left out (`measure_bones`
        gives them as data).

    Returns
    -------
    BodyShape
        The default shape when no bone is measured.
    """
    m = measure_bones(seq, min_frames=min_frames)
    name = seq.meta.get("id", "sequence")
    if m.too_few and warn:
        warnings.warn(f"{name}: too few tracked frames (< {min_frames}) to measure "
                      f"{', '.join(m.too_few)}; fitted without them", RetargetWarning, stacklevel=2)
    if not m.lengths:
        return BodyShape()
    try:
        shape = BodyShape.from_bone_lengths(m.lengths)
        return _refine_trunk(shape, seq, min_frames)
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None


def _refine_trunk(shape: BodyShape, seq: Sequence, min_frames: int) -> BodyShape:
    """``shape`` with hip_width from the hip distance and trunk from the two halves of the trunk."""
    P, ok = seq.positions, seq.confidence > TRACKED_ABOVE
    nk, to, lh, rh = J["NECK"], J["TORSO"], J["L_HIP"], J["R_HIP"]
    rows = ok[:, nk] & ok[:, to] & ok[:, lh] & ok[:, rh]
    if rows.sum() < max(1, min(min_frames, seq.n_frames)):
        return shape
    Q = P[rows]
    mid = 0.5 * (Q[:, lh] + Q[:, rh])
    measured = {
        "neck_torso": np.median(np.linalg.norm(Q[:, nk] - Q[:, to], axis=1)),
        "torso_mid": np.median(np.linalg.norm(Q[:, to] - mid, axis=1)),
        "hips": np.median(np.linalg.norm(Q[:, lh] - Q[:, rh], axis=1)),
    }
    model = _trunk_distances(shape)
    ratio = {k: measured[k] / model[k] for k in measured}
    if not all(np.isfinite(r) and r > 0 for r in ratio.values()):
        return shape
    # each distance is proportional to one factor (trunk; trunk; hip_width) in the model
    trunk = shape.trunk * math.exp(0.5 * (math.log(ratio["neck_torso"]) + math.log(ratio["torso_mid"])))
    return shape.replace(trunk=trunk, hip_width=shape.hip_width * ratio["hips"])


def _trunk_distances(shape: BodyShape) -> dict[str, float]:
    p = _rest_joints(_ik_tree(shape).body)
    mid = 0.5 * (p[J["L_HIP"]] + p[J["R_HIP"]])
    return {"neck_torso": float(np.linalg.norm(p[J["NECK"]] - p[J["TORSO"]])),
            "torso_mid": float(np.linalg.norm(p[J["TORSO"]] - mid)),
            "hips": float(np.linalg.norm(p[J["L_HIP"]] - p[J["R_HIP"]]))}


# --------------------------------------------------------------------------- camera
def _rest_joints(body: Body) -> np.ndarray:
    """World joints (15, 3) at qpos0, through the numba FK (no shared MjData: thread-safe)."""
    return body.joints_batch(body.qpos0[None])[0]


def _ankle_height(body: Body) -> float:
    return float(np.mean(_rest_joints(body)[[J["L_FOOT"], J["R_FOOT"]], 2]))


def estimate_camera(seq: Sequence, shape: BodyShape | None = None, *, min_frames: int = 10) -> CameraPose:
    """A level camera at the scene's Kinect position, its height estimated from the recording's feet.

    The camera sits at (0, 0, h) looking along +x (yaw = pitch = roll = 0), with
    h = ankle height of ``shape`` at rest - median over frames of the sensor y
    of the lower tracked foot (confidence > 0.5; ``min_frames`` such frames
    needed, else h = `DEFAULT_CAMERA_HEIGHT`). See the module docstring for why
    the tilt is not estimated.
    """
    return _estimate_camera(seq, shape, min_frames=min_frames)[0]


def _estimate_camera(seq: Sequence, shape: BodyShape | None, *, min_frames: int = 10) -> tuple[CameraPose, str]:
    shape = BodyShape() if shape is None else shape
    P, C = seq.positions, seq.confidence
    feet = [J["L_FOOT"], J["R_FOOT"]]
    y = np.where(C[:, feet] > TRACKED_ABOVE, P[:, feet, 1], np.inf).min(axis=1)
    y = y[np.isfinite(y)]
    if y.size < min_frames:
        return CameraPose(position=(0.0, 0.0, DEFAULT_CAMERA_HEIGHT)), "default"
    h = _ankle_height(_ik_tree(shape).body) - float(np.median(y))
    if not 0.05 <= h <= 4.0:
        raise ValueError(f"{seq.meta.get('id', 'sequence')}: the feet imply a camera {h:.2f} m above the "
                         "floor; pass camera= explicitly")
    return CameraPose(position=(0.0, 0.0, h)), "feet"


# --------------------------------------------------------------------------- kinematic tree
class IKTree:
    """One `Body`'s kinematic tree in the form `harsim.motion._ik_kernels` works on, and the solver on it.

    ``model`` is the `_ik_kernels.IKModel` every kernel takes, built here and
    only here: ``model.tree`` the forward-kinematics arrays of `harsim.world.body`'s
    tree (``Body.tree``) with each joint's velocity address and body,
    ``model.sites`` each site's chain of joints to the root, ``model.dofs``
    each dof's qpos address, limits and parent dof (and the limits per qpos),
    ``model.seed`` the index tables of the closed-form seed (checked against
    the hinge axes it assumes). `jacobians` gives the analytic site Jacobians;
    `solve` runs the solver.
    """

    def __init__(self, body: Body) -> None:
        m = body.model
        t = body.tree
        if np.any(t.jnt_type == _fk_kernels.BALL):
            raise ValueError("harsim.motion.retarget does not support ball joints")
        self.body = body
        self.nq, self.nv = body.nq, body.nv
        qadr_to_dof = {int(m.jnt_qposadr[j]): int(m.jnt_dofadr[j]) for j in range(m.njnt)}
        tree = _ik_kernels.Tree(
            parent=t.parent, body_pos=t.body_pos, body_mat=t.body_mat, jnt_start=t.jnt_start,
            jnt_count=t.jnt_count, jnt_type=t.jnt_type, jnt_axis=t.jnt_axis, jnt_pos=t.jnt_pos,
            jnt_qadr=t.jnt_qadr,
            jnt_dadr=np.array([qadr_to_dof[int(a)] for a in t.jnt_qadr], dtype=np.int64),
            jnt_body=np.repeat(np.arange(t.parent.size, dtype=np.int64), t.jnt_count),
            qpos0=t.qpos0)
        chains = []
        for b in t.site_body:
            bodies = []
            b = int(b)
            while b >= 0:
                bodies.append(b)
                b = int(t.parent[b])
            chains.append([j for bb in reversed(bodies)
                           for j in range(t.jnt_start[bb], t.jnt_start[bb] + t.jnt_count[bb])])
        chain_len = np.array([len(c) for c in chains], dtype=np.int64)
        sites = _ik_kernels.Sites(
            site_body=t.site_body, site_pos=t.site_pos,
            chain_start=np.concatenate([[0], np.cumsum(chain_len)[:-1]]).astype(np.int64),
            chain_len=chain_len, chain_jnt=np.array([j for c in chains for j in c], dtype=np.int64))
        dof_qadr = np.full(self.nv, -1, dtype=np.int64)
        dof_lo = np.full(self.nv, -np.inf)
        dof_hi = np.full(self.nv, np.inf)
        for k, (qa, da) in enumerate(zip(body.joint_qpos_adr, body.joint_dof_adr)):
            dof_qadr[da] = qa
            dof_lo[da], dof_hi[da] = body.joint_ranges[k]
        dofs = _ik_kernels.Dofs(
            dof_qadr=dof_qadr, dof_lo=dof_lo, dof_hi=dof_hi, dof_parent=np.array(m.dof_parentid, dtype=np.int64),
            qlo=np.ascontiguousarray(body.qpos_lower), qhi=np.ascontiguousarray(body.qpos_upper))
        self.model = _ik_kernels.IKModel(tree=tree, sites=sites, dofs=dofs, seed=_seed_tables(body))

    def jacobians(self, qpos) -> np.ndarray:
        """Translational Jacobians (15, 3, nv) of the OpenNI sites at qpos (nq,), analytic (numba)."""
        q = np.ascontiguousarray(qpos, dtype=np.float64)
        out = np.zeros((self.model.sites.site_body.size, 3, self.nv))
        _ik_kernels.site_jacobians(q, self.model, out)
        return out

    def solve(self, targets, weights, q_init, *, first_iters, iters, damping, tol, reseed_above, smooth):
        """Run `_ik_kernels.solve_sequence` on ``model``.

        Returns qpos (T, nq), residual (T, 15) for every joint, iterations (T,), reseeded (T,) bool.
        """
        T = targets.shape[0]
        qpos = np.empty((T, self.nq))
        resid = np.empty((T, self.model.sites.site_body.size))
        n_iter = np.empty(T, dtype=np.int64)
        reseeded = np.empty(T, dtype=np.bool_)
        options = _ik_kernels.SolveOptions(
            first_iters=int(first_iters), iters=int(iters), damping=float(damping), tol=float(tol),
            reseed_above=float(reseed_above), smooth=float(smooth))
        _ik_kernels.solve_sequence(np.ascontiguousarray(targets, dtype=np.float64),
                                   np.ascontiguousarray(weights, dtype=np.float64),
                                   np.ascontiguousarray(q_init, dtype=np.float64),
                                   options, self.model, qpos, resid, n_iter, reseeded)
        return qpos, resid, n_iter, reseeded


def _seed_tables(body: Body) -> _ik_kernels.Seed:
    """Index tables of `_ik_kernels.seed_pose`, checked against the axes it assumes."""
    m = body.model
    bodies = sorted(_tree_bodies(m, body.site_ids))       # the numbering of harsim.world.body's tree
    if len(bodies) != body.tree.parent.size:
        raise ValueError("harsim.motion.retarget: the kinematic tree of harsim.world.body has changed its bodies")
    index = {b: k for k, b in enumerate(bodies)}

    def jnt(name, axis):
        j = m.joint(name)
        if not np.allclose(m.jnt_axis[j.id], axis):
            raise ValueError(f"harsim.motion.retarget: joint {name!r} has axis {m.jnt_axis[j.id]}, the seed "
                             f"assumes {axis} (the conventions of models/humanoid.xml)")
        return int(m.jnt_qposadr[j.id])

    def site(name):
        return J[name]

    def parent_of(joint_name):
        return index[int(m.body_parentid[int(m.jnt_bodyid[m.joint(joint_name).id])])]

    root = np.array([site("L_HIP"), site("R_HIP"), site("NECK"), 0,
                     jnt("waist_bend", (0, 1, 0)), jnt("waist_side", (-1, 0, 0)),
                     jnt("waist_twist", (0, 0, 1))], dtype=np.int64)
    limbs, sides = [], []
    for prefix, s in (("l", 1.0), ("r", -1.0)):
        P = prefix.upper()
        for root_j, mid_j, end_j, upper, bend, bend_axis, bend_sign in (
                ("SHOULDER", "ELBOW", "HAND", "shoulder", "elbow", (0, -1, 0), 1),
                ("HIP", "KNEE", "FOOT", "hip", "knee", (0, 1, 0), -1)):
            limbs.append([site(f"{P}_{root_j}"), site(f"{P}_{mid_j}"), site(f"{P}_{end_j}"),
                          parent_of(f"{prefix}_{upper}_swing"),
                          jnt(f"{prefix}_{upper}_swing", (0, -1, 0)), jnt(f"{prefix}_{upper}_lift", (s, 0, 0)),
                          jnt(f"{prefix}_{upper}_twist", (0, 0, s)), jnt(f"{prefix}_{bend}", bend_axis),
                          bend_sign])
            sides.append(s)
    neck = np.array([site("NECK"), site("HEAD"), parent_of("neck_bend"),
                     jnt("neck_bend", (0, 1, 0)), jnt("neck_side", (-1, 0, 0))], dtype=np.int64)
    return _ik_kernels.Seed(root=root, limbs=np.array(limbs, dtype=np.int64), limb_side=np.array(sides), neck=neck)


def _tree_bodies(m, site_ids) -> set[int]:
    """MuJoCo ids of the bodies of `harsim.world.body.KinematicTree`: the sites' bodies and their ancestors."""
    needed: set[int] = set()
    for sid in site_ids:
        b = int(m.site_bodyid[sid])
        while b > 0 and b not in needed:
            needed.add(b)
            b = int(m.body_parentid[b])
    return needed


_TREES: dict[BodyShape, IKTree] = {}


def _ik_tree(shape: BodyShape) -> IKTree:
    tree = _TREES.get(shape)
    if tree is None:
        if len(_TREES) >= 64:
            _TREES.pop(next(iter(_TREES)))
        tree = _TREES[shape] = IKTree(Body(shape))
    return tree


# --------------------------------------------------------------------------- solving
def initial_qpos(body: Body, joints_world: np.ndarray, weights: np.ndarray,
                 camera: CameraPose | None = None) -> np.ndarray:
    """Where the solver starts frame 0 before its own seeding: standing, facing the camera.

    The standing pose (qpos0) turned to face ``camera`` (the origin without one)
    and shifted so that the joints with weight > 0 have the centroid of their
    targets; qpos0 at the origin when no joint has weight. Only weighted joints
    are read. The solver then seeds the root from the hips and neck and the
    limbs from their joints (`_ik_kernels.seed_pose`) when those are weighted.

    joints_world : (15, 3) targets of frame 0; weights : (15,).
    """
    p = np.asarray(joints_world, dtype=np.float64)
    ok = np.asarray(weights) > 0
    q = body.qpos0.copy()
    if not ok.any():
        return q
    c = p[ok].mean(axis=0)
    cam = np.zeros(3) if camera is None else np.asarray(camera.position)
    yaw = math.atan2(cam[1] - c[1], cam[0] - c[0]) if np.hypot(*(cam - c)[:2]) > 1e-6 else math.pi
    q = body.set_root(q, q[:3], yaw)
    model_c = body.joints_batch(q[None])[0][ok].mean(axis=0)
    q[:3] += c - model_c
    return q


@dataclass(frozen=True)
class SolverSettings:
    """Options of `retarget` (validated here, once); part of the cache key.

    iters, first_iters : maximum Levenberg-Marquardt iterations per frame and for
        frame 0 or a re-seeded frame; a frame stops earlier once no step
        component exceeds ``tol`` (m or rad).
    damping : Levenberg-Marquardt lambda (m^2) and its floor; it grows tenfold on
        a rejected step. It also holds joints a frame says nothing about (the
        twist of a straight arm, the neck's turn) at their previous angles.
    reseed_above : m; a frame whose warm-started solution leaves a pulling joint
        farther than this from its target is solved again from a closed-form
        pose of its own targets (`_ik_kernels.seed_pose`), keeping the better
        (``inf`` turns this off).
    inferred_weight : weight of a joint with 0 < confidence < 1 (OpenNI
        "inferred"); tracked joints (confidence 1) weigh 1.
    untracked_weight : weight of a joint with confidence 0; 0 (the default)
        means such joints do not pull at all. NiTE 1 (CAD-60) still reports an
        estimate for them, which a small weight (e.g. 0.1) follows where
        nothing else decides.
    weights : 15 per-joint multipliers of those weights (JOINTS order), or None.
    min_frames : see `fit_shape`.
    """

    iters: int = 10
    first_iters: int = 100
    damping: float = 1e-4
    tol: float = 1e-5
    reseed_above: float = 0.05
    smooth: float = 1e-3
    inferred_weight: float = 0.3
    untracked_weight: float = 0.0
    weights: tuple[float, ...] | None = None
    min_frames: int = 30

    def __post_init__(self) -> None:
        for name in ("iters", "first_iters", "min_frames"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"retarget: {name} must be a positive integer, got {v!r}")
            object.__setattr__(self, name, int(v))
        if isinstance(self.smooth, bool) or not isinstance(self.smooth, (int, float, np.integer, np.floating)) \
                or not (math.isfinite(self.smooth) and self.smooth >= 0):
            raise ValueError(f"retarget: smooth must be a finite number >= 0, got {self.smooth!r}")
        object.__setattr__(self, "smooth", float(self.smooth))
        for name in ("damping", "tol", "reseed_above"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) \
                    or math.isnan(v) or v <= 0 or (name != "reseed_above" and math.isinf(v)):
                raise ValueError(f"retarget: {name} must be a positive number, got {v!r}")
            object.__setattr__(self, name, float(v))
        for name in ("inferred_weight", "untracked_weight"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not 0 <= v <= 1:
                raise ValueError(f"retarget: {name} must lie in [0, 1], got {v!r}")
            object.__setattr__(self, name, float(v))
        if self.weights is not None:
            w = np.asarray(self.weights, dtype=np.float64)
            if w.shape != (N_JOINTS,) or not np.isfinite(w).all() or (w < 0).any():
                raise ValueError(f"retarget: weights must be {N_JOINTS} finite non-negative numbers (one per "
                                 f"joint, in JOINTS order), got {self.weights!r}")
            object.__setattr__(self, "weights", tuple(float(x) for x in w))

    def joint_weights(self, confidence: np.ndarray) -> np.ndarray:
        """Solver weights (T, 15) from confidences (T, 15)."""
        c = np.asarray(confidence, dtype=np.float64)
        w = np.where(c >= 1.0, 1.0, np.where(c > 0.0, self.inferred_weight, self.untracked_weight))
        if self.weights is not None:
            w = w * np.asarray(self.weights)
        return w

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["weights"] = None if self.weights is None else list(self.weights)
        return d


@dataclass(eq=False)
class RetargetResult:
    """The output of `retarget`.

    Attributes
    ----------
    motion : Motion
        qpos (T, nq) at the recording's fps, its labels and activity; ``meta``
        holds ``source``, ``source_id``, ``subject`` and ``retarget`` (version,
        camera, shape and how each was obtained, bones too rarely tracked to
        measure, solver settings, iterations, re-seeded frames, and the
        residual summary in mm: mean, p95, max, per joint).
    residual : ndarray (T, 15)
        |recorded - replayed| joint position (m) per frame and joint, **NaN
        where the recorded confidence is 0** (such joints do not pull: their
        distance is no fit error).
    shape : BodyShape
    camera : CameraPose
        The sensor -> world transform used (`CameraPose.sensor_to_world`); the
        same pose takes the replay back to the sensor frame (`to_sequence`).
    confidence : ndarray (T, 15), the recording's.
    iterations : ndarray (T,), solver iterations per frame.
    from_cache : bool
    """

    motion: Motion
    residual: np.ndarray
    shape: BodyShape
    camera: CameraPose
    confidence: np.ndarray
    iterations: np.ndarray
    from_cache: bool = False

    @property
    def summary(self) -> dict[str, Any]:
        """The residual summary (mm) of ``motion.meta["retarget"]``."""
        return self.motion.meta["retarget"]["residual"]

    def joints_world(self) -> np.ndarray:
        """World positions (T, 15, 3) of the replayed joints."""
        return _ik_tree(self.shape).body.joints_batch(self.motion.qpos)

    def to_sequence(self) -> Sequence:
        """The clean replay as the recording's camera sees it: FK -> `camera` -> sensor frame.

        Confidence, fps, labels and activity are copied from the recording;
        meta has the recording's ``id``, ``subject`` and ``source="replay"``.
        """
        pos = self.camera.world_to_sensor(self.joints_world())
        meta = {"id": self.motion.meta.get("source_id"), "subject": self.motion.meta.get("subject"),
                "source": "replay", "replay_of": self.motion.meta.get("source")}
        return Sequence(positions=pos, confidence=self.confidence.copy(), fps=self.motion.fps,
                        labels=self.motion.labels.copy(), activity=self.motion.activity, meta=meta)


def _summary(residual: np.ndarray) -> dict[str, Any]:
    mm = residual * 1000.0
    ok = np.isfinite(mm)
    per_joint = {}
    for k, name in enumerate(JOINTS):
        col = mm[ok[:, k], k]
        per_joint[name] = round(float(col.mean()), 3) if col.size else None
    v = mm[ok]
    if not v.size:
        return {"mean_mm": None, "p95_mm": None, "max_mm": None, "n": 0, "per_joint_mean_mm": per_joint}
    return {"mean_mm": round(float(v.mean()), 3), "p95_mm": round(float(np.percentile(v, 95)), 3),
            "max_mm": round(float(v.max()), 3), "n": int(v.size), "per_joint_mean_mm": per_joint}


def _key_settings(camera: CameraPose | None, shape: BodyShape | None, settings: SolverSettings) -> dict:
    return {"camera": None if camera is None else camera.to_dict(),
            "shape": None if shape is None else dataclasses.asdict(shape), **settings.to_dict()}


def _solve(seq: Sequence, camera: CameraPose | None, shape: BodyShape | None, settings: SolverSettings):
    """The solver part of `retarget`: everything the cache stores."""
    measured = measure_bones(seq, min_frames=settings.min_frames)
    shape_source = "given" if shape is not None else "fit"
    if shape is None:
        shape = fit_shape(seq, min_frames=settings.min_frames, warn=False)
    camera_source = "given"
    if camera is None:
        camera, camera_source = _estimate_camera(seq, shape)
    tree = _ik_tree(shape)
    targets = camera.sensor_to_world(seq.positions)
    w = settings.joint_weights(seq.confidence)
    q_init = initial_qpos(tree.body, targets[0], w[0], camera)
    qpos, resid, n_iter, reseeded = tree.solve(
        targets, w, q_init, first_iters=settings.first_iters, iters=settings.iters, damping=settings.damping,
        tol=settings.tol, reseed_above=settings.reseed_above, smooth=settings.smooth)
    resid = np.where(seq.confidence > 0, resid, np.nan)
    info = {
        "camera": camera.to_dict(), "camera_source": camera_source,
        "shape": dataclasses.asdict(shape), "shape_source": shape_source,
        "bones_too_few_frames": list(measured.too_few),
        "mean_iterations": round(float(n_iter.mean()), 3),
        "reseeded_frames": int(reseeded[1:].sum()),
    }
    return qpos, resid, n_iter, shape, camera, info


def _assemble(seq, qpos, resid, n_iter, shape, camera, info, key_settings, from_cache) -> RetargetResult:
    meta = {
        "source": seq.meta.get("source"), "source_id": seq.meta.get("id"), "subject": seq.meta.get("subject"),
        # through JSON, so a result read from the cache has exactly the meta of a fresh one
        "retarget": json.loads(json.dumps({"version": RETARGET_VERSION, **info, "settings": key_settings,
                                           "residual": _summary(resid)})),
    }
    motion = Motion(qpos=qpos, fps=seq.fps, shape=shape, labels=np.asarray(seq.labels, dtype=object).copy(),
                    activity=seq.activity or "", meta=meta)
    return RetargetResult(motion=motion, residual=resid, shape=shape, camera=camera,
                          confidence=seq.confidence.copy(), iterations=n_iter, from_cache=from_cache)


def _check_inputs(seq, camera, shape) -> None:
    if not isinstance(seq, Sequence):
        raise TypeError(f"retarget: seq must be a recognizer.skeleton.Sequence, got {type(seq).__name__}")
    if camera is not None and not isinstance(camera, CameraPose):
        raise TypeError(f"retarget: camera must be a CameraPose, got {type(camera).__name__}")
    if shape is not None and not isinstance(shape, BodyShape):
        raise TypeError(f"retarget: shape must be a BodyShape, got {type(shape).__name__}")


def retarget(seq: Sequence, *, camera: CameraPose | None = None, shape: BodyShape | None = None,
             **options) -> RetargetResult:
    """Replay a recording on the humanoid: fit the shape, then solve every frame's joint angles.

    Parameters
    ----------
    seq : Sequence
        Joint positions in the OpenNI sensor frame.
    camera : CameraPose, optional
        The recording camera's pose in the world; default `estimate_camera`.
    shape : BodyShape, optional
        Default `fit_shape`.
    **options
        `SolverSettings` fields: ``iters=10``, ``first_iters=100``,
        ``damping=1e-4``, ``tol=1e-5``, ``reseed_above=0.05``,
        ``inferred_weight=0.3``, ``weights=None``, ``min_frames=30``.

    Returns
    -------
    RetargetResult

    Examples
    --------
    >>> from recognizer.cad60 import default_data_dir, read_dataset
    >>> seqs = read_dataset(default_data_dir(), subjects=[1])                  # doctest: +SKIP
    >>> seq = next(s for s in seqs if s.meta["id"] == "0512171649")           # doctest: +SKIP
    >>> r = retarget(seq)                                                      # doctest: +SKIP
    >>> r.motion.qpos.shape, round(r.summary["mean_mm"]), r.camera.position    # doctest: +SKIP
    ((1525, 33), 13, (0.0, 0.0, 0.84...))
    """
    _check_inputs(seq, camera, shape)
    settings = _make_settings(options)
    qpos, resid, n_iter, shape_, camera_, info = _solve(seq, camera, shape, settings)
    return _assemble(seq, qpos, resid, n_iter, shape_, camera_, info, _key_settings(camera, shape, settings),
                     from_cache=False)


def _make_settings(options: dict) -> SolverSettings:
    known = {f.name for f in dataclasses.fields(SolverSettings)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise TypeError(f"retarget: unknown option(s) {unknown}; known: {sorted(known)}")
    return SolverSettings(**options)


# --------------------------------------------------------------------------- cache
def default_cache_dir() -> Path:
    """``harsim.paths.cache_dir("retarget")``: ``$HARSIM_CACHE/retarget`` or the user cache folder's."""
    return cache_dir("retarget")


def cache_key(seq: Sequence, *, camera: CameraPose | None = None, shape: BodyShape | None = None,
              **options) -> str:
    """Key of ``retarget(seq, ...)``: positions, confidence, camera, shape, solver settings, RETARGET_VERSION."""
    settings = _key_settings(camera, shape, _make_settings(options))
    h = hashlib.sha256()
    h.update(f"harsim.retarget v{RETARGET_VERSION}\n".encode())   # the cache key of earlier versions: caches stay valid
    h.update(np.ascontiguousarray(seq.positions, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(seq.confidence, dtype="<f8").tobytes())
    h.update(json.dumps(settings, sort_keys=True).encode())
    return h.hexdigest()[:32]


def retarget_cached(seq: Sequence, cache_dir: str | os.PathLike | None = None, *,
                    camera: CameraPose | None = None, shape: BodyShape | None = None,
                    **options) -> RetargetResult:
    """`retarget` with its solution kept in ``cache_dir`` (default `default_cache_dir`).

    The entry ``<cache_key>.npz`` holds qpos, residual, iterations and the
    solver info (shape, camera, ...); it is written atomically (temporary file,
    then rename) and read with ``allow_pickle=False``. Labels, activity and
    provenance always come from ``seq``. An unreadable or mismatched entry is
    solved again and overwritten.
    """
    _check_inputs(seq, camera, shape)
    settings = _make_settings(options)
    key_settings = _key_settings(camera, shape, settings)
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = folder / f"{cache_key(seq, camera=camera, shape=shape, **options)}.npz"
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as f:
                if int(f["version"]) != RETARGET_VERSION:
                    raise ValueError("old version")
                info = json.loads(str(f["info"]))
                qpos, resid, n_iter = f["qpos"], f["residual"], f["iterations"]
            shape_ = BodyShape(**info["shape"])
            camera_ = CameraPose.from_dict(info["camera"])
            if qpos.shape[0] == seq.n_frames and resid.shape == (seq.n_frames, N_JOINTS):
                return _assemble(seq, qpos, resid, n_iter, shape_, camera_, info, key_settings, from_cache=True)
        except (OSError, ValueError, KeyError, TypeError, json.JSONDecodeError):
            pass
    qpos, resid, n_iter, shape_, camera_, info = _solve(seq, camera, shape, settings)
    _atomic_savez(path, qpos=qpos, residual=resid, iterations=n_iter, info=np.array(json.dumps(info)),
                  version=np.array(RETARGET_VERSION))
    return _assemble(seq, qpos, resid, n_iter, shape_, camera_, info, key_settings, from_cache=False)


