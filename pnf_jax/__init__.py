"""pnf_jax: Plug-and-Forecast motion forecasting in JAX/Flax."""

__version__ = "0.1.0"
