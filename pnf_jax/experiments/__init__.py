"""The paper's experiments: suites of training runs and their tables (`python -m
pnf_jax.experiments`)."""
