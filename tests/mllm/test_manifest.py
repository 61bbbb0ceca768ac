"""The sidecar folder's manifest: written, read back, and refused for another vocabulary."""

import pytest

from pnf_jax.mllm import manifest


def test_manifest_of_another_vocabulary_is_refused(tmp_path):
  assert manifest.read_manifest(str(tmp_path)) is None
  manifest.write_manifest(str(tmp_path), {"vocab_version": "old", "simulated": True})
  with pytest.raises(manifest.SidecarMismatch, match="vocab_version"):
    manifest.check_layout(manifest.read_manifest(str(tmp_path)))
