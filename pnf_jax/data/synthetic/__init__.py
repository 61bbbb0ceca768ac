"""Synthetic WOMD-format scenes with hidden behaviour: the embedded default dataset.

Everything generated here is synthetic (scenario ids start with "syn"); results on it must be
labelled as such. Entry points: `tools/make_synthetic_womd.py`, `writer.write_dataset`,
`scene.sample_scenario`, `hidden.read_hidden`, `config.get_synthetic_config`.
"""
