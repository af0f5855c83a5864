"""The depth camera's place in the room: `CameraPose`, the one world (MuJoCo, z-up) <-> sensor
(OpenNI: metres, y up, z along the optical axis away from the camera, x = y cross z) transform.

See `harsim.sensing.sensor` for the frame conventions and the Kinect model that observes through it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any, Mapping

import numpy as np

from harsim.checks import check_real, fail, from_mapping

__all__ = ["CameraPose"]


def _rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """World -> sensor rotation; rows are the sensor's x, y, z axes in world coordinates."""
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    f = np.array([cp * cy, cp * sy, sp])          # optical axis (sensor z)
    u0 = np.array([-sp * cy, -sp * sy, cp])       # up before roll (sensor y)
    x0 = np.cross(u0, f)                          # sensor x = y cross z
    cr, sr = math.cos(roll), math.sin(roll)
    x = cr * x0 + sr * u0                         # right-handed roll about the optical axis
    y = cr * u0 - sr * x0
    return np.stack([x, y, f])


def _angles(R: np.ndarray) -> tuple[float, float, float]:
    f = R[2]
    if abs(f[2]) > 1.0 - 1e-12:
        raise ValueError("CameraPose: a camera looking straight up or down has no defined yaw; tilt it off vertical")
    pitch = math.asin(float(np.clip(f[2], -1.0, 1.0)))
    yaw = math.atan2(float(f[1]), float(f[0]))
    R0 = _rotation(yaw, pitch, 0.0)
    roll = math.atan2(float(R[0] @ R0[1]), float(R[0] @ R0[0]))
    return yaw, pitch, roll


@dataclass(frozen=True)
class CameraPose:
    """Pose and intrinsics of the depth camera in MuJoCo's z-up world.

    Parameters
    ----------
    position : (x, y, z)
        Camera centre in world coordinates, metres.
    yaw : float
        Heading of the optical axis in radians, counter-clockwise about world +z
        from world +x (yaw 0 looks along +x, pi/2 along +y).
    pitch : float
        Tilt in radians, positive looking up (a Kinect on a shelf tilted down has
        pitch < 0); within (-pi/2, pi/2).
    roll : float
        Rotation about the optical axis in radians, right-handed about the
        viewing direction.
    fovy : float, default 43
        Vertical field of view in degrees (Kinect v1 nominal 43 deg; MuJoCo's fovy).
    width, height : int, default 640 x 480
        Image size in pixels; pixels are square (as in MuJoCo), so the horizontal
        field of view is 2 atan(width / height * tan(fovy / 2)) = 55.4 deg.
    near, far : float, default 0.8, 4.0
        Depth range (m) inside which joints are tracked: the Kinect for Windows
        v1 default-mode range for skeleton tracking.
    """

    position: tuple[float, float, float] = (0.0, 0.0, 1.0)
    yaw: float = 0.0
    pitch: float = 0.0
    roll: float = 0.0
    fovy: float = 43.0
    width: int = 640
    height: int = 480
    near: float = 0.8
    far: float = 4.0
    _R: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        name = "CameraPose"
        pos = np.asarray(self.position, dtype=float)
        if pos.shape != (3,) or not np.isfinite(pos).all():
            fail(name, "position", "3 finite numbers (x, y, z world, m)", self.position)
        object.__setattr__(self, "position", tuple(float(v) for v in pos))
        for key in ("yaw", "roll"):
            object.__setattr__(self, key, check_real(name, key, getattr(self, key)))
        object.__setattr__(self, "pitch", check_real(name, "pitch", self.pitch, lo=-math.pi / 2,
                                                      hi=math.pi / 2, lo_open=True, hi_open=True))
        object.__setattr__(self, "fovy", check_real(name, "fovy", self.fovy, lo=0, hi=180,
                                                     lo_open=True, hi_open=True))
        for key in ("width", "height"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                fail(name, key, "a positive integer (pixels)", v)
            object.__setattr__(self, key, int(v))
        near = check_real(name, "near", self.near, lo=0, lo_open=True)
        far = check_real(name, "far", self.far)
        if far <= near:
            fail(name, "far", f"greater than near ({near:g})", self.far)
        object.__setattr__(self, "near", near)
        object.__setattr__(self, "far", far)
        R = _rotation(self.yaw, self.pitch, self.roll)
        R.setflags(write=False)
        object.__setattr__(self, "_R", R)

    # -- derived quantities
    @property
    def rotation(self) -> np.ndarray:
        """World -> sensor rotation (3, 3): rows are the sensor x, y, z axes in world coordinates."""
        return self._R

    @property
    def focal(self) -> float:
        """Focal length in pixels (square pixels)."""
        return 0.5 * self.height / math.tan(math.radians(self.fovy) / 2.0)

    @property
    def fovx(self) -> float:
        """Horizontal field of view in degrees."""
        return math.degrees(2.0 * math.atan(0.5 * self.width / self.focal))

    @property
    def center(self) -> tuple[float, float]:
        """Principal point (u, v) in pixels: the image centre."""
        return 0.5 * self.width, 0.5 * self.height

    # -- transforms
    def world_to_sensor(self, points: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> OpenNI sensor frame (..., 3), metres."""
        p = np.asarray(points, dtype=float)
        shape = p.shape
        if shape[-1:] != (3,):
            raise ValueError(f"CameraPose.world_to_sensor: points must have shape (..., 3), got {shape}")
        out = p.reshape(-1, 3) @ self._R.T  # 2-D matmul: BLAS, much faster than the stacked form
        out -= self._R @ np.asarray(self.position)
        return out.reshape(shape)

    def sensor_to_world(self, points: np.ndarray) -> np.ndarray:
        """OpenNI sensor frame (..., 3) -> world points (..., 3), metres."""
        p = np.asarray(points, dtype=float)
        shape = p.shape
        if shape[-1:] != (3,):
            raise ValueError(f"CameraPose.sensor_to_world: points must have shape (..., 3), got {shape}")
        out = p.reshape(-1, 3) @ self._R
        out += np.asarray(self.position)
        return out.reshape(shape)

    def project(self, points_sensor: np.ndarray, *, mirrored: bool = False) -> np.ndarray:
        """Pixel coordinates (..., 2) of sensor-frame points (..., 3).

        (u, v) are continuous pixel coordinates with (0, 0) at the top-left corner
        and the optical axis at the image centre (width/2, height/2), as the camera
        sees the scene (the image a MuJoCo render of this camera shows). With
        ``mirrored=True``, u is that of OpenNI's default mirrored depth map
        (u' = width - u), in which u grows with the sensor x. Points at z <= 0
        give non-finite coordinates.
        """
        p = np.asarray(points_sensor, dtype=float)
        f = self.focal
        cx, cy = self.center
        with np.errstate(divide="ignore", invalid="ignore"):
            z = np.where(p[..., 2] > 0, p[..., 2], np.nan)
            u = cx - f * p[..., 0] / z
            v = cy - f * p[..., 1] / z
        if mirrored:
            u = self.width - u
        return np.stack([u, v], axis=-1)

    def in_view(self, points_sensor: np.ndarray) -> np.ndarray:
        """Boolean mask (...): inside the image and within [near, far] of depth."""
        p = np.asarray(points_sensor, dtype=float)
        x, y, z = p[..., 0], p[..., 1], p[..., 2]
        f = self.focal
        return ((z >= self.near) & (z <= self.far)
                & (np.abs(x) * f <= 0.5 * self.width * z)
                & (np.abs(y) * f <= 0.5 * self.height * z))

    # -- constructors
    @classmethod
    def look_at(cls, position, target, *, roll: float = 0.0, **kwargs) -> "CameraPose":
        """A camera at ``position`` whose optical axis passes through ``target`` (world, m)."""
        pos = np.asarray(position, dtype=float)
        d = np.asarray(target, dtype=float) - pos
        n = float(np.linalg.norm(d))
        if not (n > 0 and math.isfinite(n)):
            raise ValueError("CameraPose.look_at: target must differ from position")
        d /= n
        if abs(d[2]) > 1.0 - 1e-12:
            raise ValueError("CameraPose.look_at: looking straight up or down leaves yaw undefined")
        yaw = math.atan2(d[1], d[0])
        pitch = math.asin(d[2])
        return cls(position=tuple(pos), yaw=yaw, pitch=pitch, roll=roll, **kwargs)

    @classmethod
    def from_rotation(cls, position, rotation, **kwargs) -> "CameraPose":
        """From a world -> sensor rotation matrix (rows: sensor axes in world coordinates)."""
        R = np.asarray(rotation, dtype=float)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("CameraPose.from_rotation: rotation must be a proper 3x3 rotation matrix")
        yaw, pitch, roll = _angles(R)
        return cls(position=tuple(np.asarray(position, dtype=float)), yaw=yaw, pitch=pitch, roll=roll, **kwargs)

    @classmethod
    def from_mujoco_camera(cls, model, data, name: str, *, near: float = 0.8, far: float = 4.0) -> "CameraPose":
        """The pose of MuJoCo camera ``name`` (e.g. the scene's "kinect").

        MuJoCo's camera looks along its local -z with local y up and local x to
        the image right; the sensor axes are therefore (-x_cam, y_cam, -z_cam).
        Reads ``data.cam_xpos`` / ``data.cam_xmat``, which MuJoCo fills in
        ``mj_camlight`` (called by ``mj_forward``, not by ``mj_kinematics`` alone):
        run ``mj_forward`` first. ``fovy`` comes from the camera and the image
        size from its ``resolution`` (640x480 when the MJCF leaves the default 1x1).
        """
        import mujoco  # heavy: ~0.2 s (OpenGL); this module is MuJoCo-free otherwise

        cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cam < 0:
            raise ValueError(f"CameraPose.from_mujoco_camera: the model has no camera named {name!r}")
        if int(model.cam_projection[cam]) != int(mujoco.mjtProjection.mjPROJ_PERSPECTIVE):
            raise ValueError(f"CameraPose.from_mujoco_camera: camera {name!r} is not a perspective camera")
        if np.any(model.cam_sensorsize[cam] > 0):
            raise ValueError(f"CameraPose.from_mujoco_camera: camera {name!r} uses sensorsize/focal "
                             "intrinsics; give it fovy instead")
        xmat = np.asarray(data.cam_xmat[cam], dtype=float).reshape(3, 3)
        if not np.any(xmat):
            raise ValueError("CameraPose.from_mujoco_camera: data.cam_xmat is empty; "
                             "run mujoco.mj_forward(model, data) first")
        R = np.stack([-xmat[:, 0], xmat[:, 1], -xmat[:, 2]])
        width, height = (int(v) for v in model.cam_resolution[cam])
        if (width, height) == (1, 1):
            width, height = 640, 480
        return cls.from_rotation(np.asarray(data.cam_xpos[cam], dtype=float), R,
                                 fovy=float(model.cam_fovy[cam]), width=width, height=height,
                                 near=near, far=far)

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.init}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "CameraPose":
        """From a mapping (e.g. a TOML table); an unknown key is an error that names it."""
        return from_mapping(cls, data)
