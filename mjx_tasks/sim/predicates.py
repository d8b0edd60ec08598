"""BDDL goal predicates as JAX over MJX Data, with LIBERO's exact thresholds.

The export compiled each goal atom into a spec (mjx_tasks/assets/export.py); here the specs of all tasks of a
batch become one padded table (`GoalTable`), so worlds running different tasks of the same scene are
evaluated by the same code. Per atom, following LIBERO's object states:
- on_object(item, support): support.z <= item.z, contact(support, item), |xy(item) - xy(support)| < 3 cm
  (body frame origins, as LIBERO's `body_xpos`);
- on_site(item, region): LIBERO's `SiteObject.under`: d = R_site @ (item - site) (LIBERO multiplies by
  the site matrix itself, not its transpose), size_z - 5 mm < d_z < size_z + 10 cm, |d_xy| < size_xy,
  and contact(region's parent fixture, item) when the region has a parent;
- in_site(item, region): the point-in-box test of `SiteObject.in_box` with half extents |R_site @ size|
  and the floor lowered by 1 cm;
- joints: `q OP threshold` per joint, ANY joint for Open / TurnOn, ALL joints for Close / TurnOff.
Success is the AND of a task's atoms.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_tasks.sim.precision import full_f32

PAD, ON_OBJECT, ON_SITE, IN_SITE, JOINTS = 0, 1, 2, 3, 4
KINDS = {"on_object": ON_OBJECT, "on_site": ON_SITE, "in_site": IN_SITE, "joints": JOINTS}
OPS = {"lt": 0, "le": 1, "gt": 2, "ge": 3}


@dataclass(frozen=True, eq=False)
class GoalTable:
    """Padded per-task predicate arrays: tasks T, atoms A, joints J; contact groups G."""
    kind: np.ndarray        # [T, A] int
    item: np.ndarray        # [T, A] body id
    support: np.ndarray     # [T, A] body id (on_object)
    site: np.ndarray        # [T, A] site id (on_site / in_site)
    size: np.ndarray        # [T, A, 3]
    item_cells: np.ndarray  # [T, A, K] contact cells making up the item's geoms, -1 pad
    other_cells: np.ndarray  # [T, A, K] cells of the support (on_object) or region parent (on_site)
    jadr: np.ndarray        # [T, A, J] qpos address, -1 pad
    jop: np.ndarray         # [T, A, J]
    jthr: np.ndarray        # [T, A, J]
    jany: np.ndarray        # [T, A] bool
    geom_group: np.ndarray  # [ngeom] contact cell of every geom, -1 none
    num_groups: int


def build_table(m: mujoco.MjModel, task_specs: list[list[dict[str, Any]]]) -> GoalTable:
    def obj_id(kind, name):
        i = mujoco.mj_name2id(m, kind, name)
        if i < 0:
            raise ValueError(f"goal refers to {name!r}, which is not in the scene model")
        return i

    # Geom sets of the predicates can overlap (a fixture and one of its parts), so contacts are
    # tracked per "cell": geoms that belong to exactly the same sets. A set is a union of cells.
    sets: list[tuple[str, ...]] = []
    for specs in task_specs:
        for a in specs:
            for key in ("item_geoms", "support_geoms", "parent_geoms"):
                if a.get(key) is not None and tuple(sorted(a[key])) not in sets:
                    sets.append(tuple(sorted(a[key])))
    membership: dict[int, tuple[int, ...]] = {}
    for si, geoms in enumerate(sets):
        for g in geoms:
            gid = obj_id(mujoco.mjtObj.mjOBJ_GEOM, g)
            membership[gid] = membership.get(gid, ()) + (si,)
    cell_of_signature = {sig: c for c, sig in enumerate(sorted(set(membership.values())))}
    geom_group = np.full(m.ngeom, -1, np.int32)
    for gid, sig in membership.items():
        geom_group[gid] = cell_of_signature[sig]
    cells_of_set = [sorted({cell_of_signature[sig] for sig in cell_of_signature if si in sig})
                    for si in range(len(sets))]

    def cells(geoms):
        return [] if geoms is None else cells_of_set[sets.index(tuple(sorted(geoms)))]

    T = len(task_specs)
    A = max(1, max(len(s) for s in task_specs))
    J = max([1] + [len(a["joints"]) for s in task_specs for a in s if a["kind"] == "joints"])
    K = max([1] + [len(c) for c in cells_of_set])
    t = dict(kind=np.zeros((T, A), np.int32), item=np.zeros((T, A), np.int32), support=np.zeros((T, A), np.int32),
             site=np.zeros((T, A), np.int32), size=np.zeros((T, A, 3), np.float32),
             item_cells=np.full((T, A, K), -1, np.int32), other_cells=np.full((T, A, K), -1, np.int32),
             jadr=np.full((T, A, J), -1, np.int32), jop=np.zeros((T, A, J), np.int32),
             jthr=np.zeros((T, A, J), np.float32), jany=np.zeros((T, A), bool))
    B, S, JN = mujoco.mjtObj.mjOBJ_BODY, mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_JOINT
    for ti, specs in enumerate(task_specs):
        for ai, a in enumerate(specs):
            if a.get("kind") not in KINDS:
                raise ValueError(f"task {ti}: unknown goal predicate kind {a.get('kind')!r}; known: {list(KINDS)}")
            k = KINDS[a["kind"]]
            t["kind"][ti, ai] = k
            if k == ON_OBJECT:
                t["item"][ti, ai], t["support"][ti, ai] = obj_id(B, a["item"]), obj_id(B, a["support"])
                _put(t["item_cells"][ti, ai], cells(a["item_geoms"]))
                _put(t["other_cells"][ti, ai], cells(a["support_geoms"]))
            elif k in (ON_SITE, IN_SITE):
                t["item"][ti, ai], t["site"][ti, ai] = obj_id(B, a["item"]), obj_id(S, a["site"])
                t["size"][ti, ai] = a["size"]
                if k == ON_SITE:
                    _put(t["item_cells"][ti, ai], cells(a["item_geoms"]))
                    _put(t["other_cells"][ti, ai], cells(a["parent_geoms"]))
            else:
                t["jany"][ti, ai] = a["reduce"] == "any"
                for ji, j in enumerate(a["joints"]):
                    t["jadr"][ti, ai, ji] = m.jnt_qposadr[obj_id(JN, j["joint"])]
                    t["jop"][ti, ai, ji] = OPS[j["op"]]
                    t["jthr"][ti, ai, ji] = j["threshold"]
    return GoalTable(**t, geom_group=geom_group, num_groups=max(1, len(cell_of_signature)))


def _put(row: np.ndarray, values: list[int]) -> None:
    row[: len(values)] = values


def contact_pairs(table: GoalTable, geom: jax.Array, valid: jax.Array) -> jax.Array:
    """[G, G] bool: some valid contact joins a geom of group i with one of group j (symmetric)."""
    G = table.num_groups
    gg = jnp.asarray(table.geom_group)
    g1, g2 = gg[geom[:, 0]], gg[geom[:, 1]]
    ok = valid & (g1 >= 0) & (g2 >= 0)
    idx = jnp.where(ok, g1 * G + g2, G * G)  # invalid contacts land in a dropped overflow slot
    m = jnp.zeros(G * G + 1, bool).at[idx].set(True)[: G * G].reshape(G, G)
    return m | m.T


def batched_contact_pairs(table: GoalTable, geom: jax.Array, world: jax.Array, valid: jax.Array,
                          nworld: int) -> jax.Array:
    """[nworld, G, G] from one contact buffer shared by all worlds (MJX-warp's layout)."""
    G = table.num_groups
    gg = jnp.asarray(table.geom_group)
    g1, g2 = gg[geom[:, 0]], gg[geom[:, 1]]
    ok = valid & (g1 >= 0) & (g2 >= 0) & (world >= 0) & (world < nworld)
    idx = jnp.where(ok, (world * G + g1) * G + g2, nworld * G * G)
    m = jnp.zeros(nworld * G * G + 1, bool).at[idx].set(True)[:-1].reshape(nworld, G, G)
    return m | jnp.swapaxes(m, 1, 2)


def _compare(q, op, thr):
    return jnp.select([op == 0, op == 1, op == 2], [q < thr, q <= thr, q > thr], q >= thr)


@full_f32
def atoms(table: GoalTable, task: jax.Array, xpos: jax.Array, site_xpos: jax.Array, site_xmat: jax.Array,
          qpos: jax.Array, pairs: jax.Array) -> jax.Array:
    """[A] bool, one per goal atom of `task` (padding atoms are True)."""
    sel = lambda x: jnp.asarray(x)[task]  # noqa: E731
    kind, item, support, site, size = sel(table.kind), sel(table.item), sel(table.support), sel(table.site), sel(table.size)
    ic, oc = sel(table.item_cells), sel(table.other_cells)
    p_item, p_sup = xpos[item], xpos[support]
    s_pos, s_mat = site_xpos[site], site_xmat[site].reshape(-1, 3, 3)

    def touching(a, b):  # [A, K] cell lists -> [A]: any contact between the two geom sets
        hit = pairs[jnp.maximum(a, 0)[:, :, None], jnp.maximum(b, 0)[:, None, :]]
        ok = (a >= 0)[:, :, None] & (b >= 0)[:, None, :]
        return jnp.any(hit & ok, axis=(1, 2))

    on_obj = (p_sup[:, 2] <= p_item[:, 2]) & touching(oc, ic) & \
        (jnp.linalg.norm(p_item[:, :2] - p_sup[:, :2], axis=-1) < 0.03)
    d = jnp.einsum("aij,aj->ai", s_mat, p_item - s_pos)
    under = (size[:, 2] - 0.005 < d[:, 2]) & (d[:, 2] < size[:, 2] + 0.10) & \
        jnp.all(jnp.abs(d[:, :2]) < size[:, :2], axis=-1)
    on_site = under & jnp.where(jnp.any(oc >= 0, axis=-1), touching(oc, ic), True)
    half = jnp.abs(jnp.einsum("aij,aj->ai", s_mat, size))
    lb = (s_pos - half).at[:, 2].add(-0.01)
    in_site = jnp.all(p_item > lb, axis=-1) & jnp.all(p_item < s_pos + half, axis=-1)
    jadr, jop, jthr, jany = sel(table.jadr), sel(table.jop), sel(table.jthr), sel(table.jany)
    jvalid = jadr >= 0
    jok = _compare(qpos[jnp.maximum(jadr, 0)], jop, jthr)
    joints = jnp.where(jany, jnp.any(jok & jvalid, axis=-1), jnp.all(jok | ~jvalid, axis=-1))
    return jnp.select([kind == ON_OBJECT, kind == ON_SITE, kind == IN_SITE, kind == JOINTS],
                      [on_obj, on_site, in_site, joints], True)
