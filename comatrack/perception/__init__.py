"""Perception: multi-view detection, re-identification and instruction grounding (never imports sim)."""
