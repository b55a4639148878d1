"""Instruction vocabulary and a keyword parser: colour and garment words -> described attributes."""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

COLOUR_RGB: dict[str, tuple[int, int, int]] = {
    "red": (217, 26, 26),
    "blue": (31, 64, 217),
    "green": (26, 153, 38),
    "yellow": (242, 217, 26),
    "white": (242, 242, 242),
    "black": (15, 15, 15),
    "orange": (242, 128, 13),
    "purple": (128, 38, 166),
    "grey": (128, 128, 128),
    "pink": (242, 140, 179),
    "brown": (115, 71, 31),
}
"""Colour words and the nominal RGB of clothing paint in that colour (the default naming palette)."""

COLOURS: tuple[str, ...] = tuple(COLOUR_RGB)
SKIN_TONES: tuple[tuple[int, int, int], ...] = ((245, 204, 176), (222, 171, 133), (173, 122, 87), (115, 79, 56))
"""Nominal skin tones (RGB), light to dark."""
SKIN_RGB: tuple[int, int, int] = SKIN_TONES[1]

UPPER_WORDS: frozenset[str] = frozenset({"shirt", "top", "tshirt", "jacket", "sweater", "hoodie", "coat", "blouse", "jumper"})
LOWER_WORDS: frozenset[str] = frozenset({"trousers", "pants", "jeans", "shorts", "skirt", "slacks", "leggings"})
HAT_WORDS: frozenset[str] = frozenset({"hat", "cap", "beanie"})
BACKPACK_WORDS: frozenset[str] = frozenset({"backpack", "rucksack", "bag"})
_ALIASES: dict[str, str] = {"gray": "grey", "t-shirt": "tshirt", "tee": "tshirt", "violet": "purple"}
_SLOTS: dict[str, frozenset[str]] = {"upper": UPPER_WORDS, "lower": LOWER_WORDS, "hat": HAT_WORDS,
                                     "backpack": BACKPACK_WORDS}


def tokenize(text: str) -> list[str]:
    """Lower-case word tokens with aliases resolved ("gray" -> "grey", "t-shirt" -> "tshirt")."""
    words = re.findall(r"[a-z]+(?:-[a-z]+)?", str(text).lower())
    out: list[str] = []
    for word in words:
        word = _ALIASES.get(word, word)
        if "-" in word:
            out.extend(_ALIASES.get(part, part) for part in word.split("-"))
        else:
            out.append(word)
    return out


@dataclass(frozen=True)
class Attributes:
    """What an instruction says about the target: colour words per slot, and accessory mentions.

    ``upper``/``lower``: colour word or ``None``. ``hat``/``backpack``: ``True`` when mentioned
    (with ``hat_colour``/``backpack_colour`` if a colour is bound to them), ``False`` when not.
    """

    upper: str | None = None
    lower: str | None = None
    hat: bool = False
    backpack: bool = False
    hat_colour: str | None = None
    backpack_colour: str | None = None

    @property
    def empty(self) -> bool:
        """True when the instruction names no attribute at all (e.g. AT's generic instruction)."""
        return not (self.upper or self.lower or self.hat or self.backpack)


def _slot_of(token: str) -> str | None:
    for slot, words in _SLOTS.items():
        if token in words:
            return slot
    return None


_COPULA: frozenset[str] = frozenset({"is", "are", "coloured", "colored", "colour", "color", "of"})


def _backward_copula(tokens: list[str], slots: list[str | None], i: int, window: int, used: set[int]) -> int | None:
    """Index of a garment before colour ``i`` joined to it by a copula ("shirt that is red"), else None."""
    for j in range(i - 1, max(-1, i - 2 - window), -1):
        if tokens[j] in COLOUR_RGB:
            return None
        if slots[j] is not None:
            between = set(tokens[j + 1:i])
            return j if between & _COPULA and j not in used else None
    return None


@lru_cache(maxsize=256)
def parse_instruction(text: str, window: int = 3) -> Attributes:
    """Bind each colour word to a garment/accessory word: the one before it when a copula joins them
    ("shirt that is red"), else the nearest after it, else before it, at most ``window`` tokens away; unbound colours fill the upper, then the lower slot in order of appearance.
    Cached: grounders ask about the episode's one instruction every step (``Attributes`` is frozen).
    """
    tokens = tokenize(text)
    slots = [_slot_of(t) for t in tokens]
    bound: dict[str, str] = {}
    unbound: list[str] = []
    used: set[int] = set()
    for i, token in enumerate(tokens):
        if token not in COLOUR_RGB:
            continue
        target = _backward_copula(tokens, slots, i, window, used)
        for j in range(i + 1, min(len(tokens), i + 1 + window)):
            if target is not None:
                break
            if tokens[j] in COLOUR_RGB:
                break
            if slots[j] is not None and j not in used:
                target = j
                break
        if target is None:
            for j in range(i - 1, max(-1, i - 1 - window), -1):
                if tokens[j] in COLOUR_RGB:
                    break
                if slots[j] is not None and j not in used:
                    target = j
                    break
        if target is None:
            unbound.append(token)
            continue
        used.add(target)
        bound.setdefault(slots[target], token)
    for colour in unbound:
        for slot in ("upper", "lower"):
            if slot not in bound:
                bound[slot] = colour
                break
    mentioned = {s for s in slots if s is not None}
    return Attributes(
        upper=bound.get("upper"), lower=bound.get("lower"),
        hat="hat" in mentioned, backpack="backpack" in mentioned,
        hat_colour=bound.get("hat"), backpack_colour=bound.get("backpack"),
    )
