"""Sharded writing: the tool's command line, file names, resuming, and refusing bad arguments."""

import errno
import os
import pathlib
import runpy

import pytest
import tensorflow as tf

from pnf_jax.data.synthetic import config, hidden, writer

TOOL = pathlib.Path(__file__).resolve().parents[3] / "tools" / "make_synthetic_womd.py"


def test_tool_writes_named_shards_with_hidden_files(tmp_path, capsys):
  main = runpy.run_path(str(TOOL))["main"]
  assert main(["--out", str(tmp_path), "--num_scenarios", "3", "--num_shards", "2", "--seed", "1",
               "--split", "validation", "--workers", "1"]) == 0
  names = sorted(os.listdir(tmp_path))
  assert names == ["validation.settings.json",
                   "validation.tfrecord-00000-of-00002", "validation.tfrecord-00000-of-00002.hidden.jsonl",
                   "validation.tfrecord-00001-of-00002", "validation.tfrecord-00001-of-00002.hidden.jsonl"]
  names = names[1:]
  counts = [sum(1 for _ in tf.data.TFRecordDataset(str(tmp_path / n))) for n in names[::2]]
  assert counts == [1, 2]
  ids = [r["scenario_id"] for n in names[::2] for r in hidden.read_hidden(str(tmp_path / n))]
  assert ids == ["syn-va-1-0000000", "syn-va-1-0000001", "syn-va-1-0000002"]
  assert "synthetic" in capsys.readouterr().out
  # Again with another seed: refused in one line, the folder as it was.
  before = {n: (tmp_path / n).read_bytes() for n in os.listdir(tmp_path)}
  assert main(["--out", str(tmp_path), "--num_scenarios", "3", "--num_shards", "2", "--seed", "2",
               "--split", "validation", "--workers", "1"]) == 2
  err = capsys.readouterr().err
  assert "other settings" in err and "seed" in err and "Traceback" not in err
  assert {n: (tmp_path / n).read_bytes() for n in os.listdir(tmp_path)} == before


def test_finished_shards_are_kept_and_missing_ones_regenerated(tmp_path):
  cfg = config.get_synthetic_config()
  paths = writer.write_dataset(str(tmp_path), "train", 2, 2, seed=2, cfg=cfg)
  first = [pathlib.Path(p).read_bytes() for p in paths]
  stamp = os.stat(paths[0]).st_mtime_ns
  os.remove(hidden.hidden_path(paths[1]))  # as if killed before the shard was complete
  os.remove(paths[1])
  writer.write_dataset(str(tmp_path), "train", 2, 2, seed=2, cfg=cfg)
  assert os.stat(paths[0]).st_mtime_ns == stamp
  assert [pathlib.Path(p).read_bytes() for p in paths] == first
  assert not [n for n in os.listdir(tmp_path) if n.endswith(".tmp")]


def test_a_folder_made_with_other_settings_is_refused_not_reused(tmp_path):
  cfg = config.get_synthetic_config()
  paths = writer.write_dataset(str(tmp_path), "train", 2, 1, seed=2, cfg=cfg)
  before = pathlib.Path(paths[0]).read_bytes()
  other = config.get_synthetic_config()
  other.future_seed = 3
  for kwargs, differ in ((dict(seed=3, cfg=cfg), "seed"), (dict(seed=2, cfg=other), "synthetic")):
    with pytest.raises(ValueError, match=f"other settings.*{differ}"):
      writer.write_dataset(str(tmp_path), "train", 2, 1, **kwargs)
  with pytest.raises(ValueError, match="num_scenarios"):
    writer.write_dataset(str(tmp_path), "train", 4, 1, seed=2, cfg=cfg)
  assert pathlib.Path(paths[0]).read_bytes() == before  # nothing finished was touched
  os.remove(writer.settings_path(str(tmp_path), "train"))  # shards of unknown settings
  with pytest.raises(ValueError, match="settings are unknown"):
    writer.write_dataset(str(tmp_path), "train", 2, 1, seed=2, cfg=cfg)


def test_parts_left_by_a_killed_run_are_replaced(tmp_path):
  cfg = config.get_synthetic_config()
  want = writer.write_dataset(str(tmp_path / "clean"), "train", 3, 1, seed=5, cfg=cfg)[0]
  shard = tmp_path / "killed" / pathlib.Path(want).name
  shard.parent.mkdir()
  for name in (".part00000.tmp", ".part00007.tmp", ".tmp"):  # as a killed run leaves them
    pathlib.Path(str(shard) + name).write_bytes(b"half a record")
  writer.write_dataset(str(shard.parent), "train", 3, 1, seed=5, cfg=cfg)
  assert shard.read_bytes() == pathlib.Path(want).read_bytes()
  assert sorted(os.listdir(shard.parent)) == sorted([shard.name, shard.name + hidden.HIDDEN_SUFFIX,
                                                     "train.settings.json"])


def test_same_bytes_without_copy_file_range(tmp_path, monkeypatch):
  cfg = config.get_synthetic_config()
  want = writer.write_dataset(str(tmp_path / "kernel"), "train", 3, 1, seed=6, cfg=cfg)[0]
  monkeypatch.delattr(os, "copy_file_range", raising=False)  # as on macOS and Windows
  got = writer.write_dataset(str(tmp_path / "python"), "train", 3, 1, seed=6, cfg=cfg)[0]
  assert pathlib.Path(got).read_bytes() == pathlib.Path(want).read_bytes()


def test_a_disk_error_is_raised_but_a_missing_kernel_copy_falls_back(tmp_path, monkeypatch):
  cfg = config.get_synthetic_config()
  want = writer.write_dataset(str(tmp_path / "kernel"), "train", 2, 1, seed=6, cfg=cfg)[0]

  def fails_with(code):
    def copy_file_range(*args):
      raise OSError(code, os.strerror(code))
    return copy_file_range
  monkeypatch.setattr(os, "copy_file_range", fails_with(errno.EXDEV))  # across filesystems
  got = writer.write_dataset(str(tmp_path / "python"), "train", 2, 1, seed=6, cfg=cfg)[0]
  assert pathlib.Path(got).read_bytes() == pathlib.Path(want).read_bytes()
  monkeypatch.setattr(os, "copy_file_range", fails_with(errno.ENOSPC))
  with pytest.raises(OSError, match=os.strerror(errno.ENOSPC)):
    writer.write_dataset(str(tmp_path / "full"), "train", 2, 1, seed=6, cfg=cfg)
  assert not (tmp_path / "full" / pathlib.Path(want).name).exists()


def test_bad_arguments_are_refused():
  cfg = config.get_synthetic_config()
  with pytest.raises(ValueError, match="num_shards"):
    writer.write_dataset("/tmp/unused", "train", 2, 3, seed=0, cfg=cfg)
  with pytest.raises(ValueError, match="split"):
    writer.scenario_seed("dev", 0, 0)


def test_same_bytes_with_one_or_two_workers(tmp_path):
  cfg = config.get_synthetic_config()
  one = writer.write_dataset(str(tmp_path / "one"), "train", 4, 2, seed=4, cfg=cfg, num_workers=1)
  two = writer.write_dataset(str(tmp_path / "two"), "train", 4, 2, seed=4, cfg=cfg, num_workers=2)
  for a, b in zip(one, two):
    assert pathlib.Path(a).read_bytes() == pathlib.Path(b).read_bytes()
    assert pathlib.Path(hidden.hidden_path(a)).read_bytes() == pathlib.Path(hidden.hidden_path(b)).read_bytes()


def test_splits_written_from_one_pool_equal_each_split_alone(tmp_path):
  cfg = config.get_synthetic_config()
  together = writer.write_splits(str(tmp_path / "both"), [("train", 3, 2), ("validation", 2, 1)],
                                 seed=4, cfg=cfg, num_workers=2)
  for split, count, shards in (("train", 3, 2), ("validation", 2, 1)):
    alone = writer.write_dataset(str(tmp_path / split), split, count, shards, seed=4, cfg=cfg)
    assert len(together[split]) == shards
    for a, b in zip(together[split], alone):
      assert pathlib.Path(a).read_bytes() == pathlib.Path(b).read_bytes()
      assert (pathlib.Path(hidden.hidden_path(a)).read_bytes()
              == pathlib.Path(hidden.hidden_path(b)).read_bytes())
