"""harsim.motion.retarget: shape fit, camera estimate, numba inverse kinematics, cache, CAD-60 replay."""

from __future__ import annotations

import math

import numpy as np
import pytest

from harsim.motion import retarget as rt
from harsim.world.body import Body, BodyShape
from harsim.world.camera import CameraPose
from recognizer.cad60 import LOCATIONS, read_dataset
from recognizer.skeleton import BONES, JOINTS, J, N_JOINTS, Sequence

SHAPE = BodyShape(height=1.78, trunk=1.05, upper_arm=0.95, thigh=1.04, shoulder_width=1.08, hip_width=0.95)
CAMERA = CameraPose(position=(0.2, -0.1, 1.1), yaw=0.05, pitch=-0.15, roll=0.03)


def smooth_trajectory(body: Body, rng: np.random.Generator, T: int = 240, fps: float = 30.0) -> np.ndarray:
    """(T, nq): every hinge a sinusoid inside its range, the root walking slowly ~2.5 m in front of the camera."""
    t = np.arange(T) / fps
    lo, hi = body.joint_ranges.T
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    centre = mid + rng.uniform(-0.3, 0.3, mid.size) * half
    amp = rng.uniform(0.1, 0.35, mid.size) * half
    freq = rng.uniform(0.1, 0.5, mid.size)
    phase = rng.uniform(0, 2 * np.pi, mid.size)
    q = np.tile(body.qpos0, (T, 1))
    q[:, body.joint_qpos_adr] = centre + amp * np.sin(2 * np.pi * freq * t[:, None] + phase)
    xyz = np.stack([2.5 + 0.2 * np.sin(0.3 * t), 0.3 * np.cos(0.2 * t), np.full(T, body.qpos0[2])], axis=1)
    return body.set_root(q, xyz, np.pi + 0.4 * np.sin(0.25 * t))


def sensor_sequence(body: Body, qpos: np.ndarray, camera: CameraPose = CAMERA, **kw) -> Sequence:
    pos = camera.world_to_sensor(body.joints_batch(qpos))
    return Sequence(positions=pos, confidence=np.ones(pos.shape[:2]), fps=30.0, activity="synthetic",
                    meta={"id": "synthetic", "subject": "synth", "source": "test", **kw})


@pytest.fixture(scope="module")
def body() -> Body:
    return Body(SHAPE)


@pytest.fixture(scope="module")
def motion(body):
    return smooth_trajectory(body, np.random.default_rng(3))


@pytest.fixture(scope="module")
def roundtrip(body, motion):
    seq = sensor_sequence(body, motion)
    return seq, rt.retarget(seq, camera=CAMERA)


# --------------------------------------------------------------------------- kinematics
@pytest.mark.parametrize("shape", [BodyShape(), SHAPE])
def test_analytic_jacobian_matches_mj_jacsite(shape):
    b = Body(shape)
    tree = rt.IKTree(b)
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = b.qpos0.copy()
        q[b.joint_qpos_adr] = rng.uniform(*b.joint_ranges.T)
        q[:3] = rng.normal(size=3)
        quat = rng.normal(size=4)
        q[3:7] = quat / np.linalg.norm(quat)
        np.testing.assert_allclose(tree.jacobians(q), b.site_jacobians(q), atol=1e-12)


def test_kernel_integration_matches_mj_integratepos(body):
    import mujoco

    from harsim.motion import _ik_kernels

    tree = rt.IKTree(body)
    rng = np.random.default_rng(1)
    q = body.qpos0.copy()
    quat = rng.normal(size=4)
    q[3:7] = quat / np.linalg.norm(quat)
    dq = 0.1 * rng.normal(size=body.nv)
    expected = q.copy()
    mujoco.mj_integratePos(body.model, expected, dq, 1.0)
    out = np.empty(body.nq)
    inf = np.full(body.nv, np.inf)
    unlimited = tree.model._replace(dofs=tree.model.dofs._replace(dof_lo=-inf, dof_hi=inf))
    _ik_kernels.integrate(q, dq, unlimited, out)
    np.testing.assert_allclose(out, expected, atol=1e-14)


def test_seed_pose_recovers_limb_angles(body):
    """The closed-form start reproduces the swing/lift/bend of every limb and the neck's bend/side."""
    from harsim.motion import _ik_kernels

    tree = rt.IKTree(body)
    rng = np.random.default_rng(2)
    names = [n for n in body.joint_names if any(k in n for k in ("swing", "lift", "elbow", "knee",
                                                                  "neck_bend", "neck_side"))]
    idx = [body.qpos_index(n) for n in names]
    for _ in range(20):
        q = body.qpos0.copy()
        lo, hi = body.joint_ranges.T
        q[body.joint_qpos_adr] = rng.uniform(lo + 0.3 * (hi - lo), hi - 0.3 * (hi - lo))
        q[body.joint_qpos_adr[:3]] = 0.0          # waist straight: the seed's assumption
        for n in ("l_elbow", "r_elbow", "l_knee", "r_knee"):
            q[body.qpos_index(n)] = rng.uniform(0.4, 1.5)
        target = body.joints(q)
        q2 = body.qpos0.copy()
        w = np.ones(N_JOINTS)
        rot = np.zeros((3, 3))
        assert _ik_kernels.seed_root(q2, target, w, tree.model, rot)
        pose = _ik_kernels.new_pose(tree.model)
        _ik_kernels.fk_frame(q2, tree.model, pose)
        _ik_kernels.seed_pose(q2, target, w, tree.model, pose.xmat, np.zeros(3), np.zeros(3))
        np.testing.assert_allclose(q2[idx], q[idx], atol=1e-9)
        np.testing.assert_allclose(body.joints(q2), target, atol=1e-9)   # twists follow from the bends


# --------------------------------------------------------------------------- solving
def test_roundtrip_reproduces_the_joints(body, motion, roundtrip):
    seq, r = roundtrip
    assert r.motion.qpos.shape == motion.shape
    assert r.summary["mean_mm"] < 1.0
    assert r.summary["p95_mm"] < 2.0
    np.testing.assert_allclose(r.joints_world(), body.joints_batch(motion), atol=5e-3)
    # back through the same camera: the recording itself
    np.testing.assert_allclose(r.to_sequence().positions, seq.positions, atol=5e-3)
    # without the smoothing term the solution is exact
    r0 = rt.retarget(seq, camera=CAMERA, smooth=0.0)
    assert np.nanmax(r0.residual) < 1e-4


def test_result_carries_recording_and_summary(roundtrip):
    seq, r = roundtrip
    m = r.motion
    assert m.fps == seq.fps and m.activity == "synthetic" and (m.labels == seq.labels).all()
    assert m.shape == r.shape and m.meta["source_id"] == "synthetic" and m.meta["source"] == "test"
    info = m.meta["retarget"]
    assert info["version"] == rt.RETARGET_VERSION and info["camera_source"] == "given"
    assert set(info["residual"]["per_joint_mean_mm"]) == set(JOINTS)
    assert r.residual.shape == (seq.n_frames, N_JOINTS)


def test_zero_confidence_joints_do_not_pull(body, motion):
    clean = sensor_sequence(body, motion)
    conf = clean.confidence.copy()
    conf[:, J["R_HAND"]] = 0.0
    conf[100:150, J["L_KNEE"]] = 0.0
    held = Sequence(positions=clean.positions, confidence=conf, fps=30.0)
    corrupt_pos = clean.positions.copy()
    rng = np.random.default_rng(5)
    corrupt_pos[:, J["R_HAND"]] += rng.normal(0, 1.0, (clean.n_frames, 3))
    corrupt_pos[100:150, J["L_KNEE"]] += 5.0
    corrupt = Sequence(positions=corrupt_pos, confidence=conf, fps=30.0)
    a = rt.retarget(held, camera=CAMERA, shape=SHAPE)
    b = rt.retarget(corrupt, camera=CAMERA, shape=SHAPE)
    np.testing.assert_array_equal(a.motion.qpos, b.motion.qpos)
    assert np.isnan(b.residual[:, J["R_HAND"]]).all() and np.isnan(b.residual[100:150, J["L_KNEE"]]).all()
    assert b.summary["p95_mm"] < 3.0
    # and the shape fit and camera estimate ignore them too
    assert rt.fit_shape(corrupt, warn=False) == rt.fit_shape(held, warn=False)


def test_joint_limits_hold_even_for_impossible_targets(body, motion):
    seq = sensor_sequence(body, motion)
    rng = np.random.default_rng(7)
    noisy = Sequence(positions=seq.positions + rng.normal(0, 0.15, seq.positions.shape),
                     confidence=rng.choice([0.0, 0.5, 1.0], size=seq.confidence.shape), fps=30.0)
    for s in (seq, noisy):
        r = rt.retarget(s, camera=CAMERA, shape=SHAPE)
        q = r.motion.qpos[:, body.joint_qpos_adr]
        lo, hi = body.joint_ranges.T
        assert (q >= lo).all() and (q <= hi).all()
        np.testing.assert_allclose(np.linalg.norm(r.motion.qpos[:, 3:7], axis=1), 1.0, atol=1e-12)


def test_settings_are_validated():
    seq = Sequence(positions=np.zeros((2, N_JOINTS, 3)) + np.arange(N_JOINTS)[None, :, None] * 0.01,
                   confidence=np.ones((2, N_JOINTS)))
    for bad in ({"iters": 0}, {"damping": -1.0}, {"inferred_weight": 2.0}, {"weights": [1.0] * 3},
                {"smooth": float("nan")}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            rt.retarget(seq, **bad)
    with pytest.raises(TypeError, match="unknown option"):
        rt.retarget(seq, iterations=3)
    with pytest.raises(TypeError, match="CameraPose"):
        rt.retarget(seq, camera=(0, 0, 1))


# --------------------------------------------------------------------------- shape and camera
def test_fit_shape_recovers_bone_lengths(body, motion):
    seq = sensor_sequence(body, motion)
    fitted = rt.fit_shape(seq)
    truth, got = SHAPE.bone_lengths(), fitted.bone_lengths()
    for bone in BONES:
        assert got[bone] == pytest.approx(truth[bone], rel=1e-6), bone
    hips = Body(fitted).joints(Body(fitted).qpos0)
    ref = body.joints(body.qpos0)
    assert np.linalg.norm(hips[J["L_HIP"]] - hips[J["R_HIP"]]) == pytest.approx(
        np.linalg.norm(ref[J["L_HIP"]] - ref[J["R_HIP"]]), rel=1e-6)


def test_fit_shape_reports_unmeasured_bones(body, motion):
    seq = sensor_sequence(body, motion)
    conf = seq.confidence.copy()
    conf[:, J["L_HAND"]] = 0.0
    conf[10:, J["R_HAND"]] = 0.0
    seq = Sequence(positions=seq.positions, confidence=conf, fps=30.0, meta={"id": "no-hands"})
    m = rt.measure_bones(seq, min_frames=30)
    assert m.too_few == ("L_ELBOW-L_HAND", "R_ELBOW-R_HAND")
    assert m.frames[(J["R_ELBOW"], J["R_HAND"])] == 10
    with pytest.warns(rt.RetargetWarning, match="no-hands.*L_ELBOW-L_HAND, R_ELBOW-R_HAND"):
        shape = rt.fit_shape(seq)
    assert shape.forearm == 1.0           # unmeasured segment keeps its factor
    r = rt.retarget(seq, camera=CAMERA)
    assert r.motion.meta["retarget"]["bones_too_few_frames"] == ["L_ELBOW-L_HAND", "R_ELBOW-R_HAND"]


def test_camera_estimate_puts_the_feet_on_the_floor(body):
    level = CameraPose(position=(0.0, 0.0, 1.3))
    q = body.set_root(np.tile(body.qpos0, (30, 1)), (2.5, 0.2), math.pi)
    seq = sensor_sequence(body, q, camera=level)
    cam = rt.estimate_camera(seq, SHAPE)
    assert cam.position[2] == pytest.approx(1.3, abs=1e-9)
    assert (cam.yaw, cam.pitch, cam.roll) == (0.0, 0.0, 0.0)
    no_feet = Sequence(positions=seq.positions, confidence=np.where(
        np.isin(np.arange(N_JOINTS), [J["L_FOOT"], J["R_FOOT"]]), 0.0, 1.0) * np.ones((30, 1)))
    assert rt.estimate_camera(no_feet).position[2] == rt.DEFAULT_CAMERA_HEIGHT


# --------------------------------------------------------------------------- cache
def test_cache_hit_returns_identical_arrays_without_solving(tmp_path, body, motion, monkeypatch):
    seq = sensor_sequence(body, motion[:60])
    first = rt.retarget_cached(seq, cache_dir=tmp_path, camera=CAMERA)
    assert not first.from_cache
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1 and not list(tmp_path.glob("*.tmp"))

    def no_solve(*args, **kwargs):
        raise AssertionError("solved again despite a cache entry")

    monkeypatch.setattr(rt, "_solve", no_solve)
    again = rt.retarget_cached(seq, cache_dir=tmp_path, camera=CAMERA)
    assert again.from_cache
    np.testing.assert_array_equal(again.motion.qpos, first.motion.qpos)
    np.testing.assert_array_equal(again.residual, first.residual)
    np.testing.assert_array_equal(again.iterations, first.iterations)
    assert again.shape == first.shape and again.camera == first.camera
    assert again.motion.meta == first.motion.meta
    # other settings or other data: a different key, so a solve
    assert rt.cache_key(seq, camera=CAMERA) != rt.cache_key(seq, camera=CAMERA, iters=5)
    with pytest.raises(AssertionError, match="solved again"):
        rt.retarget_cached(seq, cache_dir=tmp_path, camera=CAMERA, iters=5)


def test_cache_default_dir_follows_harsim_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("HARSIM_CACHE", str(tmp_path))
    assert rt.default_cache_dir() == tmp_path / "retarget"
    monkeypatch.delenv("HARSIM_CACHE")
    from harsim.paths import user_cache_root

    assert rt.default_cache_dir() == user_cache_root() / "retarget"


def test_corrupt_cache_entry_is_solved_again(tmp_path, body, motion):
    seq = sensor_sequence(body, motion[:30])
    key = rt.cache_key(seq, camera=CAMERA)
    (tmp_path / f"{key}.npz").write_bytes(b"not an npz")
    r = rt.retarget_cached(seq, cache_dir=tmp_path, camera=CAMERA)
    assert not r.from_cache
    assert rt.retarget_cached(seq, cache_dir=tmp_path, camera=CAMERA).from_cache


# --------------------------------------------------------------------------- CAD-60
@pytest.fixture(scope="module")
def cad60_subject1(cad60_dir):
    return read_dataset(cad60_dir, subjects=[1])


@pytest.mark.cad60
def test_cad60_sequence_replays_upright_on_the_floor(cad60_subject1):
    seq = next(s for s in cad60_subject1 if s.meta["id"] == "0512171649")     # talking on the phone
    r = rt.retarget(seq)
    assert r.summary["mean_mm"] <= 15.0
    q = r.motion.qpos
    x, y = q[:, 4], q[:, 5]
    pelvis_up_z = 1.0 - 2.0 * (x * x + y * y)             # world z of the pelvis' z axis
    assert np.degrees(np.arccos(np.median(pelvis_up_z))) < 15.0
    joints = r.joints_world()
    ankle = Body(r.shape).joints(Body(r.shape).qpos0)[J["L_FOOT"], 2]
    soles = joints[:, [J["L_FOOT"], J["R_FOOT"]], 2].min(axis=1) - ankle
    assert abs(np.median(soles)) < 0.03
    # facing the camera (at the origin, looking along +x): the pelvis' forward axis points to -x
    z = q[:, 6]
    forward_x = 1.0 - 2.0 * (y * y + z * z)
    assert np.median(forward_x) < -0.8
    assert np.median(joints[:, J["TORSO"], 0]) > 1.0


@pytest.mark.cad60
def test_cad60_subject_mean_residual(cad60_subject1):
    R = np.concatenate([rt.retarget(s).residual for s in cad60_subject1])
    assert np.nanmean(R) * 1000.0 <= 15.0


@pytest.mark.cad60
def test_cad60_replays_classified_like_originals(cad60_dir):
    """A model trained on the real recordings of one location labels their clean replays alike."""
    from recognizer.model import ActivityModel

    location = "bathroom"
    seqs = [s for s in read_dataset(cad60_dir) if s.activity in LOCATIONS[location]]
    model = ActivityModel().fit(seqs)
    agree = [model.predict(s).sequence_label == model.predict(rt.retarget(s).to_sequence()).sequence_label
             for s in seqs]
    assert np.mean(agree) >= 0.85
