"""The words and shares the simulated crowd writes with, calibrated on real crowd text
(``benchmarks/crowd_realism.py``): styles, relation, image, compass and touch phrases, path
steps, casual frames, droppable words, the keyboard for typos, and the bad kinds' texts."""

from __future__ import annotations

from paragon_data.instructions import (
    RELATION_PHRASES,
)

STYLES: tuple[str, ...] = ("plain", "casual", "terse", "polite", "chatty")
# Shares of the styles in the pool: real crowds write plain imperatives (about 85% start with a
# verb, about 1% use casual frames such as "pls" or "can you").
STYLE_SHARES: tuple[float, ...] = (0.88, 0.02, 0.06, 0.02, 0.02)

# How people say each relation: the template phrasings plus casual and slightly wrong ones
# ("above" for behind, "in the middle of" for between), as crowds write them.
CROWD_RELATION_PHRASES: dict[str, tuple[str, ...]] = {
    "left": RELATION_PHRASES["left"] + ("on the left of", "just left of", "to the left side of", "left from"),
    "right": RELATION_PHRASES["right"] + ("on the right of", "just right of", "to the right side of", "right from"),
    "front": RELATION_PHRASES["front"] + ("just in front of", "closer to me than", "below", "in front of"),
    "behind": RELATION_PHRASES["behind"] + ("in back of", "further back than", "above", "beyond"),
    "front-left": RELATION_PHRASES["front-left"]
    + ("front left of", "diagonally in front and left of", "below and left of"),
    "front-right": RELATION_PHRASES["front-right"]
    + ("front right of", "diagonally in front and right of", "below and right of"),
    "behind-left": RELATION_PHRASES["behind-left"] + ("back left of", "above and to the left of", "behind left of"),
    "behind-right": RELATION_PHRASES["behind-right"]
    + ("back right of", "above and to the right of", "behind right of"),
    "near": RELATION_PHRASES["near"] + ("by", "just by", "right next to", "close by", "next to"),
    "between": RELATION_PHRASES["between"] + ("in the middle of", "in the middle between", "exactly between"),
}
# How people who describe the picture say the sides (measured on real crowd text,
# benchmarks/crowd_realism.py): above / below / top / bottom in the image's sense for behind and
# front, compass words in the viewer's frame. ``where_phrase`` draws one of these families per
# clause with ``IMAGE_WORDS_SHARE`` and ``COMPASS_SHARE``, the phrasings above otherwise.
IMAGE_PHRASES: dict[str, tuple[str, ...]] = {
    "front": ("below", "just below", "directly below", "beneath", "under", "just under", "underneath"),
    "behind": ("above", "just above", "directly above", "over", "straight above", "at the top of"),
    "front-left": ("below and to the left of", "to the lower left of", "to the bottom left corner of"),
    "front-right": ("below and to the right of", "to the lower right of", "to the bottom right corner of"),
    "behind-left": ("above and to the left of", "to the upper left of", "to the top left corner of"),
    "behind-right": ("above and to the right of", "to the upper right of", "to the top right corner of"),
}
COMPASS_PHRASES: dict[str, tuple[str, ...]] = {
    "left": ("west of", "just west of"),
    "right": ("east of", "just east of"),
    "front": ("south of",),
    "behind": ("north of",),
    "front-left": ("southwest of",),
    "front-right": ("southeast of",),
    "behind-left": ("northwest of",),
    "behind-right": ("northeast of",),
}
# How people say "near" on a table: mostly by contact ("touches", "touching", "against", "flush":
# about 18% of real texts use a contact word, under 4% "next to", "beside", "by" or "near").
# Phrases that read in every frame ("so that it is ...", "..., put the mug").
TOUCH_PHRASES: tuple[str, ...] = (
    "against",
    "up against",
    "right up against",
    "flush against",
    "flush with",
    "touching",
)
IMAGE_WORDS_SHARE = 0.75  # of clauses whose relation has an image-sense phrasing
TOUCH_SHARE = 0.7  # of "near" clauses
COMPASS_SHARE = 0.2  # of clauses whose relation has a compass phrasing
# Multi-step paths: "<verb> the mug two spaces to the left of the bowl", "..., then slide it
# until it touches the bowl" (real texts: about a fifth).
PATH_SHARE = 0.2
STEPS = ("one space", "two spaces", "a space", "one block", "a little")
THEN = ("then slide it until it touches {ref}", "then push it until it almost touches {ref}",
         "then move it a bit closer to {ref}")  # fmt: skip
# A vaguer word for a relation, used when a worker is vague ("by the bowl" for "behind-left of").
VAGUE_RELATIONS: tuple[str, ...] = ("near", "by", "over by", "somewhere near", "around")

VERBS = ("put", "move", "place", "set", "slide", "push", "bring", "move", "place", "put")
FRAMES: dict[str, tuple[str, ...]] = {
    "plain": (
        "{verb} {target} {where}",
        "{verb} {target} {where}",
        "{verb} {target} {where}",
        "{verb} {target} {where}",
        "{verb} {target} {where}",
        "pick up {target} and put it {where}",
        "take {target} and place it {where}",
        "{verb} {target} so it is {where}",
        "{verb} {target} so that it is {where}",
        "{where}, {verb} {target}",
        "{target} should be {where}",
    ),
    "casual": (
        "can you {verb} {target} {where}",
        "pls {verb} {target} {where}",
        "{target} goes {where}",
        "{target} should go {where}",
        "grab {target} and drop it {where}",
        "move {target} so its {where}",
        "i want {target} {where}",
    ),
    "terse": ("{target} {where}", "{verb} {target} {where}", "{target} goes {where}"),
    "polite": (
        "please {verb} {target} {where}",
        "could you please {verb} {target} {where}",
        "please pick up {target} and put it {where}, thank you",
        "kindly {verb} {target} {where}",
    ),
    "chatty": (
        "ok so {verb} {target} over {where}",
        "the robot should pick up {target} and put it {where}",
        "{target} needs to be moved {where}",
        "alright, take {target} and {verb} it {where}",
        "you need to {verb} {target} {where}",
    ),
}
DROPPABLE = frozenset({"the", "a", "an", "of", "to", "it", "and", "so"})
_QWERTY = ("qwertyuiop", "asdfghjkl", "zxcvbnm")
NEIGHBOURS: dict[str, str] = {}
for _r, _row in enumerate(_QWERTY):
    for _c, _ch in enumerate(_row):
        near = [_row[j] for j in (_c - 1, _c + 1) if 0 <= j < len(_row)]
        near += [_QWERTY[rr][_c] for rr in (_r - 1, _r + 1) if 0 <= rr < 3 and _c < len(_QWERTY[rr])]
        NEIGHBOURS[_ch] = "".join(near)

OFF_TOPIC = (
    "nice pictures, looks like a kids playroom",
    "I am not sure what to write here sorry",
    "this is a good task, thank you very much",
    "the robot is moving things around on the table",
    "I like the colors of the toys on this table",
    "hello, hope you are having a great day",
    "these look like computer graphics to me",
    "no idea what changed here honestly",
)
SPAM_WORDS = ("good", "nice", "ok", "yes", "great", "done", "table")
GENERIC_FAST = (
    "move it to the left",
    "put it next to the other one",
    "move the object over there",
    "put {target} somewhere else",
    "move {target} a bit",
    "put {target} by the {other}",
)
