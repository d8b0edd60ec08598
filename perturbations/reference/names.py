"""What a LIBERO-Plus task name encodes, decoded the way the reference decodes it.

A reference task name is its LIBERO base task's name plus one perturbation suffix (sylvestf/LIBERO-plus,
libero/libero/benchmark/libero_suite_task_map.py lists all of them):
  camera      BASE_view_H_V_S_R_E_initstate_0         H, V, R, E degrees, S per cent
  robot       BASE_view_0_0_100_0_0_initstate_K       K = 1..500, the robot variant
  noise       BASE_view_0_0_100_0_0_initstate_0_noise_N
  language    BASE_language_K_view_0_0_100_0_0_initstate_0
  light       BASE_light_N
  background  BASE_table_N, BASE_tb_N                 table texture / table and wall style
  layout      BASE_add_N, BASE_levelK_sampleJ, BASE_moved_levelK_sampleJ (libero_goal)
The decoding below follows libero/libero/envs/env_wrapper.py `ControlEnv.__init__` (the view tuple,
`scale_factor = int(S) / 100`, the robot `robots[0] + str(init_state)` when K != 0, the noise code) and
`ControlEnv.step` / `reset` (the noise code N picks the corruption: N <= 10 motion blur at severity N,
<= 20 Gaussian blur at N - 10, <= 30 zoom blur, <= 40 fog, <= 50 glass blur).
"""
from __future__ import annotations

import re
from dataclasses import dataclass

# LIBERO's own task order per suite (LIBERO's libero/libero/benchmark/libero_suite_task_map.py; the
# order of our cache's task JSONs): a base task's index is its position here.
LIBERO_TASKS: dict[str, tuple[str, ...]] = {
    "libero_spatial": (
        "pick_up_the_black_bowl_between_the_plate_and_the_ramekin_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_next_to_the_ramekin_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_on_the_cookie_box_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_in_the_top_drawer_of_the_wooden_cabinet_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_on_the_ramekin_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_next_to_the_cookie_box_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_on_the_stove_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_next_to_the_plate_and_place_it_on_the_plate",
        "pick_up_the_black_bowl_on_the_wooden_cabinet_and_place_it_on_the_plate",
    ),
    "libero_object": (
        "pick_up_the_alphabet_soup_and_place_it_in_the_basket",
        "pick_up_the_cream_cheese_and_place_it_in_the_basket",
        "pick_up_the_salad_dressing_and_place_it_in_the_basket",
        "pick_up_the_bbq_sauce_and_place_it_in_the_basket",
        "pick_up_the_ketchup_and_place_it_in_the_basket",
        "pick_up_the_tomato_sauce_and_place_it_in_the_basket",
        "pick_up_the_butter_and_place_it_in_the_basket",
        "pick_up_the_milk_and_place_it_in_the_basket",
        "pick_up_the_chocolate_pudding_and_place_it_in_the_basket",
        "pick_up_the_orange_juice_and_place_it_in_the_basket",
    ),
    "libero_goal": (
        "open_the_middle_drawer_of_the_cabinet",
        "put_the_bowl_on_the_stove",
        "put_the_wine_bottle_on_top_of_the_cabinet",
        "open_the_top_drawer_and_put_the_bowl_inside",
        "put_the_bowl_on_top_of_the_cabinet",
        "push_the_plate_to_the_front_of_the_stove",
        "put_the_cream_cheese_in_the_bowl",
        "turn_on_the_stove",
        "put_the_bowl_on_the_plate",
        "put_the_wine_bottle_on_the_rack",
    ),
    "libero_10": (
        "LIVING_ROOM_SCENE2_put_both_the_alphabet_soup_and_the_tomato_sauce_in_the_basket",
        "LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket",
        "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it",
        "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it",
        "LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_white_mug_on_the_right_plate",
        "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy",
        "LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate_and_put_the_chocolate_pudding_to_the_right_of_the_plate",
        "LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket",
        "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove",
        "KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it",
    ),
}

# The reference's category labels (benchmark/task_classification.json "category") -> our axis keys.
CATEGORIES: dict[str, str] = {
    "Camera Viewpoints": "camera",
    "Robot Initial States": "robot",
    "Language Instructions": "language",
    "Light Conditions": "light",
    "Background Textures": "background",
    "Sensor Noise": "noise",
    "Objects Layout": "layout",
}
AXES = tuple(CATEGORIES.values())
# The module in perturbations/ that implements each axis on our side.
OUR_AXIS: dict[str, str] = {"camera": "camera", "robot": "init", "language": "language", "light": "light",
                            "background": "background", "noise": "noise", "layout": "layout"}

# Noise kinds in the order of the code's decades (env_wrapper.py ControlEnv.step); index = (N - 1) // 10.
NOISE_KINDS = ("motion_blur", "gaussian_blur", "zoom_blur", "fog", "glass_blur")
NOISE_SEVERITIES = 10
IDENTITY_VIEW = (0, 0, 100, 0, 0)

_VIEW = re.compile(r"_view_(\d+)_(\d+)_(\d+)_(\d+)_(\d+)_initstate_(\d+)(?:_noise_(\d+))?$")
_LANGUAGE = re.compile(r"_language_(\d+)$")
_NUMBERED = re.compile(r"_(light|table|tb|add)_(\d+)$")
_LEVEL = re.compile(r"(_moved)?_level(\d+)_sample(\d+)$")


@dataclass(frozen=True)
class NameParts:
    """The parameters one task name carries; every field at its identity when the name lacks it."""
    base: str
    suffix: str                          # the name minus the base name
    view: tuple[int, int, int, int, int] = IDENTITY_VIEW   # (H, V, S, R, E) as the name writes them
    has_view: bool = False               # the name has a `_view_..._initstate_K` part
    robot: int = 0                       # robot variant K (0: the nominal robot)
    noise: int = 0                       # noise code N (0: none)
    language: int = 0                    # rewrite number K (0: the original instruction)
    light: int = 0
    background: tuple[str, int] | None = None   # ("table" | "tb", N)
    add: int = 0                         # `_add_N` variant (not a count of objects)
    level: int = 0                       # `_levelK_sampleJ`: K, J
    sample: int = 0
    moved: bool = False                  # `_moved_levelK_sampleJ` (libero_goal)

    def axes(self) -> tuple[str, ...]:
        """The axes this name perturbs (a reference task perturbs exactly one)."""
        out = []
        if self.view != IDENTITY_VIEW:
            out.append("camera")
        if self.robot:
            out.append("robot")
        if self.language:
            out.append("language")
        if self.light:
            out.append("light")
        if self.background:
            out.append("background")
        if self.noise:
            out.append("noise")
        if self.add or self.level:
            out.append("layout")
        return tuple(out)


def parse_name(name: str) -> NameParts:
    """Split a reference task name into its base name and the parameters of its suffix."""
    rest, fields = name, {}
    m = _VIEW.search(rest)
    if m:
        g = m.groups()
        fields.update(view=tuple(int(x) for x in g[:5]), has_view=True, robot=int(g[5]),
                      noise=int(g[6]) if g[6] else 0)
        rest = rest[:m.start()]
        m = _LANGUAGE.search(rest)
        if m:
            fields["language"] = int(m.group(1))
            rest = rest[:m.start()]
    elif m := _NUMBERED.search(rest):
        kind, n = m.group(1), int(m.group(2))
        if kind in ("table", "tb"):
            fields["background"] = (kind, n)
        else:
            fields[kind] = n
        rest = rest[:m.start()]
    elif m := _LEVEL.search(rest):
        fields.update(moved=bool(m.group(1)), level=int(m.group(2)), sample=int(m.group(3)))
        rest = rest[:m.start()]
    return NameParts(base=rest, suffix=name[len(rest):], **fields)


def base_index(suite: str, base: str) -> int:
    """The base task's index in its LIBERO suite."""
    if suite not in LIBERO_TASKS:
        raise ValueError(f"unknown suite {suite!r}; the reference has {', '.join(LIBERO_TASKS)}")
    try:
        return LIBERO_TASKS[suite].index(base)
    except ValueError:
        raise ValueError(f"{base!r} is not a task of LIBERO's {suite}") from None


def noise_kind(code: int) -> str:
    """The corruption of noise code N: NOISE_KINDS[(N - 1) // 10] (env_wrapper.py ControlEnv.step)."""
    _check_noise(code)
    return NOISE_KINDS[(code - 1) // NOISE_SEVERITIES]


def noise_severity(code: int) -> int:
    """The severity 1..10 of noise code N: (N - 1) % 10 + 1, i.e. N minus its decade (ControlEnv.step)."""
    _check_noise(code)
    return (code - 1) % NOISE_SEVERITIES + 1


def _check_noise(code: int) -> None:
    if not 1 <= code <= len(NOISE_KINDS) * NOISE_SEVERITIES:
        raise ValueError(f"noise code {code} out of range 1..{len(NOISE_KINDS) * NOISE_SEVERITIES}")


def signed_degrees(a: int) -> int:
    """An angle written 0..359 in a name as -180..180: the same rotation (names write -8 as 352)."""
    return a - 360 if a > 180 else a


def name_instruction(name: str) -> str:
    """The instruction the reference gives the policy for a task whose name has no `_language_` part:
    the name with underscores as spaces, LIBERO-100 names (capitalised scene prefix) cut after their
    `SCENEn_` (benchmark/__init__.py `grab_language_from_filename`). So it keeps the suffix, e.g.
    "... on the plate view 0 0 100 2 352 initstate 0". For a base name it is LIBERO's instruction."""
    if name[:1].isupper():
        start = name.find("SCENE")
        name = name[start + (8 if "SCENE10" in name else 7):]
    return " ".join(name.split("_"))


def bddl_file(name: str) -> str:
    """The BDDL file a task loads (env_wrapper.py ControlEnv.__init__ cuts the name at `_view_` when it
    has `_view_` and `_initstate_`): BASE.bddl, BASE_language_K.bddl, or the whole name for the rest."""
    if "_view_" in name and "_initstate_" in name:
        name = name.split("_view_")[0]
    return name + ".bddl"
