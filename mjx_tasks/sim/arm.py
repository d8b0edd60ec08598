"""Kinematics and dynamics of the robot's own kinematic tree, in JAX, straight from qpos / qvel.

robosuite's OSC reads, at every 2 ms substep and after a fresh `mj_forward`: the end-effector site
pose, its Jacobian, the joint-space mass matrix of the arm and `qfrc_bias` (gravity + Coriolis). The
robot is a fixed-base tree of ~15 bodies, so these are cheap to compute here exactly, with no second
physics forward pass per substep. `tests/sim/test_arm.py` checks every quantity against CPU MuJoCo.

Conventions follow MuJoCo's `mj_kinematics`: body frame = parent frame * (body_pos, body_quat); a hinge
rotates the body about its axis through the joint anchor by (q - qpos0); a slide translates along it.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

HINGE, SLIDE = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)


def _quat_mat(q: np.ndarray) -> np.ndarray:
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(q, dtype=np.float64))
    return out.reshape(3, 3)


@dataclass(frozen=True, eq=False)
class ArmModel:
    """Static description of the robot subtree: bodies in topological order, each with <= 1 joint."""
    parent: tuple[int, ...]          # index into these bodies, -1 = the fixed root frame
    root_pos: np.ndarray             # world pose of the fixed root frame (the robot base link)
    root_mat: np.ndarray
    body_pos: np.ndarray             # [nb, 3] offset in the parent frame
    body_mat: np.ndarray             # [nb, 3, 3]
    ipos: np.ndarray                 # [nb, 3] centre of mass in the body frame
    imat: np.ndarray                 # [nb, 3, 3] principal inertia frame
    mass: np.ndarray                 # [nb]
    inertia: np.ndarray              # [nb, 3] principal moments
    jtype: tuple[int, ...]           # per body: HINGE, SLIDE or -1 (welded)
    jdof: tuple[int, ...]            # per body: column of its dof in the robot's dof vector, or -1
    jaxis: np.ndarray                # [nb, 3] joint axis in the body frame
    jpos: np.ndarray                 # [nb, 3] joint anchor in the body frame
    qpos0: np.ndarray                # [ndof]
    armature: np.ndarray             # [ndof]
    ancestors: np.ndarray            # [nb, ndof] 1 where dof moves the body
    site_body: int
    site_pos: np.ndarray
    site_mat: np.ndarray
    gravity: np.ndarray
    qpos_adr: np.ndarray             # [ndof] addresses into the full model's qpos
    dof_adr: np.ndarray              # [ndof] addresses into qvel

    @property
    def ndof(self) -> int:
        return len(self.qpos0)


def build(m: mujoco.MjModel, joint_names: list[str], site_name: str) -> ArmModel:
    """The subtree that `joint_names` move (arm + gripper fingers), rooted at its fixed parent body."""
    jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in joint_names]
    if min(jids) < 0:
        raise ValueError(f"joint {joint_names[jids.index(min(jids))]!r} not in the model")
    first = int(m.jnt_bodyid[jids[0]])
    root = int(m.body_parentid[first])
    # Every body below `root`'s child `first`, in MuJoCo's (topological) order.
    bodies = [b for b in range(m.nbody) if _is_descendant(m, b, first)]
    index = {b: i for i, b in enumerate(bodies)}
    dof_of_joint = {j: k for k, j in enumerate(jids)}
    jtype, jdof, jaxis, jpos = [], [], np.zeros((len(bodies), 3)), np.zeros((len(bodies), 3))
    for i, b in enumerate(bodies):
        if m.body_jntnum[b] > 1:
            raise ValueError(f"body {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b)} has several joints")
        if m.body_jntnum[b] == 1:
            j = int(m.body_jntadr[b])
            if j not in dof_of_joint:
                raise ValueError(f"joint {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)} moves the robot "
                                 "subtree but is not in joint_names")
            jtype.append(int(m.jnt_type[j]))
            jdof.append(dof_of_joint[j])
            jaxis[i], jpos[i] = m.jnt_axis[j], m.jnt_pos[j]
        else:
            jtype.append(-1)
            jdof.append(-1)
    parent = tuple(index.get(int(m.body_parentid[b]), -1) for b in bodies)
    anc = np.zeros((len(bodies), len(jids)))
    for i in range(len(bodies)):
        k = i
        while k >= 0:
            if jdof[k] >= 0:
                anc[i, jdof[k]] = 1.0
            k = parent[k]
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)  # the root is welded to the world, so any qpos gives its pose
    sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, site_name)
    if sid < 0:
        raise ValueError(f"site {site_name!r} not in the model")
    if int(m.site_bodyid[sid]) not in index:
        raise ValueError(f"site {site_name!r} is not on the robot subtree")
    return ArmModel(
        parent=parent, root_pos=d.xpos[root].copy(), root_mat=d.xmat[root].reshape(3, 3).copy(),
        body_pos=m.body_pos[bodies].copy(), body_mat=np.stack([_quat_mat(m.body_quat[b]) for b in bodies]),
        ipos=m.body_ipos[bodies].copy(), imat=np.stack([_quat_mat(m.body_iquat[b]) for b in bodies]),
        mass=m.body_mass[bodies].copy(), inertia=m.body_inertia[bodies].copy(),
        jtype=tuple(jtype), jdof=tuple(jdof), jaxis=jaxis, jpos=jpos,
        qpos0=m.qpos0[m.jnt_qposadr[jids]].copy(), armature=m.dof_armature[m.jnt_dofadr[jids]].copy(),
        ancestors=anc, site_body=index[int(m.site_bodyid[sid])], site_pos=m.site_pos[sid].copy(),
        site_mat=_quat_mat(m.site_quat[sid]), gravity=m.opt.gravity.copy(),
        qpos_adr=m.jnt_qposadr[jids].astype(np.int32), dof_adr=m.jnt_dofadr[jids].astype(np.int32),
    )


def _is_descendant(m: mujoco.MjModel, b: int, root: int) -> bool:
    while b != 0:
        if b == root:
            return True
        b = int(m.body_parentid[b])
    return root == 0


def _rotation(axis: jax.Array, angle: jax.Array) -> jax.Array:
    """Rodrigues; `axis` is a unit vector."""
    k = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


def forward_kinematics(arm: ArmModel, q: jax.Array):
    """World (pos [nb, 3], rot [nb, 3, 3], joint axis [nb, 3], joint anchor [nb, 3]) of every body."""
    dt = q.dtype
    pos, rot, axes, anchors = [], [], [], []
    for i, p in enumerate(arm.parent):
        ppos = jnp.asarray(arm.root_pos, dt) if p < 0 else pos[p]
        prot = jnp.asarray(arm.root_mat, dt) if p < 0 else rot[p]
        x = ppos + prot @ jnp.asarray(arm.body_pos[i], dt)
        r = prot @ jnp.asarray(arm.body_mat[i], dt)
        axis = r @ jnp.asarray(arm.jaxis[i], dt)
        anchor = x + r @ jnp.asarray(arm.jpos[i], dt)
        if arm.jtype[i] == HINGE:
            angle = q[arm.jdof[i]] - arm.qpos0[arm.jdof[i]]
            r = r @ _rotation(jnp.asarray(arm.jaxis[i], dt), angle)
            x = anchor - r @ jnp.asarray(arm.jpos[i], dt)
        elif arm.jtype[i] == SLIDE:
            x = x + axis * (q[arm.jdof[i]] - arm.qpos0[arm.jdof[i]])
        pos.append(x)
        rot.append(r)
        axes.append(axis)
        anchors.append(anchor)
    return jnp.stack(pos), jnp.stack(rot), jnp.stack(axes), jnp.stack(anchors)


def _point_jacobians(arm: ArmModel, points: jax.Array, bodies: np.ndarray, axes, anchors):
    """(jacp, jacr) [npoints, 3, ndof] of world points fixed to `bodies`."""
    n = arm.ndof
    dof_body = np.zeros(n, dtype=np.int32)
    is_hinge = np.zeros(n)
    for i, k in enumerate(arm.jdof):
        if k >= 0:
            dof_body[k] = i
            is_hinge[k] = 1.0 if arm.jtype[i] == HINGE else 0.0
    ax, an = axes[dof_body], anchors[dof_body]                       # [ndof, 3]
    lever = points[:, None, :] - an[None]                             # [np, ndof, 3]
    hinge_lin = jnp.cross(ax[None], lever)                            # [np, ndof, 3]
    lin = jnp.where(is_hinge[None, :, None] > 0, hinge_lin, ax[None])
    ang = jnp.broadcast_to(ax[None] * is_hinge[None, :, None], lin.shape)
    mask = jnp.asarray(arm.ancestors[bodies], points.dtype)[:, :, None]
    return jnp.swapaxes(lin * mask, 1, 2), jnp.swapaxes(ang * mask, 1, 2)


def _com_terms(arm: ArmModel, q: jax.Array):
    pos, rot, axes, anchors = forward_kinematics(arm, q)
    dt = q.dtype
    com = pos + jnp.einsum("bij,bj->bi", rot, jnp.asarray(arm.ipos, dt))
    irot = rot @ jnp.asarray(arm.imat, dt)
    inertia_w = jnp.einsum("bij,bj,bkj->bik", irot, jnp.asarray(arm.inertia, dt), irot)
    jp, jr = _point_jacobians(arm, com, np.arange(len(arm.parent)), axes, anchors)
    return com, inertia_w, jp, jr


def mass_matrix(arm: ArmModel, q: jax.Array) -> jax.Array:
    """Joint-space inertia [ndof, ndof] of the robot subtree, armature included (as MuJoCo's qM)."""
    _, inertia_w, jp, jr = _com_terms(arm, q)
    m = jnp.asarray(arm.mass, q.dtype)
    M = jnp.einsum("b,bxi,bxj->ij", m, jp, jp) + jnp.einsum("bxi,bxy,byj->ij", jr, inertia_w, jr)
    return M + jnp.diag(jnp.asarray(arm.armature, q.dtype))


def bias_force(arm: ArmModel, q: jax.Array, qd: jax.Array) -> jax.Array:
    """MuJoCo's qfrc_bias on the robot dofs (Coriolis/centrifugal + gravity): recursive Newton-Euler with
    zero joint accelerations, in spatial vectors expressed at the world origin (motion (w, v_O), force
    (n_O, f)); gravity enters as the root's acceleration."""
    pos, rot, axes, anchors = forward_kinematics(arm, q)
    dt = q.dtype
    com = pos + jnp.einsum("bij,bj->bi", rot, jnp.asarray(arm.ipos, dt))
    irot = rot @ jnp.asarray(arm.imat, dt)
    inertia_w = jnp.einsum("bij,bj,bkj->bik", irot, jnp.asarray(arm.inertia, dt), irot)
    mass = jnp.asarray(arm.mass, dt)

    def inertia_times(b, w, v):  # spatial inertia of body b (at the origin) times motion (w, v)
        f = mass[b] * (v + jnp.cross(w, com[b]))
        return inertia_w[b] @ w + jnp.cross(com[b], f), f

    zero = jnp.zeros(3, dt)
    root_acc = -jnp.asarray(arm.gravity, dt)
    vel, acc, force, subspace = [], [], [], []
    for i, p in enumerate(arm.parent):
        wp, vp = (zero, zero) if p < 0 else vel[p]
        ap_w, ap_v = (zero, root_acc) if p < 0 else acc[p]
        if arm.jtype[i] == HINGE:
            s_w, s_v = axes[i], jnp.cross(anchors[i], axes[i])
        elif arm.jtype[i] == SLIDE:
            s_w, s_v = zero, axes[i]
        else:
            s_w = s_v = None
        if s_w is None:
            w, v, aw, av = wp, vp, ap_w, ap_v
        else:
            qdi = qd[arm.jdof[i]]
            jw, jv = s_w * qdi, s_v * qdi
            w, v = wp + jw, vp + jv
            aw = ap_w + jnp.cross(w, jw)                       # v_i x_m (S qd)
            av = ap_v + jnp.cross(w, jv) + jnp.cross(v, jw)
        hn, hf = inertia_times(i, w, v)
        an, af = inertia_times(i, aw, av)
        n = an + jnp.cross(w, hn) + jnp.cross(v, hf)            # I a + v x_f (I v)
        f = af + jnp.cross(w, hf)
        vel.append((w, v))
        acc.append((aw, av))
        force.append([n, f])
        subspace.append((s_w, s_v))
    tau = [None] * arm.ndof
    for i in reversed(range(len(arm.parent))):
        n, f = force[i]
        if subspace[i][0] is not None:
            tau[arm.jdof[i]] = subspace[i][0] @ n + subspace[i][1] @ f
        p = arm.parent[i]
        if p >= 0:
            force[p][0] = force[p][0] + n
            force[p][1] = force[p][1] + f
    return jnp.stack(tau)


def site_frame(arm: ArmModel, q: jax.Array):
    """(pos [3], rot [3, 3], jacp [3, ndof], jacr [3, ndof]) of the end-effector site."""
    pos, rot, axes, anchors = forward_kinematics(arm, q)
    b = arm.site_body
    p = pos[b] + rot[b] @ jnp.asarray(arm.site_pos, q.dtype)
    r = rot[b] @ jnp.asarray(arm.site_mat, q.dtype)
    jp, jr = _point_jacobians(arm, p[None], np.array([b]), axes, anchors)
    return p, r, jp[0], jr[0]
