"""The training examples as a TFDS dataset built on Apache Beam (`womd_pnf.py`), and the
training input's reader of it (`reader.py`)."""
