"""Tests of the Kinect v1 sensor model (harsim.sensing.sensor)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap

import mujoco
import numpy as np
import pytest

from harsim.sensing import _sensor_kernels as K
from harsim.world.camera import CameraPose
from harsim.sensing.raycast import ray_occlusion
from harsim.sensing.sensor import INFERRED, KinectConfig, KinectSensor
from recognizer.skeleton import J, N_JOINTS

LAG_BOUND = 0.005  # m, steady state of a 0.75 m/s ramp with the SDK defaults
JITTER_RATIO = 0.5  # filtered / raw sd of a static point at 2 m, SDK defaults (measured 0.35)
CAM = CameraPose.look_at((0.0, -2.5, 1.0), (0.0, 0.0, 1.0))  # looks along world +y


def static_at_depth(cam: CameraPose, z: float, T: int) -> np.ndarray:
    """World joints (T, 15, 3) spread over a small patch at depth z in front of the camera."""
    rng = np.random.default_rng(123)
    s = np.zeros((N_JOINTS, 3))
    s[:, :2] = rng.uniform(-0.1, 0.1, (N_JOINTS, 2)) * z
    s[:, 2] = z
    return np.broadcast_to(cam.sensor_to_world(s), (T, N_JOINTS, 3)).copy()


def only(**on) -> KinectConfig:
    """Every effect off except those named (noise factor 1 unless given)."""
    return KinectConfig.perfect(**{"noise": 1.0, **on})


# --------------------------------------------------------------------------- camera

def test_world_sensor_round_trip_and_axes():
    rng = np.random.default_rng(0)
    for _ in range(20):
        cam = CameraPose(position=tuple(rng.normal(size=3)), yaw=rng.uniform(-4, 4),
                         pitch=rng.uniform(-1.5, 1.5), roll=rng.uniform(-4, 4))
        R = cam.rotation
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
        p = rng.normal(size=(7, 5, 3))
        assert np.allclose(cam.sensor_to_world(cam.world_to_sensor(p)), p, atol=1e-12)
        assert np.allclose(cam.world_to_sensor(cam.sensor_to_world(p)), p, atol=1e-12)
        back = CameraPose.from_rotation(cam.position, R)
        assert np.allclose(back.rotation, R, atol=1e-12)
    # OpenNI axes for a level camera looking along world +y: y up, z forward, x = y cross z
    # (the camera's left, world -x here).
    assert np.allclose(CAM.world_to_sensor(np.array([0.0, 0.0, 1.0])), [0, 0, 2.5], atol=1e-12)
    assert np.allclose(CAM.world_to_sensor(np.array([0.0, -2.5, 2.0])), [0, 1, 0], atol=1e-12)
    assert np.allclose(CAM.world_to_sensor(np.array([-1.0, -2.5, 1.0])), [1, 0, 0], atol=1e-12)
    # A person facing the camera: (L - R) x up points toward the camera (-z), as in CAD-60.
    L, R_ = CAM.world_to_sensor(np.array([[0.2, 0, 1.4], [-0.2, 0, 1.4]]))  # person's left is world +x
    assert np.cross(L - R_, [0, 1, 0])[2] < 0 and L[0] < R_[0]


def test_projection_centre_fov_and_look_at():
    cam = CameraPose.look_at((1.0, 2.0, 2.0), (3.0, -1.0, 0.5), roll=0.3)
    target = cam.world_to_sensor(np.array([3.0, -1.0, 0.5]))
    assert np.allclose(target[:2], 0, atol=1e-12) and target[2] > 0
    assert np.allclose(cam.project(target), [320, 240])
    assert cam.focal == pytest.approx(240 / math.tan(math.radians(21.5)))
    assert cam.fovx == pytest.approx(55.42, abs=0.01)
    # image corners are exactly on the boundary of the field of view
    z = 2.0
    corner = np.array([320 * z / cam.focal, 240 * z / cam.focal, z])
    assert np.allclose(cam.project(corner), [0, 0])
    assert cam.in_view(corner) and not cam.in_view(corner * [1.01, 1, 1])
    assert np.allclose(cam.project(corner, mirrored=True), [640, 0])


def test_from_mujoco_camera_matches_mujoco_convention():
    xml = """
    <mujoco><worldbody>
      <camera name="kinect" pos="0.5 -2.8 1.6" xyaxes="0.94 0.34 0 -0.05 0.14 0.99" fovy="43"
              resolution="640 480"/>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    with pytest.raises(ValueError, match="mj_forward"):
        CameraPose.from_mujoco_camera(model, data, "kinect")
    mujoco.mj_forward(model, data)
    cam = CameraPose.from_mujoco_camera(model, data, "kinect")
    xmat = data.cam_xmat[0].reshape(3, 3)
    assert np.allclose(cam.position, data.cam_xpos[0])
    assert (cam.width, cam.height, cam.fovy) == (640, 480, 43.0)
    # MuJoCo looks along its -z: a point on that axis projects to the image centre.
    p = data.cam_xpos[0] - 2.0 * xmat[:, 2]
    s = cam.world_to_sensor(p)
    assert np.allclose(s, [0, 0, 2.0], atol=1e-9)
    assert np.allclose(cam.project(s), [320, 240])
    # MuJoCo's image right (+x_cam) and up (+y_cam) are +u and -v.
    u, v = cam.project(cam.world_to_sensor(p + 0.3 * xmat[:, 0] + 0.2 * xmat[:, 1]))
    assert u > 320 and v < 240
    assert np.allclose(cam.project(cam.world_to_sensor(p + 0.3 * xmat[:, 0]))[0], 320 + cam.focal * 0.15)
    with pytest.raises(ValueError, match="no camera named"):
        CameraPose.from_mujoco_camera(model, data, "nope")


RENDER_SCRIPT = textwrap.dedent("""
    import json, sys, numpy as np, mujoco
    sys.path.insert(0, sys.argv[1])
    from harsim.world.camera import CameraPose
    xml = '''<mujoco><visual><headlight ambient="1 1 1" diffuse="0 0 0" specular="0 0 0"/></visual>
    <worldbody>
      <camera name="kinect" pos="0.3 -2.5 1.2" xyaxes="0.98 0.2 0 -0.02 0.1 0.99" fovy="43"/>
      <geom type="sphere" size="0.03" pos="0.45 0.2 1.45" rgba="1 0 0 1"/>
    </worldbody></mujoco>'''
    m = mujoco.MjModel.from_xml_string(xml); d = mujoco.MjData(m); mujoco.mj_forward(m, d)
    r = mujoco.Renderer(m, 480, 640); r.update_scene(d, camera="kinect"); img = r.render()
    mask = (img[..., 0] > 128) & (img[..., 1] < 80)
    rows, cols = np.nonzero(mask)
    cam = CameraPose.from_mujoco_camera(m, d, "kinect")
    u, v = cam.project(cam.world_to_sensor(np.array([0.45, 0.2, 1.45])))
    print(json.dumps([float(cols.mean() + 0.5), float(rows.mean() + 0.5), float(u), float(v), int(mask.sum())]))
""")


def test_projection_matches_a_mujoco_render():
    env = dict(os.environ, MUJOCO_GL="egl")
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        res = subprocess.run([sys.executable, "-c", RENDER_SCRIPT, root], env=env, capture_output=True,
                             text=True, timeout=60)
    except subprocess.TimeoutExpired:
        pytest.skip("offscreen rendering timed out")
    if res.returncode != 0:
        pytest.skip(f"offscreen rendering unavailable: {res.stderr.strip().splitlines()[-1:]}")
    cu, cv, u, v, n = json.loads(res.stdout.strip().splitlines()[-1])
    assert n > 20
    assert abs(cu - u) < 1.0 and abs(cv - v) < 1.0


# --------------------------------------------------------------------------- effects

def test_perfect_sensor_reproduces_input_and_quantises_to_1mm():
    rng = np.random.default_rng(1)
    X = np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.3, (50, N_JOINTS, 3))
    truth = CAM.world_to_sensor(X)
    seq = KinectSensor(KinectConfig.perfect(), CAM).observe(X, np.random.default_rng(2))
    assert np.allclose(seq.positions, truth, rtol=0, atol=1e-12)
    assert (seq.confidence == 1).all() and seq.fps == 30.0 and len(seq) == 50
    q = KinectSensor(KinectConfig.perfect(quantize=True), CAM).observe(X, np.random.default_rng(2))
    assert np.abs(q.positions - truth).max() <= 0.0005 + 1e-12
    assert np.allclose(q.positions * 1000, np.round(q.positions * 1000), atol=1e-9)
    # noise = 0 with every effect but timing on: exact positions (up to 1 mm) and no random drops
    z = KinectSensor(KinectConfig(noise=0.0, drops=False, latency_frames=0, fov_range=False), CAM)
    assert np.abs(z.observe(X, rng).positions - truth).max() <= 0.0005 + 1e-12


@pytest.mark.parametrize("depth", [1.0, 2.0, 3.0])
def test_axial_and_lateral_noise_match_nguyen(depth):
    T = 4000
    cfg = only(depth_noise=True, noise=1.0, jitter_rho=0.8)
    cam = CameraPose(position=(0, 0, 1), yaw=0.3)
    X = static_at_depth(cam, depth, T)
    truth = cam.world_to_sensor(X)
    err = KinectSensor(cfg, cam).observe(X, np.random.default_rng(7)).positions - truth
    sz = 0.0012 + 0.0019 * (depth - 0.4) ** 2
    assert cfg.axial_sigma(depth) == pytest.approx(sz)
    assert err[..., 2].std() == pytest.approx(sz, rel=0.10)
    sl = 0.8 * depth / cam.focal
    assert err[..., :2].std() == pytest.approx(sl, rel=0.10)
    # the noise factor scales linearly (the same draws, so exactly)
    err2 = KinectSensor(only(depth_noise=True, noise=2.5, jitter_rho=0.8), cam).observe(
        X, np.random.default_rng(7)).positions - truth
    assert np.allclose(err2, 2.5 * err, rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("rho", [0.5, 0.85])
def test_ar1_jitter_autocorrelation(rho):
    T = 6000
    X = static_at_depth(CAM, 2.0, T)
    e = KinectSensor(only(depth_noise=True, jitter_rho=rho), CAM).observe(X, np.random.default_rng(3)).positions
    e = e - CAM.world_to_sensor(X)
    e = e.reshape(T, -1)
    r1 = np.mean([np.corrcoef(e[1:, m], e[:-1, m])[0, 1] for m in range(e.shape[1])])
    assert r1 == pytest.approx(rho, abs=0.03)
    white = KinectSensor(only(depth_noise=True, jitter_rho=0.0), CAM).observe(X, np.random.default_rng(3))
    w = (white.positions - CAM.world_to_sensor(X)).reshape(T, -1)
    assert abs(np.mean([np.corrcoef(w[1:, m], w[:-1, m])[0, 1] for m in range(w.shape[1])])) < 0.03


def test_fov_and_range_are_untracked_and_held():
    T = 6
    s = np.tile(np.array([0.0, 0.0, 2.0]), (T, N_JOINTS, 1))
    s[:, 1, 2] = 0.5                     # nearer than 0.8 m
    s[:, 2, 2] = 4.5                     # beyond 4 m
    s[:, 3, 0] = 2.0                     # far outside the 55 deg horizontal field at 2 m
    s[:, 4, 1] = 1.0                     # above the 43 deg vertical field at 2 m (0.79 m)
    s[:, 5, 2] = -2.0                    # behind the camera
    s[:, 6, 0] = np.linspace(0, 2.0, T)  # walks out of view: tracked, then held
    X = CAM.sensor_to_world(s)
    seq = KinectSensor(only(fov_range=True, untracked="hold"), CAM).observe(X, np.random.default_rng(0))
    c = seq.confidence
    assert (c[:, 1:6] == 0).all() and (c[:, [0] + list(range(7, 15))] == 1).all()
    inside = CAM.in_view(s[:, 6])
    assert inside[0] and not inside[-1]
    assert (c[inside, 6] == 1).all() and (c[~inside, 6] == 0).all()
    last = np.nonzero(inside)[0].max()
    assert np.allclose(seq.positions[last + 1:, 6], s[last, 6])  # last reported position, held
    est = KinectSensor(only(fov_range=True), CAM).observe(X, np.random.default_rng(0))  # the default
    assert np.allclose(est.positions, s)


def test_occluded_joints_are_inferred_with_larger_error():
    T = 3000
    X = static_at_depth(CAM, 2.0, T)
    occ = np.zeros((T, N_JOINTS), dtype=bool)
    occ[:, [J["L_HAND"], J["R_HAND"]]] = True
    cfg = only(occlusion=True, depth_noise=True, fov_range=True, inferred_noise_factor=3.0, outlier_prob=0.0)
    seq = KinectSensor(cfg, CAM).observe(X, np.random.default_rng(5), occluded=occ)
    assert (seq.confidence[occ] == INFERRED).all() and (seq.confidence[~occ] == 1).all()
    err = seq.positions - CAM.world_to_sensor(X)
    ratio = err[:, occ[0], 2].std() / err[:, ~occ[0], 2].std()
    assert ratio == pytest.approx(3.0, rel=0.1)
    # an occluded joint out of view stays untracked
    far = X.copy()
    far[:, J["L_HAND"]] = CAM.sensor_to_world(np.array([0.0, 0.0, 5.0]))
    assert (KinectSensor(cfg, CAM).observe(far, np.random.default_rng(5), occluded=occ)
            .confidence[:, J["L_HAND"]] == 0).all()
    # outliers: large jumps of inferred joints only
    out = KinectSensor(only(occlusion=True, outlier_prob=0.05, outlier_sd=0.2), CAM).observe(
        X, np.random.default_rng(5), occluded=occ)
    jumps = np.linalg.norm(out.positions - CAM.world_to_sensor(X), axis=2)
    assert (jumps[:, ~occ[0]] == 0).all()
    frac = (jumps[:, occ[0]] > 0).mean()
    assert frac == pytest.approx(0.05, abs=0.015) and out.meta["sensor"]["n_outliers"] > 0
    assert np.median(jumps[jumps > 0]) > 0.2


def test_dropped_frames_repeat_the_previous_frame_and_none_is_lost():
    T = 400
    X = static_at_depth(CAM, 2.0, T) + np.linspace(0, 1, T)[:, None, None]
    labels = np.array([f"l{t // 100}" for t in range(T)], dtype=object)
    drop = np.zeros(T, dtype=bool)
    drop[[0, 10, 11, 12, 250]] = True
    seq = KinectSensor(only(drops=True, p_drop=0.0), CAM).observe(X, np.random.default_rng(0), drop=drop,
                                                                   labels=labels)
    P = CAM.world_to_sensor(X)
    assert len(seq) == T and (seq.labels == labels).all()
    assert np.allclose(seq.positions[0], P[0])  # frame 0 cannot be dropped
    for t in (10, 11, 12):
        assert np.array_equal(seq.positions[t], P[9])
    assert np.array_equal(seq.positions[250], P[249]) and np.allclose(seq.positions[251], P[251])
    assert seq.meta["sensor"]["n_dropped"] == 4
    rnd = KinectSensor(only(drops=True, p_drop=0.2, drop_burst=0.5), CAM).observe(X, np.random.default_rng(1))
    repeats = (np.abs(np.diff(rnd.positions, axis=0)).max(axis=(1, 2)) == 0).sum()
    assert len(rnd) == T and repeats == rnd.meta["sensor"]["n_dropped"] > 40


def test_latency_shifts_measurements_not_labels():
    T, k = 50, 3
    X = static_at_depth(CAM, 2.0, T) + np.linspace(0, 1, T)[:, None, None]
    labels = np.array(["a"] * 25 + ["b"] * 25, dtype=object)
    seq = KinectSensor(only(latency_frames=k), CAM).observe(X, np.random.default_rng(0), labels=labels)
    P = CAM.world_to_sensor(X)
    assert np.allclose(seq.positions[k:], P[:-k]) and np.allclose(seq.positions[:k], P[0])
    assert (seq.labels == labels).all()


def _holt_reference(raw, valid, inferred, sm, co, pr, jr, md):
    """The SDK's FilterDoubleExponential, transcribed joint by joint in plain Python."""
    T, nj, _ = raw.shape
    out = np.empty_like(raw)
    hist = [dict(n=0, raw=np.zeros(3), filt=np.zeros(3), trend=np.zeros(3)) for _ in range(nj)]
    for t in range(T):
        for j in range(nj):
            h = hist[j]
            r = raw[t, j]
            jrr, mdd = max(jr, 1e-4), md
            if inferred[t, j]:
                jrr, mdd = 2 * jrr, 2 * mdd
            if not valid[t, j]:
                h["n"] = 0
            if h["n"] == 0:
                f, tr = r.copy(), np.zeros(3)
                h["n"] = 1
            elif h["n"] == 1:
                f = 0.5 * (r + h["raw"])
                tr = co * (f - h["filt"]) + (1 - co) * h["trend"]
                h["n"] = 2
            else:
                dist = np.linalg.norm(r - h["filt"])
                f = r * dist / jrr + h["filt"] * (1 - dist / jrr) if dist <= jrr else r.copy()
                f = f * (1 - sm) + (h["filt"] + h["trend"]) * sm
                tr = co * (f - h["filt"]) + (1 - co) * h["trend"]
            p = f + tr * pr
            dist = np.linalg.norm(p - r)
            if dist > mdd:
                p = p * mdd / dist + r * (1 - mdd / dist)
            h["raw"], h["filt"], h["trend"] = r.copy(), f, tr
            out[t, j] = p
    return out


def test_holt_kernel_matches_the_sdk_logic():
    rng = np.random.default_rng(4)
    raw = np.cumsum(rng.normal(0, 0.03, (120, 4, 3)), axis=0)
    valid = rng.random((120, 4)) > 0.05
    inferred = rng.random((120, 4)) < 0.2
    args = (0.5, 0.4, 0.7, 0.05, 0.04)
    assert np.allclose(K.holt_filter(raw, valid, inferred, *args), _holt_reference(raw, valid, inferred, *args),
                       atol=1e-12)


def test_holt_filter_reduces_jitter_and_follows_a_ramp():
    T = 3000
    X = static_at_depth(CAM, 2.0, T)
    truth = CAM.world_to_sensor(X)
    raw = KinectSensor(only(depth_noise=True, jitter_rho=0.0), CAM).observe(
        X, np.random.default_rng(8)).positions
    smooth = KinectSensor(only(depth_noise=True, jitter_rho=0.0, holt_filter=True), CAM).observe(
        X, np.random.default_rng(8)).positions
    assert (smooth - truth)[100:].std() < JITTER_RATIO * (raw - truth)[100:].std()
    # a 0.75 m/s ramp: the output never strays beyond the maximum deviation radius from the
    # measurement and settles to a small, constant lag
    Tr = 90
    s = np.tile(np.array([0.0, 0.0, 2.0]), (Tr, N_JOINTS, 1))
    s[:, :, 0] = -0.5 + 0.025 * np.arange(Tr)[:, None]
    seq = KinectSensor(only(holt_filter=True), CAM).observe(CAM.sensor_to_world(s), np.random.default_rng(0))
    lag = s[..., 0] - seq.positions[..., 0]
    assert np.abs(np.linalg.norm(seq.positions - s, axis=2)).max() <= 0.04 + 1e-9
    assert np.abs(lag[30:]).max() < LAG_BOUND
    assert np.ptp(lag[30:]) < 1e-3


def test_same_seed_same_output_and_meta():
    T = 200
    X = static_at_depth(CAM, 2.5, T) + 0.1 * np.sin(np.arange(T) / 10)[:, None, None]
    occ = np.random.default_rng(0).random((T, N_JOINTS)) < 0.2
    sensor = KinectSensor(KinectConfig(holt_filter=True, p_drop=0.05), CAM)
    a = sensor.observe(X, np.random.default_rng(11), occluded=occ, meta={"subject": "s1"})
    b = sensor.observe(X, np.random.default_rng(11), occluded=occ, meta={"subject": "s1"})
    c = sensor.observe(X, np.random.default_rng(12))
    assert np.array_equal(a.positions, b.positions) and np.array_equal(a.confidence, b.confidence)
    assert not np.array_equal(a.positions, c.positions)
    m = a.meta["sensor"]
    assert a.meta["subject"] == "s1" and m["model"] == "kinect_v1"
    assert m["effects"]["holt_filter"] and m["effects"]["occlusion"] and m["effects"]["depth_noise"]
    assert c.meta["sensor"]["effects"]["occlusion"] is False  # no mask given
    assert m["config"] == sensor.config.to_dict() and m["camera"]["fovy"] == 43.0
    json.dumps(a.meta)  # serialisable for manifests
    # an explicit subject bias is applied as given
    bias = np.full((N_JOINTS, 3), 0.02)
    d = KinectSensor(only(bias=True), CAM).observe(X, np.random.default_rng(0), bias=bias)
    assert np.allclose(d.positions - CAM.world_to_sensor(X), 0.02)


def test_resampling_to_30_hz():
    T = 121
    X = static_at_depth(CAM, 2.0, T) + np.arange(T)[:, None, None] * 0.001
    labels = np.array([str(t) for t in range(T)], dtype=object)
    seq = KinectSensor(KinectConfig.perfect(), CAM).observe(X, np.random.default_rng(0), fps=120.0, labels=labels)
    assert len(seq) == 31 and seq.fps == 30.0
    assert list(seq.labels[:3]) == ["0", "4", "8"] and seq.labels[-1] == "120"
    assert np.allclose(seq.positions, CAM.world_to_sensor(X[::4]))


# --------------------------------------------------------------------------- ray casting

SCENE = """
<mujoco><worldbody>
  <body name="wall" pos="0 0 1">
    <joint name="slide" type="slide" axis="1 0 0"/>
    <geom name="box" type="box" size="0.2 0.05 0.2"/>
  </body>
  <geom name="screen" type="box" size="0.2 0.02 0.2" pos="0 2 1"/>
  <body name="arm" pos="1 1 1">
    <geom name="limb" type="capsule" size="0.06" fromto="0 0 -0.3 0 0 0.3"/>
  </body>
</worldbody></mujoco>"""


def test_ray_occlusion_box_and_self_geoms():
    model = mujoco.MjModel.from_xml_string(SCENE)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cam = np.array([0.0, -3.0, 1.0])
    joints = np.tile(np.array([3.0, 3.0, 3.0]), (N_JOINTS, 1))  # free space, nothing in the way
    joints[0] = (0, 1, 1)            # behind the box
    joints[1] = (0.5, 1, 1)          # beside it
    joints[2] = (0, -0.5, 1)         # in front of it
    joints[3] = (1, 1, 1.2)          # inside the capsule: its own limb
    joints[4] = (1.2, 1.8, 1)        # behind the capsule
    joints[5] = (0, -0.04, 1)        # 1 cm behind the box's front surface: within the margin
    occ = ray_occlusion(model, data, cam, joints)
    assert occ.shape == (N_JOINTS,)
    assert occ[0] and occ[4]
    assert not occ[[1, 2, 3, 5]].any() and not occ[6:].any()
    no_self = ray_occlusion(model, data, cam, joints, auto_self=False)
    assert no_self[3] and not no_self[5]
    assert ray_occlusion(model, data, cam, joints, auto_self=False, margin=0.0)[5]
    box, limb = model.geom("box").id, model.geom("limb").id
    ign = [()] * N_JOINTS
    ign[0] = (box,)
    assert not ray_occlusion(model, data, cam, joints, geom_exclude=ign)[0]
    bodies = [()] * N_JOINTS
    bodies[4] = (model.body("arm").id,)
    assert not ray_occlusion(model, data, cam, joints, body_exclude=bodies)[4]
    # a walk past an ignored geom still finds a real occluder behind it
    joints2 = joints.copy()
    joints2[0] = (0, 3, 1)
    ign2 = [()] * N_JOINTS
    ign2[0] = (box,)
    assert ray_occlusion(model, data, cam, joints2, geom_exclude=ign2)[0]
    # over frames, with the box sliding out of the way on frame 1
    qpos = np.array([[0.0], [1.0]])
    seq = ray_occlusion(model, data, cam, np.stack([joints, joints]), qpos=qpos)
    assert seq.shape == (2, N_JOINTS) and seq[0, 0] and not seq[1, 0]


def test_ray_occlusion_feeds_the_sensor():
    model = mujoco.MjModel.from_xml_string(SCENE)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cam = CameraPose.look_at((0.0, -3.0, 1.0), (0.0, 1.0, 1.0))
    X = np.tile(np.array([0.5, 1.0, 1.0]), (4, N_JOINTS, 1))
    X[:, 0] = (0, 1, 1)
    occ = ray_occlusion(model, data, cam.position, X)
    seq = KinectSensor(only(occlusion=True, fov_range=True), cam).observe(X, np.random.default_rng(0), occluded=occ)
    assert (seq.confidence[:, 0] == 0.5).all() and (seq.confidence[:, 1:] == 1).all()


# --------------------------------------------------------------------------- validation

@pytest.mark.parametrize("field,value", [
    ("noise", -1.0), ("jitter_rho", 1.0), ("jitter_rho", -0.1), ("p_drop", 1.5), ("outlier_prob", 2.0),
    ("latency_frames", -1), ("latency_frames", 1.5), ("quantum", 0.0), ("holt_smoothing", 1.0),
    ("holt_correction", 1.2), ("untracked", "zero"), ("depth_noise", "yes"), ("fps", 0.0),
    ("bias_sd", float("nan")), ("axial_a", -0.001),
])
def test_invalid_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=rf"KinectConfig\.{field}\b"):
        KinectConfig(**{field: value})


def test_invalid_camera_and_unknown_keys():
    with pytest.raises(ValueError, match=r"CameraPose\.far"):
        CameraPose(near=2.0, far=1.0)
    with pytest.raises(ValueError, match=r"CameraPose\.fovy"):
        CameraPose(fovy=200.0)
    with pytest.raises(ValueError, match=r"CameraPose\.pitch"):
        CameraPose(pitch=2.0)
    with pytest.raises(ValueError, match="'sigma'"):
        KinectConfig.from_dict({"noise": 1.0, "sigma": 2})
    assert KinectConfig.from_dict(KinectConfig().to_dict()) == KinectConfig()
    assert CameraPose.from_dict(CAM.to_dict()) == CAM
    with pytest.raises(ValueError, match="world_joints"):
        KinectSensor().observe(np.zeros((5, 14, 3)), np.random.default_rng(0))


# --- NiTE's skeleton geometry --------------------------------------------------------
def _moving_person(T: int = 60, seed: int = 5) -> np.ndarray:
    """World joints (T, 15, 3) of a humanoid playing a clip (the trunk bends and twists)."""
    from harsim.motion.clips import get_clip
    from harsim.motion.motions import play
    from harsim.world.body import Body

    body = Body()
    motion = play(get_clip("picking-up-object"), body, T / 30.0, np.random.default_rng(seed))
    return body.joints_batch(motion.qpos)[:T]


def test_nite_geometry_makes_the_trunk_rigid_as_measured_on_cad60():
    from harsim.sensing.sensor import nite_geometry

    X = _moving_person()
    c = KinectConfig()
    P = nite_geometry(X, c)
    ls, rs, lh, rh = P[:, J["L_SHOULDER"]], P[:, J["R_SHOULDER"]], P[:, J["L_HIP"]], P[:, J["R_HIP"]]
    neck, torso = P[:, J["NECK"]], P[:, J["TORSO"]]
    assert np.abs(neck - (ls + rs) / 2).max() < 1e-12                      # neck = shoulder midpoint
    assert np.abs(torso - (neck + (lh + rh) / 2) / 2).max() < 1e-12       # torso halfway to the hip centre
    sh, hp = rs - ls, rh - lh
    cos = (sh * hp).sum(1) / np.linalg.norm(sh, axis=1) / np.linalg.norm(hp, axis=1)
    assert cos.min() > 1 - 1e-12                                            # parallel lines
    for a, b in ((J["NECK"], J["TORSO"]), (J["L_HIP"], J["R_HIP"]), (J["L_SHOULDER"], J["R_SHOULDER"]), (J["L_HIP"], J["TORSO"])):
        d = np.linalg.norm(P[:, a] - P[:, b], axis=1)
        assert np.ptp(d) < 1e-12                                            # one rigid body
    half = np.median(np.linalg.norm((X[:, J["L_SHOULDER"]] + X[:, J["R_SHOULDER"]]) / 2
                                    - (X[:, J["L_HIP"]] + X[:, J["R_HIP"]]) / 2, axis=1)) / 2
    assert np.linalg.norm(neck - torso, axis=1)[0] == pytest.approx(half * c.nite_torso_scale)
    # the limbs keep their directions and take NiTE's lengths; the head keeps its offset from the neck
    for parent, child, scale in ((J["R_SHOULDER"], J["R_ELBOW"], c.nite_upper_arm_scale), (J["L_ELBOW"], J["L_HAND"], c.nite_forearm_scale),
                                 (J["R_HIP"], J["R_KNEE"], c.nite_thigh_scale), (J["L_KNEE"], J["L_FOOT"], c.nite_shin_scale)):
        np.testing.assert_allclose(P[:, child] - P[:, parent], scale * (X[:, child] - X[:, parent]), atol=1e-12)
    np.testing.assert_allclose(P[:, J["HEAD"]] - P[:, J["NECK"]], X[:, J["HEAD"]] - X[:, J["NECK"]], atol=1e-12)


def test_nite_geometry_moves_with_the_person_and_is_off_by_default():
    from harsim.sensing.sensor import nite_geometry

    X = _moving_person(30)
    c = KinectConfig()
    a = 0.7
    R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    t = np.array([0.3, -1.2, 0.05])
    np.testing.assert_allclose(nite_geometry(X @ R.T + t, c), nite_geometry(X, c) @ R.T + t, atol=1e-12)
    assert c.nite_skeleton is False
    rng = lambda: np.random.default_rng(3)  # noqa: E731
    plain = KinectSensor(KinectConfig.perfect(), CAM).observe(X, rng())
    nite = KinectSensor(KinectConfig.perfect(nite_skeleton=True), CAM).observe(X, rng())
    np.testing.assert_allclose(plain.positions, CAM.world_to_sensor(X), atol=1e-12)
    np.testing.assert_allclose(nite.positions, CAM.world_to_sensor(nite_geometry(X, c)), atol=1e-12)
    assert nite.meta["sensor"]["effects"]["nite_skeleton"] and not plain.meta["sensor"]["effects"]["nite_skeleton"]


@pytest.mark.parametrize("key,value", [("nite_torso_scale", 0.0), ("nite_shin_scale", -1.0), ("nite_hip_scale", 2.5),
                                       ("nite_skeleton", 1)])
def test_nite_settings_are_checked(key, value):
    with pytest.raises(ValueError, match=key):
        KinectConfig(**{key: value})


def test_nite_keeps_the_thigh_and_head_lengths_through_the_errors():
    from harsim.sensing.sensor import nite_geometry

    X = _moving_person(60)
    on = KinectConfig(nite_skeleton=True, quantize=False, drops=False, latency_frames=0, outlier_prob=0.5)
    seq = KinectSensor(on, CAM).observe(X, np.random.default_rng(8))
    ref = nite_geometry(X, on)
    for a, b in (("L_HIP", "L_KNEE"), ("R_HIP", "R_KNEE"), ("NECK", "HEAD")):
        got = np.linalg.norm(seq.positions[:, J[b]] - seq.positions[:, J[a]], axis=1)
        want = np.median(np.linalg.norm(ref[:, J[b]] - ref[:, J[a]], axis=1))
        np.testing.assert_allclose(got, want, rtol=1e-9)
    shin = np.linalg.norm(seq.positions[:, J["L_FOOT"]] - seq.positions[:, J["L_KNEE"]], axis=1)
    assert np.ptp(shin) > 1e-3                      # the shin keeps its errors, as in NiTE
    off = KinectSensor(KinectConfig(quantize=False, drops=False, latency_frames=0), CAM).observe(X, np.random.default_rng(8))
    thigh = np.linalg.norm(off.positions[:, J["L_KNEE"]] - off.positions[:, J["L_HIP"]], axis=1)
    assert np.ptp(thigh) > 1e-3                     # without NiTE, every joint has its own error
