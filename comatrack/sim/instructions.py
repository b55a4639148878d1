"""Instruction phrasing: EVT-Bench's verbs, attribute phrases and synonyms.

Two disjoint template pools: ``seen`` (train split, half of val) and ``unseen`` (test split, the other
half of val). Both pools use the same words (verbs, colours, garment nouns) so a learned text encoder can
generalise; only the sentence structures differ.
"""

from __future__ import annotations

import numpy as np

from comatrack.sim.people import Appearance

VERBS = ("Follow", "Track", "Pursue", "Chase", "Stay behind", "Walk after", "Go after")
UPPER_NOUNS = ("shirt", "top", "t-shirt", "jacket")
LOWER_NOUNS = ("trousers", "pants", "jeans")
PEOPLE_NOUNS = ("person", "man", "woman", "pedestrian", "individual")

DESCRIBED_TEMPLATES = {
    "seen": (
        "{verb} the {noun} in the {shirt} {upper} and {trousers} {lower}{extras}.",
        "{verb} the {noun} wearing a {shirt} {upper} and {trousers} {lower}{extras}.",
        "Please {verb_lower} the {noun} dressed in a {shirt} {upper} with {trousers} {lower}{extras}.",
        "{verb} the {shirt}-{upper} {noun} with {trousers} {lower}{extras}.",
    ),
    "unseen": (
        "Your target is the {noun} with a {shirt} {upper} and {trousers} {lower}{extras}; {verb_lower} them.",
        "Keep close and {verb_lower} that {noun}: {shirt} {upper}, {trousers} {lower}{extras}.",
        "I want you to {verb_lower} the {noun} whose {upper} is {shirt} and whose {lower} are {trousers}{extras}.",
        "Find the {noun} in {trousers} {lower} and a {shirt} {upper}{extras}, then {verb_lower} them.",
    ),
}
GENERIC_TEMPLATES = {
    "seen": (
        "{verb} the first person in your line of sight.",
        "{verb} the person you see first.",
        "{verb} the person directly in front of you.",
    ),
    "unseen": (
        "Whoever is first in your line of sight, {verb_lower} them.",
        "Lock on to the first person ahead of you and {verb_lower} them.",
        "Pick the person in front of you at the start and {verb_lower} them.",
    ),
}
PHRASINGS = ("seen", "unseen")


def _extras(appearance: Appearance, rng: np.random.Generator) -> str:
    parts = []
    if appearance.hat is not None and rng.random() < 0.7:
        parts.append(f"a {appearance.hat} {'hat' if rng.random() < 0.6 else 'cap'}")
    if appearance.backpack is not None and rng.random() < 0.7:
        parts.append(f"a {appearance.backpack} backpack")
    return " with " + " and ".join(parts) if parts else ""


def describe(appearance: Appearance, phrasing: str, rng: np.random.Generator) -> str:
    """An instruction naming the target's shirt and trousers colours (and sometimes accessories)."""
    template = _pick(DESCRIBED_TEMPLATES, phrasing, rng)
    verb = VERBS[int(rng.integers(len(VERBS)))]
    return template.format(
        verb=verb, verb_lower=verb.lower(), noun=PEOPLE_NOUNS[int(rng.integers(len(PEOPLE_NOUNS)))],
        shirt=appearance.shirt, upper=UPPER_NOUNS[int(rng.integers(len(UPPER_NOUNS)))],
        trousers=appearance.trousers, lower=LOWER_NOUNS[int(rng.integers(len(LOWER_NOUNS)))],
        extras=_extras(appearance, rng))


def generic(phrasing: str, rng: np.random.Generator) -> str:
    """A generic instruction for ambiguous-target episodes ("the first person in your line of sight")."""
    template = _pick(GENERIC_TEMPLATES, phrasing, rng)
    verb = VERBS[int(rng.integers(len(VERBS)))]
    return template.format(verb=verb, verb_lower=verb.lower())


def _pick(pools: dict[str, tuple[str, ...]], phrasing: str, rng: np.random.Generator) -> str:
    if phrasing not in pools:
        raise ValueError(f"phrasing {phrasing!r} is not one of {PHRASINGS}")
    pool = pools[phrasing]
    return pool[int(rng.integers(len(pool)))]
