"""Scenarios: plausible plans, deterministic simulation, labels per frame, continuous transitions, real falls."""

from __future__ import annotations

import numpy as np
import pytest

from harsim.world.body import Body, BodyShape
from harsim.motion import clips
from harsim.envs.scenario import (
    FALLING, GETTING_UP, LOOK_ALIKES, LYING_DOWN, SEATS, SITTING_DOWN, STANDING_UP, WALKING, Furniture, Scenario,
    Segment, Transitions, catalogue, draw_scenario,
)
from harsim.envs.simulation import ScenarioCache, simulate
from recognizer.skeleton import J

SLOW = ["still", "waving with arm", "drinking water", "talking on the phone", "opening pill container",
        "brushing teeth", "writing on whiteboard", "wearing contact lenses", "working on computer",
        "talking on couch"]


def clean_joints(sim) -> np.ndarray:
    """World joints (T, 15, 3) of the simulated body: no sensor in the way."""
    body = Body(BodyShape(**sim.sequence.meta["body_shape"]))
    return body.joints_batch(sim.qpos)


@pytest.fixture(scope="module")
def everyday():
    """A 30 s scenario with walking and sitting but no fall, simulated once (noise 0 and 1)."""
    tr = Transitions(fall_probability=0.0)
    seed = next(s for s in range(200)
                if {WALKING, SITTING_DOWN} <= set(draw_scenario(s, duration_s=30, transitions=tr).activities))
    sc = draw_scenario(seed, duration_s=30, transitions=tr)
    return sc, simulate(sc, noise=0.0), simulate(sc, noise=1.0)


@pytest.fixture(scope="module")
def fall():
    sc = draw_scenario(3, duration_s=16, transitions=Transitions(fall_probability=1.0, get_up_probability=0.0))
    assert sc.segments[-1].activity == FALLING
    return sc, simulate(sc, noise=0.0)


# --------------------------------------------------------------------------- plans
def test_same_seed_same_plan_other_seed_other_plan():
    assert draw_scenario(11) == draw_scenario(11)
    assert draw_scenario(11).key == draw_scenario(11).key
    assert draw_scenario(11) != draw_scenario(12)
    gen_a, gen_b = np.random.default_rng(5), np.random.default_rng(5)
    assert draw_scenario(gen_a) == draw_scenario(gen_b)


def check_rules(sc: Scenario) -> None:
    """The ordering rules of the module docstring, segment by segment."""
    cat = catalogue()
    assert all(a.end == b.start for a, b in zip(sc.segments, sc.segments[1:]))
    posture = "standing"
    place = sc.start_place
    falls = 0
    for i, s in enumerate(sc.segments):
        if i:
            assert s.activity != sc.segments[i - 1].activity, "no activity follows itself"
        if posture == "down":
            assert s.activity == GETTING_UP, "after a fall: getting up, or the end of the stream"
        if s.activity == SITTING_DOWN:
            assert posture == "standing" and place == sc.seat
            posture = "seated"
        elif s.activity == LYING_DOWN:
            assert posture == "standing" and place == sc.seat
            posture = "lying"
        elif s.activity == STANDING_UP:
            assert posture in ("seated", "lying")
            posture = "standing"
        elif s.activity == FALLING:
            falls += 1
            if s.clip in cat.seat_fall:
                assert posture == "seated" and place == sc.seat, "sliding off a chair starts seated on it"
            else:
                assert posture == "standing"
            posture = "down"
            if i == len(sc.segments) - 1:
                assert s.n_frames >= 6 * 30, "the person lies still after the fall"
            else:
                assert s.n_frames >= 3 * 30, "on the floor for a while before getting up"
        elif s.activity == GETTING_UP:
            assert posture == "down"
            posture = "standing"
        elif s.activity in cat.seated and s.clip in cat.seated[s.activity]:
            assert posture == "seated", f"{s.activity} outside sitting down .. standing up"
        else:
            assert posture == "standing", f"{s.activity} while {posture}"
        if s.activity == WALKING:
            assert s.place != place, "a walk goes somewhere"
            place = s.place
        else:
            assert s.place == place
    assert falls <= 1


def check_furniture(sc: Scenario) -> None:
    """A seat where the plan sits or lies down, of the kind its clips use; a table where a table clip is done."""
    kinds = [f.kind for f in sc.furniture]
    seats = [f for f in sc.furniture if f.kind in SEATS]
    acts = set(sc.activities)
    if acts & {SITTING_DOWN, LYING_DOWN}:
        assert len(seats) == 1 and seats[0].place == sc.seat
        for s in sc.segments:
            use = clips.get_clip(s.clip).furniture
            if use in SEATS and s.activity not in (SITTING_DOWN, STANDING_UP):
                assert use == seats[0].kind, (s.clip, seats[0].kind)
    else:
        assert not seats
    for s in sc.segments:
        if clips.get_clip(s.clip).furniture == "table" and s.activity != "working on computer":
            assert "table" in kinds and sc.piece("table").place == s.place
    for f in sc.furniture:                                  # places it does not serve keep clear of it
        for i, p in enumerate(sc.places):
            if i != f.place:
                local = np.array(p) - (f.x, f.y)
                assert np.linalg.norm(local) > 0.5, (f, p)


@pytest.mark.parametrize("seed", range(40))
def test_plans_follow_the_ordering_rules(seed):
    sc = draw_scenario(seed, duration_s=60)
    assert sc.segments[0].start == 0 and sc.n_frames == 1800
    check_rules(sc)
    check_furniture(sc)


@pytest.mark.parametrize("seed", range(30))
def test_falls_of_every_type_follow_the_rules(seed):
    cat = catalogue()
    ft = cat.fall[seed % len(cat.fall)]
    tr = Transitions(fall_probability=1.0, clip_weights={c: float(c == ft) for c in cat.fall})
    sc = draw_scenario(seed, duration_s=45, transitions=tr)
    check_rules(sc)
    check_furniture(sc)
    falls = [s for s in sc.segments if s.activity == FALLING]
    assert [s.clip for s in falls] == [ft]
    if ft in cat.seat_fall:
        assert sc.piece("chair") is not None, "sliding off a chair needs the chair"


def test_a_fall_may_end_the_stream_or_be_followed_by_getting_up_and_more():
    ends = ups = more = 0
    for seed in range(40):
        sc = draw_scenario(seed, duration_s=60, transitions=Transitions(fall_probability=1.0))
        i = next(i for i, s in enumerate(sc.segments) if s.activity == FALLING)
        if i == len(sc.segments) - 1:
            ends += 1
        else:
            ups += 1
            more += i + 2 < len(sc.segments)
    assert ends >= 8 and ups >= 8 and more >= 6, (ends, ups, more)
    never = Transitions(fall_probability=1.0, get_up_probability=0.0)
    assert all(draw_scenario(s, duration_s=40, transitions=never).activities[-1] == FALLING for s in range(10))


def test_look_alikes_are_activities_and_weights_raise_them():
    assert set(LOOK_ALIKES) == {"lying down", "sitting down", "picking up object", "tying shoe", "jumping"}
    assert set(LOOK_ALIKES) <= set(catalogue().activities)
    tr = Transitions(fall_probability=0.0, weights={a: 6.0 for a in LOOK_ALIKES})
    plain = Transitions(fall_probability=0.0)
    count = lambda t: sum(a in LOOK_ALIKES for s in range(20) for a in draw_scenario(s, transitions=t).activities)
    raised = [sum(a in LOOK_ALIKES for a in draw_scenario(s, transitions=tr).activities) for s in range(20)]
    assert min(raised) >= 1, "every fall-free minute holds a look-alike"
    assert sum(raised) > 1.5 * count(plain)
    hard = Transitions(fall_probability=0.0, weights={SITTING_DOWN: 6.0},
                       clip_weights={"sitting-down": 0.0})
    drawn = {s.clip for seed in range(10) for s in draw_scenario(seed, transitions=hard).segments
             if s.activity == SITTING_DOWN}
    assert drawn == {"sitting-down-hard"}


def test_furniture_can_be_switched_off():
    tr = Transitions(furniture=False)
    plans = [draw_scenario(s, transitions=tr) for s in range(15)]
    assert all(sc.furniture == () for sc in plans)
    assert any(SITTING_DOWN in sc.activities for sc in plans)


def test_activities_restrict_what_is_chosen():
    for seed in range(10):
        sc = draw_scenario(seed, duration_s=40, activities=["waving with arm", "drinking water", "falling"])
        assert set(sc.activities) <= {"waving with arm", "drinking water", FALLING, SITTING_DOWN, STANDING_UP}
        assert len(sc.places) == 1, "without walking the person stays at one place"
    with pytest.raises(ValueError, match="unknown activities"):
        draw_scenario(0, activities=["juggling"])


def test_scenario_validates_and_round_trips():
    with pytest.raises(ValueError, match="starts at frame"):
        Scenario((Segment("still", "still", 0, 30), Segment("walking", "walking", 31, 60)))
    with pytest.raises(ValueError, match="at most one piece"):
        Scenario((Segment("still", "still", 0, 30),), furniture=(Furniture("chair", 2, 0), Furniture("chair", 3, 0)))
    with pytest.raises(ValueError, match="Furniture.kind"):
        Furniture("sofa", 2.0, 0.0)
    sc = draw_scenario(4, duration_s=20)
    assert Scenario.from_dict(sc.to_dict()) == sc
    with_seat = next(p for p in (draw_scenario(s, duration_s=60) for s in range(40)) if p.furniture)
    back = Scenario.from_dict(with_seat.to_dict())
    assert back == with_seat and back.key == with_seat.key
    moved = Scenario.from_dict({**with_seat.to_dict(), "furniture": [
        {**with_seat.furniture[0].to_dict(), "x": with_seat.furniture[0].x + 0.1}]})
    assert moved.key != with_seat.key, "the furniture is part of the cache key"
    old = {k: v for k, v in sc.to_dict().items() if k != "furniture"}    # a plan written before furniture
    assert Scenario.from_dict(old).furniture == ()
    assert (sc.labels()[sc.segments[-1].start:] == sc.segments[-1].activity).all()


# --------------------------------------------------------------------------- simulation
def test_labels_per_frame_follow_the_segments(everyday):
    sc, clean, noisy = everyday
    assert clean.sequence.n_frames == sc.n_frames
    np.testing.assert_array_equal(clean.sequence.labels, sc.labels())
    meta = clean.sequence.meta["segments"]
    assert [(m["activity"], m["start"], m["end"]) for m in meta] == \
           [(s.activity, s.start, s.end) for s in sc.segments]


def test_simulation_is_deterministic_and_noise_only_moves_the_joints(everyday):
    sc, clean, noisy = everyday
    again = simulate(sc, noise=1.0)
    np.testing.assert_array_equal(again.sequence.positions, noisy.sequence.positions)
    np.testing.assert_array_equal(again.sequence.confidence, noisy.sequence.confidence)
    np.testing.assert_array_equal(clean.qpos, noisy.qpos)                 # same person, same motion
    assert not np.array_equal(clean.sequence.positions, noisy.sequence.positions)


def test_each_clip_starts_where_the_last_one_ended(everyday):
    sc, clean, _ = everyday
    X = clean_joints(clean)
    for s in sc.segments[1:]:
        k = s.start
        assert np.linalg.norm(clean.qpos[k, :2] - clean.qpos[k - 1, :2]) < 0.05
        assert np.linalg.norm(X[k] - X[k - 1], axis=1).max() < 0.10, f"jump into {s.activity}"


def test_no_joint_jumps_more_than_10_cm_between_frames():
    tr = Transitions(fall_probability=0.0)
    sc = draw_scenario(21, duration_s=30, activities=SLOW, transitions=tr)
    assert len(sc.segments) >= 4
    X = clean_joints(simulate(sc, noise=0.0))
    step = np.linalg.norm(np.diff(X, axis=0), axis=2)
    assert step.max() < 0.10, f"{step.max():.3f} m at frame {int(step.max(axis=1).argmax())}"


def test_walks_end_at_their_place(everyday):
    sc, clean, _ = everyday
    for m, s in zip(clean.sequence.meta["segments"], sc.segments):
        if s.activity == WALKING:
            assert np.linalg.norm(np.subtract(m["xy_end"], sc.places[s.place])) < 0.35


def test_a_fall_reaches_the_floor(fall):
    sc, sim = fall
    seg = sim.sequence.meta["segments"][-1]
    onset = sim.sequence.meta["fall_onset_frame"]
    assert seg["on_floor"] and sc.segments[-1].start <= onset < sc.segments[-1].start + 30
    X = clean_joints(sim)
    assert X[-1, J["TORSO"], 2] < 0.5 < X[sc.segments[-1].start, J["TORSO"], 2]
    assert (sim.sequence.labels[sc.segments[-1].start:] == FALLING).all()


def test_cache_hits_repeat_and_disk_round_trip(tmp_path):
    sc = draw_scenario(8, duration_s=8)
    cache = ScenarioCache(maxsize=2, directory=tmp_path)
    a = cache.get(sc, noise=0.5)
    assert cache.get(sc, noise=0.5) is a and cache.hits == 1
    assert not a.qpos.flags.writeable                                       # shared: read-only
    fresh = ScenarioCache(directory=tmp_path).get(sc, noise=0.5)           # read back from the .npz
    np.testing.assert_array_equal(fresh.sequence.positions, a.sequence.positions)
    np.testing.assert_array_equal(fresh.sequence.labels, a.sequence.labels)
    np.testing.assert_array_equal(fresh.qpos, a.qpos)
    assert fresh.camera == a.camera
    assert cache.get(sc, noise=1.0) is not a                               # noise is part of the key


# --------------------------------------------------------------------------- furniture in the simulation
def _find(pred, tr, duration_s=30.0, seeds=range(200)):
    return next(sc for sc in (draw_scenario(s, duration_s=duration_s, transitions=tr) for s in seeds) if pred(sc))


@pytest.fixture(scope="module")
def chair_fall():
    """Seated on the plan's chair, the person slides off it: physics with the chair, then getting up."""
    cat = catalogue()
    tr = Transitions(fall_probability=1.0, get_up_probability=1.0,
                     clip_weights={c: float(c in cat.seat_fall) for c in cat.fall})
    sc = _find(lambda p: GETTING_UP in p.activities, tr)
    return sc, simulate(sc, noise=0.0)


def test_sliding_off_the_chair_starts_on_its_seat_and_ends_on_the_floor(chair_fall):
    sc, sim = chair_fall
    i = sc.activities.index(FALLING)
    seg, meta = sc.segments[i], sim.sequence.meta["segments"][i]
    assert meta["fall_type"] in catalogue().seat_fall and meta["on_floor"]
    chair = sc.piece("chair")
    origin, _, seat_h = chair.anchor()
    onset = sim.sequence.meta["fall_onset_frame"]
    assert seg.start < onset < seg.start + 90
    body = Body(BodyShape(**sim.sequence.meta["body_shape"]))
    q = sim.qpos[seg.start:onset]
    assert np.linalg.norm(q[:, :2] - origin, axis=1).max() < 0.15, "seated at the chair's sitting spot"
    X = body.joints_batch(q)
    hips = X[:, [J["L_HIP"], J["R_HIP"]], 2].mean(axis=1)
    assert np.ptp(hips) < 0.04 and hips.min() > seat_h, "the chair carries her until she slips (physics)"
    assert (sim.sequence.labels[seg.start:seg.end] == FALLING).all()


def test_getting_up_continues_from_the_floor_and_ends_standing(chair_fall):
    sc, sim = chair_fall
    i = sc.activities.index(GETTING_UP)
    seg = sc.segments[i]
    X = clean_joints(sim)
    k = seg.start
    assert np.linalg.norm(X[k] - X[k - 1], axis=1).max() < 0.10, "no jump out of the physics pose"
    assert X[k, J["HEAD"], 2] < 0.7 and X[seg.end - 1, J["HEAD"], 2] > 1.3
    assert (sim.sequence.labels[seg.start:seg.end] == GETTING_UP).all()
    step = np.linalg.norm(np.diff(X[seg.start - 30:seg.end], axis=0), axis=2)
    assert step.max() < 0.15


@pytest.fixture(scope="module")
def couch():
    tr = Transitions(fall_probability=0.0, weights={LYING_DOWN: 30.0})
    sc = _find(lambda p: LYING_DOWN in p.activities and p.piece("couch") is not None, tr)
    return sc, simulate(sc, noise=0.0)


def test_lying_down_on_the_couch_lies_on_its_seat(couch):
    sc, sim = couch
    seg = sc.segments[sc.activities.index(LYING_DOWN)]
    origin, yaw, seat_h = sc.piece("couch").anchor()
    X = clean_joints(sim)
    lying = X[seg.start + int(4.5 * 30):seg.end]                  # after the 5 s clip at most speed 1.25
    assert len(lying) > 10
    torso = lying[:, J["TORSO"]]
    assert np.all(np.abs(torso[:, 2] - seat_h) < 0.3), "the trunk rests on the seat, not on the floor"
    axis = lying[:, J["NECK"]] - lying[:, J["TORSO"]]
    assert np.all(np.abs(axis[:, 2]) < 0.6 * np.linalg.norm(axis, axis=1)), "the body lies, it does not sit"
    assert np.linalg.norm(torso[:, :2] - origin, axis=1).max() < 0.6


@pytest.fixture(scope="module")
def desk():
    tr = Transitions(fall_probability=0.0, weights={"working on computer": 20.0, SITTING_DOWN: 5.0})
    sc = _find(lambda p: p.piece("chair") is not None and p.piece("table") is not None, tr)
    return sc, simulate(sc, noise=0.0)


def test_furniture_occludes_joints_in_the_stream(desk):
    """The desk in front of the chair hides the knees of the person at it (camera above the desk top)."""
    from harsim.sensing.occlusion import BodyOcclusion, StaticGeoms

    sc, sim = desk
    body = Body(BodyShape(**sim.sequence.meta["body_shape"]))
    caster = BodyOcclusion(body)
    alone = caster.mask(sim.qpos, sim.camera)
    with_f = caster.mask(sim.qpos, sim.camera, static=StaticGeoms.from_layout(sc.layout))
    assert (with_f & ~alone).sum() > 0.01 * alone.size, "the couch hides joints the body alone does not"
    conf = sim.sequence.confidence
    seen = conf > 0                                              # in the field of view and range
    by_furniture = with_f & ~alone & seen                        # (a few frames differ: latency, drops)
    assert (conf[by_furniture] == 0.5).mean() > 0.95, "joints hidden by the desk are reported as inferred"
    assert (conf[~with_f & seen] == 1.0).mean() > 0.95


def test_a_chair_fall_without_planned_furniture_gets_a_chair_under_her():
    """Transitions(furniture=False): no furniture in the plan, yet sliding off a chair needs one (synth.seat_under)."""
    from harsim.datasets import synth
    from harsim.motion.trajectory import Motion

    cat = catalogue()
    tr = Transitions(furniture=False, fall_probability=1.0, get_up_probability=0.0,
                     clip_weights={c: float(c in cat.seat_fall) for c in cat.fall})
    sc = _find(lambda p: FALLING in p.activities, tr)
    assert sc.furniture == ()
    sim = simulate(sc, noise=0.0)
    seg = sc.segments[sc.activities.index(FALLING)]
    meta = sim.sequence.meta["segments"][sc.activities.index(FALLING)]
    assert meta["fall_type"] in cat.seat_fall and meta["on_floor"]
    layout = synth.seat_under(Motion(sim.qpos[seg.start:seg.end], 30.0), "chair")
    origin, _, _ = clips.furniture_anchor_at("chair", layout["chair"])
    np.testing.assert_allclose(origin, sim.qpos[seg.start, :2], atol=1e-9)   # its sitting spot under the pelvis
