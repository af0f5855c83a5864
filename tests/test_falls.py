"""recognizer.falls: the per-frame fall detector, on hand-made skeleton streams.

The streams are built in a z-up world (x lateral, z height, d depth from the
camera) and seen by a camera at a given height and tilt; the detector gets
them in the OpenNI sensor frame (x right, y up, z away), as a Kinect gives
them. A fall is a topple about the feet (the angle from vertical grows with
the square of time, 90 degrees in 0.7 s) followed by lying on the floor.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from recognizer import _fall_kernels as _k
from recognizer.falls import FallDetector, FallParams, FallTrack, alarm_onsets, real_data_check
from recognizer.skeleton import JOINTS, Sequence

FPS = 30.0

# world (lateral, depth offset, height) of a standing person, metres
_STAND = {
    "HEAD": (0.0, 0.0, 1.65), "NECK": (0.0, 0.0, 1.45), "TORSO": (0.0, 0.0, 1.15),
    "L_SHOULDER": (-0.19, 0.0, 1.42), "L_ELBOW": (-0.24, 0.0, 1.15),
    "R_SHOULDER": (0.19, 0.0, 1.42), "R_ELBOW": (0.24, 0.0, 1.15),
    "L_HIP": (-0.10, 0.0, 0.92), "L_KNEE": (-0.10, 0.0, 0.50),
    "R_HIP": (0.10, 0.0, 0.92), "R_KNEE": (0.10, 0.0, 0.50),
    "L_HAND": (-0.27, 0.02, 0.88), "R_HAND": (0.27, 0.02, 0.88),
    "L_FOOT": (-0.11, 0.0, 0.08), "R_FOOT": (0.11, 0.0, 0.08),
}
STAND = np.array([_STAND[j] for j in JOINTS])
# seated on a 0.45 m seat, facing the camera: thighs toward it, trunk upright
_SIT = dict(_STAND)
_SIT.update({
    "HEAD": (0.0, 0.0, 1.25), "NECK": (0.0, 0.0, 1.05), "TORSO": (0.0, 0.0, 0.76),
    "L_SHOULDER": (-0.19, 0.0, 1.02), "L_ELBOW": (-0.24, -0.05, 0.76),
    "R_SHOULDER": (0.19, 0.0, 1.02), "R_ELBOW": (0.24, -0.05, 0.76),
    "L_HIP": (-0.10, 0.0, 0.52), "R_HIP": (0.10, 0.0, 0.52),
    "L_KNEE": (-0.10, -0.42, 0.52), "R_KNEE": (0.10, -0.42, 0.52),
    "L_HAND": (-0.22, -0.30, 0.62), "R_HAND": (0.22, -0.30, 0.62),
    "L_FOOT": (-0.11, -0.45, 0.08), "R_FOOT": (0.11, -0.45, 0.08),
})
SIT = np.array([_SIT[j] for j in JOINTS])


def topple(pose: np.ndarray, angle_rad: float, *, pivot_h: float = 0.08, lift: float = 0.0) -> np.ndarray:
    """``pose`` rotated about the lateral axis through the feet (falling toward the camera), lifted by ``lift``."""
    out = pose.copy()
    d, h = pose[:, 1], pose[:, 2] - pivot_h
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    out[:, 1] = d * c - h * s
    out[:, 2] = pivot_h + d * s + h * c + lift
    return out


def lying(height: float) -> np.ndarray:
    """Lying on the back, along the depth axis, the body's lowest points at ``height``."""
    p = topple(STAND, -math.pi / 2)          # head away from the camera
    p[:, 2] += height - p[:, 2].min() + 0.05
    return p


def world_to_sensor(world: np.ndarray, *, cam_height: float = 1.0, pitch_deg: float = 0.0,
                    distance: float = 2.6, lateral: float = 0.0) -> np.ndarray:
    """(T, 15, 3) world (lateral, depth offset, height) -> OpenNI sensor frame of a camera tilted down by ``pitch_deg``."""
    x = world[..., 0] + lateral
    z = world[..., 1] + distance                  # depth from the camera, horizontal
    y = world[..., 2] - cam_height
    a = math.radians(pitch_deg)                   # positive: looking down
    ys = y * math.cos(a) + z * math.sin(a)
    zs = -y * math.sin(a) + z * math.cos(a)
    return np.stack([x, ys, zs], axis=-1)


def hold(pose: np.ndarray, seconds: float) -> np.ndarray:
    return np.repeat(pose[None], int(round(seconds * FPS)), axis=0)


def move(a: np.ndarray, b: np.ndarray, seconds: float) -> np.ndarray:
    n = int(round(seconds * FPS))
    u = (np.arange(1, n + 1) / n)[:, None, None]
    u = u * u * (3 - 2 * u)                       # smooth step
    return a[None] * (1 - u) + b[None] * u


def fall(seconds: float = 0.7) -> np.ndarray:
    n = int(round(seconds * FPS))
    ang = (np.arange(1, n + 1) / n) ** 2 * (math.pi / 2)
    lie = topple(STAND, math.pi / 2, lift=0.05)
    frames = [topple(STAND, a) for a in ang]
    frames[-1] = lie
    return np.array(frames)


def observe(world: np.ndarray, seed: int = 0, noise: float = 0.01, **cam) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    pos = world_to_sensor(world, **cam) + rng.normal(0.0, noise, world.shape)
    conf = np.ones(world.shape[:2])
    return pos, conf


def fall_stream(**cam):
    """Standing 5 s (small sway), a 0.7 s fall, lying 8 s; returns (positions, confidence, onset frame)."""
    parts = [hold(STAND, 5.0), fall(0.7), hold(topple(STAND, math.pi / 2, lift=0.05), 8.0)]
    onset = len(parts[0])
    pos, conf = observe(np.concatenate(parts), **cam)
    return pos, conf, onset


# --------------------------------------------------------------------------- behaviour
def test_standing_person_who_drops_to_the_floor_and_stays():
    pos, conf, onset = fall_stream()
    tr = FallDetector().run(pos, conf, FPS)
    assert isinstance(tr, FallTrack) and tr.state.dtype == np.int8 and len(tr) == len(pos)
    assert (tr.state[:onset] == 0).all()
    assert tr.armed[onset:].all() and tr.armed_share > 0.95
    first2 = np.flatnonzero(tr.state == 2)
    first1 = np.flatnonzero(tr.state == 1)
    assert len(first2) and len(first1) and first1[0] < first2[0]
    delay = (first2[0] - onset) / FPS
    assert 0.7 < delay <= 2.5                     # on the floor at 0.7 s, then the confirmation time
    assert (tr.state[first2[0]:] == 2).all()      # stays confirmed while lying
    assert len(tr.alarms()) == 1
    # signals: standing trunk ~1 m above the floor, lying ~0.1; axis ~0 then ~90 degrees
    assert abs(np.median(tr.torso_height[60:onset]) - 0.98) < 0.12
    assert np.median(tr.torso_height[-60:]) < 0.25
    assert np.median(tr.axis_deg[60:onset]) < 10 and np.median(tr.axis_deg[-60:]) > 70
    assert tr.vertical_speed[onset:onset + 40].min() < -1.5
    assert abs(np.median(tr.head_height[60:onset]) - 1.57) < 0.12


def test_getting_up_ends_the_alarm():
    lie = topple(STAND, math.pi / 2, lift=0.05)
    world = np.concatenate([hold(STAND, 5), fall(), hold(lie, 4), move(lie, SIT, 1.5), move(SIT, STAND, 1.5),
                            hold(STAND, 3)])
    pos, conf = observe(world, seed=3)
    tr = FallDetector().run(pos, conf, FPS)
    assert (tr.state == 2).any()
    assert (tr.state[-60:] == 0).all()
    assert len(tr.alarms()) == 1


@pytest.mark.parametrize("sit_s", [1.2, 0.4])       # sitting down normally, and hard
def test_person_who_sits_raises_nothing(sit_s):
    world = np.concatenate([hold(STAND, 5), move(STAND, SIT, sit_s), hold(SIT, 12), move(SIT, STAND, 1.2),
                            hold(STAND, 3)])
    pos, conf = observe(world, seed=1)
    tr = FallDetector().run(pos, conf, FPS)
    assert (tr.state == 0).all()
    seated = slice(int(6.5 * FPS), int(16 * FPS))
    assert 0.4 < np.median(tr.torso_height[seated]) < 0.8


def test_lying_on_a_couch_is_not_a_fall():
    couch = lying(0.45)
    world = np.concatenate([hold(STAND, 5), move(STAND, SIT, 1.0), hold(SIT, 2), move(SIT, couch, 1.0),
                            hold(couch, 20)])
    pos, conf = observe(world, seed=2)
    tr = FallDetector().run(pos, conf, FPS)
    assert not (tr.state == 2).any()
    assert np.median(tr.axis_deg[-60:]) > 70          # lying...
    assert np.median(tr.torso_height[-60:]) > 0.4     # ... but not on the floor


def test_the_same_lying_pose_on_the_floor_is_confirmed_after_a_long_lie():
    floor = lying(0.0)
    world = np.concatenate([hold(STAND, 5), move(STAND, SIT, 1.0), hold(SIT, 2), move(SIT, floor, 3.0),
                            hold(floor, 12)])
    pos, conf = observe(world, seed=2)
    p = FallParams()
    tr = FallDetector(p).run(pos, conf, FPS)
    down = np.flatnonzero(tr.torso_height < p.down_height_m)[0]
    on = np.flatnonzero(tr.state == 2)
    assert len(on)
    assert not (tr.state == 1).any()                  # a slow descent is no impact
    assert p.long_lie_s <= (on[0] - down) / FPS <= p.long_lie_s + 0.5


def _upper_body_tilt(pose: np.ndarray, angle_rad: float) -> np.ndarray:
    """``pose`` with the joints above the hips turned about the lateral axis through the mid-hips."""
    out = pose.copy()
    upper = [JOINTS.index(j) for j in ("HEAD", "NECK", "TORSO", "L_SHOULDER", "L_ELBOW", "R_SHOULDER",
                                       "R_ELBOW", "L_HAND", "R_HAND")]
    pivot = 0.5 * (pose[JOINTS.index("L_HIP")] + pose[JOINTS.index("R_HIP")])
    d, h = pose[upper, 1] - pivot[1], pose[upper, 2] - pivot[2]
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    out[upper, 1] = pivot[1] + d * c - h * s
    out[upper, 2] = pivot[2] + d * s + h * c
    return out


def test_head_on_the_floor_with_the_hips_on_a_seat_is_a_fall():
    """Sliding off a chair can leave the hips on the seat and the head on the floor."""
    slid = _upper_body_tilt(SIT, math.radians(120))
    n = int(0.6 * FPS)
    tilt = np.array([_upper_body_tilt(SIT, math.radians(120) * ((k + 1) / n) ** 2) for k in range(n)])
    world = np.concatenate([hold(STAND, 5), move(STAND, SIT, 1.2), hold(SIT, 3), tilt, hold(slid, 6)])
    pos, conf = observe(world, seed=7)
    p = FallParams(down_height_m=0.3, head_floor_m=0.25)
    tr = FallDetector(p).run(pos, conf, FPS)
    onset = int(9.2 * FPS)
    assert (tr.state[:onset] == 0).all()
    assert np.median(tr.torso_height[-60:]) > p.down_height_m                  # not down by the trunk
    assert np.median(tr.head_height[-60:]) < p.head_floor_m
    on = np.flatnonzero(tr.state == 2)
    assert len(on) and (on[0] - onset) / FPS <= 2.5
    assert (tr.state[onset:on[0]] == 1).any()                                  # the head's drop is the impact
    # without the head rule the same stream raises nothing
    assert (FallDetector(p.replace(head_floor_m=0.0)).run(pos, conf, FPS).state == 0).all()


def test_bending_to_pick_something_up_is_not_a_fall():
    bent = _upper_body_tilt(STAND, math.radians(95))
    bent[:, 2] = np.maximum(bent[:, 2], 0.08)
    world = np.concatenate([hold(STAND, 5), move(STAND, bent, 0.6), hold(bent, 3), move(bent, STAND, 0.8),
                            hold(STAND, 3)])
    pos, conf = observe(world, seed=8)
    tr = FallDetector().run(pos, conf, FPS)
    assert (tr.state == 0).all()
    assert np.percentile(tr.axis_deg, 95) > 80


@pytest.mark.parametrize("pitch,height", [(20.0, 1.6), (-8.0, 0.7)])
def test_tilted_camera(pitch, height):
    pos, conf, onset = fall_stream(cam_height=height, pitch_deg=pitch)
    tr = FallDetector().run(pos, conf, FPS)
    # the estimated up direction: standing trunk height and axis as with a level camera
    assert abs(np.median(tr.torso_height[60:onset]) - 0.98) < 0.12
    assert np.median(tr.axis_deg[90:onset]) < 8.0
    assert (tr.state[:onset] == 0).all()
    on = np.flatnonzero(tr.state == 2)
    assert len(on) and (on[0] - onset) / FPS <= 2.5
    # a detector that trusted the sensor's y would see the standing trunk leaning by the tilt
    trunk = pos[60:onset, 1] - 0.5 * (pos[60:onset, 7] + pos[60:onset, 9])
    lean = np.degrees(np.arccos(trunk[:, 1] / np.linalg.norm(trunk, axis=1)))
    assert abs(np.median(lean) - abs(pitch)) < 3.0


def test_lying_from_the_first_frame_never_arms():
    pos, conf = observe(hold(lying(0.0), 10), seed=4)
    tr = FallDetector().run(pos, conf, FPS)
    assert not tr.armed.any() and (tr.state == 0).all()


def test_armed_after_calibration_and_whatever_the_feet_later():
    p = FallParams(calibration_frames=20)
    pos, conf, onset = fall_stream()
    conf[100:, 13:15] = 0.0                           # feet untracked from frame 100 on
    tr = FallDetector(p).run(pos, conf, FPS)
    assert not tr.armed[:19].any() and tr.armed[19:].all()
    assert (tr.state == 2).any()


# --------------------------------------------------------------------------- run == push, determinism
def _messy_stream(seed: int = 5):
    pos, conf, onset = fall_stream(cam_height=1.3, pitch_deg=10.0, seed=seed)
    rng = np.random.default_rng(seed)
    conf = rng.choice([0.0, 0.5, 1.0], size=conf.shape, p=[0.1, 0.2, 0.7])
    return pos, conf


def test_run_equals_the_push_loop_exactly():
    pos, conf = _messy_stream()
    det = FallDetector()
    tr = det.run(pos, conf, FPS)
    assert (tr.state == 2).any()
    push = FallDetector()
    push.reset()
    states, armed, sig = [], [], []
    for i in range(len(pos)):
        states.append(push.push(pos[i], conf[i], i / FPS))
        armed.append(push.armed)
        sig.append(push.signals)
    assert np.array_equal(tr.state, np.array(states, np.int8))
    assert np.array_equal(tr.armed, np.array(armed))
    for name in ("head_height", "torso_height", "vertical_speed", "axis_deg", "speed", "floor",
                 "head_vertical_speed"):
        assert np.array_equal(getattr(tr, name), np.array([s[name] for s in sig])), name
    # the detector is left where the push loop ended
    assert det.state == push.state and det.signals == push.signals
    nxt = (pos[-1], conf[-1], len(pos) / FPS)
    assert det.push(*nxt) == push.push(*nxt) and det.signals == push.signals


def test_deterministic_and_reset_forgets():
    pos, conf = _messy_stream(seed=6)
    det = FallDetector()
    a = det.run(pos, conf, FPS)
    for i in range(50):                               # some other stream in between
        det.push(pos[-1] + 0.3, conf[-1], 100.0 + i / FPS)
    b = det.run(pos, conf, FPS)
    for name in ("state", "armed", "torso_height", "axis_deg"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    det.reset()
    assert not det.armed and det.state == 0
    seq = Sequence(positions=pos, confidence=conf, fps=FPS)
    c = FallDetector().run(seq)
    assert np.array_equal(a.state, c.state)


def test_push_rejects_bad_input():
    det = FallDetector()
    frame, conf = STAND.copy(), np.ones(15)
    with pytest.raises(ValueError, match="shape"):
        det.push(frame[:14], conf, 0.0)
    with pytest.raises(ValueError, match="shape"):
        det.push(frame, conf[:3], 0.0)
    bad = frame.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        det.push(bad, conf, 0.0)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        det.push(frame, np.full(15, 1.5), 0.0)
    det.push(frame, conf, 1.0)
    with pytest.raises(ValueError, match="backwards"):
        det.push(frame, conf, 0.5)
    pos, cf = observe(hold(STAND, 1))
    pos[10, 2, 0] = np.inf
    with pytest.raises(ValueError, match="frame 10"):
        det.run(pos, cf, FPS)
    with pytest.raises(ValueError, match="fps"):
        det.run(pos, cf, 0.0)


# --------------------------------------------------------------------------- params
def test_params_json_round_trip(tmp_path):
    p = FallParams(down_height_m=0.3, confirm_s=0.8, calibration_frames=12)
    path = p.save(tmp_path / "fall.json")
    q = FallParams.load(path)
    assert q == p and isinstance(q.calibration_frames, int)
    assert np.array_equal(FallDetector(path).params.to_array(), p.to_array())
    assert FallDetector({"confirm_s": 0.5}).params.confirm_s == 0.5
    # a fall_fit report holds its params under "params"
    (tmp_path / "report.json").write_text(json.dumps({"params": p.to_dict(), "validation": {}}))
    assert FallParams.load(tmp_path / "report.json") == p
    assert len(p.to_array()) == _k.N_PARAMS


@pytest.mark.parametrize("field,value", [
    ("down_height_m", float("nan")), ("down_height_m", -0.1), ("down_height_m", 0.0),
    ("confirm_s", float("inf")), ("impact_speed_mps", 0.0), ("lying_axis_deg", 200.0),
    ("calibration_frames", 2.5), ("calibration_frames", 0), ("smooth_s", True), ("gate_deg", "25"),
])
def test_params_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        FallParams(**{field: value})


def test_untrusted_json_is_validated(tmp_path):
    f = tmp_path / "p.json"
    f.write_text('{"down_height_m": 1e9}')
    with pytest.raises(ValueError, match=r"p\.json.*down_height_m"):
        FallParams.load(f)
    f.write_text('{"confirm": 1.0}')
    with pytest.raises(ValueError, match="unknown.*confirm"):
        FallParams.load(f)
    f.write_text('[1, 2]')
    with pytest.raises(ValueError, match="p.json"):
        FallParams.load(f)
    f.write_text('{"down_height_m": ')
    with pytest.raises(ValueError, match="not valid JSON"):
        FallParams.load(f)
    with pytest.raises(ValueError, match="cannot read"):
        FallParams.load(tmp_path / "missing.json")
    with pytest.raises(TypeError):
        FallDetector(3.0)


def test_alarm_onsets_merge_within_5_s():
    a = np.zeros(1000, bool)
    a[100:130] = True          # alarm 1
    a[200:210] = True          # 70 frames (2.3 s) after alarm 1 ended: merged
    a[400:420] = True          # 190 frames (6.3 s) later: a new alarm
    a[999] = True
    assert alarm_onsets(a, 30.0).tolist() == [100, 400, 999]
    assert alarm_onsets(a, 30.0, merge_s=0.0).tolist() == [100, 200, 400, 999]
    assert alarm_onsets(np.zeros(5, bool), 30.0).tolist() == []


# --------------------------------------------------------------------------- real data, packaging
def test_no_alarm_on_the_real_cad60_recordings(cad60_dir):
    alarms, minutes, armed_share = real_data_check(cad60_dir)
    assert minutes > 30
    assert alarms == 0
    assert armed_share >= 0.9


def test_recognizer_falls_imports_no_simulator():
    code = ("import sys, recognizer.falls; bad = [m for m in sys.modules if m.split('.')[0] in "
            "('harsim', 'mujoco', 'gymnasium', 'pandas')]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


# --------------------------------------------------------------------------- harsim.studies.fall_fit scoring and fitting
def _fit_streams():
    from harsim.studies.fall_fit import Stream

    falls = []
    for seed in range(3):
        pos, conf, onset = fall_stream(seed=seed, cam_height=1.0 + 0.2 * seed)
        falls.append(Stream(pos, conf, FPS, ((onset - 5, len(pos), onset, "topple"),), seed, ("still", "falling")))
    world = np.concatenate([hold(STAND, 5), move(STAND, SIT, 0.4), hold(SIT, 10), move(SIT, lying(0.45), 1.0),
                            hold(lying(0.45), 20)])
    pos, conf = observe(world, seed=9)
    free = [Stream(pos, conf, FPS, (), 100, ("sitting down", "lying down"))]
    return falls, free


def test_fall_fit_score_matches_the_detector():
    from harsim.studies import fall_fit

    falls, free = _fit_streams()
    p = FallParams()
    r = fall_fit.score(p, falls, free, detail=True)
    delays = []
    for st in falls:
        tr = FallDetector(p).run(st.positions, st.confidence, FPS)
        state, armed = fall_fit._run(p.to_array(), st)       # cached signals + the decision kernel
        assert np.array_equal(state, tr.state) and np.array_equal(armed, tr.armed)
        start, _, onset, _ = st.falls[0]
        delays.append(max(0.0, (np.flatnonzero(tr.state[start:] == 2)[0] + start - onset) / FPS))
    assert r["falls"] == 3 and r["fall_recall"] == 1.0 and r["missed"] == 0
    assert r["fall_delay_median_s"] == pytest.approx(np.median(delays))
    assert r["false_alarms"] == 0 and r["episode_false_alarms"] == 0
    assert r["fall_free_hours"] == pytest.approx(len(free[0].positions) / FPS / 3600)
    # a detector that cannot confirm within the stream misses every fall
    slow = p.replace(confirm_s=30.0, long_lie_s=600.0)
    assert fall_fit.score(slow, falls, free)["fall_recall"] == 0.0


def test_fall_fit_grid_search_keeps_a_margin():
    from harsim.studies import fall_fit

    falls, free = _fit_streams()
    grid = {"down_height_m": (0.3, 0.6), "confirm_s": (0.5, 1.0)}
    p, summary = fall_fit.fit(falls, free, grid=grid, progress=False)
    # 0.6 m would call the couch (trunk at ~0.5 m) a floor: never chosen; within the 2 s delay
    # budget the longer confirmation wins
    assert p.down_height_m == 0.3 and p.confirm_s == 1.0
    assert summary["candidates"] == 4 and not summary["fallback"]
    assert summary["train"]["fall_delay_p90_s"] <= 2.0
    # a tighter budget takes the quicker confirmation
    quick, s2 = fall_fit.fit(falls, free, grid=grid, delay_budget_s=1.5, progress=False)
    assert quick.confirm_s == 0.5 and s2["train"]["fall_delay_p90_s"] <= 1.5
    assert summary["train"]["fall_recall"] == 1.0 and summary["train_loosened"]["false_alarms"] == 0
    with pytest.raises(ValueError, match="smooth_s"):
        fall_fit.fit(falls, free, grid={"smooth_s": (0.1,)}, progress=False)


def _reclined(hip_height: float = 0.45, lean_deg: float = 70.0) -> np.ndarray:
    """Sitting with the hips ``hip_height`` above the floor and the upper body leaning back ``lean_deg``
    (half reclined against a couch or a wall after falling backward)."""
    low = SIT.copy()
    low[:, 2] -= SIT[JOINTS.index("L_HIP"), 2] - hip_height
    low[:, 2] = np.maximum(low[:, 2], 0.08)
    return _upper_body_tilt(low, math.radians(-lean_deg))


def _accelerating(a: np.ndarray, b: np.ndarray, seconds: float) -> np.ndarray:
    """From ``a`` to ``b`` with the share growing as the square of time (a fall: fastest at the end)."""
    n = int(round(seconds * FPS))
    u = ((np.arange(1, n + 1) / n) ** 2)[:, None, None]
    return a[None] * (1 - u) + b[None] * u


def _fast_fall_to(end: np.ndarray, seconds: float, seed: int):
    """Standing 5 s, an accelerating fall into ``end`` in ``seconds``, 6 s there: (positions, confidence, the
    default params, their track, the onset frame, the last 2 s)."""
    world = np.concatenate([hold(STAND, 5), _accelerating(STAND, end, seconds), hold(end, 6)])
    pos, conf = observe(world, seed=seed)
    p = FallParams()
    return pos, conf, p, FallDetector(p).run(pos, conf, FPS), int(5 * FPS), slice(-60, None)


def test_a_fast_backward_fall_into_a_half_reclined_pose_is_confirmed_by_the_slumped_rule():
    pos, conf, p, tr, onset, tail = _fast_fall_to(_reclined(), 0.4, seed=11)
    # neither lying rule holds: the trunk is above down_height_m and the head far above head_floor_m ...
    assert np.median(tr.torso_height[tail]) > p.down_height_m + p.hysteresis_m
    assert np.median(tr.head_height[tail]) > p.head_down_m + p.hysteresis_m
    # ... but trunk and head are under the slumped heights, after a tilted impact
    assert np.median(tr.torso_height[tail]) < p.slump_trunk_m
    assert np.median(tr.head_height[tail]) < p.slump_head_m
    assert (tr.state[:onset] == 0).all()
    on = np.flatnonzero(tr.state == 2)
    assert len(on) and 0 <= (on[0] - onset) / FPS <= 2.0
    # the rule switched off, and the backward rule (which this fall also meets): the same stream raises nothing
    assert (FallDetector(p.replace(slump_trunk_m=0.0, back_impact_deg=180.0)).run(pos, conf, FPS).state == 0).all()


def test_sitting_down_into_the_same_pose_slowly_is_not_a_fall():
    """Kneeling to tie a shoe or settling back on the floor: the same end pose, no tilted impact."""
    end = _reclined()
    world = np.concatenate([hold(STAND, 5), move(STAND, SIT, 1.2), move(SIT, end, 2.0), hold(end, 8),
                            move(end, STAND, 2.0), hold(STAND, 2)])
    pos, conf = observe(world, seed=12)
    tr = FallDetector().run(pos, conf, FPS)
    assert (tr.state == 0).all()


def test_the_backward_lean_is_signed_forward_and_back():
    """The sagittal lean signal: about 0 standing, negative bending forward, positive reclining back."""
    bent = _upper_body_tilt(STAND, math.radians(70))
    back = _upper_body_tilt(STAND, math.radians(-50))
    world = np.concatenate([hold(STAND, 3), hold(bent, 2), hold(STAND, 2), hold(back, 2)])
    pos, conf = observe(world, seed=13, pitch_deg=15.0, cam_height=1.4)
    tr = FallDetector().run(pos, conf, FPS)
    lean = tr.back_lean_deg
    assert lean is not None and lean.shape == (len(pos),)
    assert abs(np.median(lean[60:90])) < 5
    assert abs(np.median(lean[int(4.5 * FPS):int(5 * FPS)]) + 70) < 5
    assert abs(np.median(lean[-20:]) - 50) < 5
    # FallDetector.signals reports it too, the same number as run's last frame
    det = FallDetector()
    for i in range(len(pos)):
        det.push(pos[i], conf[i], i / FPS)
    assert det.signals["back_lean_deg"] == lean[-1]


def _on_seat(hip_height: float, lean_deg: float) -> np.ndarray:
    """Sitting with the hips ``hip_height`` above the floor (the feet on it), the upper body leaning back
    ``lean_deg`` (forward when negative)."""
    p = SIT.copy()
    feet = [JOINTS.index("L_FOOT"), JOINTS.index("R_FOOT")]
    rest = [k for k in range(len(JOINTS)) if k not in feet]
    p[rest, 2] += hip_height - SIT[JOINTS.index("L_HIP"), 2]
    return _upper_body_tilt(p, math.radians(-lean_deg))


def test_a_fast_fall_back_onto_a_seat_is_confirmed_by_the_backward_rule():
    """Falling backward onto a seat: the trunk stays over the slumped height, the body leans back."""
    pos, conf, p, tr, onset, tail = _fast_fall_to(_on_seat(0.72, 70.0), 0.45, seed=14)
    # neither the lying nor the slumped rule holds: the trunk is over slump_trunk_m ...
    assert np.median(tr.torso_height[tail]) > p.slump_trunk_m
    # ... but under the backward rule's heights, leaning back
    assert np.median(tr.torso_height[tail]) < p.back_trunk_m
    assert np.median(tr.head_height[tail]) < p.back_head_m
    assert np.median(tr.back_lean_deg[tail]) > p.back_impact_deg
    assert (tr.state[:onset] == 0).all()
    on = np.flatnonzero(tr.state == 2)
    assert len(on) and 0 <= (on[0] - onset) / FPS <= 2.0
    # the rule switched off (no lean is over 180 degrees): the same stream raises nothing
    assert (FallDetector(p.replace(back_impact_deg=180.0)).run(pos, conf, FPS).state == 0).all()


@pytest.mark.parametrize("lean", [70.0, -70.0])
def test_sitting_down_then_leaning_back_or_forward_is_not_a_fall(lean):
    """Sitting down on the same seat, then leaning back against it (or bending forward): the trunk is at
    rest on the seat when the body leans, so there is no backward impact."""
    end = _on_seat(0.72, lean)
    seat = _on_seat(0.72, 0.0)
    world = np.concatenate([hold(STAND, 5), move(STAND, seat, 0.8), move(seat, end, 0.8), hold(end, 6),
                            move(end, STAND, 1.5), hold(STAND, 2)])
    pos, conf = observe(world, seed=15)
    tr = FallDetector().run(pos, conf, FPS)
    assert (tr.state == 0).all()
