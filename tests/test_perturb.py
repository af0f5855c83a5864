"""harsim.motion.perturb: per-clip draws from the recipe and their application to a Motion."""

from __future__ import annotations

import json
import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from harsim.motion import _physics_kernels as pk
from harsim.motion import perturb as P
from harsim.datasets import variation as V
from harsim.world.body import FACTORS, Body, BodyShape
from harsim.motion.trajectory import Motion
from harsim.datasets.recipe import Camera, Perturb, Range, RecipeError, Subjects, load_recipe

ROOT = Path(__file__).resolve().parent.parent
FPS = 30.0


@pytest.fixture(scope="module")
def recipe():
    return load_recipe(ROOT / "datasets" / "daily-living.toml")


@pytest.fixture(scope="module")
def body():
    return Body()


def _runs(labels) -> list:
    labels = list(labels)
    return [labels[0]] + [labels[i] for i in range(1, len(labels)) if labels[i] != labels[i - 1]]


def _wave(body: Body, T: int = 150, labels=None, xy=(0.3, -0.2), yaw=0.4) -> Motion:
    t = np.arange(T) / FPS
    q = np.tile(body.set_root(body.qpos0, xy, yaw), (T, 1))
    q[:, body.qpos_index("r_shoulder_swing")] = 1.2 * np.sin(2 * np.pi * 0.5 * t) ** 2
    q[:, body.qpos_index("r_elbow")] = 0.6 + 0.4 * np.sin(2 * np.pi * 1.0 * t)
    q[:, body.qpos_index("l_hip_swing")] = 0.3 * np.sin(2 * np.pi * 0.5 * t) ** 2
    q[:, body.qpos_index("l_knee")] = 0.5 * np.sin(2 * np.pi * 0.5 * t) ** 2
    q[:, body.qpos_index("waist_twist")] = 0.2 * np.sin(2 * np.pi * 0.3 * t)
    if labels is None:
        labels = np.array(["a"] * 40 + ["b"] * 3 + ["c"] * 1 + ["d"] * (T - 44), dtype=object)
    return Motion(q, FPS, shape=body.shape, labels=labels, activity="waving")


# --------------------------------------------------------------------------- draw
def test_same_rng_same_perturbation(recipe):
    a = V.draw(recipe.perturb, recipe.subjects, recipe.camera, np.random.default_rng(7))
    b = V.draw(recipe.perturb, recipe.subjects, recipe.camera, np.random.default_rng(7))
    c = V.draw(recipe.perturb, recipe.subjects, recipe.camera, np.random.default_rng(8))
    assert a == b and hash(a) == hash(b)
    assert a != c
    d = a.to_dict()
    assert json.loads(json.dumps(d)) == d
    assert P.Perturbation.from_dict(json.loads(json.dumps(d))) == a
    pushed = V.draw({"push_probability": 1.0, "push_force_n": [100, 200]}, None, None, np.random.default_rng(1))
    assert P.Perturbation.from_dict(json.loads(json.dumps(pushed.to_dict()))) == pushed
    assert set(d) >= {"height", "proportions", "speed", "warp_amplitudes", "style_seed", "mirror",
                      "start_phase", "distance_m", "lateral_m", "heading_deg", "camera_height_m",
                      "camera_tilt_deg", "camera_shift_m", "pushes", "seed"}


def test_fixing_one_range_does_not_change_the_others(recipe):
    fixed = Perturb(**{**{k: getattr(recipe.perturb, k) for k in recipe.perturb.__dataclass_fields__},
                       "speed": Range(1.0, 1.0)})
    a = V.draw(recipe.perturb, recipe.subjects, recipe.camera, np.random.default_rng(3))
    b = V.draw(fixed, recipe.subjects, recipe.camera, np.random.default_rng(3))
    assert b.speed == 1.0 and a.speed != 1.0
    assert a.replace(speed=1.0) == b


def test_ranges_respected(recipe):
    pr, su, ca = recipe.perturb, recipe.subjects, recipe.camera
    draws = [V.draw(pr, su, ca, np.random.default_rng(s)) for s in range(200)]

    def inside(values, r):
        return min(values) >= r.lo and max(values) <= r.hi

    assert inside([p.speed for p in draws], pr.speed)
    assert inside([p.amplitude for p in draws], pr.amplitude)
    assert inside([p.start_phase for p in draws], pr.start_phase)
    assert inside([p.distance_m for p in draws], pr.distance_m)
    assert inside([p.lateral_m for p in draws], pr.lateral_m)
    assert inside([p.heading_deg for p in draws], pr.heading_deg)
    assert inside([p.camera_height_m for p in draws], ca.height_m)
    assert inside([p.camera_tilt_deg for p in draws], ca.tilt_deg)
    assert max(abs(p.camera_shift_m) for p in draws) <= ca.distance_jitter_m
    assert all(p.style_noise_deg == pr.style_noise_deg and p.time_warp == pr.time_warp for p in draws)
    heights = [P.body_shape(p).standing_height for p in draws]
    assert inside(heights, su.height_m)
    assert np.allclose(heights, [p.height for p in draws], atol=1e-9)
    for name in FACTORS:
        assert inside([p.proportions[name] for p in draws], su.proportions)
    mirrored = np.mean([p.mirror for p in draws])
    assert abs(mirrored - pr.mirror_probability) < 0.1
    assert all(p.pushes == () for p in draws)              # push_probability = 0
    assert all(len(p.warp_amplitudes) == P.WARP_SINES for p in draws)
    assert all(P.WARP_BAND_HZ[0] <= f <= P.WARP_BAND_HZ[1] for p in draws for f in p.warp_freqs_hz)
    # the time-warp amplitudes have the recipe's rate sd
    amps = np.array([p.warp_amplitudes for p in draws])
    assert np.sqrt(np.mean(amps ** 2) * P.WARP_SINES / 2) == pytest.approx(pr.time_warp, rel=0.2)


def test_pushes_drawn_with_their_probability():
    pr = {"push_probability": 1.0, "push_force_n": [300.0, 500.0]}
    for s in range(20):
        p = V.draw(pr, None, None, np.random.default_rng(s))
        (push,) = p.pushes
        assert 300.0 <= push.force_n <= 500.0
        assert P.PUSH_T_FRAC[0] <= push.t_frac <= P.PUSH_T_FRAC[1]
        assert P.PUSH_DURATION_S[0] <= push.duration_s <= P.PUSH_DURATION_S[1]
        assert 0.0 <= push.direction_deg < 360.0


def test_dicts_are_accepted_and_validated(recipe):
    a = V.draw({"speed": [0.8, 1.25], "mirror_probability": 0.5}, {"height_m": [1.6, 1.7]},
               {"height_m": [1.2, 1.2]}, np.random.default_rng(0))
    assert 0.8 <= a.speed <= 1.25 and 1.6 <= a.height <= 1.7 and a.camera_height_m == 1.2
    b = V.draw(Perturb(speed=Range(0.8, 1.25), mirror_probability=0.5), Subjects(height_m=Range(1.6, 1.7)),
               Camera(height_m=Range(1.2, 1.2)), np.random.default_rng(0))
    assert a == b
    with pytest.raises(RecipeError, match="perturb.sped"):
        V.draw({"sped": [1, 2]}, None, None, np.random.default_rng(0))
    with pytest.raises(RecipeError, match="empty range"):
        V.draw({"speed": [1.2, 0.8]}, None, None, np.random.default_rng(0))
    with pytest.raises(TypeError, match="rng"):
        V.draw(None, None, None, 0)


def test_body_shape_and_fixed_shape():
    shape = BodyShape(height=1.8, thigh=1.05, forearm=0.97)
    p = V.draw(None, None, None, np.random.default_rng(0), shape=shape)
    got = P.body_shape(p)
    assert got.standing_height == pytest.approx(shape.standing_height, abs=1e-9)
    assert got.factors() == pytest.approx(shape.factors())
    s1 = V.draw_shape(Subjects(), seed=5)
    assert s1 == V.draw_shape(Subjects(), seed=5) and s1 != V.draw_shape(Subjects(), seed=6)


# --------------------------------------------------------------------------- time
@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("loop", [False, True])
def test_time_warp_monotonic_and_duration(seed, loop):
    p = V.draw({"speed": [0.7, 1.5], "time_warp": 0.6}, None, None, np.random.default_rng(seed))
    T = 240
    x = P.time_map(p, T, FPS, loop=loop)
    d = np.diff(x)
    assert (d > 0).all()
    assert d.min() >= 0.5 * d.mean() - 1e-9                  # rate kept >= 0.5 of the mean
    assert abs(len(x) - T / p.speed) <= 1.0
    assert x[0] == pytest.approx(0.0)
    if not loop:
        assert x[-1] == pytest.approx(T - 1)
    # some warping happened
    assert d.std() / d.mean() > 0.05


def test_output_duration_and_labels_follow_the_time_map(body):
    mo = _wave(body)
    for seed in range(5):
        p = V.draw({"speed": [0.8, 1.25], "time_warp": 0.3}, None, None, np.random.default_rng(seed))
        out = P.apply(mo, p, body=Body(P.body_shape(p)))
        assert len(out) == len(out.labels) == out.qpos.shape[0]
        assert abs(out.duration - mo.duration / p.speed) <= 1.0 / FPS + 1e-9
        assert _runs(out.labels) == _runs(mo.labels)          # every segment kept, in order
        assert out.meta["perturb_stats"]["label_segments_dropped"] == 0
        x = P.time_map(p, len(mo), FPS)
        near = np.clip(np.rint(x).astype(int), 0, len(mo) - 1)
        agree = np.mean(out.labels == mo.labels[near])
        assert agree > 0.97                                   # only the rescued short segments differ


def test_short_segments_survive_high_speed(body):
    labels = np.array(["a"] * 50 + ["b"] + ["c"] * 50 + ["d"] + ["e"] * 48, dtype=object)
    mo = _wave(body, T=150, labels=labels)
    p = P.Perturbation.neutral(speed=1.9)
    out = P.apply(mo, p, place=False)
    assert _runs(out.labels) == ["a", "b", "c", "d", "e"]
    counts = {k: int(np.sum(out.labels == k)) for k in "abcde"}
    assert counts["b"] == counts["d"] == 1


def test_start_phase_cuts_one_shot_clips_and_rotates_loops(body):
    T = 120
    t = np.arange(T) / FPS
    q = np.tile(body.qpos0, (T, 1))
    q[:, body.qpos_index("r_elbow")] = 0.8 + 0.5 * np.sin(2 * np.pi * t / (T / FPS))    # one period
    labels = np.array(["x"] * 60 + ["y"] * 60, dtype=object)
    mo = Motion(q, FPS, labels=labels, activity="loop", meta={"looping": True})
    p = P.Perturbation.neutral(start_phase=0.25)
    rotated = P.apply(mo, p, place=False)
    assert rotated.meta["perturb_stats"]["loop"] is True
    assert len(rotated) == T
    assert np.allclose(rotated.qpos, np.roll(q, -30, axis=0))
    assert _runs(rotated.labels) == ["x", "y", "x"]
    cut = P.apply(mo, p, place=False, loop=False)
    assert len(cut) == 90 and np.allclose(cut.qpos, q[30:])
    assert list(cut.labels) == list(labels[30:])
    longer = P.apply(mo, p, place=False, n_frames=300)
    assert len(longer) == 300 and np.allclose(longer.qpos[T:2 * T], rotated.qpos)


# --------------------------------------------------------------------------- joint space, mirror
def test_identity(body):
    mo = _wave(body)
    out = P.apply(mo, P.Perturbation.neutral(), place=False)
    assert np.array_equal(out.qpos, mo.qpos)
    assert list(out.labels) == list(mo.labels)
    assert out.shape == mo.shape


def test_mirror_twice_is_identity(body):
    mo = _wave(body)
    once = P.mirror(mo)
    twice = P.mirror(once)
    assert not np.allclose(once.qpos, mo.qpos)
    assert np.allclose(twice.qpos, mo.qpos, atol=1e-12)
    # the mirror plane is the person's own sagittal plane: position and facing stay
    assert np.allclose(once.qpos[:, :3].mean(0), mo.qpos[:, :3].mean(0), atol=1e-9)
    # the waving arm changed sides
    r, l_ = body.qpos_index("r_shoulder_swing"), body.qpos_index("l_shoulder_swing")
    assert np.allclose(once.qpos[:, l_], mo.qpos[:, r])
    # through apply as well
    p = P.Perturbation.neutral(mirror=True)
    assert np.allclose(P.apply(P.apply(mo, p, place=False), p, place=False).qpos, mo.qpos, atol=1e-12)


def test_amplitude_scales_around_the_mean_and_keeps_the_feet(body):
    mo = _wave(body)
    p = P.Perturbation.neutral(amplitude=0.5)
    out = P.apply(mo, p, place=False)
    adr = body.joint_qpos_adr
    mean = mo.qpos[:, adr].mean(0)
    assert np.allclose(out.qpos[:, adr] - mean, 0.5 * (mo.qpos[:, adr] - mean), atol=1e-12)
    # the lowest sole point keeps its height, the support foot does not skate
    A_in, low_in = P._feet(body, mo.qpos)
    A_out, low_out = P._feet(body, out.qpos)
    assert np.allclose(low_out.min(1), low_in.min(1), atol=1e-9)
    support = np.argmin(low_in, axis=1)
    k = np.arange(len(mo))
    assert np.allclose(np.diff(A_out[k, support, :2], axis=0)[support[1:] == support[:-1]],
                       np.diff(A_in[k, support, :2], axis=0)[support[1:] == support[:-1]], atol=1e-9)


def test_style_noise_is_smooth_bounded_and_seeded(body):
    mo = _wave(body)
    mo.qpos[:, body.joint_qpos_adr] = np.clip(mo.qpos[:, body.joint_qpos_adr], *body.joint_ranges.T)
    p = V.draw({"style_noise_deg": 5.0}, None, None, np.random.default_rng(2))
    p = P.Perturbation.neutral(style_noise_deg=5.0, style_seed=p.style_seed)
    a = P.apply(mo, p, place=False)
    assert np.array_equal(a.qpos, P.apply(mo, p, place=False).qpos)
    adr = body.joint_qpos_adr
    assert (a.qpos[:, adr] >= body.joint_ranges[:, 0] - 1e-12).all()
    assert (a.qpos[:, adr] <= body.joint_ranges[:, 1] + 1e-12).all()
    upper = np.array([n.startswith(P.STYLE_JOINTS) for n in body.joint_names])
    noise = (a.qpos[:, adr] - mo.qpos[:, adr])[:, upper]
    assert 2.0 < np.degrees(noise.std()) < 9.0
    assert np.allclose(a.qpos[:, adr][:, ~upper], mo.qpos[:, adr][:, ~upper], atol=1e-12)   # legs untouched
    # low frequency: frame-to-frame change tiny compared with the size (< 1 Hz content)
    step = np.abs(np.diff(noise, axis=0)).max()
    assert step < math.radians(5.0) * 2 * math.pi * 1.0 / FPS * 3


# --------------------------------------------------------------------------- placement, camera
def test_placement_and_camera(body):
    from harsim.world.camera import CameraPose

    mo = _wave(body)
    for seed in range(5):
        p = V.draw({"distance_m": [1.8, 3.2], "heading_deg": [-35, 35], "lateral_m": [-0.4, 0.4]},
                   None, {"height_m": [0.9, 1.6], "tilt_deg": [-5, 15], "distance_jitter_m": 0.1},
                   np.random.default_rng(seed))
        out = P.apply(mo, p)
        pelvis = out.qpos[:, :2].mean(0)
        assert pelvis[0] == pytest.approx(p.distance_m, abs=1e-9)       # depth along the camera axis
        assert pelvis[1] == pytest.approx(p.lateral_m, abs=1e-9)
        w, x, y, z = out.qpos[:, 3:7].T
        fwd = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z)], 1).mean(0)
        to_cam = -pelvis
        rel = math.degrees(math.atan2(fwd[1], fwd[0]) - math.atan2(to_cam[1], to_cam[0]))
        assert (rel - p.heading_deg + 180) % 360 - 180 == pytest.approx(0.0, abs=1e-6)
        cam = P.camera_pose(p)
        assert isinstance(cam, CameraPose)
        assert cam.position[2] == pytest.approx(p.camera_height_m)
        assert cam.pitch == pytest.approx(-math.radians(p.camera_tilt_deg))
        assert cam.position[0] == pytest.approx(p.camera_shift_m)
        # the camera looks at the person: torso near the centre (horizontally offset by the lateral shift)
        J = Body(out.shape).joints_batch(out.qpos)
        s = cam.world_to_sensor(J[:, 2])
        u, v = cam.project(s).mean(0)
        expected_u = cam.center[0] - cam.focal * p.lateral_m / s[:, 2].mean()
        assert abs(u - expected_u) < 15
        assert abs(v - cam.center[1]) < 0.25 * cam.height
        # head to hips in view (feet may leave the view: height and tilt are drawn independently)
        assert cam.in_view(cam.world_to_sensor(J[:, :11])).all()
        aimed = P.camera_pose(p, look_at=J[:, 2].mean(0))
        u, v = aimed.project(aimed.world_to_sensor(J[:, 2])).mean(0)
        assert abs(u - aimed.center[0]) < 10 and abs(v - aimed.center[1]) < 10
        assert aimed.position == cam.position


def test_camera_on_axis_centres_the_torso(body):
    mo = _wave(body)
    p = P.Perturbation.neutral(distance_m=2.5, camera_height_m=1.4,
                               camera_tilt_deg=math.degrees(math.atan2(1.4 - 1.15, 2.5)))
    out = P.apply(mo, p)
    cam = P.camera_pose(p)
    u, v = cam.project(cam.world_to_sensor(Body().joints_batch(out.qpos)[:, 2])).mean(0)
    assert abs(u - cam.center[0]) < 10 and abs(v - cam.center[1]) < 10


def test_pushes_for_turn_with_the_person(body):
    mo = _wave(body, yaw=1.0)
    spec = P.PushSpec(t_frac=0.5, direction_deg=90.0, force_n=400.0, duration_s=0.2)
    p = P.Perturbation.neutral(pushes=(spec,))
    (push,) = P.pushes_for(p, mo)
    assert push.t == pytest.approx(0.5 * mo.duration)
    assert np.allclose(push.force_n, (400 * math.cos(1.0 + math.pi / 2), 400 * math.sin(1.0 + math.pi / 2), 0))
    assert push.duration_s == 0.2 and push.body == "torso"


def test_reshape_to_the_drawn_body(body):
    mo = _wave(body)
    p = P.Perturbation.neutral(BodyShape(height=1.9, thigh=1.05))
    out = P.apply(mo, p, place=False)
    assert out.shape == P.body_shape(p)
    assert np.allclose(out.qpos[:, 7:], mo.qpos[:, 7:])
    ratio = out.shape.scale / mo.shape.scale
    low_in = P._feet(body, mo.qpos)[1].min(1)
    low_out = P._feet(Body(out.shape), out.qpos)[1].min(1)
    assert np.allclose(low_out, low_in * ratio, atol=1e-9)
    # the support foot moves as in the input (no skating)
    A_in, lows = P._feet(body, mo.qpos)
    A_out = P._feet(Body(out.shape), out.qpos)[0]
    support = np.argmin(lows, axis=1)
    k = np.arange(len(mo))
    same = support[1:] == support[:-1]
    assert np.allclose(np.diff(A_out[k, support, :2], axis=0)[same], np.diff(A_in[k, support, :2], axis=0)[same],
                       atol=1e-9)
    with pytest.raises(ValueError, match="body is for"):
        P.apply(mo, p, body=body)


def test_the_feet_kinematics_from_compiled_code_equal_the_python_loop(body, monkeypatch):
    """`_feet` calls MuJoCo's mj_kinematics from a numba loop where the C library is bound; the Python
    loop over `mujoco.mj_kinematics` is its reference: the same ankles and soles, bit for bit."""
    if pk.binding() is None:
        pytest.skip("MuJoCo's C library is not bound here (the Python loop runs)")
    rng = np.random.default_rng(3)
    q = np.tile(body.qpos0, (90, 1))
    q[:, :3] += rng.normal(0.0, 0.3, (90, 3))
    quat = rng.normal(size=(90, 4))
    q[:, 3:7] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    lo, hi = body.joint_ranges[:, 0], body.joint_ranges[:, 1]
    q[:, body.joint_qpos_adr] = lo + (hi - lo) * rng.random((90, len(lo)))
    kernel = P._feet(body, q)
    monkeypatch.setattr(pk, "binding", lambda: None)
    loop = P._feet(body, q)
    for a, b in zip(kernel, loop):
        assert a.shape == b.shape and np.array_equal(a, b)
    assert kernel[0].shape == (90, 2, 3) and kernel[1].shape == (90, 2)
    # the ankles are MuJoCo's site positions for each row
    body.data.qpos[:] = q[17]
    mujoco.mj_kinematics(body.model, body.data)
    assert np.array_equal(kernel[0][17], body.data.site_xpos[[body.model.site("l_foot").id,
                                                               body.model.site("r_foot").id]])
