"""Same seed, same bytes; train and validation never share a scenario."""

from pnf_jax.data.synthetic import config, scene, writer


def _bytes(split, seed, index):
  cfg = config.get_synthetic_config()
  sc = scene.sample_scenario(writer.scenario_seed(split, seed, index), cfg,
                             writer.scenario_id(split, seed, index))
  return writer.serialize_example(sc.features, cfg.num_roadgraph_samples), sc.hidden


def test_same_seed_same_record_and_hidden_variables():
  assert _bytes("train", 5, 3) == _bytes("train", 5, 3)


def test_splits_and_seeds_give_different_scenarios():
  a, _ = _bytes("train", 5, 3)
  b, hb = _bytes("validation", 5, 3)
  c, _ = _bytes("train", 6, 3)
  assert a != b and a != c
  assert hb["scenario_id"].startswith("syn-va-")


def test_split_seeds_are_disjoint():
  train = {tuple(writer.scenario_seed("train", s, i).generate_state(2)) for s in range(3) for i in range(50)}
  val = {tuple(writer.scenario_seed("validation", s, i).generate_state(2)) for s in range(3) for i in range(50)}
  assert not train & val


def test_scenario_ids_fit_the_batch_layout():
  from pnf_jax.data import batch
  assert len(writer.scenario_id("validation", 10**9, 9_999_999).encode()) <= batch.SCENARIO_ID_BYTES
  try:
    writer.scenario_id("validation", 10**20, 0)
  except ValueError as e:
    assert "32 bytes" in str(e)
  else:
    raise AssertionError("an over-long id must be refused")


def test_scenarios_made_together_equal_each_made_alone():
  """sample_scenarios (simulations of several scenarios in one pass, refilled as each one
  finishes) gives the same records as sample_scenario."""
  cfg = config.get_synthetic_config()
  jobs = [(writer.scenario_seed("train", 7, i), writer.scenario_id("train", 7, i)) for i in range(7)]
  together = list(scene.sample_scenarios(jobs, cfg, scenes_per_pass=3))
  assert [sc.scenario_id for sc in together] == [sid for _, sid in jobs]
  for (seed, sid), sc in zip(jobs, together):
    alone = scene.sample_scenario(seed, cfg, sid)
    assert (writer.serialize_example(sc.features, cfg.num_roadgraph_samples)
            == writer.serialize_example(alone.features, cfg.num_roadgraph_samples))
    assert sc.hidden == alone.hidden and sc.target_plans == alone.target_plans
