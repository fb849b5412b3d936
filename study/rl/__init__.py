"""Reinforcement learning: the tracking environment (``env``), its reward terms (``rewards``),
tracking metrics and the failure test (``metrics``), PPO (``ppo``), the pure training program
(``train``), its checkpoints (``checkpoint``) and device placement (``devices``)."""
