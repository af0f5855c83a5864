"""harsim.world.body and models/: the humanoid, the scene, body shapes and forward kinematics."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import math

import mujoco
import numpy as np
import pytest

from harsim.world.body import (
    FACTORS, HUMANOID_XML, SCENE_XML, SITE_NAMES, Body, BodyShape, build_model, mirror_points, shared_body,
)
from recognizer.skeleton import BONES, JOINTS, J, N_JOINTS

SHAPES = [
    BodyShape(),
    BodyShape(height=1.52),
    BodyShape(height=1.93, thigh=1.12, shin=0.95, trunk=0.92),
    BodyShape(height=1.65, trunk=1.2, neck_head=0.85, upper_arm=1.1, forearm=0.9,
              shoulder_width=1.15, hip_width=1.1),
]


@pytest.fixture(scope="module")
def body() -> Body:
    return Body()


def random_qpos(b: Body, rng: np.random.Generator, n: int) -> np.ndarray:
    """n configurations with every hinge uniform within its range and a random root pose."""
    q = np.tile(b.qpos0, (n, 1))
    lo, hi = b.joint_ranges.T
    q[:, b.joint_qpos_adr] = rng.uniform(lo, hi, size=(n, lo.size))
    q[:, :3] = rng.uniform(-3, 3, size=(n, 3))
    quat = rng.normal(size=(n, 4))
    q[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    return q


def geom_z_extent(model: mujoco.MjModel, data: mujoco.MjData, geoms) -> tuple[float, float]:
    """Lowest and highest world z of the given geoms (exact for axis-aligned geoms)."""
    lo, hi = np.inf, -np.inf
    for g in geoms:
        R = data.geom_xmat[g].reshape(3, 3)
        c = data.geom_xpos[g] + R @ model.geom_aabb[g, :3]
        e = np.abs(R[2]) @ model.geom_aabb[g, 3:]
        lo, hi = min(lo, c[2] - e), max(hi, c[2] + e)
    return lo, hi


def humanoid_geoms(model: mujoco.MjModel) -> list[int]:
    root = model.body("pelvis").id
    return [g for g in range(model.ngeom) if model.body_rootid[model.geom_bodyid[g]] == root]


# --------------------------------------------------------------------------- the MJCF files
def test_both_xml_files_compile_as_written():
    hum = mujoco.MjModel.from_xml_path(str(HUMANOID_XML))
    scene = mujoco.MjModel.from_xml_path(str(SCENE_XML))
    assert hum.nq == scene.nq == 7 + hum.njnt - 1
    assert hum.nu == hum.njnt - 1                        # one actuator per hinge
    assert scene.nbody > hum.nbody
    for m in (build_model(), build_model(scene=True)):
        assert isinstance(m, mujoco.MjModel)


def test_fifteen_sites_in_openni_order(body):
    assert SITE_NAMES == tuple(j.lower() for j in JOINTS) and len(SITE_NAMES) == N_JOINTS == 15
    names = [body.model.site(int(i)).name for i in body.site_ids]
    assert names == list(SITE_NAMES)
    scene_body = Body(scene=True)
    assert [scene_body.model.site(int(i)).name for i in scene_body.site_ids] == list(SITE_NAMES)


def test_every_hinge_is_limited_and_actuated(body):
    m = body.model
    assert len(body.joint_names) == 26
    for name, jid in zip(body.joint_names, body.joint_ids):
        assert m.jnt_type[jid] == mujoco.mjtJoint.mjJNT_HINGE
        assert m.jnt_limited[jid], name
        lo, hi = m.jnt_range[jid]
        assert lo < 0 < hi, f"{name}: qpos0 must lie strictly inside the range"
        assert hi - lo < 2 * math.pi, name
    actuated = {int(m.actuator_trnid[a, 0]) for a in range(m.nu)}
    assert actuated == set(body.joint_ids.tolist())
    assert (m.actuator_forcerange[:, 1] > 0).all() and (m.actuator_gainprm[:, 0] > 0).all()
    for required in ("waist_bend", "waist_side", "waist_twist", "neck_bend", "neck_turn",
                     "l_shoulder_swing", "l_shoulder_lift", "l_shoulder_twist", "l_elbow",
                     "r_hip_swing", "r_hip_lift", "r_hip_twist", "r_knee"):
        assert required in body.joint_names


def test_adult_mass_and_standing_pose(body):
    m, d = body.model, body.data
    assert 65 < m.body_subtreemass[m.body("pelvis").id] < 75
    d.qpos[:] = body.qpos0
    mujoco.mj_forward(m, d)
    assert d.ncon == 0                                   # no self-contact, soles just touch z = 0
    p = body.joints(body.qpos0)
    hands, shoulders = p[[J["L_HAND"], J["R_HAND"]]], p[[J["L_SHOULDER"], J["R_SHOULDER"]]]
    assert np.allclose(hands[:, :2], shoulders[:, :2]) and (hands[:, 2] < shoulders[:, 2] - 0.5).all()
    assert p[J["L_SHOULDER"], 1] > 0 > p[J["R_SHOULDER"], 1]           # the person's left is +y


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: f"h{s.height:g}")
def test_standing_height_and_feet_on_the_floor(shape):
    b = Body(shape)
    m, d = b.model, b.data
    d.qpos[:] = b.qpos0
    mujoco.mj_forward(m, d)
    lo, hi = geom_z_extent(m, d, humanoid_geoms(m))
    assert abs(lo) < 1e-9
    assert hi == pytest.approx(shape.standing_height, abs=1e-9)
    if all(v == 1.0 for v in shape.factors().values()):
        assert shape.standing_height == pytest.approx(shape.height, abs=1e-12)
    p = b.joints(b.qpos0)
    assert p[J["HEAD"], 2] < hi < p[J["HEAD"], 2] + 0.2 * shape.scale
    assert np.allclose(p[[J["L_FOOT"], J["R_FOOT"]], 2], 0.07 * shape.scale)
    assert d.ncon == 0


def test_hinge_directions_are_anatomical(body):
    p0 = body.joints(body.qpos0)

    def moved(joint: str, degrees: float, site: str) -> np.ndarray:
        q = body.qpos0.copy()
        q[body.qpos_index(joint)] = math.radians(degrees)
        return body.joints(q)[J[site]] - p0[J[site]]

    assert moved("l_shoulder_swing", 90, "L_HAND")[0] > 0.5     # arm raised forward (+x)
    assert moved("l_shoulder_lift", 90, "L_HAND")[1] > 0.5      # left arm out to +y
    assert moved("r_shoulder_lift", 90, "R_HAND")[1] < -0.5     # right arm out to -y
    assert moved("l_elbow", 90, "L_HAND")[0] > 0.25             # forearm forward
    assert moved("l_knee", 90, "L_FOOT")[0] < -0.3              # shin backward
    assert moved("r_hip_swing", 90, "R_KNEE")[0] > 0.3          # thigh forward
    assert moved("waist_bend", 30, "NECK")[0] > 0.1             # bend forward
    assert moved("waist_side", 30, "NECK")[1] > 0.1             # lean left
    assert moved("neck_bend", 30, "HEAD")[0] > 0.05
    assert moved("neck_side", 30, "HEAD")[1] > 0.05
    assert np.allclose(moved("neck_turn", 60, "HEAD"), 0.0)     # turning keeps the head centre
    # external rotation of the left upper arm swings the bent forearm outward (+y)
    q = body.qpos0.copy()
    q[body.qpos_index("l_elbow")] = math.radians(90)
    bent = body.joints(q)[J["L_HAND"]]
    q[body.qpos_index("l_shoulder_twist")] = math.radians(45)
    assert body.joints(q)[J["L_HAND"]][1] > bent[1] + 0.1


def test_left_and_right_are_mirror_images(body):
    p = body.joints(body.qpos0)
    assert np.allclose(mirror_points(p), p, atol=1e-12)
    rng = np.random.default_rng(3)
    q = random_qpos(body, rng, 20)
    for qi in q:
        assert np.allclose(body.joints(body.mirror_qpos(qi)), mirror_points(body.joints(qi)), atol=1e-9)
    assert np.allclose(body.mirror_qpos(body.mirror_qpos(q)), q)
    # mirrored angles stay within the joint ranges (ranges are symmetric left/right)
    assert np.allclose(body.clip(body.mirror_qpos(q)), body.mirror_qpos(q))


# --------------------------------------------------------------------------- shapes
def test_body_shape_validation_names_the_field():
    with pytest.raises(ValueError, match="height"):
        BodyShape(height=-1.7)
    with pytest.raises(ValueError, match="height"):
        BodyShape(height=17.0)                           # centimetres by mistake
    with pytest.raises(ValueError, match="thigh"):
        BodyShape(thigh=0.0)
    with pytest.raises(ValueError, match="forearm"):
        BodyShape(forearm=float("nan"))
    with pytest.raises(ValueError, match="shoulder_width"):
        BodyShape(shoulder_width=5.0)
    with pytest.raises(ValueError, match="trunk"):
        BodyShape(trunk="long")
    assert BodyShape(height=2) == BodyShape(height=2.0)
    assert hash(BodyShape(thigh=1.1)) == hash(BodyShape(thigh=1.1))


def test_each_shape_compiles_and_models_are_cached_per_shape():
    models = [build_model(s) for s in SHAPES]
    assert build_model(BodyShape(height=1.52)) is models[1]           # lru cache on the frozen shape
    assert build_model(SHAPES[0], scene=True) is not models[0]
    for a in range(len(models)):
        for b in range(a + 1, len(models)):
            assert not np.allclose(models[a].body_pos, models[b].body_pos)
    m0, m1 = models[0], models[1]
    assert m1.body_subtreemass[1] < m0.body_subtreemass[1]            # shorter is lighter


def test_shared_body_is_one_body_per_shape_for_playback_and_synthesis():
    from harsim.motion import motions

    a = shared_body(BodyShape(height=1.61))
    assert shared_body(BodyShape(height=1.61)) is a and shared_body(BodyShape(height=1.62)) is not a
    assert shared_body() is shared_body(BodyShape()) and not a.scene
    rng = np.random.default_rng(3)
    by_shape = motions.play("waving-with-arm", BodyShape(height=1.61), 2.0, rng)
    by_body = motions.play("waving-with-arm", Body(BodyShape(height=1.61)), 2.0, np.random.default_rng(3))
    assert np.array_equal(by_shape.qpos, by_body.qpos)                 # the shared body plays the same motion


def test_bone_lengths_scale_with_the_shape():
    base = Body().bone_lengths()
    assert set(base) == set(BONES)
    taller = Body(BodyShape(height=1.87)).bone_lengths()
    for bone in BONES:
        assert taller[bone] == pytest.approx(base[bone] * 1.1, rel=1e-12)
    arms = Body(BodyShape(upper_arm=1.2)).bone_lengths()
    for bone in BONES:
        factor = 1.2 if bone in ((J["L_SHOULDER"], J["L_ELBOW"]), (J["R_SHOULDER"], J["R_ELBOW"])) else 1.0
        assert arms[bone] == pytest.approx(base[bone] * factor, rel=1e-12)
    legs = Body(BodyShape(shin=0.9)).bone_lengths()
    assert legs[(J["L_KNEE"], J["L_FOOT"])] == pytest.approx(0.9 * base[(J["L_KNEE"], J["L_FOOT"])])
    assert legs[(J["L_HIP"], J["L_KNEE"])] == pytest.approx(base[(J["L_HIP"], J["L_KNEE"])])
    # the analytic lengths of BodyShape agree with the compiled model
    for shape in SHAPES:
        compiled, analytic = Body(shape).bone_lengths(), shape.bone_lengths()
        for bone in BONES:
            assert compiled[bone] == pytest.approx(analytic[bone], abs=1e-12)


def test_bone_lengths_are_constant_over_poses(body):
    rng = np.random.default_rng(5)
    p = body.joints_batch(random_qpos(body, rng, 200))
    base = body.bone_lengths()
    for (i, j), length in base.items():
        assert np.allclose(np.linalg.norm(p[:, j] - p[:, i], axis=1), length, atol=1e-12)


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: f"h{s.height:g}")
def test_from_bone_lengths_recovers_the_shape(shape):
    lengths = Body(shape).bone_lengths()
    fitted = BodyShape.from_bone_lengths(lengths, height=shape.height)
    for name in ("height", *FACTORS):
        assert getattr(fitted, name) == pytest.approx(getattr(shape, name), rel=1e-7), name
    # without a height the fit picks the one whose standing height is its height,
    # and still reproduces every bone
    free = BodyShape.from_bone_lengths(lengths)
    assert free.standing_height == pytest.approx(free.height, rel=1e-8)
    for bone, length in free.bone_lengths().items():
        assert length == pytest.approx(lengths[bone], rel=1e-7)
    if all(v == 1.0 for v in shape.factors().values()):
        assert free.height == pytest.approx(shape.height, rel=1e-8)


def test_from_bone_lengths_partial_noisy_and_bad_input():
    shape = BodyShape(height=1.62, upper_arm=1.1, shoulder_width=0.9)
    lengths = shape.bone_lengths()
    assert BodyShape.from_bone_lengths(lengths).height == pytest.approx(1.62, rel=1e-7)
    # reversed keys and a subset; unmeasured segments keep factor 1
    arms = {(J["L_ELBOW"], J["L_SHOULDER"]): 0.32, (J["R_SHOULDER"], J["R_ELBOW"]): 0.32}
    fit = BodyShape.from_bone_lengths(arms, height=1.70)
    assert fit.upper_arm == pytest.approx(0.32 / 0.29, rel=1e-8) and fit.thigh == pytest.approx(1.0)
    # left and right measured differently: the symmetric model takes the middle (geometric mean)
    lr = {(J["L_HIP"], J["L_KNEE"]): 0.40, (J["R_HIP"], J["R_KNEE"]): 0.44}
    fit = BodyShape.from_bone_lengths(lr, height=1.70)
    assert fit.bone_lengths()[(J["L_HIP"], J["L_KNEE"])] == pytest.approx(math.sqrt(0.40 * 0.44), rel=1e-6)
    with pytest.raises(ValueError, match="not a bone"):
        BodyShape.from_bone_lengths({(J["HEAD"], J["L_FOOT"]): 1.5})
    with pytest.raises(ValueError, match="L_SHOULDER-L_ELBOW"):
        BodyShape.from_bone_lengths({(J["L_SHOULDER"], J["L_ELBOW"]): -0.3})
    with pytest.raises(ValueError, match="non-empty"):
        BodyShape.from_bone_lengths({})
    with pytest.raises(ValueError, match="implausible"):
        BodyShape.from_bone_lengths({(J["L_SHOULDER"], J["L_ELBOW"]): 3.0}, height=1.7)


# --------------------------------------------------------------------------- kinematics
@pytest.mark.parametrize("shape", [SHAPES[0], SHAPES[3]], ids=["default", "odd"])
def test_batch_fk_matches_mj_kinematics(shape):
    b = Body(shape)
    rng = np.random.default_rng(11)
    q = random_qpos(b, rng, 300)
    q[:10, 3:7] *= 3.0                                   # unnormalised quaternions, as MuJoCo accepts
    batch = b.joints_batch(q)
    assert batch.shape == (300, 15, 3)
    ref = np.stack([b.joints(qi) for qi in q])
    assert np.max(np.abs(batch - ref)) < 1e-9
    # the scene model has extra bodies (furniture, the Kinect mount) but the same kinematics
    s = Body(shape, scene=True)
    assert np.max(np.abs(s.joints_batch(q[:20]) - ref[:20])) < 1e-9
    with pytest.raises(ValueError, match="shape"):
        b.joints_batch(q[0])


def test_site_jacobians_match_finite_differences(body):
    rng = np.random.default_rng(7)
    q = random_qpos(body, rng, 1)[0]
    jac = body.site_jacobians(q)
    assert jac.shape == (15, 3, body.nv)
    h = 1e-6
    num = np.zeros_like(jac)
    for k in range(body.nv):
        v = np.zeros(body.nv)
        v[k] = h
        qp, qm = q.copy(), q.copy()
        mujoco.mj_integratePos(body.model, qp, v, 1.0)
        mujoco.mj_integratePos(body.model, qm, v, -1.0)
        num[:, :, k] = (body.joints(qp) - body.joints(qm)) / (2 * h)
    assert np.max(np.abs(jac - num)) < 1e-6


def test_set_root_places_and_turns_the_person(body):
    q = body.set_root(body.qpos0, [2.5, -1.0], math.pi)            # stand at (2.5, -1), face -x
    p = body.joints(q)
    assert q[2] == body.qpos0[2]
    assert np.allclose(p[J["TORSO"], :2], [2.5, -1.0])
    assert p[J["L_SHOULDER"], 1] < p[J["R_SHOULDER"], 1]             # facing -x, left is -y
    qs = body.set_root(np.tile(body.qpos0, (4, 1)), np.array([[0, 0, 0.5]] * 4), np.linspace(0, 1, 4))
    assert qs.shape == (4, body.nq) and np.allclose(qs[:, 2], 0.5)
    assert np.allclose(np.linalg.norm(qs[:, 3:7], axis=1), 1.0)


# --------------------------------------------------------------------------- scene
def test_scene_has_kinect_camera_and_named_furniture():
    m = build_model(scene=True)
    cam = m.camera("kinect")
    assert cam.fovy[0] == pytest.approx(43.0)
    assert tuple(m.cam_resolution[cam.id]) == (640, 480)
    hfov = 2 * math.degrees(math.atan(math.tan(math.radians(21.5)) * 640 / 480))
    assert 55.0 < hfov < 57.5
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    assert d.cam_xpos[cam.id][2] == pytest.approx(0.8)
    view = -d.cam_xmat[cam.id].reshape(3, 3)[:, 2]                     # cameras look along local -z
    assert np.allclose(view, [1, 0, 0])
    for name in ("chair", "couch", "table"):
        assert m.body(name).id > 0
    for name in ("floor", "chair_seat", "couch_seat", "table_top"):
        g = m.geom(name)
        assert g.contype[0] & 1 and g.conaffinity[0] & 1
    # a body part and the furniture collide; two body parts do not
    foot, thigh, seat = m.geom("l_foot"), m.geom("r_thigh"), m.geom("chair_seat")
    assert (foot.contype[0] & seat.conaffinity[0]) or (seat.contype[0] & foot.conaffinity[0])
    assert not ((foot.contype[0] & thigh.conaffinity[0]) or (thigh.contype[0] & foot.conaffinity[0]))


def test_servos_hold_the_standing_pose():
    """The physics part can build on the actuators: ctrl = 0 keeps the person standing for 1 s."""
    for shape in (SHAPES[0], SHAPES[2]):
        b = Body(shape, scene=True)
        m = b.model
        d = mujoco.MjData(m)
        d.qpos[:] = b.set_root(b.qpos0, [2.5, 0.0], math.pi)
        start = b.joints(d.qpos)
        for _ in range(int(1.0 / m.opt.timestep)):
            mujoco.mj_step(m, d)
        assert np.max(np.abs(b.joints(d.qpos) - start)) < 0.02
        assert not any(w.number for w in d.warning)


def test_render_one_kinect_frame():
    m = build_model(scene=True)
    d = mujoco.MjData(m)
    b = Body(scene=True)
    d.qpos[:] = b.set_root(b.qpos0, [2.5, 0.0], math.pi)
    mujoco.mj_forward(m, d)
    try:
        renderer = mujoco.Renderer(m, height=120, width=160)
    except Exception as exc:  # no EGL/OSMesa/GLFW context on this machine
        pytest.skip(f"no OpenGL context for offscreen rendering (MUJOCO_GL={os.environ.get('MUJOCO_GL')}): {exc}")
    try:
        renderer.update_scene(d, camera="kinect")
        img = renderer.render()
    finally:
        renderer.close()
    assert img.shape == (120, 160, 3)
    assert img.std() > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 50
    # the person stands in the middle of the view: the centre column differs from the edges
    centre = img[30:90, 75:85].reshape(-1, 3).mean(0)
    assert np.abs(centre - img[30:90, :10].reshape(-1, 3).mean(0)).max() > 10
