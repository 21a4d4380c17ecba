"""fmdepth-jax: feature-metric self-supervised depth and egomotion in JAX/Flax."""

__version__ = "0.1.0"
