"""What one fidelity run records (a Trace of EEF, free objects, goal contacts, atoms and success per control
step), how it is read off a MuJoCo Data (Readout), and how two runs of the same actions compare."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, Sequence

import jax
import mujoco
import numpy as np

from mjx_tasks.sim import predicates


ACTION_DIM = 7
EEF_TOL_M = 0.005     # a run "diverges" once the EEF is this far off ...
OBJ_TOL_M = 0.01      # ... or any free object is this far off, or a contact / goal atom disagrees


@dataclass
class Trace:
    """One execution of an action sequence; row 0 is the settled state, row t the state after action t."""
    sim: str
    eef: np.ndarray          # [S+1, 3]
    objects: np.ndarray      # [S+1, O, 3]   free bodies, in the order the caller named them
    contacts: np.ndarray     # [S+1, C] bool  contact term of each goal atom that has one
    atoms: np.ndarray        # [S+1, A] bool
    success: np.ndarray      # [S+1] bool
    wall_s: float
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def steps(self) -> int:
        return len(self.eef) - 1


class Readout:
    """Reads the compared quantities off one model's Data, with ids resolved by name (so a raw and an
    edited model of the scene, or the reference's own compile, are read the same way)."""

    def __init__(self, m: mujoco.MjModel, spec: dict, objects: Sequence[str], eef_site: str):
        self.table = predicates.build_table(m, [spec["predicates"]])  # one task: index 0
        self.num_atoms = len(spec["predicates"])
        self.obj_ids = np.array([named_id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in objects], np.int64)
        self.site = named_id(m, mujoco.mjtObj.mjOBJ_SITE, eef_site)
        ic, oc = self.table.item_cells[0, :self.num_atoms], self.table.other_cells[0, :self.num_atoms]
        self.contact_atoms = np.flatnonzero((ic >= 0).any(1) & (oc >= 0).any(1))
        table = self.table
        self._atoms = jax.jit(lambda xpos, sxp, sxm, q, pairs: predicates.atoms(table, 0, xpos, sxp, sxm, q, pairs))

    def pairs(self, geom: np.ndarray) -> np.ndarray:
        """[G, G] bool from a contact list [n, 2] of geom ids (numpy twin of predicates.contact_pairs)."""
        G = self.table.num_groups
        g = self.table.geom_group[np.asarray(geom, np.int64).reshape(-1, 2)]
        g = g[(g >= 0).all(axis=1)]
        out = np.zeros((G, G), bool)
        out[g[:, 0], g[:, 1]] = True
        return out | out.T

    def touching(self, pairs: np.ndarray) -> np.ndarray:
        """[C] bool: for each goal atom with a contact term, do its two geom sets touch."""
        ic = self.table.item_cells[0, self.contact_atoms]
        oc = self.table.other_cells[0, self.contact_atoms]
        hit = pairs[np.maximum(ic, 0)[:, :, None], np.maximum(oc, 0)[:, None, :]]
        return (hit & (ic >= 0)[:, :, None] & (oc >= 0)[:, None, :]).any(axis=(1, 2))

    def read(self, d: mujoco.MjData) -> dict[str, np.ndarray]:
        pairs = self.pairs(d.contact.geom[:d.ncon])
        atoms = np.asarray(self._atoms(d.xpos, d.site_xpos, d.site_xmat, d.qpos, pairs))[:self.num_atoms]
        return {"eef": d.site_xpos[self.site].copy(), "objects": d.xpos[self.obj_ids].copy(),
                "contacts": self.touching(pairs), "atoms": atoms}


def named_id(m: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(m, kind, name)
    if i < 0:
        raise ValueError(f"{kind.name[6:].lower()} {name!r} is not in the model")
    return int(i)


def stack_rows(sim: str, rows: list[dict[str, np.ndarray]], wall: float, success=None, **extra) -> Trace:
    atoms = np.array([r["atoms"] for r in rows], bool).reshape(len(rows), -1)
    ok = atoms.all(axis=1) if success is None else np.asarray(success, bool)
    return Trace(sim=sim, eef=np.array([r["eef"] for r in rows]), objects=np.array([r["objects"] for r in rows]),
                 contacts=np.array([r["contacts"] for r in rows], bool).reshape(len(rows), -1),
                 atoms=atoms, success=ok, wall_s=wall, extra=extra)


def check_actions(actions: np.ndarray) -> np.ndarray:
    a = np.asarray(actions, np.float64)
    if a.ndim != 2 or a.shape[1] != ACTION_DIM:
        raise ValueError(f"actions must have shape (steps, {ACTION_DIM}), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"actions contain NaN or inf (first at step {int(np.flatnonzero(~np.isfinite(a).all(1))[0])})")
    if np.abs(a).max(initial=0.0) > 1.0 + 1e-6:
        raise ValueError(f"actions must lie in [-1, 1] (max |a| = {np.abs(a).max():.3g})")
    return a


def first_true(mask: np.ndarray) -> int | None:
    i = np.flatnonzero(mask)
    return int(i[0]) if len(i) else None


def compare(a: Trace, b: Trace, objects: Sequence[str], eef_tol: float = EEF_TOL_M,
            obj_tol: float = OBJ_TOL_M) -> dict[str, Any]:
    """Per-step and summary differences of two traces of the same action sequence."""
    if a.eef.shape != b.eef.shape or a.objects.shape != b.objects.shape or a.atoms.shape != b.atoms.shape:
        raise ValueError(f"traces differ in shape: {a.sim} {a.objects.shape} vs {b.sim} {b.objects.shape}")
    eef = np.linalg.norm(a.eef - b.eef, axis=-1)
    obj = np.linalg.norm(a.objects - b.objects, axis=-1)                    # [S+1, O]
    obj_max = obj.max(axis=1) if obj.size else np.zeros(len(eef))
    contact_ok = (a.contacts == b.contacts).all(axis=1)
    atoms_ok = (a.atoms == b.atoms).all(axis=1)
    success_ok = a.success == b.success
    div = {"eef": first_true(eef > eef_tol), "objects": first_true(obj_max > obj_tol),
           "contacts": first_true(~contact_ok), "atoms": first_true(~atoms_ok)}
    firsts = [v for v in div.values() if v is not None]
    sa, sb = first_true(a.success), first_true(b.success)
    end = obj[-1] if obj.size else np.zeros(0)
    return {
        "pair": f"{a.sim}-{b.sim}", "steps": a.steps,
        "eef_err_step0_m": float(eef[0]), "eef_err_max_m": float(eef.max()), "eef_err_end_m": float(eef[-1]),
        "obj_err_step0_m": float(obj_max[0]), "obj_err_max_m": float(obj_max.max()),
        "obj_err_end_m": float(obj_max[-1]),
        "obj_err_end_median_m": float(np.median(end)) if end.size else 0.0,
        "obj_err_end_per_object_m": {n: float(x) for n, x in zip(objects, end)},
        "worst_object": objects[int(np.argmax(end))] if end.size else None,
        "contact_agree": float(contact_ok.mean()), "atoms_agree": float(atoms_ok.mean()),
        "success_step_agree": float(success_ok.mean()),
        # LIBERO's evaluation ends an episode at its first success: compare that, not the last step.
        "success": [sa is not None, sb is not None], "first_success_step": [sa, sb],
        "success_agree": (sa is not None) == (sb is not None),
        "first_divergence_step": min(firsts) if firsts else None, "divergence": div,
        "per_step": {"eef_err_m": _round(eef), "obj_err_m": _round(obj_max),
                     "contact_agree": contact_ok.astype(int).tolist(), "success": [a.success.astype(int).tolist(),
                                                                                   b.success.astype(int).tolist()]},
    }


def _round(x: np.ndarray) -> list[float]:
    return [float(f"{v:.3g}") for v in np.asarray(x, float)]


class ActionSource(Protocol):
    name: str

    def __call__(self, t: int, view: dict[str, Any]) -> np.ndarray:
        """Action [7] for control step t (0-based) given `view`: eef [3], eef_rot [3, 3] (grip site),
        objects {name: [3]}, qpos, and the MJX `state` (one world)."""
