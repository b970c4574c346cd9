"""Instruction phrasing: the templates, verb and phrase synonyms, and the held-out split.

Every function here takes the already-chosen meaning of a task (which object, which target,
which direction...) as display phrases ("red moon", "star", "pen") and returns every phrasing
of it as `(text, held_out)` pairs. `held_out` is True when the phrasing uses at least one
test-only word (a held-out verb or phrase): such phrasings are produced only for the "test"
instruction split and never for "train", so an evaluation on the test split measures
generalisation to unseen phrasings of seen meanings. The held-out words: the verbs "shift",
"scoot", "drag"; "alongside" / "up against" (block2block); "all the way to" (absolute
location); "a tad" (relative location); "directly above/below/left of/right of" (block-relative
location); "isolate" and "cluster" (separate). Sampling (tasks.sample_task) and counting
(tasks.enumerate_instructions) both go through these functions, so they cannot disagree.

Directions follow board.py's image convention: "up"/"top" = small x, "left" = small y.
"""

from __future__ import annotations

from itertools import product

Phrasing = tuple[str, bool]  # (instruction text, uses a held-out word)
SPLITS = ("train", "test")

# Word lists are (phrase, held_out). The held-out verbs are plain synonyms of seen ones.
HELD_OUT_VERBS = (("shift", True), ("scoot", True), ("drag", True))
_PUSH_VERBS = (
    ("push", False), ("move", False), ("slide", False),
    ("nudge", False), ("shove", False), ("guide", False),
)
_PLACE_VERBS = (("bring", False), ("put", False), ("get", False), ("take", False))
VERBS = {
    "block2block": _PUSH_VERBS + _PLACE_VERBS + HELD_OUT_VERBS,
    "block2absolutelocation": _PUSH_VERBS + _PLACE_VERBS + HELD_OUT_VERBS,
    "block2relativelocation": _PUSH_VERBS + HELD_OUT_VERBS,
    "block2blockrelativelocation": _PUSH_VERBS + (("bring", False), ("put", False),
                                                  ("get", False), ("place", False))
    + HELD_OUT_VERBS,
    "separate": (("pull", False),) + _PUSH_VERBS + (("take", False), ("get", False))
    + HELD_OUT_VERBS,
}

# block2block: "{verb} the {obj} {prep} the {target}"
BLOCK2BLOCK_PREPOSITIONS = (
    ("to", False), ("towards", False), ("close to", False), ("next to", False),
    ("near", False), ("up to", False), ("beside", False), ("right next to", False),
    ("against", False), ("by", False),
    ("alongside", True), ("up against", True),
)

# block2absolutelocation: "{verb} the {obj} {prep} the {location phrase}"; 31 location phrases.
LOCATION_PHRASES: dict[str, tuple[str, ...]] = {
    "top_left": ("top left", "top left corner", "upper left corner", "top left of the board"),
    "top": ("top", "top side", "top edge"),
    "top_right": ("top right", "top right corner", "upper right corner", "top right of the board"),
    "left": ("left side", "left edge", "left side of the board"),
    "center": ("center", "middle", "center of the board"),
    "right": ("right side", "right edge", "right side of the board"),
    "bottom_left": ("bottom left", "bottom left corner", "lower left corner",
                    "bottom left of the board"),
    "bottom": ("bottom", "bottom side", "bottom edge"),
    "bottom_right": ("bottom right", "bottom right corner", "lower right corner",
                     "bottom right of the board"),
}
LOCATION_PREPOSITIONS = (("to", False), ("towards", False), ("over to", False),
                         ("all the way to", True))

# block2relativelocation: directions and the "slightly" (near) modifiers.
DIRECTION_WORDS: dict[str, tuple[str, ...]] = {
    "up": ("up", "upwards"),
    "down": ("down", "downwards"),
    "left": ("left", "to the left"),
    "right": ("right", "to the right"),
}
DIAGONAL_FORMS = ("{a} and {b}", "{a} and then {b}", "diagonally {a} and {b}",
                  "{a} and {b} diagonally")
SLIGHTLY_WORDS = (("slightly", False), ("a bit", False), ("a little", False),
                  ("a little bit", False), ("somewhat", False), ("a tad", True))
DIRECTIONS = ("up", "down", "left", "right", "up_left", "up_right", "down_left", "down_right")

# block2blockrelativelocation: "{verb} the {obj} {relation} the {target}".
RELATION_PHRASES: dict[str, tuple[Phrasing, ...]] = {
    "up": (("above", False), ("to the top of", False), ("to the top side of", False),
           ("directly above", True)),
    "down": (("below", False), ("to the bottom of", False), ("to the bottom side of", False),
             ("directly below", True)),
    "left": (("to the left of", False), ("left of", False), ("just left of", False),
             ("to the left side of", False), ("directly left of", True)),
    "right": (("to the right of", False), ("right of", False), ("just right of", False),
              ("to the right side of", False), ("directly right of", True)),
    "up_left": (("to the top left of", False), ("to the top left side of", False),
                ("diagonally up and to the left of", False)),
    "up_right": (("to the top right of", False), ("to the top right side of", False),
                 ("diagonally up and to the right of", False)),
    "down_left": (("to the bottom left of", False), ("to the bottom left side of", False),
                  ("diagonally down and to the left of", False)),
    "down_right": (("to the bottom right of", False), ("to the bottom right side of", False),
                   ("diagonally down and to the right of", False)),
}

# separate: "{verb} the {obj} apart from / away from the {avoid}", "separate the {obj} from ..."
SEPARATE_FORMS = (("{verb} the {obj} apart from the {avoid}", False),
                  ("{verb} the {obj} away from the {avoid}", False))
SEPARATE_FIXED = (("separate the {obj} from the {avoid}", False),
                  ("isolate the {obj} from the {avoid}", True))
GROUP_WORDS = (("group", False), ("clump", False), ("group of blocks", False),
               ("cluster", True))
REST_WORDS = (("rest of the blocks", False), ("other blocks", False))


def select(phrasings: list[Phrasing], split: str) -> list[str]:
    """The phrasings allowed in an instruction split: "train" = no held-out word, "test" = some."""
    if split not in SPLITS:
        raise ValueError(f"unknown instruction split {split!r}: expected one of {SPLITS}")
    want = split == "test"
    return [text for text, held in phrasings if held == want]


def block2block(obj: str, target: str) -> list[Phrasing]:
    """Phrasings of 'push obj until it touches target'."""
    return [(f"{v} the {obj} {p} the {target}", hv or hp)
            for (v, hv), (p, hp) in product(VERBS["block2block"], BLOCK2BLOCK_PREPOSITIONS)]


def block2absolutelocation(obj: str, location: str) -> list[Phrasing]:
    """Phrasings of 'push obj to a board location' (a key of LOCATION_PHRASES)."""
    return [(f"{v} the {obj} {p} the {loc}", hv or hp)
            for (v, hv), (p, hp), loc in product(VERBS["block2absolutelocation"],
                                                 LOCATION_PREPOSITIONS,
                                                 LOCATION_PHRASES[location])]


def direction_phrases(direction: str) -> list[str]:
    """Natural-language forms of one of DIRECTIONS ("up_left" -> "up and then to the left", ...)."""
    if "_" not in direction:
        return list(DIRECTION_WORDS[direction])
    first, second = direction.split("_")
    return [form.format(a=a, b=b) for form, a, b in
            product(DIAGONAL_FORMS, DIRECTION_WORDS[first], DIRECTION_WORDS[second])]


def block2relativelocation(obj: str, direction: str, near: bool) -> list[Phrasing]:
    """Phrasings of 'push obj in a direction', `near` for the short ("slightly") distance."""
    out = []
    for (v, hv), d in product(VERBS["block2relativelocation"], direction_phrases(direction)):
        if not near:
            out.append((f"{v} the {obj} {d}", hv))
            continue
        out.append((f"slightly {v} the {obj} {d}", hv))
        for s, hs in SLIGHTLY_WORDS:
            out.append((f"{v} the {obj} {s} {d}", hv or hs))
            out.append((f"{v} the {obj} {d} {s}", hv or hs))
    return out


def block2blockrelativelocation(obj: str, target: str, direction: str) -> list[Phrasing]:
    """Phrasings of 'push obj to the side `direction` of target'."""
    return [(f"{v} the {obj} {r} the {target}", hv or hr)
            for (v, hv), (r, hr) in product(VERBS["block2blockrelativelocation"],
                                            RELATION_PHRASES[direction])]


def avoid_phrases(avoid: tuple[str, ...] | list[str], everyone_else: bool) -> list[Phrasing]:
    """Ways to name the neighbours a block is separated from (closest first).

    One to three neighbours are listed by name ("blue cube", "blue cube and star",
    "blue cube, star, and green block"); from three on a group word may replace the list; when
    the neighbours are all the other objects (and more than one) "rest of the blocks" also fits.
    """
    n = len(avoid)
    out: list[Phrasing] = []
    if n == 1:
        out.append((avoid[0], False))
    elif n == 2:
        out.append((f"{avoid[0]} and {avoid[1]}", False))
    elif n == 3:
        out.append((f"{avoid[0]}, {avoid[1]}, and {avoid[2]}", False))
    if n >= 3:
        out.extend(GROUP_WORDS)
    if everyone_else and n >= 2:
        out.extend(REST_WORDS)
    return out


def separate(obj: str, avoid: tuple[str, ...] | list[str], everyone_else: bool) -> list[Phrasing]:
    """Phrasings of 'push obj away from its neighbours' (`avoid`: their phrases, closest first)."""
    out = []
    for a, ha in avoid_phrases(avoid, everyone_else):
        for (form, hf), (v, hv) in product(SEPARATE_FORMS, VERBS["separate"]):
            out.append((form.format(verb=v, obj=obj, avoid=a), hf or hv or ha))
        for form, hf in SEPARATE_FIXED:
            out.append((form.format(obj=obj, avoid=a), hf or ha))
    return out
