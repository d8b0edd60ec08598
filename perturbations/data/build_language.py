"""Build perturbations/data/language.json: rewrite pools for the 40 LIBERO evaluation tasks.

    python perturbations/data/build_language.py            # rewrite the JSON
    python perturbations/data/build_language.py --check    # exit 1 if the JSON is not what this builds

Every task below is written out by hand as clauses (verb, object, where it is, relation, destination),
with hand-written alternatives for each noun phrase; templates then compose rewrites at five levels
of distance from the original instruction:
  1 light paraphrase: other verbs / prepositions / connectives, same nouns;
  2 polite or framed request around a light paraphrase;
  3 restructured: goal first, relative clauses, reordered clauses, noun synonyms;
  4 verbose: step-by-step, descriptive noun phrases, politeness;
  5 verbose plus irrelevant context: sentences about the room or the other objects (never asking for
    anything else to be done).
Each (task, level) gets POOL distinct rewrites, none equal to the original, drawn with a RNG seeded
by the task and level, so the file is reproducible byte for byte. Nothing is generated at run time.
"""
from __future__ import annotations

import json
import random
import re
import sys
from pathlib import Path

POOL = 8
OUT = Path(__file__).with_name("language.json")

# ---------------------------------------------------------------------------------------------
# Noun phrases: name -> (light alternatives, descriptive alternatives). The first light form is the
# task's own wording.
# ---------------------------------------------------------------------------------------------
N = {
    "black bowl": (["black bowl", "dark bowl", "black-colored bowl"],
                   ["the small black ceramic bowl", "the dark, round bowl", "the bowl with the black glaze"]),
    "bowl": (["bowl", "black bowl", "dark bowl"],
             ["the small black bowl", "the dark ceramic bowl", "the round black bowl"]),
    "plate": (["plate", "white plate", "dinner plate"],
              ["the flat round plate", "the white ceramic plate", "the shallow dinner plate"]),
    "ramekin": (["ramekin", "small ramekin", "ramekin dish"],
                ["the little glazed ramekin", "the small porcelain ramekin", "the tiny ceramic ramekin"]),
    "cookie box": (["cookie box", "box of cookies", "cookie package"],
                   ["the cardboard box of cookies", "the flat cookie box", "the packet of cookies"]),
    "wooden cabinet": (["wooden cabinet", "wooden cupboard", "wood cabinet"],
                       ["the brown wooden cabinet", "the wooden chest of drawers", "the small wooden cupboard"]),
    "cabinet": (["cabinet", "cupboard", "drawer cabinet"],
                ["the wooden cabinet", "the cabinet with the drawers", "the chest of drawers"]),
    "stove": (["stove", "cooktop", "stovetop"],
              ["the flat electric stove", "the black cooktop", "the kitchen stove"]),
    "table center": (["table center", "center of the table", "middle of the table"],
                     ["the very middle of the table", "the central part of the tabletop", "the table's center"]),
    "top drawer of the wooden cabinet": (["top drawer of the wooden cabinet", "upper drawer of the wooden cabinet",
                                          "top drawer of the wooden cupboard"],
                                         ["the highest drawer of the wooden cabinet",
                                          "the uppermost drawer of the brown wooden cabinet",
                                          "the top drawer in the wooden chest of drawers"]),
    "alphabet soup": (["alphabet soup", "can of alphabet soup", "alphabet soup can"],
                      ["the red can of alphabet soup", "the small tin of alphabet soup", "the soup can with letters"]),
    "cream cheese": (["cream cheese", "cream cheese box", "box of cream cheese"],
                     ["the small box of cream cheese", "the cream cheese package", "the rectangular cream cheese box"]),
    "cream cheese box": (["cream cheese box", "box of cream cheese", "cream cheese package"],
                         ["the small box of cream cheese", "the rectangular cream cheese package",
                          "the little cream cheese carton"]),
    "salad dressing": (["salad dressing", "salad dressing bottle", "bottle of salad dressing"],
                       ["the tall bottle of salad dressing", "the salad dressing bottle with the cap",
                        "the bottle of dressing"]),
    "bbq sauce": (["bbq sauce", "barbecue sauce", "bottle of bbq sauce"],
                  ["the bottle of barbecue sauce", "the dark bbq sauce bottle", "the squeeze bottle of bbq sauce"]),
    "ketchup": (["ketchup", "ketchup bottle", "bottle of ketchup"],
                ["the red bottle of ketchup", "the squeeze bottle of tomato ketchup", "the ketchup bottle"]),
    "tomato sauce": (["tomato sauce", "can of tomato sauce", "tomato sauce can"],
                     ["the can of tomato sauce", "the red tin of tomato sauce", "the small tomato sauce can"]),
    "butter": (["butter", "butter box", "pack of butter"],
               ["the small box of butter", "the butter package", "the rectangular pack of butter"]),
    "milk": (["milk", "milk carton", "carton of milk"],
             ["the carton of milk", "the white milk carton", "the small milk carton"]),
    "chocolate pudding": (["chocolate pudding", "chocolate pudding box", "box of chocolate pudding"],
                          ["the small box of chocolate pudding", "the chocolate pudding package",
                           "the brown pudding box"]),
    "orange juice": (["orange juice", "orange juice carton", "carton of orange juice"],
                     ["the carton of orange juice", "the orange juice box", "the juice carton"]),
    "basket": (["basket", "woven basket", "wicker basket"],
               ["the woven basket", "the brown wicker basket", "the open basket"]),
    "middle drawer of the cabinet": (["middle drawer of the cabinet", "center drawer of the cabinet",
                                      "middle drawer of the cupboard"],
                                     ["the drawer in the middle of the cabinet",
                                      "the central drawer of the wooden cabinet",
                                      "the second drawer of the cabinet"]),
    "top drawer": (["top drawer", "upper drawer", "top drawer of the cabinet"],
                   ["the uppermost drawer of the cabinet", "the highest drawer",
                    "the drawer at the top of the cabinet"]),
    "wine bottle": (["wine bottle", "bottle of wine", "wine bottle"],
                    ["the dark bottle of wine", "the glass wine bottle", "the tall bottle of wine"]),
    "top of the cabinet": (["top of the cabinet", "top of the cupboard", "cabinet top"],
                           ["the flat top of the wooden cabinet", "the upper surface of the cabinet",
                            "the top of the wooden cupboard"]),
    "rack": (["rack", "wine rack", "bottle rack"],
             ["the wine rack", "the metal wine rack", "the rack for wine bottles"]),
    "moka pot": (["moka pot", "espresso pot", "stovetop coffee maker"],
                 ["the metal moka pot", "the little espresso maker", "the stovetop coffee pot"]),
    "moka pots": (["moka pots", "espresso pots", "moka coffee pots"],
                  ["the two metal moka pots", "both little espresso makers", "the two stovetop coffee pots"]),
    "bottom drawer of the cabinet": (["bottom drawer of the cabinet", "lowest drawer of the cabinet",
                                      "bottom drawer of the cupboard"],
                                     ["the lowest drawer of the white cabinet",
                                      "the drawer at the bottom of the cabinet",
                                      "the bottom drawer in the white cupboard"]),
    "white mug": (["white mug", "white cup", "white coffee mug"],
                  ["the plain white mug", "the white porcelain mug", "the white coffee cup"]),
    "yellow and white mug": (["yellow and white mug", "yellow-and-white mug", "yellow and white cup"],
                             ["the mug that is yellow and white", "the two-tone yellow and white mug",
                              "the white mug with the yellow band"]),
    "left plate": (["left plate", "plate on the left", "left-hand plate"],
                   ["the plate on the left side", "the left one of the two plates", "the plate to the left"]),
    "right plate": (["right plate", "plate on the right", "right-hand plate"],
                    ["the plate on the right side", "the right one of the two plates", "the plate to the right"]),
    "book": (["book", "black book", "hardcover book"],
             ["the black hardcover book", "the thin black book", "the book lying on the desk"]),
    "back compartment of the caddy": (["back compartment of the caddy", "rear compartment of the caddy",
                                       "back compartment of the desk caddy"],
                                      ["the rear section of the desk caddy", "the compartment at the back of the caddy",
                                       "the back slot of the desk organizer"]),
    "microwave": (["microwave", "microwave oven", "microwave"],
                  ["the small microwave oven", "the white microwave", "the microwave on the counter"]),
}

# Where the object is, as in the original (": light alternatives, descriptive alternatives").
L = {
    "between the plate and the ramekin": (["between the plate and the ramekin", "between the ramekin and the plate"],
                                          ["that sits between the plate and the ramekin",
                                           "that is located between the ramekin and the plate"]),
    "next to the ramekin": (["next to the ramekin", "beside the ramekin"],
                            ["that is right next to the ramekin", "sitting beside the small ramekin"]),
    "from table center": (["from table center", "from the center of the table"],
                          ["that sits in the middle of the table", "from the very center of the table"]),
    "on the cookie box": (["on the cookie box", "on top of the cookie box"],
                          ["that is resting on the cookie box", "sitting on top of the box of cookies"]),
    "in the top drawer of the wooden cabinet": (["in the top drawer of the wooden cabinet",
                                                 "inside the top drawer of the wooden cabinet"],
                                                ["that is inside the top drawer of the wooden cabinet",
                                                 "lying in the upper drawer of the wooden cupboard"]),
    "on the ramekin": (["on the ramekin", "on top of the ramekin"],
                       ["that is resting on the ramekin", "stacked on top of the small ramekin"]),
    "next to the cookie box": (["next to the cookie box", "beside the cookie box"],
                               ["that is right next to the cookie box", "sitting beside the box of cookies"]),
    "on the stove": (["on the stove", "on top of the stove"],
                     ["that is sitting on the stove", "resting on top of the cooktop"]),
    "next to the plate": (["next to the plate", "beside the plate"],
                          ["that is right next to the plate", "sitting beside the plate"]),
    "on the wooden cabinet": (["on the wooden cabinet", "on top of the wooden cabinet"],
                              ["that is sitting on the wooden cabinet", "resting on top of the wooden cupboard"]),
}

# Relations: light alternatives (first = original wording).
R = {"on": ["on", "onto", "on top of"], "in": ["in", "into", "inside"], "on top of": ["on top of", "onto", "on"],
     "to the right of": ["to the right of", "on the right side of", "just right of"],
     "to the front of": ["to the front of", "in front of", "to the front side of"]}

PICK = ["pick up", "grab", "take", "lift", "grasp", "pick"]
PLACE = ["place {}", "put {}", "set {}", "put {} down", "lay {}"]   # {} = the object ("it")
PUT = ["put", "place", "set", "move"]
THEN = [" and ", " and then ", ", then ", " and afterwards "]

# What else is in each task's scene (from its exported task JSON: objects and fixtures), as
# (phrase, word(s) that mark it as part of the instruction). Level 5 may say to leave these alone.
_ITEM = {"black_bowl": ("the other black bowl", None), "cookies": ("the cookie box", "cookie"),
         "ramekin": ("the ramekin", "ramekin"), "plate": ("the plate", "plate"), "stove": ("the stove", "stove"),
         "wooden_cabinet": ("the wooden cabinet", ("cabinet", "drawer")), "alphabet_soup": ("the alphabet soup", "soup"),
         "basket": ("the basket", "basket"), "butter": ("the butter", "butter"),
         "cream_cheese": ("the cream cheese", "cheese"), "milk": ("the milk carton", "milk"),
         "salad_dressing": ("the salad dressing", "dressing"), "tomato_sauce": ("the tomato sauce", "tomato"),
         "orange_juice": ("the orange juice", "juice"), "ketchup": ("the ketchup", "ketchup"),
         "bbq_sauce": ("the bbq sauce", "bbq"), "chocolate_pudding": ("the chocolate pudding", "pudding"),
         "bowl": ("the black bowl", "bowl"), "wine_bottle": ("the wine bottle", "wine bottle"),
         "wine_rack": ("the wine rack", "rack"), "frypan": ("the frying pan", "pan"),
         "white_cabinet": ("the white cabinet", ("cabinet", "drawer")), "white_mug": ("the white mug", "white mug"),
         "red_mug": ("the red mug", "red mug"), "yellow_white_mug": ("the yellow and white mug", "yellow"),
         "book": ("the book", "book"), "caddy": ("the desk caddy", "caddy"),
         "microwave": ("the microwave", "microwave"),
         "moka_pot": ("the moka pot", "moka")}
_SPATIAL = ["black_bowl", "cookies", "ramekin", "plate", "stove", "wooden_cabinet"]
_OBJECT = [["alphabet_soup", "butter", "cream_cheese", "milk", "salad_dressing", "tomato_sauce"],
           ["alphabet_soup", "butter", "cream_cheese", "milk", "orange_juice", "tomato_sauce"],
           ["alphabet_soup", "cream_cheese", "ketchup", "milk", "salad_dressing", "tomato_sauce"],
           ["alphabet_soup", "bbq_sauce", "chocolate_pudding", "cream_cheese", "ketchup", "salad_dressing"],
           ["alphabet_soup", "bbq_sauce", "cream_cheese", "ketchup", "milk", "salad_dressing"],
           ["bbq_sauce", "butter", "chocolate_pudding", "milk", "orange_juice", "tomato_sauce"],
           ["bbq_sauce", "butter", "chocolate_pudding", "ketchup", "orange_juice", "tomato_sauce"],
           ["butter", "chocolate_pudding", "cream_cheese", "milk", "orange_juice", "tomato_sauce"],
           ["alphabet_soup", "bbq_sauce", "chocolate_pudding", "ketchup", "orange_juice", "salad_dressing"],
           ["bbq_sauce", "butter", "chocolate_pudding", "ketchup", "orange_juice", "salad_dressing"]]
_GOAL = ["bowl", "cream_cheese", "plate", "wine_bottle", "stove", "wine_rack", "wooden_cabinet"]
_LIVING = ["alphabet_soup", "basket", "butter", "cream_cheese", "ketchup", "milk", "orange_juice", "tomato_sauce"]
_TEN = [_LIVING, _LIVING, ["frypan", "moka_pot", "stove"], ["bowl", "wine_bottle", "white_cabinet", "wine_rack"],
        ["plate", "white_mug", "red_mug", "yellow_white_mug"], ["book", "yellow_white_mug", "caddy"],
        ["chocolate_pudding", "plate", "white_mug", "red_mug"],
        ["alphabet_soup", "basket", "cream_cheese", "ketchup", "tomato_sauce"], ["moka_pot", "stove"],
        ["white_mug", "yellow_white_mug", "microwave"]]
SCENE_ITEMS = {"libero_spatial": [_SPATIAL] * 10, "libero_object": [o + ["basket"] for o in _OBJECT],
               "libero_goal": [_GOAL] * 10, "libero_10": _TEN}


def others(suite: str, index: int) -> list[str]:
    """Scene items the instruction does not mention."""
    original = TASKS[suite][index][0]
    out = []
    for key in SCENE_ITEMS[suite][index]:
        phrase, words = _ITEM[key]
        words = (words,) if isinstance(words, str) else words or ()
        if not any(w in original for w in words):
            out.append(phrase)
    return out


CONTEXT = [
    "We are expecting guests later today.", "The kitchen could use a little tidying.",
    "It has been a long and busy day.", "I just finished my coffee.", "The light in here is a bit dim today.",
    "Someone left the radio on in the other room.", "I will water the plants after this.",
    "There is no rush at all.", "The weather outside is lovely this afternoon.",
    "I am trying to get the room organized.", "My sister is coming over for dinner.",
    "This table was cleaned this morning.",
]
LEAVE = ["{o} can stay exactly where it is.", "Please do not worry about {o}.", "Leave {o} alone.",
         "Ignore {o} for now.", "{o} is not part of this.", "Nothing needs to happen to {o}."]
POLITE = ["please {}", "{}, please", "could you {}?", "can you {}?", "would you {}?", "I'd like you to {}.",
          "go ahead and {}.", "your task is to {}.", "kindly {}.", "I need you to {}."]


def _clause_pick_place(obj, loc, rel, dst):
    return {"kind": "pick_place", "obj": obj, "loc": loc, "rel": rel, "dst": dst}


def _put(obj, rel, dst):
    return {"kind": "put", "obj": obj, "rel": rel, "dst": dst}


# suite -> [(original instruction, clauses)]
TASKS = {
    "libero_spatial": [
        (f"pick up the black bowl {loc} and place it on the plate",
         [_clause_pick_place("black bowl", loc, "on", "plate")])
        for loc in ["between the plate and the ramekin", "next to the ramekin", "from table center",
                    "on the cookie box", "in the top drawer of the wooden cabinet", "on the ramekin",
                    "next to the cookie box", "on the stove", "next to the plate", "on the wooden cabinet"]],
    "libero_object": [
        (f"pick up the {obj} and place it in the basket", [_clause_pick_place(obj, None, "in", "basket")])
        for obj in ["alphabet soup", "cream cheese", "salad dressing", "bbq sauce", "ketchup", "tomato sauce",
                    "butter", "milk", "chocolate pudding", "orange juice"]],
    "libero_goal": [
        ("open the middle drawer of the cabinet", [{"kind": "open", "obj": "middle drawer of the cabinet"}]),
        ("put the bowl on the stove", [_put("bowl", "on", "stove")]),
        ("put the wine bottle on top of the cabinet", [_put("wine bottle", "on", "top of the cabinet")]),
        ("open the top drawer and put the bowl inside",
         [{"kind": "open", "obj": "top drawer"}, {"kind": "put_inside", "obj": "bowl", "dst": "top drawer"}]),
        ("put the bowl on top of the cabinet", [_put("bowl", "on top of", "cabinet")]),
        ("push the plate to the front of the stove", [{"kind": "push", "obj": "plate", "rel": "to the front of",
                                                        "dst": "stove"}]),
        ("put the cream cheese in the bowl", [_put("cream cheese", "in", "bowl")]),
        ("turn on the stove", [{"kind": "turn_on", "obj": "stove"}]),
        ("put the bowl on the plate", [_put("bowl", "on", "plate")]),
        ("put the wine bottle on the rack", [_put("wine bottle", "on", "rack")]),
    ],
    "libero_10": [
        ("put both the alphabet soup and the tomato sauce in the basket",
         [{"kind": "put_both", "objs": ["alphabet soup", "tomato sauce"], "rel": "in", "dst": "basket"}]),
        ("put both the cream cheese box and the butter in the basket",
         [{"kind": "put_both", "objs": ["cream cheese box", "butter"], "rel": "in", "dst": "basket"}]),
        ("turn on the stove and put the moka pot on it",
         [{"kind": "turn_on", "obj": "stove"}, {"kind": "put_it", "obj": "moka pot", "rel": "on", "dst": "stove"}],
         ),
        ("put the black bowl in the bottom drawer of the cabinet and close it",
         [_put("black bowl", "in", "bottom drawer of the cabinet"),
          {"kind": "close_it", "obj": "bottom drawer of the cabinet"}]),
        ("put the white mug on the left plate and put the yellow and white mug on the right plate",
         [_put("white mug", "on", "left plate"), _put("yellow and white mug", "on", "right plate")]),
        ("pick up the book and place it in the back compartment of the caddy",
         [_clause_pick_place("book", None, "in", "back compartment of the caddy")]),
        ("put the white mug on the plate and put the chocolate pudding to the right of the plate",
         [_put("white mug", "on", "plate"), _put("chocolate pudding", "to the right of", "plate")]),
        ("put both the alphabet soup and the cream cheese box in the basket",
         [{"kind": "put_both", "objs": ["alphabet soup", "cream cheese box"], "rel": "in", "dst": "basket"}]),
        ("put both moka pots on the stove",
         [{"kind": "put_both_plural", "obj": "moka pots", "rel": "on", "dst": "stove"}]),
        ("put the yellow and white mug in the microwave and close it",
         [_put("yellow and white mug", "in", "microwave"), {"kind": "close_it", "obj": "microwave"}]),
    ],
}


# ---------------------------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------------------------

def _alt(rng: random.Random, options: list[str], level: int) -> str:
    """One of `options` (the first is the original wording); level 1 mostly keeps the original, so a
    light paraphrase changes one or two words."""
    return options[0] if level == 1 and rng.random() < 0.65 else rng.choice(options)


def _noun(rng: random.Random, name: str, level: int) -> str:
    """'the X' for a noun phrase: light alternatives up to level 3, descriptive ones at 4-5."""
    light, desc = N[name]
    return "the " + _alt(rng, light, level) if level <= 3 else rng.choice(desc)


def _loc(rng: random.Random, loc: str | None, level: int) -> str:
    if loc is None:
        return ""
    light, desc = L[loc]
    return " " + (_alt(rng, light, level) if level <= 3 else rng.choice(desc))


def _rel(rng: random.Random, rel: str, level: int = 3) -> str:
    return _alt(rng, R[rel], level)


def _clause(rng: random.Random, c: dict, level: int) -> str:
    """One clause as an imperative, with verbs varied from level 1 on."""
    k = c["kind"]
    alt = lambda options: _alt(rng, options, level)  # noqa: E731
    noun = lambda name: _noun(rng, name, level)  # noqa: E731
    if k == "pick_place":
        obj, loc, dst = noun(c["obj"]), _loc(rng, c.get("loc"), level), noun(c["dst"])
        place = alt(PLACE).format("it")
        return f"{alt(PICK)} {obj}{loc}{alt(THEN)}{place} {_rel(rng, c['rel'], level)} {dst}"
    if k == "put":
        return f"{alt(PUT)} {noun(c['obj'])} {_rel(rng, c['rel'], level)} {noun(c['dst'])}"
    if k == "put_inside":
        return f"{alt(PUT)} {noun(c['obj'])} {alt(['inside', 'in it', 'inside it', 'in there'])}"
    if k == "put_it":
        return f"{alt(PUT)} {noun(c['obj'])} {alt(['on it', 'on top of it', 'onto it'])}"
    if k == "put_both":
        a, b = (noun(o) for o in c["objs"])
        if level > 1 and rng.random() < 0.5:
            a, b = b, a
        both = alt(["both {a} and {b}", "{a} and {b}", "{a} as well as {b}", "{a} together with {b}"])
        return f"{alt(PUT)} {both.format(a=a, b=b)} {_rel(rng, c['rel'], level)} {noun(c['dst'])}"
    if k == "put_both_plural":
        obj = alt(N[c["obj"]][0]) if level <= 3 else rng.choice(["metal moka pots", "little espresso makers",
                                                                 "stovetop coffee pots"])
        both = alt(["both {o}", "the two {o}", "each of the {o}", "both of the {o}"]).format(o=obj)
        return f"{alt(PUT)} {both} {_rel(rng, c['rel'], level)} {noun(c['dst'])}"
    if k == "open":
        return f"{alt(['open', 'pull open', 'slide open'])} {noun(c['obj'])}"
    if k == "close_it":
        return alt(["close it", "shut it", "push it closed", "close it again"])
    if k == "turn_on":
        return alt(["turn on {o}", "switch on {o}", "power on {o}", "turn {o} on", "switch {o} on"]).format(
            o=noun(c["obj"]))
    if k == "push":
        return f"{alt(['push', 'slide', 'shove'])} {noun(c['obj'])} {_rel(rng, c['rel'], level)} {noun(c['dst'])}"
    raise ValueError(f"unknown clause kind {k!r}")


def _light(rng: random.Random, clauses: list[dict]) -> str:
    parts = [_clause(rng, c, 1) for c in clauses]
    return parts[0] if len(parts) == 1 else _alt(rng, THEN, 1).join(parts)


def _restructured(rng: random.Random, clauses: list[dict]) -> str:
    """Level 3: goal first, relative clauses, or reordered clauses, with noun synonyms."""
    if len(clauses) > 1:
        a, b = (_clause(rng, c, 3) for c in clauses)
        return rng.choice([f"first {a}, and once that is done, {b}", f"{a}; after that, {b}",
                           f"start by doing this: {a}. then {b}", f"{a}. when you are done with that, {b}"])
    c = clauses[0]
    k = c["kind"]
    if k in ("pick_place", "put"):
        obj, loc = _noun(rng, c["obj"], 3), _loc(rng, c.get("loc"), 3)
        dst, rel, base = _noun(rng, c["dst"], 3), _rel(rng, c["rel"]), R[c["rel"]][0]
        pick, place = rng.choice(PICK), rng.choice(PLACE)
        return rng.choice([f"{dst} is where {obj}{loc} should go; {pick} it and {place.format('it')} there",
                           f"{place.format(obj + loc)} {rel} {dst}", f"get {obj}{loc} {rel} {dst}",
                           f"{base} {dst}: that is where {obj}{loc} belongs",
                           f"move {obj}{loc} so that it ends up {base} {dst}",
                           f"take {obj}{loc}, then {place.format('it')} {rel} {dst}"])
    if k in ("put_both", "put_both_plural"):
        dst, rel, put = _noun(rng, c["dst"], 3), _rel(rng, c["rel"]), rng.choice(PUT)
        if k == "put_both":
            a, b = (_noun(rng, o, 3) for o in c["objs"])
            return rng.choice([f"{rel} {dst}, {put} both {a} and {b}", f"{a} and {b} both belong {rel} {dst}; {put} "
                               "them there", f"get {b} and {a} {rel} {dst}",
                               f"{dst} should end up with {a} and {b} {rel} it"])
        obj = rng.choice(N[c["obj"]][0])
        return rng.choice([f"both {obj} belong {rel} {dst}; {put} them there", f"get the two {obj} {rel} {dst}",
                           f"{rel} {dst}, {put} both {obj}", f"{dst} should end up with both {obj} {rel} it"])
    if k == "open":
        return rng.choice(["{o} should be opened", "get {o} open", "make sure {o} is open",
                           "{o} needs to be open; open it", "open up {o}"]).format(o=_noun(rng, c["obj"], 3))
    if k == "turn_on":
        return rng.choice(["{o} should be switched on", "get {o} turned on", "make sure {o} is on",
                           "{o} needs to be on; turn it on", "have {o} switched on"]).format(o=_noun(rng, c["obj"], 3))
    if k == "push":
        obj, rel, dst = _noun(rng, c["obj"], 3), _rel(rng, c["rel"]), _noun(rng, c["dst"], 3)
        return rng.choice([f"{obj} needs to go {rel} {dst}; push it there", f"move {obj} {rel} {dst} by pushing it"])
    raise ValueError(f"unknown clause kind {k!r}")


def _steps(rng: random.Random, c: dict) -> list[str]:
    """Level 4-5: one clause as explicit steps with descriptive noun phrases."""
    k, rel = c["kind"], _rel(rng, c["rel"]) if "rel" in c else ""
    how = lambda: rng.choice(["gently", "carefully", "slowly"])  # noqa: E731
    if k == "pick_place":
        obj, loc, dst = _noun(rng, c["obj"], 4), _loc(rng, c.get("loc"), 4), _noun(rng, c["dst"], 4)
        return [f"reach over and {rng.choice(['carefully', 'gently', 'firmly'])} {rng.choice(PICK)} {obj}{loc}",
                f"{how()} {rng.choice(PLACE).format('it')} {rel} {dst}"]
    if k in ("put", "put_it"):
        obj, dst = _noun(rng, c["obj"], 4), _noun(rng, c["dst"], 4)
        return [f"{rng.choice(['pick up', 'grab', 'take hold of'])} {obj}", f"{how()} {rng.choice(PLACE).format('it')} "
                f"{rel} {dst}"]
    if k == "put_inside":
        return [f"{rng.choice(['pick up', 'grab'])} {_noun(rng, c['obj'], 4)}",
                f"{how()} place it inside {_noun(rng, c['dst'], 4)}"]
    if k in ("put_both", "put_both_plural"):
        return [_clause(rng, c, 4) + ", one at a time"]
    if k == "open":
        return [f"take the handle and {rng.choice(['pull open', 'slide open'])} {_noun(rng, c['obj'], 4)}"]
    if k == "close_it":
        return [f"{rng.choice(['push', 'slide'])} {_noun(rng, c['obj'], 4)} closed again"]
    if k == "turn_on":
        return [f"{rng.choice(['turn', 'rotate'])} the knob to switch on {_noun(rng, c['obj'], 4)}"]
    if k == "push":
        return [f"{how()} push {_noun(rng, c['obj'], 4)} across the table until it is {rel} {_noun(rng, c['dst'], 4)}"]
    raise ValueError(f"unknown clause kind {k!r}")


def _verbose(rng: random.Random, clauses: list[dict]) -> str:
    """Level 4: polite, step by step, descriptive noun phrases."""
    steps = [s for c in clauses for s in _steps(rng, c)]
    style = rng.randrange(3)
    if style == 0:
        if len(steps) == 1:
            body = f"{rng.choice(['Here is what I need:', 'This is the job:', 'One thing to do:'])} {steps[0]}."
        else:
            words = ["First", "Next", "Then"]
            body = " ".join(f"{'Finally' if i == len(steps) - 1 else words[min(i, 2)]}, {s}."
                            for i, s in enumerate(steps))
        return rng.choice(["I could use your help with something. ", "Listen carefully. ", ""]) + body
    if style == 1:
        thanks = rng.choice(["Thank you!", "Thanks a lot.", "Much appreciated."])
        return f"Would you be so kind as to {', and then '.join(steps)}? {thanks}"
    thanks = rng.choice(["Thanks.", "Thank you very much.", ""])
    return f"When you have a moment, please {', after which you should '.join(steps)}. {thanks}".strip()


def _distracting(rng: random.Random, clauses: list[dict], items: list[str]) -> str:
    """Level 5: the verbose request with irrelevant sentences before and after it."""
    body = _verbose(rng, clauses)
    before = rng.sample(CONTEXT, 2)
    after = rng.choice(LEAVE).format(o=rng.choice(items)) if items else "Everything else can stay where it is."
    after = after[0].upper() + after[1:]
    order = [before[0], before[1], body, after] if rng.random() < 0.5 else [before[0], body, after, before[1]]
    return " ".join(order)


def _tidy(s: str) -> str:
    s = re.sub(r"\s+", " ", s).strip()
    s = re.sub(r" ([,.;:?!])", r"\1", s)
    s = re.sub(r"([.?!] )([a-z])", lambda m: m.group(1) + m.group(2).upper(), s)
    return s[0].upper() + s[1:] if s else s


def _norm(s: str) -> str:
    """Words only: two rewrites that differ in punctuation or hyphens count as the same."""
    return " ".join(re.findall(r"[a-z0-9]+", s.lower()))


def rewrites(suite: str, index: int) -> dict[str, list[str]]:
    original, clauses = TASKS[suite][index]
    items = others(suite, index)
    out: dict[str, list[str]] = {}
    seen = {_norm(original)}
    for level in range(1, 6):
        rng = random.Random(f"{suite}/{index}/{level}")
        pool: list[str] = []
        for _ in range(5000):
            if level == 1:
                s = _light(rng, clauses)
            elif level == 2:
                s = rng.choice(POLITE).format(_light(rng, clauses))
            elif level == 3:
                s = _restructured(rng, clauses)
            elif level == 4:
                s = _verbose(rng, clauses)
            else:
                s = _distracting(rng, clauses, items)
            s = _tidy(s) if level >= 2 else s
            if _norm(s) not in seen:
                seen.add(_norm(s))
                pool.append(s)
            if len(pool) == POOL:
                break
        if len(pool) < POOL:
            raise RuntimeError(f"{suite} task {index} level {level}: only {len(pool)} distinct rewrites")
        out[str(level)] = pool
    return out


def build() -> dict:
    data = {"version": 1, "pool": POOL, "suites": {}}
    for suite, tasks in TASKS.items():
        data["suites"][suite] = [{"original": t[0], "levels": rewrites(suite, i)} for i, t in enumerate(tasks)]
    return data


def dumps(data: dict) -> str:
    return json.dumps(data, indent=1, ensure_ascii=False) + "\n"


def main(argv: list[str]) -> int:
    text = dumps(build())
    if "--check" in argv:
        same = OUT.exists() and OUT.read_text() == text
        print("language.json is up to date" if same else "language.json differs from what build_language.py builds")
        return 0 if same else 1
    OUT.write_text(text)
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
