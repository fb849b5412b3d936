"""Robots: a robot's config (joint semantics, gains, feet, asset) built into a MuJoCo model (``model``),
and the embedded toy robots a fresh machine runs on (``toy``)."""
