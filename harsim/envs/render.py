"""Previews of a sequence: the humanoid seen from the Kinect with the noisy skeleton drawn over it.

`Renderer` draws the room of models/scene.xml with the humanoid of one
`BodyShape` from a `harsim.world.camera.CameraPose`, through MuJoCo's offscreen
renderer (``mujoco.Renderer``; headless: ``MUJOCO_GL=egl`` or ``osmesa``).
`Renderer.render_frames` yields BGR images with the skeleton of a
`recognizer.skeleton.Sequence` drawn over them by OpenCV (bones as lines,
joints as circles: tracked green, inferred yellow, untracked hollow red), the
frame's label and time in the top-left corner and, with ``depth=True``, the
simulated depth image next to it (metres colour-mapped over the Kinect's
0.8-4 m range; outside it black, as the Kinect reports no depth there).
`write_video` writes frames to an MP4 (OpenCV, ``mp4v``) or a folder of PNGs,
atomically. `main_render` is ``harsim render``: it re-simulates one job of a
recipe (`harsim.datasets.synth.simulate_clip`, same seed, so the skeleton is the one
stored in the dataset) and writes its preview.

Camera
------
The scene's "kinect" camera sits on the mocap body "kinect_mount"; the
renderer moves the mount (``MjData.mocap_pos`` / ``mocap_quat``) and sets the
camera's ``fovy`` so that the MuJoCo camera *is* the `CameraPose` (position,
yaw, pitch and roll): a world point ``p`` appears in the image at
``camera.project(camera.world_to_sensor(p))`` (to a fraction of a pixel). The
image has the renderer's size; with another aspect ratio than the camera's
the vertical field of view is kept (MuJoCo's ``fovy``), and the overlay uses
the camera with the renderer's width and height (`Renderer.image_camera`).

Speed
-----
Shadows, reflections, the skybox and multi-sampling are off (Mesa renders in
software): about 10-30 ms per 640x480 frame, twice that with the depth panel.
The OpenGL context is created on first use, never at import.

What the render shows is the simulated world: the humanoid as the sensor saw
it, in the room with its furniture. `harsim.datasets.synth` does not place the person
relative to the furniture (the person may stand in the table, or sit on an
invisible chair); ``furniture=False`` (``--no-furniture``) hides chair, table
and couch. Occlusion in the skeleton (inferred joints) comes from the body
alone, as in the simulation. The skeleton is the sensor's output at each
frame, so it trails the body by the sensor latency (``latency_frames``, 2 by
default): visible in fast motions, e.g. 20-30 cm during a fall.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import difflib
import math
import os
import re
import shutil
import struct
import sys
import tempfile
import uuid
import warnings
import zlib
from collections.abc import Iterable, Iterator, Sequence as SequenceABC
from pathlib import Path

if "mujoco" not in sys.modules and "MUJOCO_GL" not in os.environ and sys.platform.startswith("linux") \
        and not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
    # Headless Linux: MuJoCo's default (GLFW) needs a display; EGL does not. Only a default for the
    # backend MuJoCo picks when it is imported; no context is created here.
    os.environ["MUJOCO_GL"] = "egl"

import cv2
import mujoco
import numpy as np

from recognizer.exits import EXIT_OK, bad_input, run_failed
from recognizer.files import atomic_path, check_output
from recognizer.outputs import WRITTEN_BY as MARKER_KEY, append_video_marker, png_text, video_ours
from recognizer.skeleton import BONES, JOINTS, Sequence

from harsim.world.body import BodyShape, build_model
from harsim.datasets.recipe import RecipeError, load_recipe
from harsim.world.camera import CameraPose
from harsim.sensing.sensor import INFERRED, TRACKED

__all__ = [
    "text_box",
    "Renderer", "RenderError", "render_frames", "write_video", "main_render", "depth_colormap",
    "draw_skeleton", "VIDEO_SUFFIXES", "DEPTH_RANGE", "CAMERA", "COLORS",
]

#: The scene's Kinect camera (on the mocap body "kinect_mount").
CAMERA = "kinect"
#: Depth range (m) of the depth panel: the Kinect v1 default-mode range.
DEPTH_RANGE = (0.8, 4.0)
#: Suffix -> fourcc of the video containers `write_video` writes.
VIDEO_SUFFIXES = {".mp4": "mp4v", ".m4v": "mp4v", ".avi": "MJPG"}
_IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".gif", ".tif", ".tiff"}
#: BGR colours of the overlay by confidence.
COLORS = {"tracked": (60, 220, 60), "inferred": (0, 220, 255), "untracked": (40, 40, 255),
          "text": (255, 255, 255), "box": (0, 0, 0)}
_FURNITURE_BODIES = ("chair", "table", "couch")
_SHIFT = 4                      # cv2 sub-pixel bits (coordinates x 16)


class RenderError(RuntimeError):
    """Rendering cannot proceed (no OpenGL context, bad arguments, unknown sequence id, ...)."""


# --------------------------------------------------------------------------- camera maths
def _camera_xmat(camera: CameraPose) -> np.ndarray:
    """World orientation (3, 3) of the MuJoCo camera showing ``camera``: columns = camera x, y, z axes.

    MuJoCo's camera looks along its local -z with y up and x to the image right;
    the sensor axes are (-x_cam, y_cam, -z_cam) (see `CameraPose.from_mujoco_camera`).
    """
    R = camera.rotation
    return np.stack([-R[0], R[1], -R[2]], axis=1)


# --------------------------------------------------------------------------- renderer
class Renderer:
    """Offscreen renderer of the room with the humanoid of ``shape``, seen from a `CameraPose`.

    Parameters
    ----------
    shape : BodyShape, optional
        The body whose qpos will be drawn (default: the 1.70 m reference).
    width, height : int
        Image size in pixels (default 640 x 480, the Kinect's).
    furniture : bool
        Draw the chair, table and couch (default); False hides them.

    The MuJoCo model is a private copy of ``build_model(shape, scene=True)``
    (shadows, reflections, multi-sampling off; offscreen buffer sized to the
    image). The ``mujoco.Renderer`` and its OpenGL context are created by the
    first render; `close` (or a ``with`` block) frees them. Not thread-safe:
    use one Renderer per thread.
    """

    def __init__(self, shape: BodyShape | None = None, width: int = 640, height: int = 480, *,
                 furniture: bool = True) -> None:
        self.shape = BodyShape() if shape is None else shape
        if not isinstance(self.shape, BodyShape):
            raise TypeError(f"Renderer: shape must be a BodyShape, got {type(self.shape).__name__}")
        for name, v in (("width", width), ("height", height)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 16 <= v <= 8192:
                raise ValueError(f"Renderer: {name} must be an integer in [16, 8192] pixels, got {v!r}")
        self.width, self.height = int(width), int(height)
        m = copy.copy(build_model(self.shape, scene=True))  # the cached model is shared: never modify it
        m.vis.quality.offsamples = 0            # no MSAA
        m.vis.quality.shadowsize = 0            # no shadow map
        m.vis.global_.offwidth = max(int(m.vis.global_.offwidth), self.width)
        m.vis.global_.offheight = max(int(m.vis.global_.offheight), self.height)
        m.light_castshadow[:] = 0
        m.mat_reflectance[:] = 0.0
        if not furniture:
            for name in _FURNITURE_BODIES:
                bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
                if bid >= 0:
                    m.geom_rgba[np.asarray(m.geom_bodyid) == bid, 3] = 0.0
        self.model = m
        self.data = mujoco.MjData(m)
        self.nq = int(m.nq)
        cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA)
        if cam < 0:
            raise RenderError(f"models/scene.xml has no camera {CAMERA!r}")
        body = int(m.cam_bodyid[cam])
        mocap = int(m.body_mocapid[body])
        if mocap < 0:
            raise RenderError(f"camera {CAMERA!r} is not on a mocap body")
        self._cam = cam
        self._mocap = mocap
        local = np.zeros(9)
        mujoco.mju_quat2Mat(local, np.asarray(m.cam_quat[cam], dtype=float))
        self._cam_local_mat = local.reshape(3, 3)          # camera axes in the mount's frame
        self._cam_local_pos = np.asarray(m.cam_pos[cam], dtype=float).copy()
        self._option = mujoco.MjvOption()
        self._renderer: mujoco.Renderer | None = None
        self._closed = False

    def __repr__(self) -> str:
        return f"Renderer({self.shape!r}, {self.width}x{self.height})"

    # ----- lifetime
    def _gl(self) -> mujoco.Renderer:
        if self._closed:
            raise RenderError("Renderer: used after close()")
        if self._renderer is None:
            try:
                r = mujoco.Renderer(self.model, height=self.height, width=self.width)
            except Exception as exc:  # no display / EGL / OSMesa
                backend = os.environ.get("MUJOCO_GL", "(unset: GLFW)")
                raise RenderError(f"cannot create an OpenGL context for MuJoCo (MUJOCO_GL={backend}): "
                                  f"{type(exc).__name__}: {exc}. Headless, set MUJOCO_GL=egl "
                                  f"(or osmesa) before starting Python") from exc
            flags = r.scene.flags
            for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                         mujoco.mjtRndFlag.mjRND_SKYBOX, mujoco.mjtRndFlag.mjRND_FOG,
                         mujoco.mjtRndFlag.mjRND_HAZE):
                flags[flag] = False
            self._renderer = r
        return self._renderer

    def close(self) -> None:
        """Free the OpenGL context (idempotent); the Renderer cannot be used afterwards."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._closed = True

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass

    # ----- camera
    def image_camera(self, camera: CameraPose) -> CameraPose:
        """``camera`` with this renderer's image size: the pose whose `CameraPose.project` matches the image."""
        if (camera.width, camera.height) == (self.width, self.height):
            return camera
        return dataclasses.replace(camera, width=self.width, height=self.height)

    def set_camera(self, camera: CameraPose) -> None:
        """Put the scene's Kinect at ``camera`` (mount pose and fovy)."""
        if not isinstance(camera, CameraPose):
            raise TypeError(f"camera must be a CameraPose, got {type(camera).__name__}")
        C = _camera_xmat(camera)
        B = C @ self._cam_local_mat.T                      # mount orientation: C = B @ local
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(B).ravel())
        self.data.mocap_quat[self._mocap] = quat
        self.data.mocap_pos[self._mocap] = np.asarray(camera.position) - B @ self._cam_local_pos
        self.model.cam_fovy[self._cam] = camera.fovy

    def _pose(self, qpos: np.ndarray) -> None:
        q = np.asarray(qpos, dtype=float)
        if q.shape != (self.nq,):
            raise ValueError(f"qpos must have shape ({self.nq},), got {q.shape}")
        self.data.qpos[:] = q
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def render(self, qpos, camera: CameraPose, *, depth: bool = False):
        """One frame: RGB image (H, W, 3) uint8, or (rgb, depth) with the depth (H, W) float32.

        ``depth`` is MuJoCo's metric depth: the distance along the optical axis
        (the sensor z, what a Kinect depth pixel measures), in metres.
        """
        self.set_camera(camera)
        self._pose(qpos)
        r = self._gl()
        r.disable_depth_rendering()
        r.update_scene(self.data, camera=self._cam, scene_option=self._option)
        rgb = r.render()
        if not depth:
            return rgb
        r.enable_depth_rendering()
        try:
            r.update_scene(self.data, camera=self._cam, scene_option=self._option)
            d = r.render()
        finally:
            r.disable_depth_rendering()
        return rgb, d

    def camera_pose(self) -> CameraPose:
        """The MuJoCo camera's current pose read back from the model (a check of `set_camera`)."""
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        return CameraPose.from_mujoco_camera(self.model, self.data, CAMERA)

    def render_frames(self, motion_qpos, camera: CameraPose, *, skeleton: Sequence | None = None,
                      depth: bool = False, stride: int = 1, label: bool = True, fps: float | None = None,
                      labels=None, title: str | None = None, max_frames: int | None = None
                      ) -> Iterator[np.ndarray]:
        """Yield BGR uint8 preview frames of a motion seen from ``camera``.

        Parameters
        ----------
        motion_qpos : (T, nq)
            The humanoid's qpos per frame (e.g. ``Motion.qpos``).
        camera : CameraPose
            The Kinect pose (e.g. the one `harsim.datasets.synth.simulate_clip` returns).
        skeleton : Sequence, optional
            Drawn over the image (positions in the sensor frame of ``camera``).
            Frame t of the motion (time t / fps) shows skeleton frame
            ``floor(t * skeleton.fps / fps)``, the sample-and-hold of
            `KinectSensor.observe`; equal rates give frame t.
        depth : bool
            Add the colour-mapped depth image to the right: frames are (H, 2W, 3).
        stride : int
            Render every stride-th frame.
        label : bool
            Write the frame's label (from ``skeleton`` or ``labels``), time and
            frame number in the top-left corner (and ``title`` above them).
        fps : float, optional
            Frame rate of ``motion_qpos``; default the skeleton's or 30.
        labels : (T,) str, optional
            Labels per motion frame when there is no skeleton.
        max_frames : int, optional
            Stop after this many motion frames (before the stride).
        """
        q = np.asarray(motion_qpos, dtype=float)
        if q.ndim != 2 or q.shape[1] != self.nq or q.shape[0] == 0:
            raise ValueError(f"motion_qpos must have shape (T, {self.nq}) with T >= 1, got {q.shape}")
        if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
            raise ValueError(f"stride must be an integer >= 1, got {stride!r}")
        if fps is None:
            fps = skeleton.fps if skeleton is not None else 30.0
        fps = float(fps)
        if not (math.isfinite(fps) and fps > 0):
            raise ValueError(f"fps must be positive, got {fps!r}")
        if skeleton is not None and not isinstance(skeleton, Sequence):
            raise TypeError(f"skeleton must be a recognizer Sequence, got {type(skeleton).__name__}")
        if labels is not None:
            labels = np.asarray(labels, dtype=object)
            if labels.shape != (q.shape[0],):
                raise ValueError(f"labels must have shape ({q.shape[0]},), got {labels.shape}")
        T = q.shape[0] if max_frames is None else min(q.shape[0], max(1, int(max_frames)))
        img_cam = self.image_camera(camera)
        pix = None
        if skeleton is not None:
            pix = img_cam.project(skeleton.positions)          # (Ts, 15, 2)
        for t in range(0, T, int(stride)):
            out = self.render(q[t], camera, depth=depth)
            rgb, dep = out if depth else (out, None)
            frame = np.ascontiguousarray(rgb[..., ::-1])     # RGB -> BGR (OpenCV)
            k = None
            text = None
            if skeleton is not None:
                k = min(int(math.floor(t * skeleton.fps / fps + 1e-9)), skeleton.n_frames - 1)
                text = str(skeleton.labels[k])
            elif labels is not None:
                text = str(labels[t])
            if label:                                   # text first: the skeleton keeps its colours on top
                lines = [] if title is None else [str(title)]
                stamp = f"t = {t / fps:.2f} s   frame {t}"
                lines.append(stamp if not text else f"{text}   {stamp}")
                text_box(frame, lines, (8, 8))
                if skeleton is not None:
                    _legend(frame)
            if k is not None:
                draw_skeleton(frame, pix[k], skeleton.confidence[k])
            if dep is not None:
                panel = depth_colormap(dep)
                if label:
                    text_box(panel, [f"depth {DEPTH_RANGE[0]:g}-{DEPTH_RANGE[1]:g} m"], (8, 8))
                    _colorbar(panel)
                frame = np.hstack([frame, panel])
            yield frame


def render_frames(motion_qpos, camera: CameraPose, *, shape: BodyShape | None = None,
                  renderer: Renderer | None = None, skeleton: Sequence | None = None, depth: bool = False,
                  stride: int = 1, label: bool = True, **kwargs) -> Iterator[np.ndarray]:
    """`Renderer.render_frames` with a renderer of ``shape`` at the camera's image size, closed at the end.

    Pass ``renderer`` to reuse one (it is then left open).
    """
    own = renderer is None
    r = Renderer(shape, camera.width, camera.height) if own else renderer
    try:
        yield from r.render_frames(motion_qpos, camera, skeleton=skeleton, depth=depth, stride=stride,
                                   label=label, **kwargs)
    finally:
        if own:
            r.close()


# --------------------------------------------------------------------------- drawing
def _pt(uv) -> tuple[int, int]:
    # CameraPose.project: continuous coordinates, (0, 0) = the top-left corner of the image;
    # OpenCV: integer coordinates = pixel centres. Fixed point with _SHIFT fractional bits.
    return (int(round((float(uv[0]) - 0.5) * (1 << _SHIFT))), int(round((float(uv[1]) - 0.5) * (1 << _SHIFT))))


def _conf_color(c: float) -> tuple[int, int, int]:
    if c >= TRACKED - 1e-6:
        return COLORS["tracked"]
    if c >= INFERRED - 1e-6:
        return COLORS["inferred"]
    return COLORS["untracked"]


def draw_skeleton(img: np.ndarray, pixels: np.ndarray, confidence: np.ndarray, *,
                  radius: float | None = None, thickness: int | None = None) -> np.ndarray:
    """Draw one skeleton frame in place on a BGR image and return it.

    ``pixels`` (15, 2) are `CameraPose.project` coordinates (non-finite = not
    drawn); ``confidence`` (15,). Bones (`recognizer.skeleton.BONES`) take the
    colour of their less confident end; joints are filled circles (tracked
    green, inferred yellow) or hollow red rings (untracked), with a dark
    outline so they stay visible on any background.
    """
    h = img.shape[0]
    r = max(3.0, h / 110.0) if radius is None else float(radius)
    th = max(2, int(round(h / 240.0))) if thickness is None else int(thickness)
    P = np.asarray(pixels, dtype=float)
    conf = np.asarray(confidence, dtype=float)
    lim = 4.0 * max(img.shape[:2])
    ok = np.isfinite(P).all(axis=1) & (np.abs(P) < lim).all(axis=1)
    for i, j in BONES:
        if ok[i] and ok[j]:
            cv2.line(img, _pt(P[i]), _pt(P[j]), (20, 20, 20), th + 2, cv2.LINE_AA, _SHIFT)
            cv2.line(img, _pt(P[i]), _pt(P[j]), _conf_color(min(conf[i], conf[j])), th, cv2.LINE_AA, _SHIFT)
    rr = int(round(r * (1 << _SHIFT)))
    for j in range(len(JOINTS)):
        if not ok[j]:
            continue
        c = _conf_color(conf[j])
        if conf[j] >= INFERRED - 1e-6:
            cv2.circle(img, _pt(P[j]), rr + (1 << _SHIFT), (20, 20, 20), -1, cv2.LINE_AA, _SHIFT)
            cv2.circle(img, _pt(P[j]), rr, c, -1, cv2.LINE_AA, _SHIFT)
        else:
            cv2.circle(img, _pt(P[j]), rr + (1 << _SHIFT), (20, 20, 20), th + 2, cv2.LINE_AA, _SHIFT)
            cv2.circle(img, _pt(P[j]), rr + (1 << _SHIFT), c, th, cv2.LINE_AA, _SHIFT)
    return img


def _font_scale(img: np.ndarray) -> float:
    return max(0.35, img.shape[0] / 960.0)


def text_box(img: np.ndarray, lines: list[str], origin: tuple[int, int]) -> None:
    """Write ``lines`` on a darkened box at ``origin`` of a BGR image (in place)."""
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, _font_scale(img)
    th = 1
    sizes = [cv2.getTextSize(s, font, scale, th) for s in lines]
    line_h = max(sz[0][1] + sz[1] for sz in sizes) + 4
    w = max(sz[0][0] for sz in sizes) + 10
    x0, y0 = origin
    H = line_h * len(lines) + 6
    roi = img[y0:y0 + H, x0:x0 + w]
    roi[:] = (roi.astype(np.uint16) * 2 // 5).astype(np.uint8)   # darkened, semi-transparent box
    for n, s in enumerate(lines):
        y = y0 + 3 + line_h * (n + 1) - sizes[n][1] - 2
        cv2.putText(img, s, (x0 + 5, y), font, scale, COLORS["text"], th, cv2.LINE_AA)


def _legend(img: np.ndarray) -> None:
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, _font_scale(img) * 0.9
    h, w = img.shape[:2]
    items = [("tracked", True), ("inferred", True), ("untracked", False)]
    (tw, tht), base = cv2.getTextSize("untracked", font, scale, 1)
    r = max(3, int(round(h / 110.0)))
    step = tht + base + 6
    bw = 2 * r + 18 + tw
    x0, y0 = w - 8 - bw, 8
    roi = img[y0:y0 + step * len(items) + 4, x0:x0 + bw]
    roi[:] = (roi.astype(np.uint16) * 2 // 5).astype(np.uint8)
    for n, (name, filled) in enumerate(items):
        cy = y0 + 2 + step * n + step // 2
        c = COLORS[name]
        cv2.circle(img, (x0 + 6 + r, cy), r, c, -1 if filled else 2, cv2.LINE_AA)
        cv2.putText(img, name, (x0 + 2 * r + 14, cy + tht // 2), font, scale, COLORS["text"], 1, cv2.LINE_AA)


def depth_colormap(depth: np.ndarray, depth_range: tuple[float, float] = DEPTH_RANGE,
                   colormap: int = cv2.COLORMAP_TURBO) -> np.ndarray:
    """BGR image of a metric depth map: ``depth_range`` mapped onto ``colormap`` (near = blue), outside black."""
    d = np.asarray(depth, dtype=np.float32)
    lo, hi = float(depth_range[0]), float(depth_range[1])
    valid = np.isfinite(d) & (d >= lo) & (d <= hi)
    u8 = np.zeros(d.shape, dtype=np.uint8)
    u8[valid] = np.clip(np.rint((d[valid] - lo) / (hi - lo) * 255.0), 0, 255).astype(np.uint8)
    out = cv2.applyColorMap(u8, colormap)
    out[~valid] = 0
    return out


def _colorbar(panel: np.ndarray) -> None:
    h, w = panel.shape[:2]
    bw, bh = max(8, w // 60), h // 2
    x0, y0 = w - bw - 40, (h - bh) // 2
    ramp = np.linspace(255, 0, bh).astype(np.uint8)[:, None].repeat(bw, axis=1)
    panel[y0:y0 + bh, x0:x0 + bw] = cv2.applyColorMap(ramp, cv2.COLORMAP_TURBO)
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, _font_scale(panel) * 0.9
    for value, y in ((DEPTH_RANGE[1], y0 + 4), (DEPTH_RANGE[0], y0 + bh)):
        cv2.putText(panel, f"{value:g}", (x0 + bw + 4, y), font, scale, COLORS["text"], 1, cv2.LINE_AA)


# --------------------------------------------------------------------------- output
def _is_folder_target(path: str | os.PathLike) -> bool:
    s = os.fspath(path)
    if s.endswith(("/", os.sep)):
        return True
    suffix = Path(s).suffix.lower()
    if suffix in VIDEO_SUFFIXES:
        return False
    if suffix in _IMAGE_SUFFIXES:
        raise ValueError(f"write_video: {s!r}: give a folder (ending in '/') for PNG frames or a video "
                         f"file ({', '.join(VIDEO_SUFFIXES)})")
    return True


WRITTEN_BY = "harsim render"  # the marker of its videos and PNG frames (recognizer.outputs)
_FRAME_RE = re.compile(r"frame_\d{5}\.png")


def _png_with_marker(png: bytes, what: str) -> bytes:
    """PNG bytes with a ``written_by`` tEXt chunk inserted after the IHDR chunk."""
    n = struct.unpack(">I", png[8:12])[0]
    end = 8 + 12 + n  # signature + IHDR (length, type, data, crc)
    data = b"written_by\0" + what.encode("latin-1")
    chunk = struct.pack(">I", len(data)) + b"tEXt" + data + struct.pack(">I", zlib.crc32(b"tEXt" + data))
    return png[:end] + chunk + png[end:]


def frames_folder_ours(folder: str | os.PathLike, what: str = WRITTEN_BY) -> bool:
    """Is ``folder`` a folder of PNG frames written by `write_video`? (frame_NNNNN.png only, marked or older)"""
    names = sorted(p.name for p in Path(folder).iterdir())
    if not names or not all(_FRAME_RE.fullmatch(n) for n in names):
        return False
    text = png_text(Path(folder) / names[0])
    return text.get(MARKER_KEY, what) == what


def check_video_target(path: str | os.PathLike, *, force: bool = False, what: str = WRITTEN_BY) -> Path:
    """Refuse (one line) a video file or PNG folder target that ``what`` did not write, unless ``force``."""
    folder = _is_folder_target(path)
    target = Path(os.fspath(path).rstrip("/" + os.sep) or ".")
    if folder:
        return check_output(target, force=force, ours=lambda d: frames_folder_ours(d, what), kind="dir",
                            what=what)
    return check_output(target, force=force, ours=video_ours(what), kind="file", what=what)


def write_video(frames: Iterable[np.ndarray], path: str | os.PathLike, fps: float = 30.0, *,
                force: bool = True, written_by: str = WRITTEN_BY) -> Path:
    """Write BGR uint8 frames to a video file or a folder of PNGs; returns the path written.

    * ``.mp4`` / ``.m4v``: MPEG-4 Part 2 (fourcc ``mp4v``) through ``cv2.VideoWriter``;
      ``.avi``: Motion-JPEG. If OpenCV cannot open an MP4 writer here, the
      video is written as ``.avi`` (MJPG) next to it instead, with a warning,
      and that path is returned.
    * a path ending in "/" or without a video suffix: a folder of
      ``frame_00000.png``, ... (an existing folder of that name is replaced).

    Atomic: the video is written under a temporary name in the same folder and
    renamed; PNGs go into a temporary folder that is renamed. Frames are
    consumed one at a time (an iterator is never held in memory); all must
    have the size of the first.

    Marked as written by ``written_by``: a video ends with a marker (an MP4
    ``free`` box, an AVI ``JUNK`` chunk; players skip both), each PNG frame
    holds a ``written_by`` text chunk. With ``force=False`` an existing target
    (the AVI fallback included) that does not carry the same marker is refused
    (`recognizer.files.OutputExistsError`) before anything is written.
    """
    fps = float(fps)
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"write_video: fps must be positive, got {fps!r}")
    folder = _is_folder_target(path)
    target = Path(os.fspath(path).rstrip("/" + os.sep) or ".")
    check_video_target(path, force=force, what=written_by)
    target.parent.mkdir(parents=True, exist_ok=True)
    it = iter(frames)
    try:
        first = next(it)
    except StopIteration:
        raise ValueError("write_video: no frames") from None
    first = _check_frame(first, None)
    if folder:
        return _write_pngs(first, it, target, written_by)
    return _write_video_file(first, it, target, fps, force=force, written_by=written_by)


def _check_frame(frame, size) -> np.ndarray:
    f = np.asarray(frame)
    if f.dtype != np.uint8 or f.ndim != 3 or f.shape[2] != 3:
        raise ValueError(f"write_video: frames must be BGR uint8 (H, W, 3), got {f.dtype} {f.shape}")
    if size is not None and f.shape[:2] != size:
        raise ValueError(f"write_video: frame of size {f.shape[1]}x{f.shape[0]} after frames of "
                         f"{size[1]}x{size[0]}")
    return np.ascontiguousarray(f)


def _tmp_name(target: Path, suffix: str = "") -> Path:
    return target.with_name(f".{target.stem}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}{suffix}")


def _write_pngs(first: np.ndarray, it: Iterator, target: Path, written_by: str = WRITTEN_BY) -> Path:
    if target.exists() and not target.is_dir():
        raise ValueError(f"write_video: {target} exists and is not a folder")
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.tmp-", dir=target.parent))
    try:
        size = first.shape[:2]
        n = 0
        for frame in _chain(first, it):
            f = _check_frame(frame, size)
            ok, png = cv2.imencode(".png", f)
            if not ok:
                raise OSError(f"write_video: cannot encode frame {n} as PNG")
            (tmp / f"frame_{n:05d}.png").write_bytes(_png_with_marker(png.tobytes(), written_by))
            n += 1
        os.chmod(tmp, 0o777 & ~_umask())
        old = None
        if target.exists():
            old = _tmp_name(target, ".old")
            os.replace(target, old)
        os.replace(tmp, target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return target


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _chain(first, it):
    yield first
    yield from it


def _open_writer(path: Path, fourcc: str, fps: float, size: tuple[int, int]):
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (size[1], size[0]))
    if not w.isOpened():
        w.release()
        return None
    return w


class _NoWriter(Exception):
    """OpenCV cannot open a writer for this container here."""


def _encode(first: np.ndarray, it: Iterator, target: Path, fourcc: str, fps: float, written_by: str) -> Path:
    """The frames encoded into ``target`` through a temporary file of the same suffix (`atomic_path`)."""
    size = first.shape[:2]
    with atomic_path(target, suffix=target.suffix.lower()) as tmp:
        writer = _open_writer(Path(tmp), fourcc, fps, size)
        if writer is None:
            raise _NoWriter
        try:
            for frame in _chain(first, it):
                writer.write(_check_frame(frame, size))
        finally:
            writer.release()
        if os.path.getsize(tmp) == 0:
            raise RenderError(f"write_video: OpenCV wrote nothing to {tmp}")
        append_video_marker(tmp, written_by)
    return target


def _write_video_file(first: np.ndarray, it: Iterator, target: Path, fps: float, *, force: bool = True,
                      written_by: str = WRITTEN_BY) -> Path:
    suffix = target.suffix.lower()
    try:
        return _encode(first, it, target, VIDEO_SUFFIXES[suffix], fps, written_by)
    except _NoWriter:
        if suffix == ".avi":
            raise RenderError(f"write_video: OpenCV cannot open a video writer for {target}; "
                              f"give a folder ending in '/' to write PNG frames") from None
    fallback = target.with_suffix(".avi")
    check_video_target(fallback, force=force, what=written_by)
    warnings.warn(f"write_video: OpenCV cannot write {suffix} ({VIDEO_SUFFIXES[suffix]}) here; writing {fallback} "
                  f"(Motion-JPEG) instead", RuntimeWarning, stacklevel=3)
    try:
        return _encode(first, it, fallback, "MJPG", fps, written_by)
    except _NoWriter:
        raise RenderError(f"write_video: OpenCV cannot open a video writer for {fallback}; "
                          f"give a folder ending in '/' to write PNG frames") from None


# --------------------------------------------------------------------------- command line
def build_parser(prog: str = "harsim render") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=prog,
        description="Re-simulate one sequence of a recipe (same seed, so the same skeleton as in the "
                    "dataset) and write a preview: the humanoid seen from the Kinect with the noisy "
                    "skeleton drawn over it, optionally with the depth image.")
    p.add_argument("recipe", metavar="RECIPE", help="recipe file, or a built-in recipe by name (smoke, daily-living, ...)")
    p.add_argument("--list", action="store_true", help="print the recipe's sequence ids and exit")
    p.add_argument("--sequence", metavar="ID", help="sequence id (see --list)")
    p.add_argument("--out", metavar="FILE.mp4|DIR/",
                   help="an .mp4 (or .avi) video, or a folder of PNG frames (a path ending in '/' or "
                        "without a video suffix); default ./<ID>.mp4")
    p.add_argument("--depth", action="store_true", help="add the simulated depth image side by side")
    p.add_argument("--stride", type=int, default=1, metavar="N",
                   help="render every N-th frame (the video keeps real time: fps / N)")
    p.add_argument("--seconds", type=float, default=None, metavar="S", help="only the first S seconds")
    p.add_argument("--seed", type=int, default=None, metavar="N",
                   help="override the recipe's seed (as given to harsim generate --seed)")
    p.add_argument("--size", default="640x480", metavar="WxH", help="image size (default 640x480)")
    p.add_argument("--no-skeleton", action="store_true", help="do not draw the skeleton")
    p.add_argument("--no-furniture", action="store_true", help="hide chair, table and couch")
    p.add_argument("--force", action="store_true",
                   help="overwrite --out even if harsim render did not write it")
    return p


def _jobs(recipe):
    from harsim.datasets.generate import discover_sources, plan_jobs  # noqa: PLC0415 (heavy: pandas, pyarrow; not for Renderer users)

    return plan_jobs(recipe, discover_sources(recipe))


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise RenderError(f"--size must be WIDTHxHEIGHT (e.g. 640x480), got {text!r}") from None
    return w, h


def main_render(argv: SequenceABC[str] | None = None) -> int:
    """``harsim render RECIPE --sequence ID [--out FILE.mp4|DIR/] [--depth] [--stride N] [--seconds S]``.

    ``harsim render --list RECIPE`` prints the recipe's sequence ids. Returns
    0 on success, 2 for a bad recipe, argument or sequence id, 1 when the
    simulation or the rendering fails (`recognizer.exits`).
    """
    from harsim.datasets.generate import GenerateError  # noqa: PLC0415 (heavy: pandas, pyarrow; not for Renderer users)

    args = build_parser().parse_args(None if argv is None else list(argv))
    prog = "harsim render"
    try:
        recipe = load_recipe(args.recipe)
        if args.seed is not None:
            recipe = recipe.with_seed(args.seed)
        jobs = _jobs(recipe)
    except (RecipeError, GenerateError, OSError) as exc:
        return bad_input(prog, exc)
    if args.list:
        for job in jobs:
            print(f"{job.sequence_id}\t{job.activity}\t{job.source}")
        return EXIT_OK
    if not args.sequence:
        return bad_input(prog, f"give --sequence ID (or --list to see the ids); e.g. --sequence "
                               f"{jobs[0].sequence_id}")
    by_id = {job.sequence_id: job for job in jobs}
    job = by_id.get(args.sequence)
    if job is None:
        close = difflib.get_close_matches(args.sequence, list(by_id), n=5, cutoff=0.4)
        shown = close or [j.sequence_id for j in jobs[:5]]
        return bad_input(prog, f"{args.recipe}: no sequence {args.sequence!r} among its {len(jobs)} sequences; "
                               f"{'close matches' if close else 'e.g.'}: {', '.join(shown)} "
                               f"(harsim render --list {args.recipe} lists them all)")
    try:
        width, height = _size(args.size)
        if args.stride < 1:
            raise RenderError(f"--stride must be >= 1, got {args.stride}")
        if args.seconds is not None and not (math.isfinite(args.seconds) and args.seconds > 0):
            raise RenderError(f"--seconds must be positive, got {args.seconds}")
        out = args.out if args.out is not None else f"{job.sequence_id}.mp4"
        check_video_target(out, force=args.force)
    except (RenderError, ValueError) as exc:
        return bad_input(prog, exc)

    from harsim.datasets.synth import simulate_clip  # noqa: PLC0415 (heavy: the simulation stack, after the arguments are checked)

    try:
        motion, body, camera, seq = simulate_clip(job, recipe)
    except Exception as exc:  # the job's own failure, as harsim generate would report it
        return run_failed(prog, f"simulating {job.sequence_id} (job {job.index}, seed {job.seed}) failed: "
                                f"{type(exc).__name__}: {exc}")
    max_frames = None if args.seconds is None else max(1, int(math.ceil(args.seconds * motion.fps - 1e-9)))
    try:
        with Renderer(body.shape, width, height, furniture=not args.no_furniture) as r:
            frames = r.render_frames(motion.qpos, camera, skeleton=None if args.no_skeleton else seq,
                                     depth=args.depth, stride=args.stride, fps=motion.fps,
                                     labels=motion.labels, title=f"{job.sequence_id}  ({job.source})",
                                     max_frames=max_frames)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", RuntimeWarning)
                path = write_video(frames, out, fps=motion.fps / args.stride, force=args.force)
            for w in caught:
                print(f"{prog}: warning: {w.message}", file=sys.stderr)
    except (RenderError, ValueError, OSError) as exc:  # the rendering or the writing failed
        return run_failed(prog, exc)
    print(path)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main_render())
