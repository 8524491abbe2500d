"""The word lists and terms the QC rules match answers against: English, the catalog's kinds and
colours, label words and units."""

from __future__ import annotations

from paragon_data.catalog import KINDS, PALETTE
from paragon_data.instructions import plural
from paragon_data.relations import (
    ORDINAL_WORDS,
    PATH_WORDS,
    PLACE_WORDS,
    RELATION_WORDS,
)

# Words of a kind's synonyms that do not name the object on their own ("coffee" of "coffee mug").
_MODIFIERS = frozenset({"coffee", "rubber", "dinner", "traffic", "piece", "plush"})

_FUNCTION_WORDS = """
a an the this that these those it its it's them they one ones some any each other another all both either
to of in on at by for from with into onto over under near next behind front left right back side between
and or but so then than as if is are be been being was were will would can could should must may might do
does did done not no yes there here where which who what when how please just also very more most less
up down out off away around across along toward towards beside besides above below middle center centre
put place move set position pick grab take bring slide push drop leave make keep go get lift
i you we my your our me us he she his her him
""".split()
_PLACEMENT_WORDS = """
table top end ends edge corner space spot area closer nearer farther further far close slightly little bit
between among directly right-hand left-hand object objects item items thing things small big large medium
tall short round square long tiny huge other first second third last same two three four
""".split()


def _catalog_words() -> set[str]:
    words: set[str] = set()
    for info in KINDS.values():
        for phrase in (info.kind, info.plural, *info.synonyms):
            words.update(phrase.lower().split())
            words.update(plural(phrase).lower().split())
    for colour in PALETTE:
        words.add(colour.name)
        words.update(colour.synonyms)
    return words


#: The word list of ``not_english``: function words, placement words, the relation vocabulary,
#: the catalog's kinds and colours.
ENGLISH_WORDS: frozenset[str] = (
    frozenset(_FUNCTION_WORDS)
    | frozenset(_PLACEMENT_WORDS)
    | frozenset(RELATION_WORDS)
    | frozenset(PLACE_WORDS + ORDINAL_WORDS + PATH_WORDS)
    | frozenset(_catalog_words())
)

# Words that name no object but may stand beside a label ("number 6", "piece 3"), with the
# catalog's words, for the labels of ``off_topic``.
LABEL_HEADS = ("number", "no", "piece", "object", "item", "logo", "square")
# Words after "block 2" that make the number a distance, not a name ("2 inches").
UNITS = (
    "inch", "inches", "cm", "centimeters", "centimetres", "mm", "feet", "foot", "ft", "space", "spaces", "unit",
    "units", "step", "steps", "square", "squares", "times", "width", "widths", "length", "lengths", "percent",
    "row", "rows", "column", "columns", "block", "blocks", "brick", "bricks", "cube", "cubes", "height", "heights",
    "spot", "spots", "place", "places", "position", "positions", "more", "half", "quarter", "third", "thirds",
)  # fmt: skip


def normalise(text: str) -> str:
    """What duplicate checks compare (the SQL ``_norm`` of ``rules`` does the same): lower case,
    runs of anything but letters and digits folded into one space."""
    import re

    return " ".join(re.sub(r"[^\w]|_", " ", text.lower()).split())


def kind_terms(kind: str) -> list[str]:
    """Single words that name an object of ``kind``: its words, its synonyms', their plurals."""
    terms: set[str] = set()
    info = KINDS.get(kind)
    for phrase in (kind, *(info.synonyms if info else ())):
        for form in (phrase, plural(phrase)):
            terms.update(w for w in form.lower().split() if w not in _MODIFIERS)
    return sorted(terms)


def colour_terms(colour: str) -> list[str]:
    """Single words that name ``colour``: its name and the palette's synonyms."""
    terms = {colour.lower()}
    for c in PALETTE:
        if c.name == colour:
            terms.update(s.lower() for s in c.synonyms)
    return sorted(terms)


def target_terms(kind: str, colour: str) -> list[str]:
    """Single words that name an object of ``kind`` and ``colour`` (see ``missing_target``)."""
    return sorted(set(kind_terms(kind)) | set(colour_terms(colour)))


def regex_words(words: list[str]) -> str:
    """A regex alternation of ``words``, longest first (so "blocks" wins over "block")."""
    import re

    return "|".join(re.escape(w) for w in sorted(set(words), key=lambda w: (-len(w), w)))
