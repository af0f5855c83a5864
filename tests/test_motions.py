"""harsim.motion.motions and datasets/motions: the authored clip library, its validation and `play`."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import math
import re
from pathlib import Path

import mujoco
import numpy as np
import pytest

from harsim.motion import motions as M
from harsim.motion import clips as C
from harsim.world.body import Body, BodyShape
from harsim.motion.trajectory import Motion
from recognizer.cad60 import ACTIVITIES
from recognizer.skeleton import JOINTS

SEED_ACTIVITIES = ("falling", "waving with arm", "follow me", "walking", "jumping",
                   "standing up", "sitting down", "still")
#: Activities of the fall work (issue 7): getting up after a fall and the fall look-alikes.
FALL_WORK_ACTIVITIES = ("getting up", "lying down", "picking up object", "tying shoe")
FPS = 30.0
ALL_CLIPS = sorted(C.load_all())


class J:
    """OpenNI joint indices by name (recognizer.skeleton.JOINTS order)."""


for _i, _name in enumerate(JOINTS):
    setattr(J, _name, _i)


@pytest.fixture(scope="module")
def body() -> Body:
    return Body()


@pytest.fixture(scope="module")
def tall() -> Body:
    return Body(BodyShape(height=1.93, thigh=1.05, shin=1.06))


def play(name, body, seconds=5.0, seed=0, **kw) -> Motion:
    return M.play(C.get_clip(name), body, seconds, np.random.default_rng(seed), fps=FPS, **kw)


def sole_z(body: Body, qpos: np.ndarray) -> np.ndarray:
    """(T,) lowest world z of the two foot boxes (exact: the lowest box corner)."""
    m, d = body.model, mujoco.MjData(body.model)
    feet = [m.geom("l_foot").id, m.geom("r_foot").id]
    out = np.empty(len(qpos))
    for k, q in enumerate(qpos):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        out[k] = min(d.geom_xpos[g][2] - np.abs(d.geom_xmat[g].reshape(3, 3)[2]) @ m.geom_size[g] for g in feet)
    return out


def body_frame(motion: Motion, points: np.ndarray) -> np.ndarray:
    """Joint positions (T, 15, 3) in the root's heading frame (x forward, y left, z up; origin under the pelvis)."""
    q = motion.qpos
    yaw = 2.0 * np.arctan2(q[:, 6], q[:, 3])
    rel = points - np.concatenate([q[:, None, :2], np.zeros((len(q), 1, 1))], axis=2)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    out = rel.copy()
    out[..., 0] = c * rel[..., 0] + s * rel[..., 1]
    out[..., 1] = -s * rel[..., 0] + c * rel[..., 1]
    return out


def is_standing(clip: C.Clip) -> bool:
    """On the feet throughout (getting up starts lying on the floor)."""
    return (clip.posture == "standing" and not clip.flight and clip.physics == "none"
            and clip.activity != "getting up"
            and float(clip.tracks["sit"].values.max()) == 0.0)


# --------------------------------------------------------------------------- library
def test_library_covers_every_activity_with_exact_names():
    clips = C.list_clips()
    assert set(ACTIVITIES) <= set(clips), set(ACTIVITIES) - set(clips)
    assert set(SEED_ACTIVITIES) <= set(clips), set(SEED_ACTIVITIES) - set(clips)
    assert set(FALL_WORK_ACTIVITIES) <= set(clips), set(FALL_WORK_ACTIVITIES) - set(clips)
    assert set(clips) == set(ACTIVITIES) | set(SEED_ACTIVITIES) | set(FALL_WORK_ACTIVITIES)  # no misspelt label
    assert sum(map(len, clips.values())) >= 20
    assert all(names == sorted(names) for names in clips.values())
    assert sorted(n for names in clips.values() for n in names) == ALL_CLIPS


def test_list_clips_on_another_folder(tmp_path):
    (tmp_path / "a.toml").write_text('activity = "x"\n[[keyframes]]\nt = 0\n')
    (tmp_path / "b.toml").write_text('activity = "x"\n[[keyframes]]\nt = 0\n')
    assert C.list_clips(tmp_path) == {"x": ["a", "b"]}
    assert C.get_clip("a", tmp_path).activity == "x"


def test_get_clip_accepts_the_builtin_prefix_and_names_unknown_clips():
    assert C.get_clip("builtin:still").name == "still"
    with pytest.raises(KeyError, match="brushing-teeth"):
        C.get_clip("brushing-teeht")


@pytest.mark.parametrize("name", ALL_CLIPS)
def test_every_clip_plays_finite_within_limits(name, body):
    motion = play(name, body, 5.0)
    clip = C.get_clip(name)
    assert motion.qpos.shape == (150, body.nq)
    assert np.isfinite(motion.qpos).all()
    hinges = motion.qpos[:, body.joint_qpos_adr]
    lo, hi = body.joint_ranges.T
    assert (hinges >= lo - 1e-9).all() and (hinges <= hi + 1e-9).all()
    assert np.allclose(np.linalg.norm(motion.qpos[:, 3:7], axis=1), 1.0)
    assert motion.activity == clip.activity and (motion.labels == clip.activity).all()
    assert motion.meta["clip"] == name and motion.meta["source"] == f"builtin:{name}"
    assert motion.shape == body.shape and motion.fps == FPS
    # the body never goes through the floor
    assert sole_z(body, motion.qpos[::5]).min() > -0.02


# --------------------------------------------------------------------------- determinism, timing
def test_same_seed_same_motion_different_seed_different(body):
    for name in ("brushing-teeth", "walking", "sitting-down"):
        a, b, c = (play(name, body, 4.0, seed=s) for s in (3, 3, 4))
        assert np.array_equal(a.qpos, b.qpos)
        assert a.meta["variation"] == b.meta["variation"]
        assert not np.allclose(a.qpos, c.qpos)


@pytest.mark.parametrize("seconds", [0.5, 7.3, 23.0])
def test_looping_clips_fill_the_requested_duration(seconds, body):
    for name in ("brushing-teeth", "cooking-stirring", "walking", "talking-on-the-phone"):
        motion = play(name, body, seconds)
        assert len(motion) == round(seconds * FPS)
        assert motion.duration == pytest.approx(round(seconds * FPS) / FPS)


def test_one_shot_clips_hold_their_last_pose(body):
    motion = play("sitting-down", body, 6.0, variation=0.0)
    tail = motion.qpos[-30:]
    assert np.allclose(tail, tail[0])


def test_loop_repeats_with_the_cycle_period(body):
    clip = C.get_clip("waving-with-arm")
    motion = play("waving-with-arm", body, 6.0, variation=0.0)
    n = int(round(clip.cycle * FPS))                      # 0.7 s = 21 frames
    h = motion.qpos[:, body.joint_qpos_adr]
    start = int(math.ceil(clip.loop[0] * FPS)) + n        # the first cycle starts from the intro
    assert np.allclose(h[start:start + 60], h[start + n:start + n + 60], atol=1e-9)
    assert np.ptp(h[start:start + n], axis=0).max() > math.radians(30)


def test_variation_zero_plays_the_keyframes_as_authored(body):
    motion = play("drinking-water", body, 6.0, variation=0.0)
    k = int(round(2.1 * FPS))                             # keyframe t = 2.1: glass at the lips
    q = motion.qpos[k]
    assert math.degrees(q[body.qpos_index("r_elbow")]) == pytest.approx(145.0, abs=1e-6)
    assert math.degrees(q[body.qpos_index("r_shoulder_swing")]) == pytest.approx(54.0, abs=1e-6)
    assert motion.meta["variation"]["speed"] == 1.0 and motion.meta["variation"]["amplitude"] == 1.0


def test_speed_variation_changes_the_tempo(body):
    slow = [play("cooking-chopping", body, 6.0, seed=s) for s in range(8)]
    speeds = [m.meta["variation"]["speed"] for m in slow]
    lo, hi = C.get_clip("cooking-chopping").variation.speed
    assert all(lo <= s <= hi for s in speeds) and np.ptp(speeds) > 0.1

    def chops(m):   # knife strokes per second: sign changes of the elbow velocity / 2
        e = m.qpos[45:, body.qpos_index("r_elbow")]
        return np.count_nonzero(np.diff(np.sign(np.diff(e))) != 0) / 2 / ((len(e) - 2) / FPS)

    rates = [chops(m) for m in slow]
    assert np.corrcoef(speeds, rates)[0, 1] > 0.9


# --------------------------------------------------------------------------- placement
@pytest.mark.parametrize("name", [n for n in ALL_CLIPS if is_standing(C.get_clip(n))])
def test_standing_clips_keep_the_lowest_foot_on_the_floor(name, body, tall):
    for b in (body, tall):
        z = sole_z(b, play(name, b, 5.0).qpos[::3])
        assert np.abs(z).max() < 0.02, (b.shape.height, float(np.abs(z).max()))


def test_sitting_clips_put_the_hips_at_seat_height(body, tall):
    for name in ALL_CLIPS:
        clip = C.get_clip(name)
        if clip.posture != "sitting" or clip.tracks["sit"].values.min() < 1.0:
            continue
        _, _, seat = C.furniture_anchor(clip.furniture)
        for b in (body, tall):
            p = b.joints_batch(play(name, b, 5.0).qpos)
            hips = p[:, [J.L_HIP, J.R_HIP], 2]
            assert (hips > seat + 0.03).all() and (hips < seat + 0.14).all(), (name, hips.min(), hips.max())
            # the soles reach the floor (or dangle a little for the legs stretched out on the couch)
            assert -0.02 < sole_z(b, play(name, b, 2.0).qpos[::10]).min() < 0.05


def test_sitting_down_and_standing_up_move_between_floor_and_seat(body):
    _, _, seat = C.furniture_anchor("chair")
    down = body.joints_batch(play("sitting-down", body, 4.0).qpos)
    up = body.joints_batch(play("standing-up", body, 4.0).qpos)
    standing_hip = body.joints(body.qpos0)[J.L_HIP, 2]
    for start, end in ((down[0], down[-1]), (up[-1], up[0])):        # (standing, seated)
        assert start[J.L_HIP, 2] == pytest.approx(standing_hip, abs=0.03)
        assert end[J.L_HIP, 2] == pytest.approx(seat + 0.07, abs=0.04)
    # as authored, the pelvis goes from standing to seat height in about 1.5 s
    z = body.joints_batch(play("sitting-down", body, 4.0, variation=0.0).qpos)[:, J.L_HIP, 2]
    drop = z[0] - z[-1]
    moving = np.flatnonzero((z < z[0] - 0.02 * drop) & (z > z[-1] + 0.02 * drop))
    assert 1.0 < (moving[-1] - moving[0] + 1) / FPS < 2.0


def test_at_furniture_places_the_clip_on_the_scene_seat(body):
    motion = play("working-on-computer", body, 2.0, at_furniture=True)
    origin, yaw, seat = C.furniture_anchor("chair")
    assert np.allclose(motion.qpos[:, :2], origin, atol=1e-6)
    heading = 2.0 * np.arctan2(motion.qpos[:, 6], motion.qpos[:, 3])
    assert np.allclose(np.cos(heading - yaw), 1.0)
    assert motion.meta["furniture"] == "chair" and motion.meta["seat_height_m"] == pytest.approx(0.46)


# --------------------------------------------------------------------------- the activities look like themselves
def hand_head(motion, body, hand=J.R_HAND):
    p = body.joints_batch(motion.qpos)
    return np.linalg.norm(p[:, hand] - p[:, J.HEAD], axis=1)


def test_drinking_brings_the_hand_to_the_mouth(body):
    for name in C.list_clips()["drinking water"]:
        d = hand_head(play(name, body, 8.0, seed=1), body)
        assert d.min() < 0.17 and d.max() > 0.4          # to the mouth and back down


def test_talking_on_the_phone_holds_the_hand_at_the_ear(body):
    for name in C.list_clips()["talking on the phone"]:
        d = hand_head(play(name, body, 10.0, seed=2), body)
        assert np.median(d) < 0.16 and np.mean(d[45:] < 0.2) > 0.95


def test_brushing_teeth_is_a_fast_small_oscillation_at_the_mouth(body):
    motion = play("brushing-teeth", body, 6.0, seed=3)
    p = body_frame(motion, body.joints_batch(motion.qpos))[45:]
    assert np.median(np.linalg.norm(p[:, J.R_HAND] - p[:, J.HEAD], axis=1)) < 0.2
    y = p[:, J.R_HAND, 1]
    assert 0.02 < np.ptp(y) < 0.15
    strokes = np.count_nonzero(np.diff(np.sign(np.diff(y))) != 0) / 2 / (len(y) / FPS)
    assert strokes > 1.5


def test_contact_lenses_bring_both_hands_to_the_eyes(body):
    motion = play("wearing-contact-lenses", body, 8.0)
    r, l = hand_head(motion, body, J.R_HAND), hand_head(motion, body, J.L_HAND)
    both = (r < 0.2) & (l < 0.2)
    assert both.mean() > 0.3


def lean_deg(points: np.ndarray, a: int, b: int) -> np.ndarray:
    """(T,) angle (deg) of the segment from joint ``a`` (or the hip centre, a = -1) to joint ``b`` off the vertical."""
    lo = (points[:, J.L_HIP] + points[:, J.R_HIP]) / 2 if a < 0 else points[:, a]
    v = points[:, b] - lo
    return np.degrees(np.arccos(np.clip(v[:, 2] / np.linalg.norm(v, axis=1), -1.0, 1.0)))


def test_chopping_leans_over_the_table_from_the_hips(body):
    # CAD-60 subjects 1-2 chop with the hip centre -> neck line 31 and 44 degrees off vertical
    # (Kinect frame) and their legs upright: the clip leans from the hips, not from the knees.
    p = body.joints_batch(play("cooking-chopping", body, 6.0, variation=0.0).qpos)[45:]
    assert 24.0 < np.median(lean_deg(p, -1, J.NECK)) < 36.0
    for hip, knee in ((J.L_HIP, J.L_KNEE), (J.R_HIP, J.R_KNEE)):
        assert (180.0 - lean_deg(p, hip, knee)).max() < 10.0


def test_rinsing_bends_over_the_basin_then_holds_the_hand_at_the_mouth(body):
    # Subjects 1-2 lean over 40 degrees in 18% of their rinsing frames (to scoop water) and
    # stand upright otherwise, the hand at the mouth while the water swirls.
    p = np.concatenate([body.joints_batch(play("rinsing-mouth-with-water", body, 12.0, seed=s).qpos)[30:]
                        for s in range(4)])
    lean = lean_deg(p, -1, J.NECK)
    assert 0.08 < (lean > 40.0).mean() < 0.3 and (lean < 15.0).mean() > 0.5
    mouth = np.linalg.norm(p[:, J.R_HAND] - p[:, J.HEAD], axis=1) < 0.2
    assert 0.15 < (mouth & (lean < 15.0)).mean() < 0.5


@pytest.mark.parametrize("name", ["cooking-chopping", "cooking-stirring"])
def test_cooking_hands_stay_at_table_height_in_front(name, body):
    table = C.table_height()
    motion = play(name, body, 6.0, seed=4)
    world = body.joints_batch(motion.qpos)[45:]
    local = body_frame(Motion(motion.qpos[45:], FPS, body.shape), world)
    for hand in (J.R_HAND, J.L_HAND):
        assert (world[:, hand, 2] > table + 0.02).all() and (world[:, hand, 2] < table + 0.3).all()
        assert (local[:, hand, 0] > 0.25).all()                   # over the table, in front
    exact = play(name, body, 6.0, variation=0.0)                   # the authored stroke shape
    r = body_frame(exact, body.joints_batch(exact.qpos))[45:, J.R_HAND]
    if name == "cooking-chopping":                                 # vertical chops
        assert np.ptp(r[:, 2]) > 0.03 and np.ptp(r[:, 2]) > 1.5 * max(np.ptp(r[:, 0]), np.ptp(r[:, 1]))
    else:                                                          # horizontal circles
        assert np.ptp(r[:, 0]) > 0.06 and np.ptp(r[:, 1]) > 0.06 and np.ptp(r[:, 2]) < 0.6 * np.ptp(r[:, 1])


def test_pill_container_and_whiteboard_hands(body):
    m = play("opening-pill-container", body, 6.0)
    p = body_frame(m, body.joints_batch(m.qpos))[30:]
    for hand in (J.R_HAND, J.L_HAND):                                # chest height, in front
        assert (p[:, hand, 2] > p[:, J.TORSO, 2] - 0.1).all() and (p[:, hand, 2] < p[:, J.NECK, 2]).all()
        assert (p[:, hand, 0] > 0.15).all()
    assert np.median(np.linalg.norm(p[:, J.R_HAND] - p[:, J.L_HAND], axis=1)) < 0.15
    m = play("writing-on-whiteboard", body, 8.0)
    p = body_frame(m, body.joints_batch(m.qpos))[30:]
    assert (p[:, J.R_HAND, 2] > p[:, J.R_SHOULDER, 2] - 0.2).all() and (p[:, J.R_HAND, 0] > 0.3).all()
    assert np.ptp(p[:, J.R_HAND, 1]) > 0.2                            # strokes along the board


def test_working_on_computer_types_at_the_table(body):
    m = play("working-on-computer", body, 6.0, at_furniture=True)
    p = body.joints_batch(m.qpos)
    table = C.table_height()
    for hand in (J.R_HAND, J.L_HAND):
        assert (np.abs(p[:, hand, 2] - (table + 0.05)) < 0.1).all()
        assert (p[:, hand, 0] < 2.6 + 0.02).all()                     # over the table top (x <= 2.6)
    assert np.ptp(p[:, J.L_HAND, 2]) < 0.08                          # small typing movements


def test_walking_moves_the_root_without_sliding_feet(body):
    for name in C.list_clips()["walking"]:
        m = play(name, body, 5.0, seed=5)
        assert np.linalg.norm(m.qpos[-1, :2] - m.qpos[0, :2]) > 0.5 * (1 if name == "walking" else 0.6)
        assert np.linalg.norm(np.diff(m.qpos[:, :2], axis=0), axis=1).sum() > 3.0
        p = body.joints_batch(m.qpos)
        support = np.argmin(p[:, [J.L_FOOT, J.R_FOOT], 2], axis=1)
        v = np.linalg.norm(np.diff(p[:, [J.L_FOOT, J.R_FOOT], :2], axis=0), axis=2)
        assert np.median(v[np.arange(len(v)), support[1:]]) * FPS < 0.05


def test_jumping_leaves_the_floor(body):
    m = play("jumping", body, 4.0)
    z = sole_z(body, m.qpos)
    assert z.max() > 0.12 and np.mean(z < 0.02) > 0.4
    assert m.qpos[:, 2].max() - body.qpos0[2] > 0.12


def test_waving_raises_the_hand_above_the_head_and_follow_me_beckons_in_front(body):
    m = play("waving-with-arm", body, 4.0)
    p = body_frame(m, body.joints_batch(m.qpos))[30:]
    assert np.mean(p[:, J.R_HAND, 2] > p[:, J.HEAD, 2]) > 0.3
    assert np.median(p[:, J.R_HAND, 1] - p[:, J.R_SHOULDER, 1]) < -0.1   # out to the right side
    m = play("follow-me", body, 5.0, variation=0.0)
    p = body_frame(m, body.joints_batch(m.qpos))
    assert np.median(p[:, J.R_HAND, 0] - p[:, J.R_SHOULDER, 0]) > 0.2    # in front of the body
    yaw = 2.0 * np.arctan2(m.qpos[:, 6], m.qpos[:, 3])
    assert np.degrees(np.ptp(yaw)) > 30                                  # turns and steps


def test_still_barely_moves(body):
    m = play("still", body, 8.0)
    p = body.joints_batch(m.qpos)
    assert np.abs(np.diff(p, axis=0)).max() * FPS < 0.15
    assert np.ptp(p[:, J.HEAD], axis=0).max() < 0.06


def test_falling_hands_over_to_physics_and_ends_on_the_floor(body):
    for name in C.list_clips()["falling"]:
        clip = C.get_clip(name)
        m = play(name, body, 5.0, seed=6)
        phys = m.meta["physics"]
        assert phys["mode"] == "fall" == clip.physics
        speed = m.meta["variation"]["speed"]
        assert phys["push_time_s"] == pytest.approx(clip.push_time / speed)
        assert phys["push_frame"] == round(clip.push_time / speed * FPS)
        assert phys["fall_mode"] == clip.fall_mode in C.FALL_MODES
        p = body.joints_batch(m.qpos)
        push = phys["push_frame"]
        upright = 1.0 if clip.posture == "sitting" else 1.4            # seated (sliding off a chair) or standing
        assert p[:push, J.HEAD, 2].min() > upright, name               # upright before the push
        assert p[-1, J.HEAD, 2] < 0.45, name                           # lying after it
    assert "physics" not in play("still", body, 1.0).meta


def test_activities_are_distinct_in_joint_space(body):
    """Each clip's pose statistics (mean and spread of body-frame joint positions) differ from other activities'."""
    desc = {}
    for name in ALL_CLIPS:
        m = play(name, body, 8.0, seed=7, variation=0.0)
        p = body_frame(m, body.joints_batch(m.qpos))
        p = p - p[:, J.TORSO:J.TORSO + 1] * np.array([0, 0, 1])      # height relative to the torso
        desc[name] = np.concatenate([p.mean(axis=0).ravel(), 2.0 * p.std(axis=0).ravel()])
    names = list(desc)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            if C.get_clip(a).activity == C.get_clip(b).activity:
                continue
            assert np.linalg.norm(desc[a] - desc[b]) > 0.15, (a, b)


# --------------------------------------------------------------------------- validation
GOOD = """activity = "waving with arm"
loop = { start = 0.5, end = 1.5 }
[pose]
l_elbow = 10
[[keyframes]]
t = 0.0
[[keyframes]]
t = 0.5
r_elbow = 60
[[keyframes]]
t = 1.0
r_elbow = 20
[variation]
speed = [0.8, 1.2]
"""


def write(tmp_path, text, name="clip") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def test_a_good_clip_loads(tmp_path):
    clip = C.load_clip(write(tmp_path, GOOD))
    assert clip.name == "clip" and clip.looping and clip.cycle == pytest.approx(1.0)
    assert clip.keyframes[1].values == {"r_elbow": 60.0}
    assert math.degrees(clip.tracks["l_elbow"].values[0]) == pytest.approx(10.0)


@pytest.mark.parametrize("edit, key, message", [
    (lambda s: "colour = 'red'\n" + s, "colour", "unknown key"),
    (lambda s: s.replace("activity", "activty"), "activty", "did you mean 'activity'"),
    (lambda s: s.replace("r_elbow = 60", "r_elbo = 60"), "keyframes[1].r_elbo", "did you mean 'r_elbow'"),
    (lambda s: s.replace("r_elbow = 60", "r_elbow = 170"), "keyframes[1].r_elbow", r"outside the joint range \[-5, 150\]"),
    (lambda s: s.replace("l_elbow = 10", "l_elbow = -20"), "pose.l_elbow", "outside the joint range"),
    (lambda s: s.replace("t = 1.0", "t = 0.5"), "keyframes[2].t", "must increase"),
    (lambda s: s.replace("t = 0.0", "t = 0.2"), "keyframes[0].t", "first keyframe must be at t = 0"),
    (lambda s: s.replace("r_elbow = 20", "r_elbow = '20'"), "keyframes[2].r_elbow", "expected a number"),
    (lambda s: s.replace("end = 1.5", "end = 0.8"), "keyframes[2].t", "after loop.end"),
    (lambda s: s.replace("start = 0.5", "start = 0.3"), None, None),     # valid: held value at start
    (lambda s: s + "[[keyframes]]\nt = 1.5\nr_elbow = 30\n", "keyframes[3].r_elbow", "must repeat"),
    (lambda s: s.replace("speed = [0.8, 1.2]", "speed = [1.2, 0.8]"), "variation.speed", "lo > hi"),
    (lambda s: s.replace("speed = [0.8, 1.2]", "sped = [0.8, 1.2]"), "variation.sped", "unknown key"),
    (lambda s: s + "[variation.groups.arm]\njoints = ['x_*']\n", "variation.groups.arm.joints[0]", "matches no"),
    (lambda s: s.replace('activity = "waving with arm"', 'activity = "x"\nposture = "sitting"'),
     "furniture", "needs a seat"),
    (lambda s: s.replace("r_elbow = 60", "r_elbow = 60\nsit = 1"), "keyframes[1].sit", "needs furniture"),
    (lambda s: "physics = 'fall'\n" + s, "physics", "cannot loop"),
    (lambda s: s.replace("loop = { start = 0.5, end = 1.5 }", "push_time = 1.0"), "push_time", "physics"),
    (lambda s: s.replace("loop = { start = 0.5, end = 1.5 }", "flight = [[0.2, 2.0]]"), "flight[0][1]",
     "above the maximum"),
])
def test_validation_errors_name_the_file_and_the_key(tmp_path, edit, key, message):
    path = write(tmp_path, edit(GOOD))
    if key is None:
        C.load_clip(path)
        return
    with pytest.raises(C.ClipError) as info:
        C.load_clip(path)
    text = str(info.value)
    assert str(path) in text
    assert f": {key}: " in text, text
    if message:
        assert re.search(message, text), text


def test_invalid_toml_and_a_missing_file_are_clip_errors(tmp_path):
    with pytest.raises(C.ClipError, match=r"bad\.toml: invalid TOML"):
        C.load_clip(write(tmp_path, "activity = \n", "bad"))
    with pytest.raises(C.ClipError, match="cannot read"):
        C.load_clip(tmp_path / "missing.toml")


def test_planted_clips_may_not_key_dx_while_standing(tmp_path):
    text = 'activity = "x"\nfeet = "planted"\n[[keyframes]]\nt = 0\ndx = 0.1\n[[keyframes]]\nt = 1\ndx = 0.5\n'
    with pytest.raises(C.ClipError, match=r"keyframes\[1\]: with feet = 'planted'"):
        C.load_clip(write(tmp_path, text))


def test_play_rejects_bad_arguments(body):
    clip = C.get_clip("still")
    with pytest.raises(ValueError, match="duration_s"):
        M.play(clip, body, 0.0, np.random.default_rng(0))
    with pytest.raises(TypeError, match="Generator"):
        M.play(clip, body, 1.0, 0)
    with pytest.raises(TypeError, match="Body or BodyShape"):
        M.play(clip, "tall", 1.0, np.random.default_rng(0))
    assert len(M.play(clip, BodyShape(height=1.6), 1.0, np.random.default_rng(0))) == 30
