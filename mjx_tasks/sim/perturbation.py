"""A world's perturbation: what perturbations/ draws and the env applies, as a typed JAX pytree.

`Perturbation()` is the unperturbed env bit for bit. Every part is optional: a part left as None (the
`model` dict left empty) leaves that part of the env as it is and has no leaves, so `jax.vmap`, `jax.jit`
and `jax.tree.map` see only the parts that are set; two perturbations stack or map together when they set
the same parts (the same pytree structure). The fields are fixed: a misspelt part is an error (TypeError
from the constructor or `dataclasses.replace`, AttributeError on reading, FrozenInstanceError on setting),
where a free-form dict would have ignored it.

The same type holds one world's values (what an axis's `sample` / `identity` returns) or a batch's, every
leaf with a leading world axis (what `BatchedEnv.reset(..., perturbation=)` takes).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import jax


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Perturbation:
    """Per world (shapes without the batch's leading world axis):

    model             {MJX Model field name: this world's full value}, e.g. cam_pos [ncam, 3] (camera),
                      light_diffuse [nlight, 3] (light), geom_matid [ngeom] (background); put on the world's
                      model, on top of its task's fixture poses, wherever the env uses the model (physics and
                      rendering). Empty: the scene's model.
    qpos_delta        [nq] float32 added to the init state's qpos at reset: the arm's start pose (init),
                      object and distractor positions (layout).
    nullspace_target  [7] float32 joint posture the OSC nullspace pulls toward (init); None: the robot's
                      nominal init pose.
    reset_qpos        [7] float32 arm pose robosuite's controller was built at in env.reset() (init): the
                      state it caches for the first control step after a state load, and the orientation goal
                      it holds; None: the nominal pose.
    image             sensor-noise parameters for BatchedEnv's image transform (perturbations.noise.apply):
                      {"kind", "severity", "seed", "redraw"} scalars; the physics ignores them.
    instruction       int32 index into the task's language rewrite pool (perturbations.language; 0 = the
                      original); the env ignores it, the policy's prompt is read from it
                      (perturbations.cells.instructions).
    layout            the layout axis's own bookkeeping, which the env ignores: its draw, from `sample` to
                      `resolve` ({"key", "radius", "count"}), and what `resolve` did ({"shifted"} per task
                      object, {"placed"} per distractor; read by perturbations.cells.describe).

    `==` compares field by field, as dicts compare: fine where the leaves are Python values (e.g. the
    shapes of `jax.tree.map(jnp.shape, p)`); compare arrays leaf by leaf (jax.tree.map).
    """
    model: dict[str, jax.Array] = field(default_factory=dict)
    qpos_delta: jax.Array | None = None
    nullspace_target: jax.Array | None = None
    reset_qpos: jax.Array | None = None
    image: dict[str, jax.Array] | None = None
    instruction: jax.Array | None = None
    layout: dict[str, jax.Array] | None = None

    def parts(self) -> dict[str, Any]:
        """{field name: value} of the parts set (not None; `model` when it has fields), in field order;
        {} for the unperturbed env."""
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if value is not None and not (f.name == "model" and not value):
                out[f.name] = value
        return out

