"""icarus_jax: gate racing for an MJX quadrotor, trained end to end by one compiled PPO program."""

__version__ = "0.1.0"
