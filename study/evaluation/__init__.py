"""Held-out evaluation of trained policies on whole clips (``evaluate``)."""
