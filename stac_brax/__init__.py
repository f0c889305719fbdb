"""stac-brax: Stochastic Actor-Critic trained by one compiled JAX program on MJX/Brax envs."""

__version__ = "0.1.0"
