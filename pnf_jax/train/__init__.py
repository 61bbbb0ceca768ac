"""Training: the loop, its step, checkpoints, the device mesh, logs, processes and the demo."""
