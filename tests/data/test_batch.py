"""The batch types: one spec, named columns, flat names for the pipeline, shape checks."""

import numpy as np
import pytest

from pnf_jax.data import batch as batch_lib

LAYOUT = batch_lib.BatchLayout(num_targets=2, num_agents=3, num_polylines=4, points_per_polyline=5,
                               agent_multihot_dim=6, scene_multihot_dim=7)


def test_random_batch_matches_its_spec_and_round_trips_through_flat_names():
  batch = batch_lib.random_batch(LAYOUT, 2)
  batch.validate(LAYOUT)
  flat = batch_lib.flatten(batch)
  assert tuple(flat) == batch_lib.FIELD_NAMES
  assert "agents/features" in flat and "tracks/object_id" in flat
  again = batch_lib.unflatten(flat)
  for name, value in batch_lib.flatten(again).items():
    assert value is flat[name], name
  with pytest.raises(ValueError, match="unexpected batch fields"):
    batch_lib.unflatten({**flat, "agents/extra": flat["agents/slot"]})
  with pytest.raises(ValueError, match="missing.*mllm/scene_multihot"):
    batch_lib.unflatten({k: v for k, v in flat.items() if k != "mllm/scene_multihot"})


def test_training_batches_have_no_track_slots():
  spec = batch_lib.batch_spec(LAYOUT, 2, training=True)
  assert spec.tracks.trajectory.shape == (2, 0, 91, 7) and spec.tracks.object_id.shape == (2, 0)
  assert spec.agents.features.shape == (2, 2, 3, 11, 8)


def test_named_columns_are_the_feature_lists():
  batch = batch_lib.random_batch(LAYOUT, 1)
  features = batch.agents.features
  np.testing.assert_array_equal(batch.agents.xy, features[..., 0:2])
  np.testing.assert_array_equal(batch.agents.velocity, features[..., 4:6])
  np.testing.assert_array_equal(batch.agents.size, features[..., 6:8])
  np.testing.assert_array_equal(batch.roadgraph.direction, batch.roadgraph.features[..., 2:4])
  np.testing.assert_array_equal(batch.tracks.xy, batch.tracks.trajectory[..., 0:2])


def test_validate_names_the_wrong_field():
  batch = batch_lib.random_batch(LAYOUT, 2)
  wrong = batch_lib.replace_fields(batch, {"roadgraph/type": batch.roadgraph.type.astype(np.int32)})
  with pytest.raises(ValueError, match="roadgraph.type: expected int8"):
    wrong.validate()
  short = batch_lib.replace_fields(batch, {"agents/valid": batch.agents.valid[..., :3]})
  with pytest.raises(ValueError, match="agents.valid: expected shape"):
    short.validate()
  with pytest.raises(ValueError, match="mllm.agent_multihot"):
    batch.validate(batch_lib.BatchLayout(num_targets=2, num_agents=3, num_polylines=4,
                                         points_per_polyline=5))  # a layout without multi-hots
  fewer = batch_lib.replace_fields(batch, {"mllm/scene_multihot": batch.mllm.scene_multihot[:1]})
  with pytest.raises(ValueError, match="mllm.scene_multihot: leading dims"):
    fewer.validate()
  with pytest.raises(KeyError, match="no batch fields"):
    batch_lib.replace_fields(batch, {"agents/feature": batch.agents.features})
