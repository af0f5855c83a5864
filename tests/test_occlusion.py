"""harsim.sensing.occlusion: the numba self-occlusion caster against MuJoCo's rays (harsim.sensing.raycast.ray_occlusion)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numba
import numpy as np
import pytest

from harsim.world import _fk_kernels
from harsim.world.body import SITE_NAMES, Body, BodyShape
from harsim.sensing.occlusion import CONTAIN_TOL, BodyOcclusion, body_geomgroups
from harsim.sensing.raycast import ray_occlusion
from recognizer.skeleton import JOINTS, J, N_JOINTS

# The joints that models/humanoid.xml puts exactly on a geom surface (chest top; shin end, foot top).
ON_SURFACE = {J["NECK"], J["L_FOOT"], J["R_FOOT"]}
FRONT_CAMERA = np.array([2.5, 0.0, 1.0])


@pytest.fixture(scope="module")
def body() -> Body:
    return Body()


@pytest.fixture(scope="module")
def caster(body) -> BodyOcclusion:
    return BodyOcclusion(body)


def random_poses(b: Body, rng: np.random.Generator, n: int, *, upright_share: float = 0.5) -> np.ndarray:
    """Hinges uniform in their ranges; some upright with a random heading, the rest in any orientation."""
    q = np.tile(b.qpos0, (n, 1))
    lo, hi = b.joint_ranges.T
    q[:, b.joint_qpos_adr] = rng.uniform(lo, hi, size=(n, lo.size))
    k = int(n * upright_share)
    q[:k] = b.set_root(q[:k], rng.uniform(-0.4, 0.4, (k, 2)), rng.uniform(-np.pi, np.pi, k))
    quat = rng.normal(size=(n - k, 4))
    q[k:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    q[k:, :3] = rng.uniform(-0.4, 0.4, (n - k, 3)) + [0.0, 0.0, 0.9]
    return q


def random_cameras(rng: np.random.Generator, n: int) -> np.ndarray:
    ang = rng.uniform(-np.pi, np.pi, n)
    r = rng.uniform(0.8, 4.0, n)
    return np.c_[r * np.cos(ang), r * np.sin(ang), rng.uniform(0.3, 2.5, n)]


def reference(b: Body, qpos, cams, joints, **kw) -> np.ndarray:
    """ray_occlusion frame by frame (it takes one camera position per call)."""
    gg = body_geomgroups(b.model)
    return np.array([ray_occlusion(b.model, b.data, cams[t], joints[t:t + 1], qpos=qpos[t:t + 1], geomgroup=gg,
                                   flg_static=False, **kw)[0] for t in range(len(qpos))])


# --------------------------------------------------------------------------- agreement with MuJoCo
@pytest.mark.parametrize("shape", [BodyShape(), BodyShape(height=1.93, thigh=1.12, shin=0.95, trunk=0.92)])
def test_agrees_with_mujoco_rays_on_random_poses(shape):
    b = Body(shape)
    caster = BodyOcclusion(b)
    rng = np.random.default_rng(7)
    n = 600
    q = random_poses(b, rng, n)
    cams = random_cameras(rng, n)
    world = b.joints_batch(q)
    ours = caster.mask(q, cams, world)
    ref = reference(b, q, cams, world, contain_tol=CONTAIN_TOL)
    agreement = float((ours == ref).mean())
    assert agreement >= 0.995, agreement
    assert 0.05 < ours.mean() < 0.5                  # the poses do hide joints: the test is not vacuous
    # with ray_occlusion's default (no tolerance) the only differences are the joints on a surface,
    # whose "inside" both decide by rounding
    ours0 = caster.mask(q, cams, world, contain_tol=0.0)
    ref0 = reference(b, q, cams, world)
    differ = set(np.nonzero((ours0 != ref0).any(axis=0))[0].tolist())
    assert differ <= ON_SURFACE, [JOINTS[j] for j in differ]
    rest = sorted(set(range(N_JOINTS)) - ON_SURFACE)
    assert (ours0[:, rest] == ours[:, rest]).all()


def test_geom_poses_match_mujoco_kinematics(body, caster):
    rng = np.random.default_rng(1)
    q = random_poses(body, rng, 40)
    gpos, gmat = caster.geom_poses(q)
    d = mujoco.MjData(body.model)
    for t in range(len(q)):
        d.qpos[:] = q[t]
        mujoco.mj_kinematics(body.model, d)
        np.testing.assert_allclose(gpos[t], d.geom_xpos[caster.geom_ids], atol=1e-12)
        np.testing.assert_allclose(gmat[t], d.geom_xmat[caster.geom_ids].reshape(-1, 3, 3), atol=1e-12)
    # the body-pose kernel behind it is the tree walk of Body.joints_batch
    t = body._tree
    nb = t.parent.size
    xpos, xmat = np.empty((len(q), nb, 3)), np.empty((len(q), nb, 3, 3))
    _fk_kernels.fk_bodies(q, 0, len(q), t.fk_tree, xpos, xmat)
    sites = np.einsum("tsij,sj->tsi", xmat[:, t.site_body], t.site_pos) + xpos[:, t.site_body]
    np.testing.assert_allclose(sites, body.joints_batch(q), atol=1e-12)


def test_casts_against_every_humanoid_geom(body, caster):
    m = body.model
    assert caster.geom_ids.tolist() == list(range(m.ngeom))          # the humanoid model is all body
    assert set(caster.geom_names) >= {"chest", "head", "l_hand", "r_foot", "pelvis"}
    assert {int(t) for t in caster.geom_types} == {int(mujoco.mjtGeom.mjGEOM_CAPSULE),
                                                    int(mujoco.mjtGeom.mjGEOM_ELLIPSOID),
                                                    int(mujoco.mjtGeom.mjGEOM_BOX)}
    assert caster.other_geoms.size == 0
    scene = BodyOcclusion(Body(scene=True))                            # same geoms in the room model
    assert scene.geom_names == caster.geom_names
    assert BodyOcclusion(body.model).geom_names == caster.geom_names   # from a bare MjModel too


# --------------------------------------------------------------------------- poses with a known answer
def test_standing_front_and_back_views_hide_nothing(body, caster):
    for yaw in (0.0, np.pi):                                           # facing the camera, then turned away
        q = body.set_root(body.qpos0, (0.0, 0.0), yaw)
        assert not caster.mask(q, FRONT_CAMERA).any()
    # without the tolerance the ankles sit on their shins' surface and may or may not hide themselves
    q = body.set_root(body.qpos0, (0.0, 0.0), 0.0)
    extra = caster.mask(q, FRONT_CAMERA, contain_tol=0.0)
    assert set(np.nonzero(extra)[0].tolist()) <= ON_SURFACE


@pytest.mark.parametrize("side", ["L", "R"])
def test_sideways_body_hides_the_far_arm(body, caster, side):
    yaw = np.pi / 2 if side == "L" else -np.pi / 2                     # this side turned away from the camera
    near = "R" if side == "L" else "L"
    q = body.set_root(body.qpos0, (0.0, 0.0), yaw)
    occ = caster.mask(q, FRONT_CAMERA)
    for part in ("HAND", "ELBOW", "SHOULDER", "KNEE", "FOOT"):
        assert occ[J[f"{side}_{part}"]], f"{side}_{part}"
    for part in ("HAND", "ELBOW", "SHOULDER", "KNEE", "FOOT"):
        assert not occ[J[f"{near}_{part}"]], f"{near}_{part}"
    assert not occ[J["HEAD"]]
    world = body.joints(q)
    assert (occ == ray_occlusion(body.model, body.data, FRONT_CAMERA, world, qpos=q[None],
                                 geomgroup=body_geomgroups(body.model), flg_static=False,
                                 contain_tol=CONTAIN_TOL)).all()


def test_arm_pointing_at_the_camera_hides_its_shoulder_and_elbow(body, caster):
    q = body.qpos0.copy()
    q[body.qpos_index("r_shoulder_swing")] = np.pi / 2                 # right arm straight forward
    world = body.joints(q)
    cam = np.array([2.5, world[J["R_SHOULDER"], 1], world[J["R_SHOULDER"], 2]])
    occ = caster.mask(q, cam)
    assert set(np.nonzero(occ)[0].tolist()) == {J["R_SHOULDER"], J["R_ELBOW"]}
    assert not caster.mask(q, cam, margin=1.0)[J["R_ELBOW"]]          # the hand is < 1 m in front of the elbow


# --------------------------------------------------------------------------- API
def test_per_frame_cameras(body, caster):
    q = np.tile(body.set_root(body.qpos0, (0.0, 0.0), np.pi / 2), (4, 1))
    cams = np.array([[2.5, 0.0, 1.0], [-2.5, 0.0, 1.0], [0.0, 2.5, 1.0], [0.0, -2.5, 1.0]])
    occ = caster.mask(q, cams)
    for t in range(4):
        assert (occ[t] == caster.mask(q[t], cams[t])).all()
    # the left side faces -x: hidden from +x, seen from -x; from the front and back neither hand is hidden
    assert occ[0, J["L_HAND"]] and not occ[0, J["R_HAND"]]
    assert occ[1, J["R_HAND"]] and not occ[1, J["L_HAND"]]
    assert not occ[2:, [J["L_HAND"], J["R_HAND"]]].any()


def test_joints_default_to_the_forward_kinematics(body, caster):
    rng = np.random.default_rng(3)
    q = random_poses(body, rng, 300)
    cams = random_cameras(rng, 300)
    world = body.joints_batch(q)
    occ = caster.mask(q, cams, world)
    assert (caster.mask(q, cams) == occ).all()
    joints, occ2 = caster.joints_and_mask(q, cams)
    np.testing.assert_array_equal(joints, world)
    assert (occ2 == occ).all()
    own = caster.mask(q, cams, world, own_limbs=True)          # what `harsim.datasets.synth.observe` asks
    assert (own != occ).any()
    joints, occ3 = caster.joints_and_mask(q, cams, own_limbs=True)
    np.testing.assert_array_equal(joints, world)
    assert (occ3 == own).all()


def test_deterministic_and_thread_independent(body, caster):
    rng = np.random.default_rng(5)
    q = random_poses(body, rng, 1000)                                  # several chunks of frames
    cams = random_cameras(rng, 1000)
    first = caster.mask(q, cams)
    assert (caster.mask(q, cams) == first).all()
    assert (BodyOcclusion(body).mask(q, cams) == first).all()
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one = caster.mask(q, cams)
        numba.set_num_threads(min(2, numba.config.NUMBA_NUM_THREADS))
        two = caster.mask(q, cams)
    finally:
        numba.set_num_threads(before)
    assert (one == first).all() and (two == first).all()


def test_contain_tol_in_ray_occlusion():
    """A point exactly on a sphere's surface is inside it with contain_tol, whatever the rounding."""
    xml = """<mujoco><worldbody><body><freejoint/>
      <geom name="ball" type="sphere" size="0.1"/></body></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    cam = np.array([0.0, -3.0, 0.0])
    joints = np.tile([3.0, 3.0, 3.0], (N_JOINTS, 1))
    joints[0] = (0.0, 0.1, 0.0)        # far side of the ball, on its surface: hidden unless "inside"
    joints[1] = (0.0, 0.1 + 1e-3, 0.0)  # 1 mm behind it: hidden unless the tolerance reaches it
    assert not ray_occlusion(m, d, cam, joints, contain_tol=1e-6)[0]
    assert ray_occlusion(m, d, cam, joints, contain_tol=1e-6)[1]
    assert not ray_occlusion(m, d, cam, joints, contain_tol=1e-2)[1]       # within 1 cm: inside too
    with pytest.raises(ValueError, match="contain_tol"):
        ray_occlusion(m, d, cam, joints, contain_tol=-1.0)


def test_rejects_bad_input(body, caster):
    q = np.tile(body.qpos0, (3, 1))
    with pytest.raises(ValueError, match="qpos"):
        caster.mask(q[:, :-1], FRONT_CAMERA)
    with pytest.raises(ValueError, match="camera_pos_world"):
        caster.mask(q, np.zeros((2, 3)))
    with pytest.raises(ValueError, match="joints_world"):
        caster.mask(q, FRONT_CAMERA, np.zeros((3, 14, 3)))
    with pytest.raises(ValueError, match="margin"):
        caster.mask(q, FRONT_CAMERA, margin=-0.1)
    with pytest.raises(ValueError, match="contain_tol"):
        caster.mask(q, FRONT_CAMERA, contain_tol=float("nan"))
    with pytest.raises(TypeError):
        BodyOcclusion("humanoid")
    m = Body(scene=True).model
    with pytest.raises(ValueError, match="not on a body"):           # the floor plane is the world's
        BodyOcclusion(m, geoms=[m.geom("floor").id])


# --------------------------------------------------------------------------- furniture (static geoms)
def test_furniture_agrees_with_mujoco_rays_on_a_moved_layout(body, caster):
    """StaticGeoms.from_layout = ray_occlusion(flg_static=True) on the scene with the furniture moved there."""
    import copy

    from harsim.motion import physics
    from harsim.world.body import build_model
    from harsim.sensing.occlusion import StaticGeoms

    layout = {"chair": (2.2, 0.3, 150.0), "table": (1.6, 0.2, 30.0), "couch": (2.8, -0.6, 200.0)}
    static = StaticGeoms.from_layout(layout)
    rng = np.random.default_rng(3)
    n = 300
    q = np.tile(body.qpos0, (n, 1))
    lo, hi = body.joint_ranges.T
    q[:, body.joint_qpos_adr] = 0.5 * rng.uniform(lo, hi, (n, lo.size))
    q = body.set_root(q, np.c_[rng.uniform(1.5, 3.0, n), rng.uniform(-1.0, 1.0, n)], rng.uniform(-np.pi, np.pi, n))
    q[:, 2] = rng.uniform(0.3, 1.0, n)
    cam = np.array([0.0, 0.0, 0.9])
    world = body.joints_batch(q)
    ours = caster.mask(q, cam, world, static=static)
    m = copy.copy(build_model(body.shape, scene=True))
    physics.place_furniture(m, layout)
    for g in range(m.ngeom):                     # only the body and the furniture, as the caster
        if m.geom(g).name in ("floor", "wall_back", "wall_left", "wall_right", "kinect_device"):
            m.geom_rgba[g, 3] = 0.0
            m.geom_matid[g] = -1
    d = mujoco.MjData(m)
    ref = np.array([ray_occlusion(m, d, cam, world[t:t + 1], qpos=q[t:t + 1], flg_static=True,
                                  contain_tol=CONTAIN_TOL)[0] for t in range(n)])
    assert (ref == ours).mean() >= 0.995
    extra = ours & ~caster.mask(q, cam, world)
    assert extra.sum() > 0.05 * ours.size, "the furniture hides joints the body alone does not"
    assert (caster.mask(q, cam, world, static=StaticGeoms.empty()) == caster.mask(q, cam, world)).all()


def test_a_couch_in_front_hides_the_legs_not_the_head_and_a_table_hides_little(body, caster):
    from harsim.sensing.occlusion import StaticGeoms

    q = body.set_root(body.qpos0, (2.9, 0.0), np.pi)              # standing at 2.9 m facing the camera
    cam = np.array([0.0, 0.0, 0.8])
    couch = StaticGeoms.from_layout({"couch": (2.2, 0.0, 0.0)})     # its back (0.85 m high) between them
    occ = caster.mask(q, cam, static=couch)
    assert occ[[J["L_KNEE"], J["R_KNEE"], J["L_FOOT"], J["R_FOOT"]]].all()
    assert not occ[[J["HEAD"], J["NECK"], J["L_SHOULDER"], J["R_SHOULDER"]]].any()
    table = StaticGeoms.from_layout({"table": (2.4, 0.0, 90.0)})    # a 4 cm top on thin legs: rays pass under it
    assert not caster.mask(q, cam, static=table)[[J["HEAD"], J["L_KNEE"], J["R_KNEE"]]].any()
    with pytest.raises(TypeError, match="StaticGeoms"):
        caster.mask(q, FRONT_CAMERA, static={"table": (2.0, 0.0, 0.0)})


# --------------------------------------------------------------------------- own limbs (sensor.own_limbs)
def _own_bodies(model) -> list[set[int]]:
    """Per joint, the MuJoCo bodies it sits on: its site's body, plus that body's parent when the
    parent is a limb (not the torso site's body or the pelvis): the documented rule, written out."""
    torso = int(model.site_bodyid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "torso")])
    trunk = {torso, int(model.body_parentid[torso])}
    out = []
    for name in SITE_NAMES:
        b = int(model.site_bodyid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)])
        p = int(model.body_parentid[b])
        out.append({b} | ({p} if p not in trunk else set()))
    return out


def test_own_limbs_agree_with_mujoco_rays_excluding_those_bodies(body, caster):
    rng = np.random.default_rng(11)
    q = random_poses(body, rng, 120)
    cams = random_cameras(rng, 120)
    joints = body.joints_batch(q)
    own = caster.mask(q, cams, joints, own_limbs=True)
    plain = caster.mask(q, cams, joints)
    assert not (own & ~plain).any()                  # ignoring more geoms never hides more
    assert (plain & ~own).any()                      # and it does un-hide some joints
    excl = _own_bodies(body.model)
    ref = np.array([ray_occlusion(body.model, body.data, cams[t], joints[t:t + 1], qpos=q[t:t + 1],
                                  geomgroup=body_geomgroups(body.model), flg_static=False,
                                  contain_tol=CONTAIN_TOL, body_exclude=excl)[0] for t in range(len(q))])
    assert (own == ref).mean() >= 0.995


def test_own_limbs_see_a_seated_knee_but_keep_the_far_arm_hidden(body, caster):
    q = body.qpos0.copy()
    for side in ("l", "r"):
        q[body.qpos_index(f"{side}_hip_swing")] = np.radians(88)      # seated: thighs forward
        q[body.qpos_index(f"{side}_knee")] = np.radians(95)           # shins down
    q = body.set_root(q, (0.0, 0.0), 0.0)
    cam = np.array([2.5, 0.0, 1.4])                                    # a Kinect above, in front
    own = caster.mask(q, cam, own_limbs=True)
    assert not own[J["L_KNEE"]] and not own[J["R_KNEE"]]
    assert caster.mask(q, cam).sum() >= own.sum()
    side = body.set_root(body.qpos0, (0.0, 0.0), np.pi / 2)            # turned: the left side away
    assert caster.mask(side, FRONT_CAMERA, own_limbs=True)[[J["L_HAND"], J["L_ELBOW"], J["L_SHOULDER"]]].all()
