"""harsim.envs.render: previews from the Kinect camera, the skeleton overlay, depth, video/PNG output, the CLI.

Tests that need an OpenGL context (MuJoCo offscreen rendering) are skipped with
the reason when none can be made (headless: run with MUJOCO_GL=egl or osmesa).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from harsim.datasets import dataset
from harsim.envs import render
from harsim.world.body import Body, BodyShape
from harsim.datasets.recipe import load_recipe
from harsim.envs.render import Renderer, RenderError, write_video
from harsim.world.camera import CameraPose
from recognizer.skeleton import BONES, J, N_JOINTS, Sequence

ROOT = Path(__file__).resolve().parent.parent
SMOKE = ROOT / "datasets" / "smoke.toml"
WAVE_ID = "waving-with-arm-s01-c01"


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def gl():
    """A Renderer with a working OpenGL context, or skip the test."""
    r = Renderer(BodyShape())
    try:
        r.render(Body().qpos0, CameraPose())
    except RenderError as exc:
        r.close()
        pytest.skip(f"no OpenGL context for MuJoCo offscreen rendering "
                    f"(MUJOCO_GL={os.environ.get('MUJOCO_GL', 'unset')}): {exc}")
    yield r
    r.close()


@pytest.fixture(scope="module")
def clip():
    """The smoke recipe's waving clip: (motion, body, camera, sequence) from simulate_clip."""
    from harsim.datasets.synth import simulate_clip

    recipe = load_recipe(SMOKE)
    job = next(j for j in render._jobs(recipe) if j.sequence_id == WAVE_ID)
    return simulate_clip(job, recipe)


@pytest.fixture(scope="module")
def shaped(gl, clip):
    """A renderer for the clip's body (GL checked by `gl`)."""
    motion, body, camera, seq = clip
    with Renderer(body.shape, camera.width, camera.height) as r:
        yield r


def _standing(body: Body, distance: float = 2.5) -> np.ndarray:
    """qpos0 moved ``distance`` along +x and turned to face the default camera at the origin."""
    return body.set_root(body.qpos0, [distance, 0.0], math.pi)


# --------------------------------------------------------------------------- camera (no GL)
@pytest.mark.parametrize("cam", [
    CameraPose(),
    CameraPose(position=(0.3, -0.4, 1.3), yaw=0.25, pitch=-0.3, roll=0.2, fovy=50.0),
    CameraPose.look_at((-0.5, 1.0, 2.2), (2.5, 0.0, 1.0), roll=-0.4),
])
def test_set_camera_puts_the_mujoco_camera_at_the_pose(cam):
    r = Renderer()
    r.set_camera(cam)
    back = r.camera_pose()
    np.testing.assert_allclose(back.position, cam.position, atol=1e-9)
    np.testing.assert_allclose(back.rotation, cam.rotation, atol=1e-9)
    assert back.fovy == pytest.approx(cam.fovy)
    r.close()


def test_renderer_is_lazy_and_leaves_the_cached_model_alone():
    from harsim.world.body import build_model

    shared = build_model(BodyShape(), scene=True)
    samples = shared.vis.quality.offsamples
    r = Renderer()
    assert r._renderer is None                     # no GL context until the first render
    assert r.model is not shared and r.model.vis.quality.offsamples == 0
    assert shared.vis.quality.offsamples == samples
    r.close()
    with pytest.raises(RenderError, match="after close"):
        r.render(Body().qpos0, CameraPose())


# --------------------------------------------------------------------------- rendering
def test_three_frames_have_the_right_size_and_are_not_blank(shaped, clip):
    motion, body, camera, seq = clip
    frames = list(shaped.render_frames(motion.qpos, camera, skeleton=seq, max_frames=3, fps=motion.fps))
    assert len(frames) == 3
    for f in frames:
        assert f.shape == (camera.height, camera.width, 3) and f.dtype == np.uint8
        assert f.std() > 10 and len(np.unique(f.reshape(-1, 3), axis=0)) > 100
    strided = list(shaped.render_frames(motion.qpos, camera, stride=2, max_frames=5, depth=True))
    assert len(strided) == 3 and strided[0].shape == (camera.height, 2 * camera.width, 3)
    one = list(render.render_frames(motion.qpos[:1], camera, shape=body.shape, skeleton=seq))
    np.testing.assert_array_equal(one[0], frames[0])       # the module function, same image


def test_skeleton_overlay_changes_pixels_near_the_projected_joints(shaped, clip):
    motion, body, camera, seq = clip
    t = 10
    kw = dict(label=False, max_frames=1, fps=motion.fps)
    plain = next(shaped.render_frames(motion.qpos[t:], camera, **kw))
    drawn = next(shaped.render_frames(motion.qpos[t:], camera, skeleton=_frame(seq, t), **kw))
    diff = np.abs(plain.astype(int) - drawn.astype(int)).sum(axis=2) > 0
    uv = camera.project(seq.positions[t])
    inside = np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) \
        & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    assert inside.sum() >= 10
    for j in np.nonzero(inside)[0]:                # every joint in view is drawn where it projects
        u, v = (int(c) for c in uv[j])
        assert diff[max(v - 2, 0):v + 3, max(u - 2, 0):u + 3].all(), f"joint {j} not drawn at {u, v}"
    near = np.zeros(diff.shape, np.uint8)          # and nothing is drawn far from the skeleton
    finite = np.isfinite(uv).all(axis=1)
    for a, b in BONES:
        if finite[a] and finite[b]:
            cv2.line(near, tuple(int(c) for c in uv[a]), tuple(int(c) for c in uv[b]), 1, 24)
    for j in np.nonzero(finite)[0]:
        cv2.circle(near, tuple(int(c) for c in uv[j]), 12, 1, -1)
    assert diff.sum() > 500
    assert not (diff & (near == 0)).any()


def _frame(seq: Sequence, t: int) -> Sequence:
    return Sequence(positions=seq.positions[t:t + 1], confidence=seq.confidence[t:t + 1], fps=seq.fps,
                    labels=seq.labels[t:t + 1])


def test_projected_world_points_lie_on_the_humanoid(gl):
    """Joints projected with CameraPose.project land on the rendered body; the depth there is the body's."""
    body = Body()
    q = _standing(body)
    away = q.copy()
    away[0] += 100.0                               # the same scene without the person in view
    cams = [CameraPose(position=(0.0, 0.0, 1.0)),
            CameraPose(position=(0.2, 0.3, 1.3), yaw=-0.05, pitch=-0.15, roll=0.2)]
    joints = body.joints(q)
    for cam in cams:
        rgb, depth = gl.render(q, cam, depth=True)
        rgb0, depth0 = gl.render(away, cam, depth=True)
        P = cam.world_to_sensor(joints)
        uv = cam.project(P)
        for j in range(N_JOINTS):
            u, v = (int(c) for c in uv[j])
            assert 0 <= u < cam.width and 0 <= v < cam.height
            assert depth[v, u] < depth0[v, u] - 0.05, f"joint {j} at {u, v} is not on the silhouette"
            assert (rgb[v, u] != rgb0[v, u]).any()
        u, v = (int(c) for c in uv[J["HEAD"]])
        d = float(depth[v, u])
        # the head is an ellipsoid 0.10 m deep in front of its centre (the HEAD site)
        assert math.isfinite(d) and abs(d - (P[J["HEAD"], 2] - 0.10)) < 0.10


@pytest.mark.parametrize("cam", [
    CameraPose(position=(0.0, 0.0, 1.0)),
    CameraPose(position=(0.3, -0.2, 1.2), yaw=0.1, pitch=0.05, roll=0.12),
])
def test_projection_matches_the_render_to_a_pixel(gl, cam):
    """The top edge of the back wall (x = 5.30, z = 2.8) is where CameraPose.project puts it."""
    body = Body()
    _, depth = gl.render(body.set_root(body.qpos0, [2.5, 1.5], math.pi), cam, depth=True)
    errors = []
    for y in np.linspace(-1.5, 1.5, 13):
        u, v = cam.project(cam.world_to_sensor(np.array([5.30, y, 2.8])))
        covered = np.nonzero(depth[:, int(u)] < 100.0)[0]     # above the wall: nothing (far plane)
        errors.append(covered[0] + 0.5 - v)                   # first covered pixel centre vs the edge
    assert -0.2 < min(errors) and max(errors) < 1.5, np.round(errors, 2)


def test_depth_panel_at_the_head(gl):
    body = Body()
    q = _standing(body, 2.0)
    cam = CameraPose(position=(0.0, 0.0, 1.0))
    head = cam.world_to_sensor(body.joints(q)[J["HEAD"]])
    u, v = (int(c) for c in cam.project(head))
    rgb, depth = gl.render(q, cam, depth=True)
    assert depth.shape == (cam.height, cam.width) and abs(float(depth[v, u]) - head[2]) < 0.15
    frame = next(gl.render_frames(q[None], cam, depth=True, label=False))
    panel = frame[:, cam.width:]
    assert panel[v, u].any()                       # in range: coloured
    far = depth > render.DEPTH_RANGE[1]
    assert far.any() and not panel[far].any()      # beyond 4 m: black, as the Kinect reports nothing


# --------------------------------------------------------------------------- output (no GL)
def _frames(n: int = 3, size=(48, 64)):
    rng = np.random.default_rng(0)
    return [rng.integers(0, 255, (*size, 3), dtype=np.uint8) for _ in range(n)]


def test_write_mp4_is_readable(tmp_path):
    frames = _frames()
    path = write_video(iter(frames), tmp_path / "sub" / "clip.mp4", fps=15)
    assert path.exists() and path.suffix in (".mp4", ".avi")
    cap = cv2.VideoCapture(str(path))
    got = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        got.append(f)
    cap.release()
    assert len(got) == 3 and got[0].shape == frames[0].shape
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]   # no temporary file left


def test_write_png_folder_is_readable_and_replaced(tmp_path):
    frames = _frames()
    out = write_video(frames, str(tmp_path / "frames") + "/")
    assert out == tmp_path / "frames"
    names = sorted(p.name for p in out.iterdir())
    assert names == ["frame_00000.png", "frame_00001.png", "frame_00002.png"]
    np.testing.assert_array_equal(cv2.imread(str(out / names[1])), frames[1])
    write_video(_frames(2), tmp_path / "frames")   # no suffix: a folder too; replaces the old one
    assert len(list(out.iterdir())) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames"]


def test_write_video_falls_back_to_avi(tmp_path, monkeypatch):
    real = render._open_writer
    monkeypatch.setattr(render, "_open_writer",
                        lambda path, fourcc, fps, size: None if fourcc == "mp4v" else real(path, fourcc, fps, size))
    with pytest.warns(RuntimeWarning, match="MJPG|Motion-JPEG"):
        path = write_video(_frames(), tmp_path / "clip.mp4")
    assert path == tmp_path / "clip.avi" and cv2.VideoCapture(str(path)).read()[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clip.avi"]


def test_write_video_errors(tmp_path):
    with pytest.raises(ValueError, match="no frames"):
        write_video([], tmp_path / "a.mp4")
    with pytest.raises(ValueError, match="size"):
        write_video(_frames(1) + _frames(1, (32, 32)), tmp_path / "b.mp4")
    with pytest.raises(ValueError, match="folder"):
        write_video(_frames(1), tmp_path / "c.png")
    assert not any(tmp_path.iterdir())


# --------------------------------------------------------------------------- synth and CLI
def test_simulate_clip_is_synthesize_clip(clip):
    from harsim.datasets.synth import synthesize_clip

    recipe = load_recipe(SMOKE)
    job = next(j for j in render._jobs(recipe) if j.sequence_id == WAVE_ID)
    seq = synthesize_clip(job, recipe)
    motion, body, camera, seq2 = clip
    ids = dict(id=job.sequence_id, subject=job.subject, source=job.source, seed=job.seed)
    seq2 = Sequence(positions=seq2.positions, confidence=seq2.confidence, fps=seq2.fps, labels=seq2.labels,
                    meta={**seq2.meta, **ids})
    seq.meta.update(ids)                           # as harsim.datasets.generate.run_job does
    assert dataset.part_bytes(seq) == dataset.part_bytes(seq2)
    assert motion.qpos.shape[0] == seq.n_frames
    np.testing.assert_allclose(camera.world_to_sensor(body.joints_batch(motion.qpos))[:, J["TORSO"]],
                               seq.positions[:, J["TORSO"]], atol=0.3)


def test_main_render_lists_and_rejects_unknown_ids(capsys):
    assert render.main_render(["--list", str(SMOKE)]) == 0
    ids = capsys.readouterr().out.split()
    assert WAVE_ID in ids
    assert render.main_render([str(SMOKE), "--sequence", "waving-s09"]) == 2
    err = capsys.readouterr().err
    assert "no sequence 'waving-s09'" in err and "waving-with-arm-s0" in err


def test_main_render_writes_a_file(gl, tmp_path, capsys):
    out = tmp_path / "wave.mp4"
    rc = render.main_render([str(SMOKE), "--sequence", WAVE_ID, "--out", str(out), "--depth",
                             "--seconds", "0.3", "--stride", "2"])
    assert rc == 0
    written = Path(capsys.readouterr().out.strip())
    assert written.exists() and written.parent == tmp_path
    cap = cv2.VideoCapture(str(written))
    ok, f = cap.read()
    n = 1 + sum(1 for _ in iter(lambda: cap.read()[0], False))
    cap.release()
    assert ok and f.shape == (480, 1280, 3) and n == 5
