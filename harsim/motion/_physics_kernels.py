"""The stepping loop of `harsim.motion.physics.track` as one numba kernel that calls MuJoCo's C library.

`harsim.motion.physics._Simulation` is the readable reference: one Python
method per part of a step around ``mujoco.mj_step``. `run` is the same loop
compiled: the controller, the harness, the pushes, the loss-of-support
detector, the checks and the records run in numba, and ``mj_step`` is called
through ``ctypes`` on the model and data the Python bindings own (their
``_address``), so nothing crosses into Python between steps. The arithmetic is
the reference's, operation for operation (``np.dot`` for its 3x3 products,
MuJoCo's own ``mju_subQuat``), so both give the same states bit for bit
(tested); the one difference is ``hypot``: the kernel's is the C library's,
Python's ``math.hypot`` rounds differently in the last bit for about 0.5% of
arguments, so the two could part only where a distance lies within one ulp
of a threshold (the recorded XCoM peak is recomputed with Python's, see
`harsim.motion.physics`).

The few scalars the loop reads from ``mjData`` (``ncon``, the bad-acceleration
warning count, the contacts in the arena) have no array view in the
bindings; `binding` finds them from the header layout and checks it on a
probe model first. Where it cannot (another MuJoCo layout, no shared
library found), `binding` returns None and `track` runs the Python loop.
"""

from __future__ import annotations

import ctypes
import glob
import math
import os
from typing import NamedTuple

import mujoco
import numpy as np
from numba import njit

# codes of the outcome (state slots below)
CAUSE_PUSH, CAUSE_COLLAPSE, CAUSE_LOST_BALANCE = 1, 2, 3
BY_RELEASE, BY_LOSE_SUPPORT, BY_DETECTOR = 1, 2, 3
ERR_UNSTABLE, ERR_BADQACC = 1, 2
# int state: fallen, onset_step, cause, onset_by, still_steps, rest_from, error, error_frame, f_count
S_FALLEN, S_ONSET, S_CAUSE, S_BY, S_STILL, S_REST_FROM, S_ERROR, S_ERROR_FRAME, S_F_COUNT = range(9)
N_ISTATE = 9
# float state: max_pen, xcom_peak, its two components, f_sq_sum, f_peak, error value
F_MAX_PEN, F_XCOM_PEAK, F_XCOM_X, F_XCOM_Y, F_F_SQ, F_F_PEAK, F_ERROR_VALUE = range(7)
N_FSTATE = 7


class Views(NamedTuple):
    """MuJoCo's buffers as numpy views (writes go to the model and data the C library steps)."""

    qpos: np.ndarray
    qvel: np.ndarray
    ctrl: np.ndarray
    qfrc_applied: np.ndarray
    xfrc_applied: np.ndarray
    qfrc_bias: np.ndarray
    subtree_com: np.ndarray
    site_xpos: np.ndarray
    gainprm: np.ndarray        # model: the servo gains (`physics._Servos.set_gains`)
    biasprm: np.ndarray
    ncon: np.ndarray           # (1,) int32 alias of mjData.ncon
    badqacc: np.ndarray        # (1,) int32 alias of mjData.warning[mjWARN_BADQACC].number
    contact_dist: np.ndarray   # (max contacts,) float64 strided alias of mjData.contact[:].dist


class Reference(NamedTuple):
    """`physics._Reference` at every step, plus what `_Simulation` derives from it."""

    hinge: np.ndarray
    hinge_vel: np.ndarray
    pos: np.ndarray
    vel: np.ndarray
    quat: np.ndarray
    com: np.ndarray
    com_vel: np.ndarray
    up: np.ndarray
    omega_world: np.ndarray


class Control(NamedTuple):
    """The controller's, harness's and detector's constants (`physics._Simulation`'s attributes)."""

    ff_vel: np.ndarray         # (nu,)
    upper: np.ndarray          # (k,) int64: servos with gravity compensation, ascending
    comp_dofs: np.ndarray      # (k,) int64
    comp_kp: np.ndarray        # (k,)
    act_dadr: np.ndarray       # (nu,) int64
    kp0: np.ndarray            # (nu,)
    kv0: np.ndarray            # (nu,)
    noise: np.ndarray          # (frames, nu): motor noise per frame (0 rows when off)
    push_steps: np.ndarray     # (n, 2) int64: first and end step of each push
    push_body: np.ndarray      # (n,) int64
    push_force: np.ndarray     # (n, 3)
    push_release: np.ndarray   # (n,) bool
    flags: np.ndarray          # (4,) bool: assisted, gravity_comp, detect_falls, motor noise
    ints: np.ndarray           # (5,) int64: n_sub, pelvis, torso_site, release_step (-1: none), rest_steps (-1)
    gains: np.ndarray          # (6,): kp_pos, kd_pos, kp_rot, kd_rot, f_max, t_max
    detector: np.ndarray       # (5,): g, xcom_tol, pos_tol, drop_tol, cos_tilt
    consts: np.ndarray         # (4,): dt, fall_gain, floor_torso_m, max_qvel


class Binding(NamedTuple):
    """The C functions and the ``mjData`` offsets the kernel needs (`binding`)."""

    mj_step: object
    mju_subquat: object
    off_ncon: int
    off_badqacc: int
    off_arena: int
    contact_size: int
    mj_kinematics: object      # `kinematics_rows`: forward kinematics only, no layout offsets needed


_BINDING: list = []


def _library_path() -> str | None:
    folder = os.path.dirname(mujoco.__file__)
    for pattern in ("libmujoco.so*", "libmujoco*.dylib", "mujoco.dll"):
        found = sorted(glob.glob(os.path.join(folder, pattern)))
        if found:
            return found[0]
    return None


def _int_alias(address: int) -> np.ndarray:
    return np.ctypeslib.as_array((ctypes.c_int * 1).from_address(address))


def _offsets(d: mujoco.MjData) -> tuple[int, int, int]:
    """ncon, warning[mjWARN_BADQACC].number and the arena pointer, as byte offsets into mjData (header order:
    solver_fwdinv[2], warning[mjNWARNING] {int, int}, timer[mjNTIMER] {double, int}, ncon, ...; time, energy[2],
    buffer, arena)."""
    base = d._address
    warning = d.solver_fwdinv.ctypes.data - base + 2 * 8
    n_warn = int(mujoco.mjtWarning.mjNWARNING)
    n_timer = int(mujoco.mjtTimer.mjNTIMER)
    off_ncon = warning + 8 * n_warn + 16 * n_timer
    off_badqacc = warning + 8 * int(mujoco.mjtWarning.mjWARN_BADQACC) + 4
    off_arena = d.energy.ctypes.data - base + 2 * 8 + 8
    return off_ncon, off_badqacc, off_arena


def _probe(b: Binding) -> bool:
    """The offsets checked on a ball dropped on a plane: ncon, the warning count and the contacts read through
    them equal the bindings' own, and ``mj_step`` through ctypes equals ``mujoco.mj_step``."""
    m = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="plane" size="2 2 .1"/>'
        '<body pos="0 0 .3"><freejoint/><geom type="box" size=".1 .1 .1"/></body></worldbody></mujoco>')
    d, ref = mujoco.MjData(m), mujoco.MjData(m)
    base = d._address
    ncon = _int_alias(base + b.off_ncon)
    warn = _int_alias(base + b.off_badqacc)
    arena = ctypes.c_void_p.from_address(base + b.off_arena).value
    seen = False
    for _ in range(200):
        b.mj_step(m._address, d._address)
        mujoco.mj_step(m, ref)
        if int(ncon[0]) != d.ncon or not np.array_equal(d.qpos, ref.qpos):
            return False
        if d.ncon:
            dist = d.contact.dist
            if dist.ctypes.data != arena or dist.strides[0] != b.contact_size:
                return False
            seen = True
    d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number = 7
    return seen and int(warn[0]) == 7


def binding() -> Binding | None:
    """The C entry points and checked offsets, or None where the kernel cannot run (the Python loop then does)."""
    if not _BINDING:
        _BINDING.append(_make_binding())
    return _BINDING[0]


def _make_binding() -> Binding | None:
    """The binding, checked by `_probe`; None with ``HARSIM_PHYSICS_ENGINE=python`` (read once, at the first
    call), without MuJoCo's shared library, or when the probe disagrees. None also sends `kinematics_rows`'
    caller (`harsim.motion.perturb`) to its Python loop."""
    if os.environ.get("HARSIM_PHYSICS_ENGINE", "").strip().lower() == "python":
        return None
    path = _library_path()
    if path is None:
        return None
    try:
        lib = ctypes.CDLL(path)
        step, subquat, kin = lib.mj_step, lib.mju_subQuat, lib.mj_kinematics
    except (OSError, AttributeError):
        return None
    step.argtypes, step.restype = [ctypes.c_void_p, ctypes.c_void_p], None
    kin.argtypes, kin.restype = [ctypes.c_void_p, ctypes.c_void_p], None
    subquat.argtypes, subquat.restype = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p], None
    probe_m = mujoco.MjModel.from_xml_string("<mujoco/>")
    off_ncon, off_badqacc, off_arena = _offsets(mujoco.MjData(probe_m))
    size = _contact_size()
    if size % 8:                            # pragma: no cover - dist could not be read as a float64 stride
        return None
    b = Binding(step, subquat, off_ncon, off_badqacc, off_arena, size, kin)
    try:
        return b if _probe(b) else None
    except Exception:                       # pragma: no cover - a layout we do not know
        return None


def _contact_size() -> int:
    """sizeof(mjContact), from the stride of the bindings' contact view on a model in contact."""
    m = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><geom type="plane" size="2 2 .1"/>'
        '<body pos="0 0 .09"><freejoint/><geom type="box" size=".1 .1 .1"/></body></worldbody></mujoco>')
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return int(d.contact.dist.strides[0])


def views(b: Binding, m: mujoco.MjModel, d: mujoco.MjData) -> Views:
    """The arrays `run` reads and writes: the bindings' own views, and aliases of the scalars and contacts at
    ``b``'s offsets. The aliases do not keep ``m`` and ``d`` alive: the caller does, for as long as it uses them."""
    base = d._address
    arena = ctypes.c_void_p.from_address(base + b.off_arena).value
    n_max = max(1, int(m.narena) // b.contact_size)
    buf = (ctypes.c_char * (n_max * b.contact_size)).from_address(arena)
    dist = np.frombuffer(buf, dtype=np.float64)[::b.contact_size // 8]
    return Views(d.qpos, d.qvel, d.ctrl, d.qfrc_applied, d.xfrc_applied, d.qfrc_bias, d.subtree_com, d.site_xpos,
                 m.actuator_gainprm, m.actuator_biasprm, _int_alias(base + b.off_ncon),
                 _int_alias(base + b.off_badqacc), dist)


# --------------------------------------------------------------------------- the kernel
@njit(cache=True)
def _quat_mat(w, x, y, z):  # pragma: no cover - compiled
    """`physics._quat_entries` as a (3, 3) matrix (the same formulas)."""
    R = np.empty((3, 3))
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - w * z)
    R[0, 2] = 2 * (x * z + w * y)
    R[1, 0] = 2 * (x * y + w * z)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - w * x)
    R[2, 0] = 2 * (x * z - w * y)
    R[2, 1] = 2 * (y * z + w * x)
    R[2, 2] = 1 - 2 * (x * x + y * y)
    return R


@njit(cache=True)
def _copy(dst, src):  # pragma: no cover - compiled
    """``dst[:] = src`` for two 1-D arrays of one length, as a loop: an array assignment compiles numba's
    shape-mismatch message (string formatting), about 5 of the kernel's 11-13 s of first-run compiling."""
    for j in range(dst.shape[0]):
        dst[j] = src[j]


@njit(cache=True)
def _fall_now(step, cause, by, hold, hinge_ref, gainprm, biasprm, kp0, kv0, g, ist):  # pragma: no cover
    """`_Simulation._fall_now`: the onset; the servos hold the reference at ``step`` with ``fall_gain`` ``g``.

    Takes arrays, not the `Views` / `Control` / `Reference` tuples: each compiled function that takes
    those costs about a second more of first-run compiling. The callers pass ``cause`` and ``by`` as
    ``np.int64``: the bare module constants are literal types, one compilation per constant."""
    ist[S_FALLEN] = 1
    ist[S_ONSET] = step
    ist[S_CAUSE] = cause
    ist[S_BY] = by
    _copy(hold, hinge_ref[step])
    for j in range(kp0.shape[0]):
        gainprm[j, 0] = kp0[j] * g
        biasprm[j, 1] = -kp0[j] * g
        biasprm[j, 2] = -kv0[j] * g


# The helpers that take the tuples are inlined into `run` (numba IR inlining): the tuples' types are then
# compiled into one function instead of five, about 2 s less of first-run compiling; the arithmetic is the same.
@njit(cache=True, inline="always")
def _controls(i, v, c, ref, hold, ctrl, noise, fallen):  # pragma: no cover - compiled
    """`_Simulation._set_joint_controls`."""
    if fallen:
        _copy(ctrl, hold)
    else:
        for j in range(ctrl.shape[0]):
            ctrl[j] = c.ff_vel[j] * ref.hinge_vel[i, j]
            ctrl[j] += ref.hinge[i, j]
        if c.flags[1]:
            for k in range(c.upper.shape[0]):
                ctrl[c.upper[k]] += v.qfrc_bias[c.comp_dofs[k]] / c.comp_kp[k]
    _copy(v.ctrl, ctrl)
    v.qfrc_applied[:] = 0.0
    if c.flags[3]:
        for j in range(c.act_dadr.shape[0]):
            v.qfrc_applied[c.act_dadr[j]] = noise[j]


@njit(cache=True, inline="always")
def _harness(i, subquat, v, c, ref, err, fst, ist):  # pragma: no cover - compiled
    """`_Simulation._apply_harness` (the caller checks assisted and not fallen)."""
    qpos, qvel = v.qpos, v.qvel
    kp_pos, kd_pos, kp_rot, kd_rot, f_max, t_max = c.gains[0], c.gains[1], c.gains[2], c.gains[3], c.gains[4], \
        c.gains[5]
    R = _quat_mat(qpos[3], qpos[4], qpos[5], qpos[6])
    F = np.empty(3)
    for a in range(3):
        F[a] = kp_pos * (ref.pos[i, a] - qpos[a]) + kd_pos * (ref.vel[i, a] - qvel[a])
    fn = math.sqrt(F[0] * F[0] + F[1] * F[1] + F[2] * F[2])
    if fn > f_max:
        s = f_max / fn
        for a in range(3):
            F[a] *= s
        fn = f_max
    quat = qpos[3:7].copy()
    qr = ref.quat[i].copy()
    subquat(err.ctypes.data, qr.ctypes.data, quat.ctypes.data)
    Re = np.dot(R, err)
    Rw = np.dot(R, qvel[3:6].copy())
    tau = np.empty(3)
    for a in range(3):
        tau[a] = kp_rot * Re[a] + kd_rot * (ref.omega_world[i, a] - Rw[a])
    tn = math.sqrt(tau[0] * tau[0] + tau[1] * tau[1] + tau[2] * tau[2])
    if tn > t_max:
        s = t_max / tn
        for a in range(3):
            tau[a] *= s
    p = c.ints[1]
    for a in range(3):
        v.xfrc_applied[p, a] = F[a]
        v.xfrc_applied[p, 3 + a] = tau[a]
    fst[F_F_SQ] += fn * fn
    fst[F_F_PEAK] = max(fst[F_F_PEAK], fn)
    ist[S_F_COUNT] += 1


@njit(cache=True, inline="always")
def _pushed_recently(c, step, window_steps):  # pragma: no cover - compiled
    """`_PushSchedule.recent`."""
    for k in range(c.push_steps.shape[0]):
        if c.push_steps[k, 0] <= step and step - c.push_steps[k, 1] < window_steps:
            return True
    return False


@njit(cache=True, inline="always")
def _detect(i, v, c, ref, com_prev, hold, fst, ist):  # pragma: no cover - compiled
    """`_Simulation._detect_loss_of_support`, after step ``i``."""
    g, xcom_tol, pos_tol, drop_tol, cos_tilt = c.detector[0], c.detector[1], c.detector[2], c.detector[3], \
        c.detector[4]
    dt = c.consts[0]
    p = c.ints[1]
    com = v.subtree_com[p]
    fallen = ist[S_FALLEN] == 1
    xcom_err = 0.0
    if i > 0 and not fallen:
        w0 = math.sqrt(g / max(ref.com[i, 2], 0.2))
        ex0 = (com[0] - ref.com[i, 0]) + ((com[0] - com_prev[0]) / dt - ref.com_vel[i, 0]) / w0
        ex1 = (com[1] - ref.com[i, 1]) + ((com[1] - com_prev[1]) / dt - ref.com_vel[i, 1]) / w0
        xcom_err = math.hypot(ex0, ex1)
        if xcom_err > fst[F_XCOM_PEAK]:
            fst[F_XCOM_PEAK] = xcom_err
            fst[F_XCOM_X] = ex0
            fst[F_XCOM_Y] = ex1
    _copy(com_prev, com)
    if not fallen and c.flags[2]:
        qpos = v.qpos
        e0 = ref.pos[i + 1, 0] - qpos[0]
        e1 = ref.pos[i + 1, 1] - qpos[1]
        e2 = ref.pos[i + 1, 2] - qpos[2]
        w, x, y, z = qpos[3], qpos[4], qpos[5], qpos[6]
        u0, u1, u2 = 2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)
        r = ref.up[i + 1]
        tilt_cos = u0 * r[0] + u1 * r[1] + u2 * r[2]
        if xcom_err > xcom_tol or math.hypot(e0, e1) > pos_tol or e2 > drop_tol or tilt_cos < cos_tilt:
            recent = _pushed_recently(c, i + 1, 0.5 / dt)
            _fall_now(i + 1, np.int64(CAUSE_PUSH if recent else CAUSE_LOST_BALANCE), np.int64(BY_DETECTOR), hold,
                      ref.hinge, v.gainprm, v.biasprm, c.kp0, c.kv0, c.consts[1], ist)


@njit(cache=True)
def _max_abs(a):  # pragma: no cover - compiled
    m = 0.0
    for x in a:
        ax = abs(x)
        if ax > m or ax != ax:
            m = ax
    return m


@njit(cache=True)
def _all_finite(a):  # pragma: no cover - compiled
    for x in a:
        if not math.isfinite(x):
            return False
    return True


@njit(cache=True)
def run(mj_step, subquat, m_ptr, d_ptr, v, c, ref, out, torso_z, com_prev, ist, fst):  # pragma: no cover
    """`_Simulation.run`: every step from the current state; ``out`` / ``torso_z`` hold frame 0 already.
    The outcome goes to ``ist`` / ``fst`` (the S_* and F_* slots); an error stops the loop (S_ERROR)."""
    n_sub, p_torso = c.ints[0], c.ints[2]
    release_step, rest_steps = c.ints[3], c.ints[4]
    floor_z, max_qvel = c.consts[2], c.consts[3]
    nu = c.ff_vel.shape[0]
    hold = np.zeros(nu)
    ctrl = np.empty(nu)
    noise = np.zeros(nu)
    err = np.zeros(3)
    n_steps = ref.hinge.shape[0] - 1
    released_by_push = False
    for k in range(c.push_steps.shape[0]):
        if c.push_release[k] and c.push_steps[k, 0] == release_step:
            released_by_push = True
    for i in range(n_steps):
        fallen = ist[S_FALLEN] == 1
        if rest_steps >= 0 and fallen and ist[S_STILL] >= rest_steps and i % n_sub == 0:   # _at_rest
            kf = i // n_sub
            for r in range(kf, out.shape[0]):
                _copy(out[r], v.qpos)
                torso_z[r] = v.site_xpos[p_torso, 2]
            ist[S_REST_FROM] = kf
            break
        if not fallen and release_step >= 0 and i >= release_step:                          # _release_if_due
            if released_by_push:
                _fall_now(release_step, np.int64(CAUSE_PUSH), np.int64(BY_RELEASE), hold, ref.hinge, v.gainprm,
                          v.biasprm, c.kp0, c.kv0, c.consts[1], ist)
            else:
                _fall_now(release_step, np.int64(CAUSE_COLLAPSE), np.int64(BY_LOSE_SUPPORT), hold, ref.hinge,
                          v.gainprm, v.biasprm, c.kp0, c.kv0, c.consts[1], ist)
            fallen = True
        if c.flags[3] and i % n_sub == 0:                                                      # _draw_noise
            _copy(noise, c.noise[i // n_sub])
        _controls(i, v, c, ref, hold, ctrl, noise, fallen)
        v.xfrc_applied[:] = 0.0                                                                # _apply_harness
        if c.flags[0] and not fallen:
            _harness(i, subquat, v, c, ref, err, fst, ist)
        for k in range(c.push_steps.shape[0]):                                                 # _apply_pushes
            if c.push_steps[k, 0] <= i < c.push_steps[k, 1]:
                for a in range(3):
                    v.xfrc_applied[c.push_body[k], a] += c.push_force[k, a]
        mj_step(m_ptr, d_ptr)
        _detect(i, v, c, ref, com_prev, hold, fst, ist)
        n = v.ncon[0]                                                                          # _measure_penetration
        if n:
            lo = v.contact_dist[0]
            for k in range(1, n):
                if v.contact_dist[k] < lo:
                    lo = v.contact_dist[k]
            fst[F_MAX_PEN] = max(fst[F_MAX_PEN], -lo)
        if (i + 1) % n_sub == 0:                                                               # _record_frame
            kf = (i + 1) // n_sub
            if not (_all_finite(v.qpos) and _all_finite(v.qvel)) or _max_abs(v.qvel) > max_qvel:
                ist[S_ERROR], ist[S_ERROR_FRAME] = ERR_UNSTABLE, kf
                fst[F_ERROR_VALUE] = _max_abs(v.qvel)
                return
            if v.badqacc[0]:
                ist[S_ERROR], ist[S_ERROR_FRAME] = ERR_BADQACC, kf
                return
            _copy(out[kf], v.qpos)
            torso_z[kf] = v.site_xpos[p_torso, 2]
        if rest_steps >= 0 and ist[S_FALLEN] == 1:                                             # _count_still
            if v.site_xpos[p_torso, 2] < floor_z and _max_abs(v.qvel) < 0.05:
                ist[S_STILL] += 1
            else:
                ist[S_STILL] = 0


@njit(cache=True)
def kinematics_rows(mj_kinematics, m_ptr, d_ptr, qpos, q, geom_xpos, geom_xmat, site_xpos, gids, sids, gpos, gmat,
                    spos):  # pragma: no cover - compiled
    """MuJoCo's own ``mj_kinematics`` for every row of ``q`` (T, nq), called from compiled code: the rows'
    poses of the geoms ``gids`` into ``gpos`` (T, G, 3) / ``gmat`` (T, G, 9) and of the sites ``sids`` into
    ``spos`` (T, S, 3). ``qpos``, ``geom_xpos``, ``geom_xmat`` and ``site_xpos`` are the bindings' views of
    the same ``mjData``; the same numbers as the Python loop over `mujoco.mj_kinematics`, bit for bit."""
    for k in range(q.shape[0]):
        for j in range(q.shape[1]):
            qpos[j] = q[k, j]
        mj_kinematics(m_ptr, d_ptr)
        for f in range(gids.shape[0]):
            g = gids[f]
            for a in range(3):
                gpos[k, f, a] = geom_xpos[g, a]
            for a in range(9):
                gmat[k, f, a] = geom_xmat[g, a]
        for f in range(sids.shape[0]):
            for a in range(3):
                spos[k, f, a] = site_xpos[sids[f], a]
