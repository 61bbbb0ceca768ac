"""Data: the WOMD spec, the tf.data pipeline, agent-centric transforms and batch layout."""

import os

# Quiet TF's C++ start-up banner before anything imports tensorflow.
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
