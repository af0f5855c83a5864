"""harsim.motion.physics: PD tracking in MuJoCo, the root harness, pushes and falls."""

from __future__ import annotations

import math

import numpy as np
import pytest

from harsim.motion import physics as ph
from harsim.world.body import Body, BodyShape
from harsim.motion.trajectory import Motion

FPS = 30.0


def _torso_z(motion: Motion) -> np.ndarray:
    return Body(motion.shape).joints_batch(motion.qpos)[:, 2, 2]


def _facing(motion: Motion, k: int = 0) -> float:
    w, x, y, z = motion.qpos[k, 3:7]
    return math.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))


def _push(motion: Motion, t: float, force: float, direction_deg: float, **kw) -> ph.Push:
    ang = _facing(motion) + math.radians(direction_deg)
    return ph.Push(t, "torso", (force * math.cos(ang), force * math.sin(ang), 0.0), 0.2, **kw)


@pytest.fixture(scope="module")
def standing() -> Motion:
    return ph.standing_motion(duration_s=3.0, fps=FPS)


def _check_sane(result: Motion) -> None:
    sim = result.meta["simulation"]
    assert np.isfinite(result.qpos).all()
    assert sim["max_penetration_m"] < 0.02
    # no body part below the floor by more than 2 cm (sites are inside the bodies)
    J = Body(result.shape).joints_batch(result.qpos)
    assert J[..., 2].min() > -0.02


def test_standing_assisted_stays_upright():
    mo = ph.standing_motion(duration_s=2.0, fps=FPS)
    r = ph.track(mo)
    sim = r.meta["simulation"]
    z0 = _torso_z(mo)[0]
    assert np.abs(_torso_z(r) - z0).max() < 0.05
    assert not sim["fall"] and sim["fall_onset_s"] is None
    assert list(r.labels) == list(mo.labels)
    assert len(r) == len(mo) and r.fps == mo.fps and r.shape == mo.shape
    # the harness is weak: it only corrects drift while standing
    assert sim["assist_force_max_n"] < 0.1 * 70 * 9.81
    _check_sane(r)


@pytest.mark.parametrize("shape", [BodyShape(height=1.55, thigh=0.95, shin=1.05, trunk=1.04),
                                   BodyShape(height=1.95, upper_arm=1.05, hip_width=0.95)])
def test_other_bodies_stand(shape):
    mo = ph.standing_motion(shape, duration_s=2.0, fps=FPS)
    r = ph.track(mo)
    assert np.abs(_torso_z(r) - _torso_z(mo)[0]).max() < 0.05
    assert not r.meta["simulation"]["fall"]


def test_hard_push_without_assistance_falls(standing):
    t_push = 0.5
    r = ph.track(standing, pushes=[_push(standing, t_push, 600.0, 0.0, release=True)])
    sim = r.meta["simulation"]
    z = _torso_z(r)
    t = np.arange(len(r)) / FPS
    assert sim["fall"] and sim["fall_cause"] == "push" and sim["fall_onset_by"] == "release"
    assert sim["fall_onset_s"] == pytest.approx(t_push, abs=1.0 / FPS)
    assert z[t <= t_push + 2.5].min() < 0.5
    assert sim["on_floor"] and sim["final_torso_height_m"] < 0.5
    assert sim["time_to_floor_s"] is not None and sim["time_to_floor_s"] < 2.0
    onset = sim["fall_onset_frame"]
    assert onset == math.ceil(t_push * FPS - 1e-6)
    assert set(r.labels[onset:]) == {ph.FALL_LABEL}
    assert set(r.labels[:onset]) == {"standing"}
    assert sim["pushes"][0]["force_n"][0] == pytest.approx(r.meta["simulation"]["pushes"][0]["force_n"][0])
    _check_sane(r)


def test_hard_push_overwhelms_the_harness(standing):
    """Without release the capped harness is overwhelmed, the detector trips and the person falls."""
    r = ph.track(standing, pushes=[_push(standing, 0.5, 600.0, 180.0)])
    sim = r.meta["simulation"]
    assert sim["fall"] and sim["fall_onset_by"] == "detector" and sim["fall_cause"] == "push"
    assert 0.5 < sim["fall_onset_s"] < 1.2
    assert sim["on_floor"]
    assert set(r.labels[sim["fall_onset_frame"]:]) == {ph.FALL_LABEL}
    _check_sane(r)


@pytest.mark.parametrize("direction", [0.0, 90.0, 180.0])
def test_small_push_with_assistance_recovers(standing, direction):
    r = ph.track(standing, pushes=[_push(standing, 0.5, 150.0, direction)])
    sim = r.meta["simulation"]
    assert not sim["fall"]
    z = _torso_z(r)
    assert np.abs(z - z[0]).max() < 0.05
    assert set(r.labels) == {"standing"}
    assert sim["assist_force_max_n"] > 20          # the harness did work against the push
    _check_sane(r)


def test_simulate_fall_push_reaches_the_floor_and_is_deterministic():
    a = ph.simulate_fall(None, np.random.default_rng(3))
    b = ph.simulate_fall(None, np.random.default_rng(3))
    c = ph.simulate_fall(None, np.random.default_rng(4))
    assert np.array_equal(a.qpos, b.qpos) and list(a.labels) == list(b.labels)
    assert a.meta["simulation"] == b.meta["simulation"]
    assert not np.array_equal(a.qpos, c.qpos)
    sim = a.meta["simulation"]
    assert len(a) == 90 and a.duration == pytest.approx(3.0)
    assert sim["on_floor"] and sim["time_to_floor_s"] < 2.0
    assert sim["fall_request"]["mode"] == "push"
    assert set(a.labels[sim["fall_onset_frame"]:]) == {ph.FALL_LABEL}
    _check_sane(a)


def test_simulate_fall_from_a_pose_or_a_short_motion():
    body = Body()
    pose = body.set_root(body.qpos0, (1.5, 1.2), 0.3)
    r = ph.simulate_fall(pose, np.random.default_rng(1), duration_s=2.5, t_push=0.3)
    assert len(r) == 75 and r.meta["simulation"]["on_floor"]
    short = ph.standing_motion(duration_s=1.0, fps=FPS)
    r = ph.simulate_fall(short, np.random.default_rng(1), duration_s=2.5, t_push=0.3)
    assert len(r) == 75 and r.meta["simulation"]["on_floor"]


def test_simulate_fall_faint_collapses():
    r = ph.simulate_fall(None, np.random.default_rng(0), mode="faint", t_push=0.5)
    sim = r.meta["simulation"]
    assert sim["fall_cause"] == "collapse" and sim["fall_onset_s"] == pytest.approx(0.5, abs=0.01)
    assert sim["on_floor"] and sim["time_to_floor_s"] < 2.0
    _check_sane(r)


def test_simulate_fall_direction_and_fixed_values():
    """direction 0 = pushed from behind: the person falls forward (the way they face)."""
    r = ph.simulate_fall(None, np.random.default_rng(0), direction_deg=0.0, force_n=600.0, t_push=0.4)
    yaw = _facing(r, 0)
    disp = r.qpos[-1, :2] - r.qpos[0, :2]
    head = Body(r.shape).joints_batch(r.qpos[-1:])[0, 0, :2] - r.qpos[0, :2]
    fwd = np.array([math.cos(yaw), math.sin(yaw)])
    assert head @ fwd > 0.8 and disp @ fwd > -0.2
    req = r.meta["simulation"]["fall_request"]
    assert (req["direction_deg"], req["force_n"], req["t_push"]) == (0.0, 600.0, 0.4)


def test_free_root_push_falls_and_is_labelled(standing):
    r = ph.track(standing, root="free", pushes=[_push(standing, 0.5, 600.0, 90.0)])
    sim = r.meta["simulation"]
    assert sim["root"] == "free" and sim["assist"] is None and sim["assist_force_max_n"] == 0.0
    assert sim["fall"] and sim["on_floor"]
    _check_sane(r)


def test_slow_arm_motion_is_tracked():
    body = Body()
    mo = ph.standing_motion(duration_s=4.0, fps=FPS)
    q = mo.qpos.copy()
    t = np.arange(len(q)) / FPS
    s = 0.5 * (1 - np.cos(2 * np.pi * 0.25 * t))
    cols = [body.qpos_index(n) for n in ("l_shoulder_swing", "l_elbow", "r_shoulder_lift")]
    q[:, cols[0]] = np.radians(80) * s
    q[:, cols[1]] = np.radians(40) * s
    q[:, cols[2]] = np.radians(60) * s
    arm = Motion(q, FPS, activity="raising arms")
    r = ph.track(arm)
    rms = np.degrees(np.sqrt(np.mean((r.qpos[:, cols] - q[:, cols]) ** 2, axis=0)))
    assert rms.max() < 5.0, rms
    assert r.meta["simulation"]["tracking_rms_deg"] < 5.0
    assert not r.meta["simulation"]["fall"]


def test_fall_onto_furniture_or_empty_room(standing):
    """furniture=False leaves only the floor colliding (same API, different room)."""
    r = ph.track(standing, pushes=[_push(standing, 0.5, 600.0, 0.0, release=True)], furniture=False)
    assert r.meta["simulation"]["furniture"] is False and r.meta["simulation"]["on_floor"]


def test_motor_noise_needs_rng_and_is_seeded(standing):
    with pytest.raises(ValueError, match="rng"):
        ph.track(standing, motor_noise_nm=1.0)
    a = ph.track(standing, motor_noise_nm=2.0, rng=np.random.default_rng(1))
    b = ph.track(standing, motor_noise_nm=2.0, rng=np.random.default_rng(1))
    assert np.array_equal(a.qpos, b.qpos)
    assert not np.array_equal(a.qpos, ph.track(standing).qpos)


def test_bad_arguments(standing):
    with pytest.raises(ValueError, match="root"):
        ph.track(standing, root="kinematic")
    with pytest.raises(ValueError, match="Push.body"):
        ph.track(standing, pushes=[ph.Push(0.1, "tail", (1, 0, 0))])
    with pytest.raises(ValueError, match="force_n"):
        ph.Push(0.1, "torso", (1, 0))
    with pytest.raises(ValueError, match="duration_s"):
        ph.Push(0.1, "torso", (1, 0, 0), duration_s=0.0)
    with pytest.raises(ValueError, match="t_push"):
        ph.simulate_fall(None, np.random.default_rng(0), t_push=5.0, duration_s=3.0)
    with pytest.raises(ValueError, match="contact_timeconst"):
        ph.track(standing, contact_timeconst=0.001)


# --------------------------------------------------------------------------- furniture layouts, resting
def test_place_furniture_moves_the_pieces_and_removes_the_rest():
    import copy

    import mujoco

    from harsim.world.body import build_model

    m = copy.copy(build_model(BodyShape(), scene=True))
    ph.place_furniture(m, {"chair": (1.0, 2.0, 90.0)})
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    seat = m.geom("chair_seat").id
    np.testing.assert_allclose(d.geom_xpos[seat], [1.0, 2.0, 0.44], atol=1e-9)
    back = m.geom("chair_back").id                                # 0.21 m behind the seat: +x turned by 90 deg
    np.testing.assert_allclose(d.geom_xpos[back][:2], [1.0, 2.21], atol=1e-9)
    for name in ("table_top", "couch_seat"):
        g = m.geom(name).id
        assert m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0 and d.geom_xpos[g][2] < -10
    assert m.geom_contype[m.geom("wall_back").id] == 1, "the walls stay"
    ph.place_furniture(m, {"couch": (3.0, 0.0, 0.0)})                # another layout brings a piece back
    mujoco.mj_kinematics(m, d)
    g = m.geom("couch_seat").id
    assert m.geom_contype[g] == 1 and d.geom_xpos[g][2] > 0 and d.geom_xpos[seat][2] < -10
    geoms = ph.furniture_geoms({"chair": (1.0, 2.0, 90.0)})
    assert set(geoms["piece"]) == {"chair"} and len(geoms["type"]) == 6          # seat, back, 4 legs
    with pytest.raises(ValueError, match="unknown piece"):
        ph.place_furniture(m, {"sofa": (0, 0, 0)})
    with pytest.raises(ValueError, match="3 finite numbers"):
        ph.furniture_geoms({"chair": (0, 0)})


def test_a_seated_person_is_carried_by_the_chair_of_a_layout():
    from harsim.motion import motions
    from harsim.motion import clips

    body = Body()
    seated = motions.play("drinking-water-sitting", body, 2.0, np.random.default_rng(0), variation=0.0)
    # the clip in its chair's frame; put a chair there, at an arbitrary spot and turn
    x, y, yaw = 1.2, -0.5, 30.0
    anchor, a_yaw, _ = clips.furniture_anchor_at("chair", (x, y, yaw))
    c, s = math.cos(a_yaw), math.sin(a_yaw)
    q = seated.qpos.copy()
    q[:, 0], q[:, 1] = anchor[0] + c * seated.qpos[:, 0] - s * seated.qpos[:, 1], \
        anchor[1] + s * seated.qpos[:, 0] + c * seated.qpos[:, 1]
    h = a_yaw / 2
    w1, z1 = math.cos(h), math.sin(h)
    w, qx, qy, qz = (seated.qpos[:, i].copy() for i in range(3, 7))
    q[:, 3], q[:, 4], q[:, 5], q[:, 6] = w1 * w - z1 * qz, w1 * qx - z1 * qy, w1 * qy + z1 * qx, w1 * qz + z1 * w
    mo = Motion(q, FPS, shape=body.shape)
    on = ph.track(mo, furniture={"chair": (x, y, yaw)})
    off = ph.track(mo, furniture=False)
    assert not on.meta["simulation"]["fall"] and on.meta["simulation"]["furniture"] == {"chair": [x, y, yaw]}
    assert abs(on.qpos[-1, 2] - q[-1, 2]) < 0.03, "the seat holds the pelvis up"
    assert off.meta["simulation"]["fall"], "without the chair the person sinks (the detector trips)"


def test_rest_stop_holds_the_lying_pose():
    full = ph.simulate_fall(None, np.random.default_rng(4), duration_s=6.0)
    rest = ph.simulate_fall(None, np.random.default_rng(4), duration_s=6.0, rest_stop_s=0.5)
    k = rest.meta["simulation"]["rest_from_frame"]
    assert full.meta["simulation"]["rest_from_frame"] is None
    assert k is not None and k < len(rest.qpos) - 30
    np.testing.assert_array_equal(rest.qpos[:k], full.qpos[:k])              # the same until it stops
    assert (rest.qpos[k:] == rest.qpos[k]).all()
    assert np.abs(full.qpos[k:, :3] - rest.qpos[k:, :3]).max() < 0.02      # full simulation barely moves on
    assert rest.meta["simulation"]["on_floor"]


# --------------------------------------------------------------------------- the compiled loop
def _both_engines(monkeypatch, fn):
    out = []
    for engine in ("python", "kernel"):
        monkeypatch.setattr(ph, "ENGINE", engine)
        out.append(fn())
    return out


@pytest.mark.parametrize("case", ["push", "faint-rest", "free", "noise", "no-gravity-comp", "chair", "walking"])
def test_the_compiled_loop_equals_the_python_loop_bit_for_bit(monkeypatch, standing, case):
    """`_physics_kernels.run` is `_Simulation._run_python` compiled: the same states, labels and meta."""
    if ph._pk.binding() is None:
        pytest.skip("the compiled physics loop cannot run with this MuJoCo build (the Python loop runs)")
    rng = lambda: np.random.default_rng(11)                       # noqa: E731
    fns = {
        "push": lambda: ph.simulate_fall(standing, rng(), direction_deg=30.0),
        "faint-rest": lambda: ph.simulate_fall(standing, rng(), mode="faint", rest_stop_s=0.3),
        "free": lambda: ph.track(standing, root="free"),
        "noise": lambda: ph.track(standing, motor_noise_nm=3.0, rng=rng()),
        "no-gravity-comp": lambda: ph.simulate_fall(standing, rng(), gravity_comp=False, direction_deg=200.0),
        "chair": lambda: ph.simulate_fall(standing, rng(), furniture={"chair": (0.45, 0.0, 180.0)},
                                          direction_deg=180.0),
        "walking": lambda: ph.track(standing, pushes=(_push(standing, 0.5, 150.0, 90.0),
                                                      _push(standing, 1.5, 300.0, 0.0))),
    }
    a, b = _both_engines(monkeypatch, fns[case])
    assert np.array_equal(a.qpos, b.qpos)
    assert list(a.labels) == list(b.labels)
    assert a.meta == b.meta


def test_the_compiled_loop_reports_an_explosion_like_the_python_loop(monkeypatch, standing, tmp_path):
    if ph._pk.binding() is None:
        pytest.skip("the compiled physics loop cannot run with this MuJoCo build (the Python loop runs)")
    monkeypatch.chdir(tmp_path)            # MuJoCo writes its warning to MUJOCO_LOG.TXT in the working folder
    huge = ph.Push(0.2, "torso", (1e9, 0.0, 0.0), 0.1)
    msgs = []
    for engine in ("python", "kernel"):
        monkeypatch.setattr(ph, "ENGINE", engine)
        with pytest.raises(ph.PhysicsError) as e:
            ph.track(standing, pushes=(huge,))
        msgs.append(str(e.value))
    assert msgs[0] == msgs[1]


def test_an_unknown_engine_is_refused(monkeypatch, standing):
    monkeypatch.setattr(ph, "ENGINE", "fortran")
    with pytest.raises(ValueError, match="engine"):
        ph.track(standing)
