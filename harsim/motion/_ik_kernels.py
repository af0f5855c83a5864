"""Numba kernels for inverse kinematics (used by `harsim.motion.retarget`).

The kinematic tree reaches the kernels as one structure, an `IKModel`: four
NamedTuples of flat arrays (numba compiles NamedTuples of arrays as plain
arguments: attribute access costs nothing), built in one place,
`harsim.motion.retarget.IKTree`.

* `Tree` (``model.tree``): bodies and joints, the flat-array form of
  `harsim.world.body.KinematicTree` (see `harsim.world._fk_kernels.fk_sites`, whose
  rotation helpers these kernels reuse) plus per joint its first velocity index
  (``jnt_dadr``) and body (``jnt_body``).
* `Sites` (``model.sites``): per site its body and offset and the joints on its
  path to the root (``chain_start``, ``chain_len``, ``chain_jnt``).
* `Dofs` (``model.dofs``): per dof its qpos address, limits and parent dof, and
  the limits per qpos coordinate.
* `Seed` (``model.seed``): the index tables of the closed-form start
  (`seed_root`, `seed_pose`).

Two more NamedTuples hold the buffers the kernels write: `Pose` (the world
frames of one configuration, `fk_frame`'s output) and `Work` (the scratch of
the Levenberg-Marquardt iterations); `new_pose` and `new_work` allocate them
for a model. `SolveOptions` carries the scalar settings of `solve_sequence`.

Velocity coordinates follow MuJoCo: a free joint has 6 dofs (linear velocity
in the world frame, then angular velocity in the body frame), a hinge or slide
1. Ball joints are not supported (the humanoid has none).

Per frame, `solve_sequence` runs Levenberg-Marquardt on the confidence-weighted
site residuals: H = J^T W J + lambda I (nv x nv) solved by an LDL factorisation
that follows the tree (every site's Jacobian lives on one chain of dofs, so H
has the sparsity of MuJoCo's mass matrix and no fill-in), the step projected
onto the hinge limits (a hinge that would leave its range is fixed at the
limit and the rest solved again), MuJoCo's position integration (quaternion
times exp of the body-frame rotation) and the usual accept / reject of the
step with lambda divided / multiplied. `seed_root` and `seed_pose` give a
closed-form start from one frame's joints (the axis conventions of
models/humanoid.xml, checked by `harsim.motion.retarget.IKTree`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from harsim.world._fk_kernels import FREE, HINGE, SLIDE, axis_angle_to_mat, matmul_inplace, quat_to_mat, place_body


# --------------------------------------------------------------------------- structures
class Tree(NamedTuple):
    """Bodies and joints of the kinematic tree (nb bodies, parents first; nj joints; int arrays int64)."""

    parent: np.ndarray      #: (nb,) parent body, -1 for a child of the world
    body_pos: np.ndarray    #: (nb, 3) offset in the parent's frame
    body_mat: np.ndarray    #: (nb, 3, 3) rotation in the parent's frame
    jnt_start: np.ndarray   #: (nb,) first joint of the body
    jnt_count: np.ndarray   #: (nb,) number of joints of the body
    jnt_type: np.ndarray    #: (nj,) mjtJoint (FREE, SLIDE or HINGE)
    jnt_axis: np.ndarray    #: (nj, 3) axis in the body's frame
    jnt_pos: np.ndarray     #: (nj, 3) anchor in the body's frame
    jnt_qadr: np.ndarray    #: (nj,) first qpos index
    jnt_dadr: np.ndarray    #: (nj,) first velocity (dof) index
    jnt_body: np.ndarray    #: (nj,) body of the joint
    qpos0: np.ndarray       #: (nq,) the reference configuration (hinge and slide angles are q - qpos0)


class Sites(NamedTuple):
    """The sites (ns) and the joints on each one's path to the root (root first)."""

    site_body: np.ndarray    #: (ns,) body of the site
    site_pos: np.ndarray     #: (ns, 3) offset in the body's frame
    chain_start: np.ndarray  #: (ns,) first entry of the site's chain in chain_jnt
    chain_len: np.ndarray    #: (ns,) number of joints on the chain
    chain_jnt: np.ndarray    #: (sum chain_len,) the chains' joints, concatenated


class Dofs(NamedTuple):
    """Per dof (nv) its qpos address, limits and parent; the same limits per qpos coordinate (nq)."""

    dof_qadr: np.ndarray    #: (nv,) qpos index of a hinge dof, -1 for the free root's six
    dof_lo: np.ndarray      #: (nv,) lower limit (-inf for the root)
    dof_hi: np.ndarray      #: (nv,) upper limit (inf for the root)
    dof_parent: np.ndarray  #: (nv,) parent dof, -1 at the root (MuJoCo's dof_parentid)
    qlo: np.ndarray         #: (nq,) lower limit per qpos coordinate (-inf for the root)
    qhi: np.ndarray         #: (nq,) upper limit per qpos coordinate (inf for the root)


class Seed(NamedTuple):
    """Index tables of the closed-form start (`seed_root`, `seed_pose`; int64 unless said otherwise).

    root : [l_hip site, r_hip site, neck site, root qadr, waist qadr x3].
    limbs : (n, 9) [root site, middle site, end site, parent body, qadr of
    swing, lift, twist, bend, bend sign (+1 elbow: the lower segment flexes
    toward local +x, -1 knee: toward -x)]. limb_side : (n,) float, +1 left,
    -1 right (right-side axes are the mirror images of the left ones).
    neck : [neck site, head site, parent body, qadr of bend, qadr of side].
    """

    root: np.ndarray
    limbs: np.ndarray
    limb_side: np.ndarray
    neck: np.ndarray


class IKModel(NamedTuple):
    """Everything the kernels know of one body: the kinematic tree as one argument."""

    tree: Tree
    sites: Sites
    dofs: Dofs
    seed: Seed


class Pose(NamedTuple):
    """World frames of one configuration, written by `fk_frame`; allocate with `new_pose`."""

    xpos: np.ndarray     #: (nb, 3) body origins
    xmat: np.ndarray     #: (nb, 3, 3) body frames
    janchor: np.ndarray  #: (nj, 3) joint anchors (a free joint: the body origin)
    jaxis: np.ndarray    #: (nj, 3) joint axes (a free joint: unused, 0)
    sites: np.ndarray    #: (ns, 3) site positions
    rloc: np.ndarray     #: (3, 3) scratch
    tmp: np.ndarray      #: (3, 3) scratch


class Work(NamedTuple):
    """Scratch of the Levenberg-Marquardt iterations (`_lm`); allocate with `new_work`."""

    cols: np.ndarray     #: (nv, 3) non-zero Jacobian columns of one site (`site_columns`)
    col_dof: np.ndarray  #: (nv,) int64, their dofs
    H: np.ndarray        #: (nv, nv) normal matrix at the current point (lower triangle)
    g: np.ndarray        #: (nv,) gradient at the current point
    H1: np.ndarray       #: (nv, nv) the same at the trial point
    g1: np.ndarray       #: (nv,)
    A: np.ndarray        #: (nv, nv) damped system, then its factors (`limited_step`)
    rhs: np.ndarray      #: (nv,)
    dq: np.ndarray       #: (nv,) the step
    fixed: np.ndarray    #: (nv,) bool, dofs held at a limit
    q_try: np.ndarray    #: (nq,) the trial point


class SolveOptions(NamedTuple):
    """Scalar settings of `solve_sequence` (see there)."""

    first_iters: int
    iters: int
    damping: float
    tol: float
    reseed_above: float
    smooth: float


@njit(cache=True)
def new_pose(model):
    """Zeroed `Pose` buffers for ``model``."""
    nb = model.tree.parent.shape[0]
    nj = model.tree.jnt_type.shape[0]
    ns = model.sites.site_body.shape[0]
    return Pose(np.zeros((nb, 3)), np.zeros((nb, 3, 3)), np.zeros((nj, 3)), np.zeros((nj, 3)),
                np.zeros((ns, 3)), np.zeros((3, 3)), np.zeros((3, 3)))


@njit(cache=True)
def new_work(model):
    """Zeroed `Work` buffers for ``model``."""
    nv = model.dofs.dof_qadr.shape[0]
    nq = model.tree.qpos0.shape[0]
    return Work(np.zeros((nv, 3)), np.zeros(nv, dtype=np.int64), np.zeros((nv, nv)), np.zeros(nv),
                np.zeros((nv, nv)), np.zeros(nv), np.zeros((nv, nv)), np.zeros(nv), np.zeros(nv),
                np.zeros(nv, dtype=np.bool_), np.zeros(nq))


# --------------------------------------------------------------------------- kinematics
@njit(cache=True)
def fk_frame(q, model, pose):
    """Forward kinematics of one configuration q (nq,) into ``pose`` (a `Pose`, written in place).

    Besides the body frames and sites, gives the world anchor and axis of every
    joint (a free joint's anchor is the body origin, its axis unused).
    """
    tree, st = model.tree, model.sites
    body_pos, body_mat, jnt_axis, jnt_pos = tree.body_pos, tree.body_mat, tree.jnt_axis, tree.jnt_pos
    jnt_type, jnt_qadr, qpos0 = tree.jnt_type, tree.jnt_qadr, tree.qpos0
    xpos, xmat, janchor, jaxis, rloc, tmp = pose.xpos, pose.xmat, pose.janchor, pose.jaxis, pose.rloc, pose.tmp
    nb = tree.parent.shape[0]
    for b in range(nb):
        j0 = tree.jnt_start[b]
        nj = tree.jnt_count[b]
        if nj == 1 and jnt_type[j0] == FREE:
            a = jnt_qadr[j0]
            for i in range(3):
                xpos[b, i] = q[a + i]
                janchor[j0, i] = q[a + i]
                jaxis[j0, i] = 0.0
            quat_to_mat(q[a + 3], q[a + 4], q[a + 5], q[a + 6], xmat[b])
            continue
        place_body(b, tree.parent[b], body_pos, body_mat, xpos, xmat)
        for j in range(j0, j0 + nj):
            a = jnt_qadr[j]
            for i in range(3):
                jaxis[j, i] = (xmat[b, i, 0] * jnt_axis[j, 0] + xmat[b, i, 1] * jnt_axis[j, 1]
                               + xmat[b, i, 2] * jnt_axis[j, 2])
                janchor[j, i] = (xpos[b, i] + xmat[b, i, 0] * jnt_pos[j, 0] + xmat[b, i, 1] * jnt_pos[j, 1]
                                 + xmat[b, i, 2] * jnt_pos[j, 2])
            if jnt_type[j] == SLIDE:
                d = q[a] - qpos0[a]
                for i in range(3):
                    xpos[b, i] += d * jaxis[j, i]
                    janchor[j, i] += d * jaxis[j, i]
                continue
            axis_angle_to_mat(jnt_axis[j, 0], jnt_axis[j, 1], jnt_axis[j, 2], q[a] - qpos0[a], rloc)
            matmul_inplace(xmat[b], rloc, tmp)
            for i in range(3):
                xpos[b, i] = janchor[j, i] - (xmat[b, i, 0] * jnt_pos[j, 0] + xmat[b, i, 1] * jnt_pos[j, 1]
                                              + xmat[b, i, 2] * jnt_pos[j, 2])
    site_pos, sites = st.site_pos, pose.sites
    for s in range(st.site_body.shape[0]):
        b = st.site_body[s]
        for i in range(3):
            sites[s, i] = (xpos[b, i] + xmat[b, i, 0] * site_pos[s, 0] + xmat[b, i, 1] * site_pos[s, 1]
                           + xmat[b, i, 2] * site_pos[s, 2])


@njit(cache=True)
def site_columns(s, model, pose, cols, col_dof):
    """Non-zero columns of the translational Jacobian of site ``s`` at ``pose`` (from `fk_frame`).

    Writes cols[k] (3,) = d site / d qvel[col_dof[k]] for k < n and returns n.
    cols : (maxcols, 3), col_dof : (maxcols,) int64.
    """
    tree, st = model.tree, model.sites
    xpos, xmat, janchor, jaxis, sites = pose.xpos, pose.xmat, pose.janchor, pose.jaxis, pose.sites
    n = 0
    for c in range(st.chain_start[s], st.chain_start[s] + st.chain_len[s]):
        j = st.chain_jnt[c]
        d = tree.jnt_dadr[j]
        jt = tree.jnt_type[j]
        if jt == FREE:
            b = tree.jnt_body[j]
            rx = sites[s, 0] - xpos[b, 0]
            ry = sites[s, 1] - xpos[b, 1]
            rz = sites[s, 2] - xpos[b, 2]
            for k in range(3):
                cols[n, 0] = 0.0
                cols[n, 1] = 0.0
                cols[n, 2] = 0.0
                cols[n, k] = 1.0
                col_dof[n] = d + k
                n += 1
            for k in range(3):
                ax = xmat[b, 0, k]
                ay = xmat[b, 1, k]
                az = xmat[b, 2, k]
                cols[n, 0] = ay * rz - az * ry
                cols[n, 1] = az * rx - ax * rz
                cols[n, 2] = ax * ry - ay * rx
                col_dof[n] = d + 3 + k
                n += 1
        elif jt == HINGE:
            ax = jaxis[j, 0]
            ay = jaxis[j, 1]
            az = jaxis[j, 2]
            rx = sites[s, 0] - janchor[j, 0]
            ry = sites[s, 1] - janchor[j, 1]
            rz = sites[s, 2] - janchor[j, 2]
            cols[n, 0] = ay * rz - az * ry
            cols[n, 1] = az * rx - ax * rz
            cols[n, 2] = ax * ry - ay * rx
            col_dof[n] = d
            n += 1
        else:  # SLIDE
            cols[n, 0] = jaxis[j, 0]
            cols[n, 1] = jaxis[j, 1]
            cols[n, 2] = jaxis[j, 2]
            col_dof[n] = d
            n += 1
    return n


@njit(cache=True)
def site_jacobians(q, model, out):
    """Dense translational Jacobians out (ns, 3, nv) of every site at q (nq,); for tests and tools."""
    pose = new_pose(model)
    work = new_work(model)
    cols, col_dof = work.cols, work.col_dof
    fk_frame(q, model, pose)
    out[:] = 0.0
    for s in range(model.sites.site_body.shape[0]):
        n = site_columns(s, model, pose, cols, col_dof)
        for k in range(n):
            for i in range(3):
                out[s, i, col_dof[k]] = cols[k, i]


# --------------------------------------------------------------------------- Levenberg-Marquardt
@njit(cache=True)
def normal_equations(target, w, q, q_prev, smooth, model, pose, cols, col_dof, H, g):
    """Gauss-Newton normal equations of the frame's cost at q, whose kinematics ``pose`` holds.

    cost = sum_s w_s |target_s - site_s|^2 + smooth * sum_hinges (q - q_prev)^2;
    H = J^T W J + smooth I_hinges (lower triangle), g = -1/2 d cost / d qvel.
    target (ns, 3), w (ns,); cols, col_dof : `site_columns` scratch. Returns the cost.
    """
    sites = pose.sites
    dof_qadr = model.dofs.dof_qadr
    nv = H.shape[0]
    for a in range(nv):
        g[a] = 0.0
        for b in range(a + 1):
            H[a, b] = 0.0
    cost = 0.0
    for s in range(sites.shape[0]):
        ws = w[s]
        if ws <= 0.0:
            continue
        ex = target[s, 0] - sites[s, 0]
        ey = target[s, 1] - sites[s, 1]
        ez = target[s, 2] - sites[s, 2]
        cost += ws * (ex * ex + ey * ey + ez * ez)
        n = site_columns(s, model, pose, cols, col_dof)
        for k in range(n):
            dk = col_dof[k]
            g[dk] += ws * (cols[k, 0] * ex + cols[k, 1] * ey + cols[k, 2] * ez)
            for m in range(n):
                dm = col_dof[m]
                if dm <= dk:
                    H[dk, dm] += ws * (cols[k, 0] * cols[m, 0] + cols[k, 1] * cols[m, 1]
                                       + cols[k, 2] * cols[m, 2])
    if smooth > 0.0:
        for a in range(nv):
            qa = dof_qadr[a]
            if qa >= 0:
                diff = q[qa] - q_prev[qa]
                cost += smooth * diff * diff
                g[a] -= smooth * diff
                H[a, a] += smooth
    return cost


@njit(cache=True)
def tree_ldl_solve(A, dof_parent, b, x):
    """Solve A x = b for symmetric positive definite A whose sparsity follows the kinematic tree.

    A (nv, nv): only the lower triangle is read, and A[i, j] (j < i) may be
    non-zero only when dof j is an ancestor of dof i (``dof_parent`` chains,
    MuJoCo's ``dof_parentid``), as for J^T W J of sites on chains. A is
    overwritten by its factors A = L^T D L (MuJoCo's mj_factorM order: from
    the leaves to the root, so there is no fill-in; cost sum of depth^2).
    Returns False (x undefined) when A is not numerically positive definite.
    """
    nv = A.shape[0]
    for k in range(nv - 1, -1, -1):
        dk = A[k, k]
        if dk <= 0.0:
            return False
        i = dof_parent[k]
        while i >= 0:
            t = A[k, i] / dk
            j = i
            while j >= 0:
                A[i, j] -= t * A[k, j]
                j = dof_parent[j]
            A[k, i] = t
            i = dof_parent[i]
    for k in range(nv):
        x[k] = b[k]
    for k in range(nv - 1, -1, -1):          # x <- L^-T x
        i = dof_parent[k]
        while i >= 0:
            x[i] -= A[k, i] * x[k]
            i = dof_parent[i]
    for k in range(nv):                      # x <- D^-1 x
        x[k] /= A[k, k]
    for k in range(nv):                      # x <- L^-1 x
        i = dof_parent[k]
        while i >= 0:
            x[k] -= A[k, i] * x[i]
            i = dof_parent[i]
    return True


@njit(cache=True)
def limited_step(H, g, lam, q, model, A, rhs, dq, fixed):
    """The damped Gauss-Newton step dq (nv,) projected onto the hinge limits of ``model.dofs``.

    Solves (H + lam I) dq = g (`tree_ldl_solve`); every dof whose value
    q[dof_qadr] + dq would leave [dof_lo, dof_hi] is fixed at the limit it
    crosses and the others are solved again with it (up to nv passes, usually
    one or two). A (nv, nv), rhs (nv,), fixed (nv,) bool : scratch (`Work`).
    Returns False if the system could not be factorised.
    """
    dofs = model.dofs
    dof_qadr, dof_lo, dof_hi = dofs.dof_qadr, dofs.dof_lo, dofs.dof_hi
    nv = H.shape[0]
    n_fixed = 0
    for a in range(nv):
        fixed[a] = False
    for _ in range(nv):
        for a in range(nv):
            if fixed[a]:
                for b in range(a):
                    A[a, b] = 0.0
                A[a, a] = 1.0
                rhs[a] = dq[a]
                continue
            r = g[a]
            if n_fixed > 0:
                for b in range(nv):
                    if fixed[b]:
                        r -= (H[a, b] if b <= a else H[b, a]) * dq[b]
                for b in range(a):
                    A[a, b] = 0.0 if fixed[b] else H[a, b]
            else:
                for b in range(a):
                    A[a, b] = H[a, b]
            rhs[a] = r
            A[a, a] = H[a, a] + lam
        if not tree_ldl_solve(A, dofs.dof_parent, rhs, dq):
            return False
        changed = False
        for a in range(nv):
            qa = dof_qadr[a]
            if qa < 0 or fixed[a]:
                continue
            v = q[qa] + dq[a]
            if v > dof_hi[a]:
                dq[a] = dof_hi[a] - q[qa]
            elif v < dof_lo[a]:
                dq[a] = dof_lo[a] - q[qa]
            else:
                continue
            fixed[a] = True
            n_fixed += 1
            changed = True
        if not changed:
            break
    return True


@njit(cache=True)
def integrate(q, dq, model, out):
    """out = q (+) dq: MuJoCo's mj_integratePos (dt = 1), then hinges clipped to ``model.dofs``' limits."""
    tree = model.tree
    jnt_type, jnt_qadr, jnt_dadr = tree.jnt_type, tree.jnt_qadr, tree.jnt_dadr
    dof_lo, dof_hi = model.dofs.dof_lo, model.dofs.dof_hi
    for i in range(q.shape[0]):
        out[i] = q[i]
    for j in range(jnt_type.shape[0]):
        a = jnt_qadr[j]
        d = jnt_dadr[j]
        if jnt_type[j] == FREE:
            for i in range(3):
                out[a + i] = q[a + i] + dq[d + i]
            wx = dq[d + 3]
            wy = dq[d + 4]
            wz = dq[d + 5]
            ang = np.sqrt(wx * wx + wy * wy + wz * wz)
            if ang > 1e-15:
                s = np.sin(0.5 * ang) / ang
                c = np.cos(0.5 * ang)
                rx, ry, rz = s * wx, s * wy, s * wz
                w0, x0, y0, z0 = q[a + 3], q[a + 4], q[a + 5], q[a + 6]
                w1 = w0 * c - x0 * rx - y0 * ry - z0 * rz
                x1 = w0 * rx + x0 * c + y0 * rz - z0 * ry
                y1 = w0 * ry - x0 * rz + y0 * c + z0 * rx
                z1 = w0 * rz + x0 * ry - y0 * rx + z0 * c
            else:
                w1, x1, y1, z1 = q[a + 3], q[a + 4], q[a + 5], q[a + 6]
            n = np.sqrt(w1 * w1 + x1 * x1 + y1 * y1 + z1 * z1)
            out[a + 3] = w1 / n
            out[a + 4] = x1 / n
            out[a + 5] = y1 / n
            out[a + 6] = z1 / n
        else:
            v = q[a] + dq[d]
            if v > dof_hi[d]:
                v = dof_hi[d]
            elif v < dof_lo[d]:
                v = dof_lo[d]
            out[a] = v


# --------------------------------------------------------------------------- closed-form start
@njit(cache=True)
def _mat_to_quat(R, q, a):
    """Unit quaternion (w, x, y, z) of rotation matrix R (3, 3), written to q[a:a + 4] (Shepperd)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    n = np.sqrt(w * w + x * x + y * y + z * z)
    q[a] = w / n
    q[a + 1] = x / n
    q[a + 2] = y / n
    q[a + 3] = z / n


@njit(cache=True)
def _local_unit(target, i, j, xmat, b, side, out):
    """Unit vector target[j] - target[i] in the frame of body b, y scaled by side; False if degenerate."""
    dx = target[j, 0] - target[i, 0]
    dy = target[j, 1] - target[i, 1]
    dz = target[j, 2] - target[i, 2]
    for k in range(3):
        out[k] = xmat[b, 0, k] * dx + xmat[b, 1, k] * dy + xmat[b, 2, k] * dz
    out[1] *= side
    n = np.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2])
    if n < 1e-9:
        return False
    for k in range(3):
        out[k] /= n
    return True


@njit(cache=True)
def _clip(v, lo, hi):
    return min(max(v, lo), hi)


@njit(cache=True)
def _wrap(a):
    """Angle in (-pi, pi]."""
    while a > np.pi:
        a -= 2.0 * np.pi
    while a <= -np.pi:
        a += 2.0 * np.pi
    return a


@njit(cache=True)
def _violation(v, lo, hi):
    return max(lo - v, 0.0) + max(v - hi, 0.0)


@njit(cache=True)
def seed_pose(q, target, w, model, xmat, d, f):
    """Closed-form start pose from the targets of one frame (the conventions of models/humanoid.xml).

    q (nq,) is changed in place. Root: position = mid-hip, orientation = the
    trunk frame (z along mid-hip -> NECK, y along R_HIP -> L_HIP), waist hinges
    0. Each limb whose middle joint pulls: swing and lift point the upper
    segment at it, and if its end joint pulls too, the bend and twist put the
    lower segment through it; the head: neck bend and side. Joints the frame
    does not weigh keep their angles; every hinge is clipped to its limits
    (``model.dofs.qlo`` / ``qhi``). The index tables are ``model.seed`` (`Seed`).

    xmat : (nb, 3, 3) world frames at the seeded root (the caller runs fk_frame
    in between: see `solve_sequence`); d, f : (3,) scratch.
    """
    root, limbs, limb_side, neck = model.seed.root, model.seed.limbs, model.seed.limb_side, model.seed.neck
    qlo, qhi = model.dofs.qlo, model.dofs.qhi
    for i in range(4, 7):
        q[root[i]] = _clip(0.0, qlo[root[i]], qhi[root[i]])
    nl = limbs.shape[0]
    for k in range(nl):
        rs, ms, es, pb = limbs[k, 0], limbs[k, 1], limbs[k, 2], limbs[k, 3]
        a_sw, a_li, a_tw, a_be = limbs[k, 4], limbs[k, 5], limbs[k, 6], limbs[k, 7]
        bend_sign = float(limbs[k, 8])
        if w[ms] <= 0.0 or w[rs] <= 0.0:
            continue
        if not _local_unit(target, rs, ms, xmat, pb, limb_side[k], d):
            continue
        # d = (sin sw cos l, sin l, -cos sw cos l); two branches (sw, l) and (sw + pi, pi - l)
        li1 = np.arcsin(_clip(d[1], -1.0, 1.0))
        sw1 = np.arctan2(d[0], -d[2]) if abs(np.cos(li1)) > 1e-6 else q[a_sw]
        sw2 = _wrap(sw1 + np.pi)
        li2 = _wrap(np.pi - li1)
        v1 = _violation(sw1, qlo[a_sw], qhi[a_sw]) + _violation(li1, qlo[a_li], qhi[a_li])
        v2 = _violation(sw2, qlo[a_sw], qhi[a_sw]) + _violation(li2, qlo[a_li], qhi[a_li])
        sw, li = (sw1, li1) if v1 <= v2 else (sw2, li2)
        sw = _clip(sw, qlo[a_sw], qhi[a_sw])
        li = _clip(li, qlo[a_li], qhi[a_li])
        q[a_sw] = sw
        q[a_li] = li
        if w[es] <= 0.0 or not _local_unit(target, ms, es, xmat, pb, limb_side[k], f):
            continue
        # lower segment in the frame after swing and lift: R^T f with R = Ry(-sw) Rx(li)
        cs, ss, cl, sl = np.cos(sw), np.sin(sw), np.cos(li), np.sin(li)
        fx = cs * f[0] + ss * f[2]                      # Ry(sw) f
        fz = -ss * f[0] + cs * f[2]
        fy = f[1]
        gy = cl * fy + sl * fz                          # Rx(-li)
        gz = -sl * fy + cl * fz
        gx = fx
        bend = np.arccos(_clip(-gz, -1.0, 1.0))         # angle between the segments
        q[a_be] = _clip(bend, qlo[a_be], qhi[a_be])
        if np.sin(bend) > 0.1:
            tw = np.arctan2(bend_sign * gy, bend_sign * gx)
            q[a_tw] = _clip(tw, qlo[a_tw], qhi[a_tw])
    ns, hs, pb, a_be, a_si = neck[0], neck[1], neck[2], neck[3], neck[4]
    if w[hs] > 0.0 and w[ns] > 0.0 and _local_unit(target, ns, hs, xmat, pb, 1.0, d):
        # head direction = (sin b cos s, sin s, cos b cos s)
        q[a_si] = _clip(np.arcsin(_clip(d[1], -1.0, 1.0)), qlo[a_si], qhi[a_si])
        q[a_be] = _clip(np.arctan2(d[0], d[2]), qlo[a_be], qhi[a_be])


@njit(cache=True)
def seed_root(q, target, w, model, R):
    """Root of q (in place) at the recorded hips: position mid-hip, orientation the trunk frame.

    The sites and the root's qpos address are ``model.seed.root``. Needs both
    hips and the neck weighted; returns False (q untouched) otherwise or when
    degenerate. R : (3, 3) scratch.
    """
    root = model.seed.root
    lh, rh, nk, a = root[0], root[1], root[2], root[3]
    if w[lh] <= 0.0 or w[rh] <= 0.0 or w[nk] <= 0.0:
        return False
    mid = 0.5 * (target[lh] + target[rh])
    z = target[nk] - mid
    y = target[lh] - target[rh]
    nz = np.sqrt(z[0] * z[0] + z[1] * z[1] + z[2] * z[2])
    if nz < 1e-6:
        return False
    z /= nz
    y -= (y[0] * z[0] + y[1] * z[1] + y[2] * z[2]) * z
    ny = np.sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2])
    if ny < 1e-6:
        return False
    y /= ny
    x = np.empty(3)
    x[0] = y[1] * z[2] - y[2] * z[1]
    x[1] = y[2] * z[0] - y[0] * z[2]
    x[2] = y[0] * z[1] - y[1] * z[0]
    for i in range(3):
        R[i, 0] = x[i]
        R[i, 1] = y[i]
        R[i, 2] = z[i]
        q[a + i] = mid[i]
    _mat_to_quat(R, q, a + 3)
    return True


# --------------------------------------------------------------------------- solver
@njit(cache=True)
def _lm(q, target, w, q_prev, smooth, n_it, damping, tol, model, pose, work, best_sites):
    """Levenberg-Marquardt from q (improved in place); best_sites (ns, 3) gets the sites at the result.

    pose (`Pose`) and work (`Work`) are scratch. Returns (cost, iterations):
    cost = sum of w |target - site|^2 at the result.
    """
    cols, col_dof, H, g, H1, g1 = work.cols, work.col_dof, work.H, work.g, work.H1, work.g1
    A, rhs, dq, fixed, q_try = work.A, work.rhs, work.dq, work.fixed, work.q_try
    sites = pose.sites
    nq = q.shape[0]
    nv = model.dofs.dof_qadr.shape[0]
    ns = model.sites.site_body.shape[0]
    fk_frame(q, model, pose)
    cost = normal_equations(target, w, q, q_prev, smooth, model, pose, cols, col_dof, H, g)
    for s in range(ns):
        for i in range(3):
            best_sites[s, i] = sites[s, i]
    lam = damping
    done = 0
    for it in range(n_it):
        done = it + 1
        for a in range(nv):
            dq[a] = 0.0
        if not limited_step(H, g, lam, q, model, A, rhs, dq, fixed):
            lam *= 10.0
            continue
        integrate(q, dq, model, q_try)
        fk_frame(q_try, model, pose)
        cost_try = normal_equations(target, w, q_try, q_prev, smooth, model, pose, cols, col_dof, H1, g1)
        step = 0.0
        for a in range(nv):
            step = max(step, abs(dq[a]))
        if cost_try <= cost:
            for i in range(nq):
                q[i] = q_try[i]
            for a in range(nv):
                g[a] = g1[a]
                for b in range(a + 1):
                    H[a, b] = H1[a, b]
            for s in range(ns):
                for i in range(3):
                    best_sites[s, i] = sites[s, i]
            cost = cost_try
            lam = max(0.3 * lam, damping)
        else:
            lam *= 10.0     # rejected: H and g still describe q
        if step < tol:
            break
    return cost, done


@njit(cache=True)
def _worst(target, best_sites, w):
    """Largest |target - site| over the joints that pull."""
    worst = 0.0
    for s in range(best_sites.shape[0]):
        if w[s] > 0.0:
            dx = target[s, 0] - best_sites[s, 0]
            dy = target[s, 1] - best_sites[s, 1]
            dz = target[s, 2] - best_sites[s, 2]
            worst = max(worst, np.sqrt(dx * dx + dy * dy + dz * dz))
    return worst


@njit(cache=True)
def solve_sequence(targets, weights, q_init, options, model, qpos_out, resid_out, iters_out, reseeded_out):
    """Levenberg-Marquardt inverse kinematics of every frame, warm started from the previous one.

    Parameters
    ----------
    targets : (T, ns, 3) site targets (world, m). weights : (T, ns), >= 0 (0 = the joint does not pull).
    q_init : (nq,) start of frame 0 before seeding (hinges within limits).
    options : `SolveOptions`
        first_iters, iters : maximum iterations for frame 0 (and a re-seeded frame) and for the others.
        damping : Levenberg-Marquardt lambda and its floor (it grows tenfold on a rejected step).
        tol : a frame stops when the largest step component (m or rad) falls below it.
        reseed_above : when a warm-started frame ends with a pulling joint farther than this (m) from
        its target, the frame is solved again from `seed_pose` and the better solution kept.
        smooth : weight (m^2 / rad^2) of the hinges' squared change from the previous frame's solution
        in the cost (not on frame 0): it steadies angles the joints barely determine.
    model : `IKModel`
        The kinematic tree (``model.tree``, ``model.sites``), the dofs' limits and parents
        (``model.dofs``) and the seed's tables (``model.seed``, see `seed_pose`).
    qpos_out : (T, nq), resid_out : (T, ns) |target - site| (m) at the solution, for every joint
    whatever its weight; iters_out : (T,) int64 iterations run; reseeded_out : (T,) bool, the
    seeded solve won.

    Frame 0 starts from q_init with the root and limbs seeded from its targets.
    """
    first_iters, iters, damping, tol = options.first_iters, options.iters, options.damping, options.tol
    reseed_above, smooth = options.reseed_above, options.smooth
    T = targets.shape[0]
    ns = model.sites.site_body.shape[0]
    nq = q_init.shape[0]
    pose = new_pose(model)
    work = new_work(model)
    best_sites = np.zeros((ns, 3))
    best2 = np.zeros((ns, 3))
    d = np.zeros(3)
    f = np.zeros(3)
    q = q_init.copy()
    q_prev = q_init.copy()
    q2 = np.zeros(nq)
    for t in range(T):
        target = targets[t]
        w = weights[t]
        seeded = False
        mu = smooth if t > 0 else 0.0
        for i in range(nq):
            q_prev[i] = q[i]
        if t > 0:
            cost, done = _lm(q, target, w, q_prev, mu, iters, damping, tol, model, pose, work, best_sites)
            seed = _worst(target, best_sites, w) > reseed_above
        else:
            cost, done = np.inf, 0
            seed = True
        if seed:
            for i in range(nq):
                q2[i] = q[i]
            seed_root(q2, target, w, model, pose.rloc)
            fk_frame(q2, model, pose)
            seed_pose(q2, target, w, model, pose.xmat, d, f)
            cost2, done2 = _lm(q2, target, w, q_prev, mu, first_iters, damping, tol, model, pose, work, best2)
            done += done2
            if cost2 < cost:
                seeded = True
                for i in range(nq):
                    q[i] = q2[i]
                for s in range(ns):
                    for i in range(3):
                        best_sites[s, i] = best2[s, i]
        for i in range(nq):
            qpos_out[t, i] = q[i]
        for s in range(ns):
            dx = target[s, 0] - best_sites[s, 0]
            dy = target[s, 1] - best_sites[s, 1]
            dz = target[s, 2] - best_sites[s, 2]
            resid_out[t, s] = np.sqrt(dx * dx + dy * dy + dz * dz)
        iters_out[t] = done
        reseeded_out[t] = seeded
