"""A compositional instruction grammar used to augment text-encoder training.

It is derived only from the train split's ("seen") sentence templates (:mod:`comatrack.sim.instructions`)
and generic rules, never from the test split's ("unseen") templates, so the unseen-phrasing grounding
figure measures generalisation: the pieces of the seen templates (verbs, "Please ...", "the <noun>", the
links "in (the)", "wearing (a)", "dressed in (a)", "with", the "<colour>-<garment> <noun>" form) are
recombined with generic rules -- the two attributes in either order (coordination is commutative), with
or without articles, either joiner ("and"/"with"), optional accessories. Word-level noise (unknown words
inserted, filler words dropped) is applied on token ids at training time
(:func:`comatrack.learning.perception_training.token_noise`).
"""

from __future__ import annotations

import numpy as np

VERBS = ("Follow", "Track", "Pursue", "Chase", "Stay behind", "Walk after", "Go after")
NOUNS = ("person", "man", "woman", "pedestrian", "individual")
UPPER = ("shirt", "top", "t-shirt", "jacket")
LOWER = ("trousers", "pants", "jeans")
LINKS = ("in", "in the", "wearing", "wearing a", "dressed in", "dressed in a", "with", "with a")


def _choice(rng: np.random.Generator, items):
    return items[int(rng.integers(len(items)))]


def compose(shirt: str, trousers: str, rng: np.random.Generator, hat: str | None = None,
            backpack: str | None = None) -> str:
    """A random instruction naming ``shirt`` and ``trousers`` colours (and maybe a hat/backpack)."""
    verb = _choice(rng, VERBS)
    noun = _choice(rng, NOUNS)
    upper = f"{shirt} {_choice(rng, UPPER)}"
    lower = f"{trousers} {_choice(rng, LOWER)}"
    extras = []
    if hat is not None and rng.random() < 0.6:
        extras.append(f"a {hat} {_choice(rng, ('hat', 'cap'))}")
    if backpack is not None and rng.random() < 0.6:
        extras.append(f"a {backpack} backpack")
    tail = (" with " + " and ".join(extras)) if extras else ""
    if rng.random() < 0.2:  # the seen "<colour>-<garment> <noun> with <lower>" form, either garment first
        first, second = (upper, lower) if rng.random() < 0.5 else (lower, upper)
        body = f"the {first.replace(' ', '-')} {noun} with {second}{tail}"
    else:
        parts = [upper, lower]
        if rng.random() < 0.5:
            parts.reverse()
        if rng.random() < 0.5:
            parts[1] = "a " + parts[1]
        joiner = _choice(rng, (" and ", " with "))
        body = f"the {noun} {_choice(rng, LINKS)} {parts[0]}{joiner}{parts[1]}{tail}"
    if rng.random() < 0.3:
        return f"Please {verb.lower()} {body}."
    return f"{verb} {body}."
