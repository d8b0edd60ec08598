"""The scripted expert (mjx_tasks.expert.expert): phase logic on constructed states, short closed-loop rollouts
that bring the gripper to the object of each goal type (CPU MuJoCo, and the MJX env for one task), and
plan tables for all 40 LIBERO tasks. Grasp searches are memoised on disk (expert_plan.cached_grasps), so
the first run of this file is the slow one."""
from __future__ import annotations

from collections import defaultdict

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_tasks.expert import expert, plan as P
from mjx_tasks.expert import primitives as prim
from mjx_tasks.expert.cpu import CpuExpert
from mjx_tasks.expert.geometry import hand_lead

_CACHE: dict[tuple[str, int], CpuExpert] = {}


def cpu_expert(suite: str, task: int) -> CpuExpert:
    if (suite, task) not in _CACHE:
        _CACHE[(suite, task)] = CpuExpert(suite, task)
    return _CACHE[(suite, task)]


def single_state(**kw) -> expert.ExpertState:
    ps = jax.tree_util.tree_map(lambda x: x[0], expert.initial_state(1))
    return ps._replace(**{k: jnp.asarray(v, getattr(ps, k).dtype) for k, v in kw.items()})


def settled_obs(ex: CpuExpert, init: int = 0, qpos_edit: dict | None = None) -> dict:
    ex.reset(init, qpos_edit)
    return expert.numpy_obs(ex.env.data, 0, ex.atoms())


def with_eef(ex: CpuExpert, ob: dict, pos, rot) -> dict:
    """The observation with the grip site moved to `pos` / `rot` (nothing else changes)."""
    ob = dict(ob)
    site = ex.plan.eef_site
    ob["site_xpos"], ob["site_xmat"] = ob["site_xpos"].copy(), ob["site_xmat"].copy()
    ob["site_xpos"][site], ob["site_xmat"][site] = np.asarray(pos), np.asarray(rot)
    return ob


def step(ex: CpuExpert, ps, ob):
    action, nxt, cmd = ex._step(ps, ob)
    return np.asarray(action), nxt, cmd


# ---- (a) phase logic on constructed states ------------------------------------------------------------

def test_pick_approach_advances_only_at_the_hover_waypoint():
    ex = cpu_expert("libero_spatial", 0)
    ob = settled_obs(ex)
    _, ps, cmd = step(ex, single_state(), ob)
    assert int(ps.phase) == 0 and int(ps.timer) == 1, "the arm starts far from the bowl: still approaching"
    # Put the hand exactly where the command points, with the commanded orientation, until it advances.
    for k in range(8):
        _, ps, cmd_next = step(ex, ps, with_eef(ex, ob, cmd.pos, cmd.rot))
        if int(ps.phase) == 1:
            break
        cmd = cmd_next
    else:
        pytest.fail("approach never advanced although the hand sat on its waypoints")
    hover = np.asarray(cmd.pos)
    # Descend: the next target is the grasp straight below the hover point.
    _, ps2, cmd2 = step(ex, ps, with_eef(ex, ob, hover, cmd.rot))
    assert int(ps2.phase) == 1
    assert np.linalg.norm(np.asarray(cmd2.pos)[:2] - hover[:2]) < 1e-4
    assert np.asarray(cmd2.pos)[2] < hover[2] - 0.03
    assert np.asarray(cmd2.grip) < 0, "gripper stays open until the grasp"


def test_lift_without_the_object_restarts_the_pick():
    ex = cpu_expert("libero_spatial", 0)
    ob = settled_obs(ex)
    item = int(ex.plan.body[0, 0])
    eef = ob["site_xpos"][ex.plan.eef_site].copy()
    R = ob["site_xmat"][ex.plan.eef_site].copy()
    offset = ob["xpos"][item] - eef
    ps = single_state(phase=3, timer=5, anchor=eef, offset=offset, height=eef[2] + 0.15, rot=R, prev=eef)
    up = eef + np.array([0.0, 0.0, 0.06])
    # The hand rose 6 cm and the object stayed: a failed grasp, back to the approach, one more try.
    _, nxt, _ = step(ex, ps, with_eef(ex, ob, up, R))
    assert (int(nxt.sub), int(nxt.phase), int(nxt.tries), int(nxt.timer)) == (0, 0, 1, 0)
    # The object rose with the hand: keep lifting.
    held = dict(with_eef(ex, ob, up, R))
    held["xpos"] = held["xpos"].copy()
    held["xpos"][item] += np.array([0.0, 0.0, 0.06])
    _, nxt, _ = step(ex, ps, held)
    assert (int(nxt.phase), int(nxt.tries), int(nxt.timer)) == (3, 0, 6)


def test_subgoal_moves_on_when_its_atom_holds_and_comes_back_when_undone():
    ex = cpu_expert("libero_spatial", 0)
    ob = settled_obs(ex)
    done = dict(ob, atoms=np.ones_like(ob["atoms"]))
    _, nxt, _ = step(ex, single_state(), done)
    assert int(nxt.sub) == 1, "goal already holds at phase 0: nothing to do"
    a, idle, _ = step(ex, nxt, done)
    assert int(idle.sub) == 1 and np.allclose(a[:6], 0.0, atol=1e-6) and a[6] < 0, "idle: hold still, open"
    _, back, _ = step(ex, idle, ob)
    assert (int(back.sub), int(back.phase)) == (0, 0), "the goal came undone: redo it"
    # A primitive that finishes without its atom holding restarts; with the atom it moves on.
    last = len(prim.PICK_PHASES) - 1
    ps = single_state(phase=last, timer=30, anchor=ob["site_xpos"][ex.plan.eef_site])
    _, nxt, _ = step(ex, ps, ob)
    assert (int(nxt.sub), int(nxt.phase), int(nxt.tries)) == (0, 0, 1)
    _, nxt, _ = step(ex, ps, done)
    assert (int(nxt.sub), int(nxt.phase), int(nxt.tries)) == (1, 0, 0)


def test_drawer_prerequisite_is_a_joint_test():
    ex = cpu_expert("libero_goal", 3)   # open the top drawer and put the bowl inside
    plan = ex.plan
    assert plan.subgoal_names(0) == ["pull", "pick"]
    assert plan.check_atom[0, 0] == -1 and plan.prereq[0, 0] and plan.check_atom[0, 1] == 0
    jadr, thr, op = int(plan.check_jadr[0, 0]), float(plan.check_thr[0, 0]), int(plan.check_op[0, 0])
    opened = thr + (0.02 if op >= P.OPS["gt"] else -0.02)
    _, nxt, _ = step(ex, single_state(), settled_obs(ex))
    assert int(nxt.sub) == 0, "drawer closed: pull it first"
    _, nxt, _ = step(ex, single_state(), settled_obs(ex, qpos_edit={jadr: opened}))
    assert int(nxt.sub) == 1, "drawer already open: go straight to the pick"



def test_plate_grasps_pinch_the_rim_lip_radially():
    """A plate is too flat for the default search's 5 mm pad span: its grasps straddle the rim's lip with
    the fingers along the radius, a few mm inside the lip (expert_plan.LIP_*), not tangential pinches."""
    ex = cpu_expert("libero_goal", 5)   # push the plate to the front of the stove
    ok = ex.plan.cand_ok[0, 0]
    pos, axis = ex.plan.cand_pos[0, 0][ok], ex.plan.cand_axis[0, 0][ok]
    assert len(pos) >= 4
    r = np.linalg.norm(pos[:, :2], axis=1)
    radial = np.abs(np.einsum("kj,kj->k", axis[:, :2], pos[:, :2] / r[:, None]))
    # The lip's outer edge is 6.7 cm from the plate's centre.
    assert np.median(radial) > 0.85, f"finger axes vs radius: {radial.round(2).tolist()}"
    assert np.median(r) < 0.062, f"grasp radii (m): {r.round(3).tolist()}"
    inset = P._lip_grasps(np.array([[0.06, 0.0, 0.02]]), np.array([[-1.0, 0.0, 0.0]]), np.zeros(2))
    np.testing.assert_allclose(inset, [[0.06 - P.LIP_INSET, 0.0, 0.02 - P.LIP_DROP]], atol=1e-9)


def test_place_in_the_bottom_drawer_keeps_clear_of_the_drawer_above():
    """The open bottom drawer sits half under the middle one: the place point moves toward the drawer's
    open end (a bowl lowered at the region's centre lands on the middle drawer), staying in the region."""
    ex = cpu_expert("libero_10", 3)   # put the black bowl in the bottom drawer of the cabinet and close it
    plan = ex.plan
    assert plan.subgoal_names(0) == ["pull", "pick", "push"]
    jadr, thr, op = int(plan.check_jadr[0, 0]), float(plan.check_thr[0, 0]), int(plan.check_op[0, 0])
    raw = settled_obs(ex, qpos_edit={jadr: thr + (0.02 if op >= P.OPS["gt"] else -0.02)})
    ob, r = prim.observe(ex.tables, raw), prim.row(ex.tables, 0, 1)
    site = np.asarray(prim._target_point(r, ob))
    moved = np.asarray(prim._under_roof(r, ob, jnp.asarray(site), r["excl"]))
    out = np.asarray(ex.env.data.xmat[int(plan.body[0, 2])]).reshape(3, 3) @ plan.out_dir[0, 2]
    shift = moved - site
    assert shift[2] == 0.0 and np.all(np.abs(shift[:2]) <= plan.target_half[0, 1, :2] - 0.01 + 1e-6)
    assert shift[:2] @ out[:2] > 0.015, f"shift {shift.round(3)} vs the drawer's outward {out.round(2)}"
    # A region with nothing above keeps its centre (libero_goal task 5: the front of the stove).
    ex5 = cpu_expert("libero_goal", 5)
    ob5, r5 = prim.observe(ex5.tables, settled_obs(ex5)), prim.row(ex5.tables, 0, 0)
    t5 = prim._target_point(r5, ob5)
    np.testing.assert_allclose(np.asarray(prim._under_roof(r5, ob5, t5, r5["excl"])), np.asarray(t5), atol=1e-7)


def test_carry_height_allows_for_a_rim_held_object_swinging():
    """A bowl pinched at its rim swings about the fingers once lifted, so the carry clears the path by the
    bowl's farthest point from the grasp (up to SWING_MARGIN more); a grasp over its centre keeps the plain
    clearance."""
    ex = cpu_expert("libero_goal", 3)   # open the top drawer and put the bowl inside
    ob, r = prim.observe(ex.tables, settled_obs(ex)), prim.row(ex.tables, 0, 1)
    xi = ob.xpos[r["body"]]
    goal_xy = xi[:2] + jnp.array([0.1, -0.2])

    def height(eef):
        o = ob._replace(eef=jnp.asarray(eef, jnp.float32))
        gr = prim._Grasp(xi, 0, o.eef, jnp.eye(3), o.eef, jnp.eye(3), xi - o.eef, 0.0, 0.0)
        return float(prim._carry_height(ex.tables, r, o, gr, goal_xy)), float(o.eef[2] - (xi[2] + r["bottom"]))

    centred, above = height(xi + jnp.array([0.0, 0.0, 0.04]))
    rim, _ = height(xi + jnp.array([0.0, 0.045, 0.04]))
    lever, radius = 0.045, float(r["radius"])
    assert lever > 0.5 * radius
    assert rim - centred == pytest.approx(min(np.hypot(lever + radius, above) - above, prim.SWING_MARGIN), abs=2e-3)
    assert rim - centred > 0.02


def test_insert_into_the_microwave_enters_through_its_open_front():
    """libero_10 task 9: the microwave's cavity has a roof that a top-down hand cannot pass under, so the mug
    goes in by INSERT: held by the grasp whose hand trails it (its handle faces the robot), carried to an
    entry point in front of the opening, then moved in along the opening's direction to a depth where the
    mug's origin is past the opening and the hand is still out from under the roof."""
    ex = cpu_expert("libero_10", 9)
    plan, tb = ex.plan, ex.tables
    assert plan.subgoal_names(0) == ["insert", "door"]
    raw = settled_obs(ex)
    site, item = int(plan.target_id[0, 0]), int(plan.body[0, 0])
    n = raw["site_xmat"][site] @ plan.entry_dir[0, 0]
    assert abs(n[2]) < 1e-6 and abs(np.linalg.norm(n) - 1.0) < 1e-5
    # The roof: the world-fixed box over the region's centre; its near edge along n is the opening.
    m, d = ex.env.model, ex.env.data
    centre = raw["site_xpos"][site]
    roofs = [g for g in plan.boxes if m.body_weldid[m.geom_bodyid[g]] == 0
             and np.all(np.abs(d.geom_xpos[g][:2] - centre[:2]) < m.geom_size[g][:2])
             and d.geom_xpos[g][2] - m.geom_size[g][2] > centre[2]]
    assert roofs, "the microwave's cavity has a roof"
    roof = min(roofs, key=lambda g: d.geom_xpos[g][2])
    edge = d.geom_xpos[roof] @ n - np.abs(d.geom_xmat[roof].reshape(3, 3) @ m.geom_size[roof]) @ np.abs(n)
    # The wall test found the open side: the region's centre looks out through it, the roof's edge in front.
    assert centre @ n > edge
    # The first step chooses the grasp: its hand footprint trails the mug's origin.
    _, ps, cmd = step(ex, single_state(), raw)
    xi, Ri = raw["xpos"][item], raw["xmat"][item]
    k = int(ps.cand)
    grasp, axis = xi + Ri @ plan.cand_pos[0, 0, k], Ri @ plan.cand_axis[0, 0, k]
    g = plan.grip
    assert hand_lead(grasp - xi, axis, n, g.hand_half_len, g.hand_half_width) < 0.0
    # Holding the mug by that grasp, entering the carry (the place is searched and latched): the entry
    # point puts all of the mug in front of the opening.
    held = np.asarray(cmd.rot)
    offset = xi - grasp
    lifted = grasp + np.array([0.0, 0.0, 0.1])
    ps4 = single_state(phase=4, cand=k, anchor=grasp, offset=offset, height=1.2, rot=held, prev=lifted)
    lifted_ob = with_eef(ex, raw, lifted, held)
    lifted_ob["xpos"] = lifted_ob["xpos"].copy()
    lifted_ob["xpos"][item] = lifted + offset
    _, ps5, carry = step(ex, ps4, lifted_ob)
    start = np.asarray(carry.pos) + offset
    radius = float(plan.radius[0, 0])
    assert start @ n + radius < edge, f"entry {start.round(3)}: the mug reaches under the roof"
    # Insert phase: the mug's origin past the opening, no point of the hand inside the roof.
    _, _, ins = step(ex, ps5._replace(phase=jnp.int32(6), timer=jnp.int32(5)), lifted_ob)
    place = np.asarray(ins.pos)
    assert abs(place[2] - np.asarray(carry.pos)[2]) > 0.05, "the carry is high, the insertion low"
    assert (place + offset) @ n > edge + 0.005, f"place {(place + offset).round(3)} vs opening {edge:.3f}"
    hand = place + np.asarray(tb.envelope) @ held.T
    local = (hand - d.geom_xpos[roof]) @ d.geom_xmat[roof].reshape(3, 3)
    assert not np.any(np.all(np.abs(local) < m.geom_size[roof], axis=1)), "the hand would be under the roof"
    np.testing.assert_allclose((place - np.asarray(carry.pos))[:2] @ np.array([-n[1], n[0]]), 0.0, atol=1e-5)

# ---- (b) short closed-loop rollouts reach the object -----------------------------------------------------

def _world_grasp(ex: CpuExpert, ps, sub: int) -> np.ndarray:
    """The grasp point the expert chose (pick / twist) on the body at its current pose."""
    d, body = ex.env.data, int(ex.plan.body[0, sub])
    R = d.xmat[body].reshape(3, 3)
    return d.xpos[body] + R @ ex.plan.cand_pos[0, sub, int(ps.cand)]


def _handle(ex: CpuExpert, sub: int) -> np.ndarray:
    d, body = ex.env.data, int(ex.plan.body[0, sub])
    return d.xpos[body] + d.xmat[body].reshape(3, 3) @ ex.plan.point[0, sub]


def _min_distance(ex: CpuExpert, horizon: int, target, ps=None) -> tuple[float, int]:
    """Smallest eef-target distance over a closed-loop rollout, and the step it happened."""
    best, at = np.inf, 0
    for t, _, _, _, _, nxt in ex.steps(horizon, ps):
        dist = float(np.linalg.norm(ex.env.eef_pos - target(nxt)))
        if dist < best:
            best, at = dist, t
    return best, at


@pytest.mark.parametrize("suite,task,kind", [("libero_spatial", 0, P.PICK),    # On (an object)
                                             ("libero_object", 0, P.PICK),     # In (the basket)
                                             ("libero_goal", 0, P.PULL),       # Open (a drawer)
                                             ("libero_goal", 7, P.TWIST)])     # TurnOn (the stove)
def test_cpu_rollout_reaches_the_object(suite, task, kind):
    ex = cpu_expert(suite, task)
    assert ex.plan.kind[0, 0] == kind
    ex.reset(0)
    start = float(np.linalg.norm(ex.env.eef_pos - (_handle(ex, 0) if kind == P.PULL else
                                                   ex.env.data.xpos[int(ex.plan.body[0, 0])])))
    target = (lambda ps: _handle(ex, 0)) if kind == P.PULL else (lambda ps: _world_grasp(ex, ps, 0))
    dist, at = _min_distance(ex, 90, target)
    assert start > 0.1, "the task must start with the hand away from the object"
    assert dist < 0.015, f"{suite} task {task}: closest approach {dist * 100:.1f} cm (step {at})"


def test_cpu_rollout_closes_the_microwave():
    """Close: libero_10 task 9 starts with the microwave open; start the expert at its door sub-goal."""
    ex = cpu_expert("libero_10", 9)
    sub = int(np.flatnonzero(ex.plan.kind[0] == P.DOOR)[0])
    jadr, sign = int(ex.plan.jadr[0, sub]), int(ex.plan.jsign[0, sub])
    ex.reset(0)
    q0 = float(ex.env.data.qpos[jadr])
    assert not ex.atoms()[int(ex.plan.check_atom[0, sub])], "the door starts open"
    dist, _ = _min_distance(ex, 90, lambda ps: _handle(ex, sub), single_state(sub=sub))
    moved = sign * (float(ex.env.data.qpos[jadr]) - q0)
    assert dist < 0.08, f"the hand never came to the door ({dist * 100:.1f} cm)"
    assert moved > 0.2, f"the door turned only {moved:.3f} rad toward closed"


def test_mjx_rollout_reaches_the_bowl(spatial_env):
    """The same expert, batched and jitted inside the MJX rollout: two worlds of different tasks of one
    scene in one batch, the policy state carried through the scan (no host round trips within a call)."""
    from mjx_tasks.eval import rollout
    from mjx_tasks.sim.policy import policy_obs
    from mjx_tasks.sim.batched import BatchedEnv

    benv = BatchedEnv(spatial_env, render=None)
    policy = expert.expert_policy(spatial_env)
    state = jax.jit(lambda k: benv.reset(k, jnp.array([0, 1]), jnp.array([0, 0]), render=False))(
        jax.random.PRNGKey(0))
    ps = jax.jit(lambda s: policy.init(policy_obs(benv, policy, s)[1]))(state)
    run = rollout.chunk_runner(benv, policy, queries=20)
    plan = P.build_plan(spatial_env.mj_model, spatial_env.robot, spatial_env.specs, spatial_env.init_states[:, 0])
    dists = []
    for _ in range(3):   # 60 control steps
        state, ps = run(state, ps, jax.random.PRNGKey(1))
        xpos, xmat = np.asarray(state.data.xpos), np.asarray(state.data.xmat).reshape(2, -1, 3, 3)
        eef = np.asarray(state.obs["eef_pos"])
        cand = np.asarray(ps.cand)
        d = []
        for w in range(2):
            body = int(plan.body[w, 0])
            grasp = xpos[w, body] + xmat[w, body] @ plan.cand_pos[w, 0, cand[w]]
            d.append(float(np.linalg.norm(eef[w] - grasp)))
        dists.append(d)
    dists = np.array(dists)
    assert np.all(np.isfinite(dists))
    assert np.all(dists.min(0) < 0.02), f"eef-grasp distances per 20 steps (m): {dists.round(3).tolist()}"


# ---- (c) plan tables for all 40 tasks ----------------------------------------------------------------------

_PLACE = ("on_object", "on_site", "in_site")
_JOINT_KINDS = {"open": (P.PULL,), "close": (P.PUSH, P.DOOR), "turnon": (P.TWIST,), "turnoff": (P.TWIST,)}


def test_plans_cover_every_goal_atom_of_the_40_tasks():
    from mjx_tasks.assets import paths, scene
    from mjx_tasks.assets.tasks import load_task
    from mjx_tasks.assets.suites import EVAL_SUITES, get_suite

    built, inserts = 0, 0
    for suite in EVAL_SUITES:
        by_scene = defaultdict(list)
        for t in range(get_suite(suite).num_tasks):
            by_scene[load_task(suite, t)["scene"]].append(t)
        for scene_id, tasks in by_scene.items():
            specs = [load_task(suite, t) for t in tasks]
            flats = np.stack([np.load(paths.task_dir(suite) / f"{t:02d}_init.npy")[0] for t in tasks])
            plan = P.build_plan(scene.load_model(scene_id), scene.robot_spec(scene_id), specs, flats)
            for i, (t, spec) in enumerate(zip(tasks, specs)):
                n, atoms = int(plan.num_sub[i]), spec["predicates"]
                label = f"{suite} task {t}"
                checks = plan.check_atom[i, :n]
                assert sorted(c for c in checks if c >= 0) == list(range(len(atoms))), label
                assert np.all(plan.kind[i, :n] != P.NONE) and np.all(plan.kind[i, n:] == P.NONE), label
                for s in range(n):
                    kind = int(plan.kind[i, s])
                    if checks[s] < 0:   # derived step: only a drawer opened for an In region
                        assert kind == P.PULL and plan.prereq[i, s], label
                        continue
                    atom = atoms[checks[s]]
                    expected = (P.PICK, P.INSERT) if atom["kind"] == "in_site" else \
                        (P.PICK,) if atom["kind"] in _PLACE else _JOINT_KINDS[atom["predicate"]]
                    assert kind in expected, f"{label}: {P.KIND_NAMES[kind]} for {atom}"
                    inserts += kind == P.INSERT
                    if kind in (P.PICK, P.TWIST, P.INSERT):
                        assert plan.cand_ok[i, s].any(), f"{label}: no grasp candidate"
                        assert np.all(np.isfinite(plan.cand_pos[i, s])), label
                # Closing comes last, after whatever goes inside.
                kinds = list(plan.kind[i, :n])
                for closing in (P.PUSH, P.DOOR):
                    if closing in kinds:
                        assert kinds.index(closing) == n - 1, label
                built += 1
    assert built == 40
    assert inserts == 1, "only the microwave's region (libero_10 task 9) is enclosed from above"
