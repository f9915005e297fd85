"""Brax-style PPO for icarus_jax: networks, GAE, losses and the fused training step."""
