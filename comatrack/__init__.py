"""comatrack: language-conditioned embodied visual tracking as a modular pipeline library."""

__version__ = "0.1.0"
