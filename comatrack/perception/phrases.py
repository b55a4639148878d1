"""A compositional instruction grammar used to augment text-encoder training.

It recombines the benchmark's words (verbs, people nouns, colours, garment nouns) in varied English
structures: adjective-noun and copula ("the shirt is red") attribute phrases, either attribute first,
optional accessories. Its purpose is to keep a learned text encoder from memorising one word order.
"""

from __future__ import annotations

import numpy as np

VERBS = ("Follow", "Track", "Pursue", "Chase", "Stay behind", "Walk after", "Go after")
NOUNS = ("person", "man", "woman", "pedestrian", "individual")
UPPER = ("shirt", "top", "t-shirt", "jacket")
LOWER = ("trousers", "pants", "jeans")


def _choice(rng: np.random.Generator, items):
    return items[int(rng.integers(len(items)))]


def _attribute(rng: np.random.Generator, colour: str, noun: str, plural: bool) -> str:
    form = int(rng.integers(4))
    if form == 0:
        return f"{colour} {noun}"
    if form == 1:
        return f"a {colour} {noun}" if not plural else f"{colour} {noun}"
    if form == 2:
        return f"{noun} that {'are' if plural else 'is'} {colour}"
    return f"{colour}-{noun}" if not plural else f"{colour} {noun}"


def compose(shirt: str, trousers: str, rng: np.random.Generator, hat: str | None = None,
            backpack: str | None = None) -> str:
    """A random instruction naming ``shirt`` and ``trousers`` colours (and maybe a hat/backpack)."""
    verb = _choice(rng, VERBS)
    noun = _choice(rng, NOUNS)
    upper, lower = _choice(rng, UPPER), _choice(rng, LOWER)
    if rng.random() < 0.3:  # copula clauses
        parts = [f"whose {upper} is {shirt}", f"whose {lower} are {trousers}"]
    else:
        parts = [_attribute(rng, shirt, upper, False), _attribute(rng, trousers, lower, True)]
    if rng.random() < 0.5:
        parts.reverse()
    joiner = _choice(rng, (" and ", ", ", " with ", " and also "))
    link = _choice(rng, ("in", "wearing", "with", "dressed in", "who has", ""))
    body = f"the {noun} {link} {parts[0]}{joiner}{parts[1]}".replace("  ", " ")
    extras = []
    if hat is not None and rng.random() < 0.6:
        extras.append(f"a {hat} {_choice(rng, ('hat', 'cap'))}")
    if backpack is not None and rng.random() < 0.6:
        extras.append(f"a {backpack} backpack")
    if extras:
        body += " with " + " and ".join(extras)
    style = int(rng.integers(3))
    if style == 0:
        return f"{verb} {body}."
    if style == 1:
        return f"Please {verb.lower()} {body}."
    return f"Look for {body} and {verb.lower()} them."
