"""Numba kernels for inverse kinematics (used by `harsim.retarget`).

The kinematic tree is the flat-array form of `harsim.body.KinematicTree`
(see `harsim._fk_kernels.fk_sites`, whose rotation helpers these kernels
reuse), plus per joint its first velocity index (``jnt_dadr``) and body, per
site the joints on its path to the root (``chain_start``, ``chain_len``,
``chain_jnt``) and per dof its qpos address, limits and parent dof. Velocity
coordinates follow MuJoCo: a free joint has 6 dofs (linear velocity in the
world frame, then angular velocity in the body frame), a hinge or slide 1.
Ball joints are not supported (the humanoid has none).

Per frame, `solve_sequence` runs Levenberg-Marquardt on the confidence-weighted
site residuals: H = J^T W J + lambda I (nv x nv) solved by an LDL factorisation
that follows the tree (every site's Jacobian lives on one chain of dofs, so H
has the sparsity of MuJoCo's mass matrix and no fill-in), the step projected
onto the hinge limits (a hinge that would leave its range is fixed at the
limit and the rest solved again), MuJoCo's position integration (quaternion
times exp of the body-frame rotation) and the usual accept / reject of the
step with lambda divided / multiplied. `seed_root` and `seed_pose` give a
closed-form start from one frame's joints (the axis conventions of
models/humanoid.xml, checked by `harsim.retarget.IKTree`).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ._fk_kernels import FREE, HINGE, SLIDE, axis_angle_to_mat, matmul_inplace, quat_to_mat, place_body


@njit(cache=True)
def fk_frame(q, parent, body_pos, body_mat, jnt_start, jnt_count, jnt_type, jnt_axis, jnt_pos,
             jnt_qadr, qpos0, site_body, site_pos, xpos, xmat, janchor, jaxis, sites, rloc, tmp):
    """Forward kinematics of one configuration, with the world anchor and axis of every joint.

    q : (nq,). Outputs, written in place: xpos (nb, 3), xmat (nb, 3, 3),
    janchor (nj, 3), jaxis (nj, 3) (world; for a free joint the body origin and
    unused), sites (ns, 3). rloc, tmp : (3, 3) scratch.
    """
    nb = parent.shape[0]
    for b in range(nb):
        j0 = jnt_start[b]
        nj = jnt_count[b]
        if nj == 1 and jnt_type[j0] == FREE:
            a = jnt_qadr[j0]
            for i in range(3):
                xpos[b, i] = q[a + i]
                janchor[j0, i] = q[a + i]
                jaxis[j0, i] = 0.0
            quat_to_mat(q[a + 3], q[a + 4], q[a + 5], q[a + 6], xmat[b])
            continue
        place_body(b, parent[b], body_pos, body_mat, xpos, xmat)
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
    for s in range(site_body.shape[0]):
        b = site_body[s]
        for i in range(3):
            sites[s, i] = (xpos[b, i] + xmat[b, i, 0] * site_pos[s, 0] + xmat[b, i, 1] * site_pos[s, 1]
                           + xmat[b, i, 2] * site_pos[s, 2])


@njit(cache=True)
def site_columns(s, chain_start, chain_len, chain_jnt, jnt_type, jnt_dadr, xpos, xmat, janchor, jaxis,
                 jnt_body, sites, cols, dofs):
    """Non-zero columns of the translational Jacobian of site ``s``.

    Writes cols[k] (3,) = d site / d qvel[dofs[k]] for k < n and returns n.
    cols : (maxcols, 3), dofs : (maxcols,) int64.
    """
    n = 0
    for c in range(chain_start[s], chain_start[s] + chain_len[s]):
        j = chain_jnt[c]
        d = jnt_dadr[j]
        jt = jnt_type[j]
        if jt == FREE:
            b = jnt_body[j]
            rx = sites[s, 0] - xpos[b, 0]
            ry = sites[s, 1] - xpos[b, 1]
            rz = sites[s, 2] - xpos[b, 2]
            for k in range(3):
                cols[n, 0] = 0.0
                cols[n, 1] = 0.0
                cols[n, 2] = 0.0
                cols[n, k] = 1.0
                dofs[n] = d + k
                n += 1
            for k in range(3):
                ax = xmat[b, 0, k]
                ay = xmat[b, 1, k]
                az = xmat[b, 2, k]
                cols[n, 0] = ay * rz - az * ry
                cols[n, 1] = az * rx - ax * rz
                cols[n, 2] = ax * ry - ay * rx
                dofs[n] = d + 3 + k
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
            dofs[n] = d
            n += 1
        else:  # SLIDE
            cols[n, 0] = jaxis[j, 0]
            cols[n, 1] = jaxis[j, 1]
            cols[n, 2] = jaxis[j, 2]
            dofs[n] = d
            n += 1
    return n


@njit(cache=True)
def site_jacobians(q, parent, body_pos, body_mat, jnt_start, jnt_count, jnt_type, jnt_axis, jnt_pos,
                   jnt_qadr, jnt_dadr, jnt_body, qpos0, site_body, site_pos, chain_start, chain_len,
                   chain_jnt, nv, out):
    """Dense translational Jacobians out (ns, 3, nv) of every site at q (nq,); for tests and tools."""
    nb = parent.shape[0]
    nj = jnt_type.shape[0]
    ns = site_body.shape[0]
    xpos = np.zeros((nb, 3))
    xmat = np.zeros((nb, 3, 3))
    janchor = np.zeros((nj, 3))
    jaxis = np.zeros((nj, 3))
    sites = np.zeros((ns, 3))
    rloc = np.zeros((3, 3))
    tmp = np.zeros((3, 3))
    cols = np.zeros((nv, 3))
    dofs = np.zeros(nv, dtype=np.int64)
    fk_frame(q, parent, body_pos, body_mat, jnt_start, jnt_count, jnt_type, jnt_axis, jnt_pos,
             jnt_qadr, qpos0, site_body, site_pos, xpos, xmat, janchor, jaxis, sites, rloc, tmp)
    out[:] = 0.0
    for s in range(ns):
        n = site_columns(s, chain_start, chain_len, chain_jnt, jnt_type, jnt_dadr, xpos, xmat, janchor,
                         jaxis, jnt_body, sites, cols, dofs)
        for k in range(n):
            for i in range(3):
                out[s, i, dofs[k]] = cols[k, i]


@njit(cache=True)
def normal_equations(sites, target, w, chain_start, chain_len, chain_jnt, jnt_type, jnt_dadr, xpos, xmat,
                     janchor, jaxis, jnt_body, cols, dofs, H, g, q, q_prev, smooth, dof_qadr):
    """Gauss-Newton normal equations of the frame's cost at q.

    cost = sum_s w_s |target_s - site_s|^2 + smooth * sum_hinges (q - q_prev)^2;
    H = J^T W J + smooth I_hinges (lower triangle), g = -1/2 d cost / d qvel.
    Returns the cost.
    """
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
        n = site_columns(s, chain_start, chain_len, chain_jnt, jnt_type, jnt_dadr, xpos, xmat, janchor,
                         jaxis, jnt_body, sites, cols, dofs)
        for k in range(n):
            dk = dofs[k]
            g[dk] += ws * (cols[k, 0] * ex + cols[k, 1] * ey + cols[k, 2] * ez)
            for m in range(n):
                dm = dofs[m]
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
def limited_step(H, g, lam, q, dof_qadr, dof_lo, dof_hi, dof_parent, A, rhs, dq, fixed):
    """The damped Gauss-Newton step dq (nv,) projected onto the hinge limits.

    Solves (H + lam I) dq = g (`tree_ldl_solve`); every dof whose value
    q[dof_qadr] + dq would leave [dof_lo, dof_hi] is fixed at the limit it
    crosses and the others are solved again with it (up to nv passes, usually
    one or two). Returns False if the system could not be factorised.
    """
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
        if not tree_ldl_solve(A, dof_parent, rhs, dq):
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
def integrate(q, dq, jnt_type, jnt_qadr, jnt_dadr, dof_qadr, dof_lo, dof_hi, out):
    """out = q (+) dq: MuJoCo's mj_integratePos (dt = 1), then hinges clipped to their limits."""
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
def seed_pose(q, target, w, root, limbs, limb_side, neck, qlo, qhi, xmat, d, f):
    """Closed-form start pose from the targets of one frame (the conventions of models/humanoid.xml).

    q (nq,) is changed in place. Root: position = mid-hip, orientation = the
    trunk frame (z along mid-hip -> NECK, y along R_HIP -> L_HIP), waist hinges
    0. Each limb whose middle joint pulls: swing and lift point the upper
    segment at it, and if its end joint pulls too, the bend and twist put the
    lower segment through it; the head: neck bend and side. Joints the frame
    does not weigh keep their angles; every hinge is clipped to its limits.

    root : int64 [l_hip site, r_hip site, neck site, root qadr, waist qadr x3].
    limbs : int64 (n, 9) [root site, middle site, end site, parent body, qadr of
    swing, lift, twist, bend, bend sign (+1 elbow: the lower segment flexes
    toward local +x, -1 knee: toward -x)]. limb_side : (n,) +1 left, -1 right
    (right-side axes are the mirror images of the left ones).
    neck : int64 [neck site, head site, parent body, qadr of bend, qadr of side].
    xmat : (nb, 3, 3) world frames at the seeded root (the caller runs fk_frame
    in between: see `solve_sequence`); d, f : (3,) scratch.
    """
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
def seed_root(q, target, w, root, R):
    """Root of q (in place) at the recorded hips: position mid-hip, orientation the trunk frame.

    Needs both hips and the neck weighted; returns False (q untouched) otherwise or when degenerate.
    R : (3, 3) scratch.
    """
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


@njit(cache=True)
def _lm(q, target, w, q_prev, smooth, n_it, damping, tol, parent, body_pos, body_mat, jnt_start, jnt_count, jnt_type,
        jnt_axis, jnt_pos, jnt_qadr, jnt_dadr, jnt_body, qpos0, site_body, site_pos, chain_start, chain_len,
        chain_jnt, dof_qadr, dof_lo, dof_hi, dof_parent, xpos, xmat, janchor, jaxis, sites, best_sites, rloc,
        tmp, cols, dofs, H, g, H1, g1, A, rhs, dq, fixed, q_try):
    """Levenberg-Marquardt from q (improved in place); best_sites gets the sites at the result.

    Returns (cost, iterations): cost = sum of w |target - site|^2 at the result.
    """
    nq = q.shape[0]
    nv = dof_qadr.shape[0]
    ns = site_body.shape[0]
    fk_frame(q, parent, body_pos, body_mat, jnt_start, jnt_count, jnt_type, jnt_axis, jnt_pos,
             jnt_qadr, qpos0, site_body, site_pos, xpos, xmat, janchor, jaxis, sites, rloc, tmp)
    cost = normal_equations(sites, target, w, chain_start, chain_len, chain_jnt, jnt_type, jnt_dadr,
                            xpos, xmat, janchor, jaxis, jnt_body, cols, dofs, H, g, q, q_prev, smooth, dof_qadr)
    for s in range(ns):
        for i in range(3):
            best_sites[s, i] = sites[s, i]
    lam = damping
    done = 0
    for it in range(n_it):
        done = it + 1
        for a in range(nv):
            dq[a] = 0.0
        if not limited_step(H, g, lam, q, dof_qadr, dof_lo, dof_hi, dof_parent, A, rhs, dq, fixed):
            lam *= 10.0
            continue
        integrate(q, dq, jnt_type, jnt_qadr, jnt_dadr, dof_qadr, dof_lo, dof_hi, q_try)
        fk_frame(q_try, parent, body_pos, body_mat, jnt_start, jnt_count, jnt_type, jnt_axis, jnt_pos,
                 jnt_qadr, qpos0, site_body, site_pos, xpos, xmat, janchor, jaxis, sites, rloc, tmp)
        cost_try = normal_equations(sites, target, w, chain_start, chain_len, chain_jnt, jnt_type,
                                    jnt_dadr, xpos, xmat, janchor, jaxis, jnt_body, cols, dofs, H1, g1,
                                    q_try, q_prev, smooth, dof_qadr)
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
def solve_sequence(targets, weights, q_init, first_iters, iters, damping, tol, reseed_above, smooth,
                   parent, body_pos, body_mat, jnt_start, jnt_count, jnt_type, jnt_axis, jnt_pos,
                   jnt_qadr, jnt_dadr, jnt_body, qpos0, site_body, site_pos, chain_start, chain_len,
                   chain_jnt, dof_qadr, dof_lo, dof_hi, dof_parent, qlo, qhi, root, limbs, limb_side, neck,
                   qpos_out, resid_out, iters_out, reseeded_out):
    """Levenberg-Marquardt inverse kinematics of every frame, warm started from the previous one.

    Parameters
    ----------
    targets : (T, ns, 3) site targets (world, m). weights : (T, ns), >= 0 (0 = the joint does not pull).
    q_init : (nq,) start of frame 0 before seeding (hinges within limits).
    first_iters, iters : maximum iterations for frame 0 (and a re-seeded frame) and for the others.
    damping : Levenberg-Marquardt lambda and its floor (it grows tenfold on a rejected step).
    tol : a frame stops when the largest step component (m or rad) falls below it.
    reseed_above : when a warm-started frame ends with a pulling joint farther than this (m) from
        its target, the frame is solved again from `seed_pose` and the better solution kept.
    smooth : weight (m^2 / rad^2) of the hinges' squared change from the previous frame's solution in
        the cost (not on frame 0): it steadies angles the joints barely determine.
    dof_qadr : (nv,) qpos index of a hinge dof, -1 for the root's six; dof_lo / dof_hi its limits;
    dof_parent : (nv,) parent dof (MuJoCo's dof_parentid);
    qlo / qhi : (nq,) the same per qpos (infinite for the root).
    root, limbs, limb_side, neck : see `seed_pose`.
    qpos_out : (T, nq), resid_out : (T, ns) |target - site| (m) at the solution, for every joint
    whatever its weight; iters_out : (T,) int64 iterations run; reseeded_out : (T,) bool, the
    seeded solve won.

    Frame 0 starts from q_init with the root and limbs seeded from its targets.
    """
    T = targets.shape[0]
    ns = site_body.shape[0]
    nb = parent.shape[0]
    nj = jnt_type.shape[0]
    nq = q_init.shape[0]
    nv = dof_qadr.shape[0]
    xpos = np.zeros((nb, 3))
    xmat = np.zeros((nb, 3, 3))
    janchor = np.zeros((nj, 3))
    jaxis = np.zeros((nj, 3))
    sites = np.zeros((ns, 3))
    best_sites = np.zeros((ns, 3))
    best2 = np.zeros((ns, 3))
    rloc = np.zeros((3, 3))
    tmp = np.zeros((3, 3))
    cols = np.zeros((nv, 3))
    dofs = np.zeros(nv, dtype=np.int64)
    H = np.zeros((nv, nv))
    g = np.zeros(nv)
    H1 = np.zeros((nv, nv))
    g1 = np.zeros(nv)
    A = np.zeros((nv, nv))
    rhs = np.zeros(nv)
    dq = np.zeros(nv)
    fixed = np.zeros(nv, dtype=np.bool_)
    d = np.zeros(3)
    f = np.zeros(3)
    q = q_init.copy()
    q_prev = q_init.copy()
    q2 = np.zeros(nq)
    q_try = np.zeros(nq)
    for t in range(T):
        target = targets[t]
        w = weights[t]
        seeded = False
        mu = smooth if t > 0 else 0.0
        for i in range(nq):
            q_prev[i] = q[i]
        if t > 0:
            cost, done = _lm(q, target, w, q_prev, mu, iters, damping, tol, parent, body_pos, body_mat, jnt_start,
                             jnt_count, jnt_type, jnt_axis, jnt_pos, jnt_qadr, jnt_dadr, jnt_body, qpos0,
                             site_body, site_pos, chain_start, chain_len, chain_jnt, dof_qadr, dof_lo, dof_hi,
                             dof_parent, xpos, xmat, janchor, jaxis, sites, best_sites, rloc, tmp, cols, dofs, H,
                             g, H1, g1, A, rhs, dq, fixed, q_try)
            seed = _worst(target, best_sites, w) > reseed_above
        else:
            cost, done = np.inf, 0
            seed = True
        if seed:
            for i in range(nq):
                q2[i] = q[i]
            seed_root(q2, target, w, root, rloc)
            fk_frame(q2, parent, body_pos, body_mat, jnt_start, jnt_count, jnt_type, jnt_axis, jnt_pos,
                     jnt_qadr, qpos0, site_body, site_pos, xpos, xmat, janchor, jaxis, sites, rloc, tmp)
            seed_pose(q2, target, w, root, limbs, limb_side, neck, qlo, qhi, xmat, d, f)
            cost2, done2 = _lm(q2, target, w, q_prev, mu, first_iters, damping, tol, parent, body_pos, body_mat,
                               jnt_start, jnt_count, jnt_type, jnt_axis, jnt_pos, jnt_qadr, jnt_dadr, jnt_body,
                               qpos0, site_body, site_pos, chain_start, chain_len, chain_jnt, dof_qadr, dof_lo,
                               dof_hi, dof_parent, xpos, xmat, janchor, jaxis, sites, best2, rloc, tmp, cols, dofs,
                               H, g, H1, g1, A, rhs, dq, fixed, q_try)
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
