"""Pictures of what the models do: scene plots with their forecasts, and comparison charts.

`scene`: one scenario of an evaluation batch drawn with the map renderer the MLLM's images use
(`pnf_jax.mllm.images.bev`), its targets' ground-truth futures, the predicted modes coloured by
time with their probabilities, and the MLLM's answers beside it. `plots`: the baseline / +PnF
comparison per type and horizon with standard-error bars.
"""
