"""Every config variant builds, does what its name says, and every key is read by the code."""

import pathlib
import re

import pytest
from ml_collections import config_dict

from configs import nuscenes_motionlm, nuscenes_wayformer, womd_motionlm, womd_wayformer

REPO = pathlib.Path(__file__).resolve().parents[2]
# Files that define config keys (a key written there is not a key read).
DEFINITIONS = {"pnf_jax/models/presets.py", "pnf_jax/mllm/config.py",
               "pnf_jax/data/synthetic/config.py"}
VARIANTS = ["", "baseline", "gain=none", "gain=constant", "gain=learned", "groups=signal",
            "groups=type+scene", "no_intention", "delay=0", "delay=1", "delay=2",
            "preset=unitraj_parity", "tiny", "baseline,tiny", "gain=constant,no_scene,tiny",
            "demo", "demo,tiny", "demo,baseline"]


def _leaves(config, prefix=""):
  for key, value in config.items():
    path = f"{prefix}{key}"
    if isinstance(value, config_dict.ConfigDict):
      yield from _leaves(value, path + ".")
    else:
      yield path


def _code() -> str:
  files = [p for p in (REPO / "pnf_jax").rglob("*.py")
           if str(p.relative_to(REPO)) not in DEFINITIONS]
  files += list((REPO / "tools").glob("*.py"))
  return "\n".join(p.read_text() for p in files)


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_key_is_read_by_the_code(variant):
  _assert_every_key_read(womd_wayformer.get_config(variant))


@pytest.mark.parametrize("variant", ["", "baseline", "tiny", "baseline,tiny"])
def test_every_nuscenes_key_is_read_and_there_is_no_demo(variant):
  config = nuscenes_wayformer.get_config(variant)
  assert config.data.dataset == "nuscenes"
  _assert_every_key_read(config)
  with pytest.raises(ValueError, match="no demo variant"):
    nuscenes_wayformer.get_config("demo")


@pytest.mark.parametrize("variant", ["", "baseline", "tiny", "demo", "demo,baseline",
                                     "gain=constant,no_scene,tiny"])
def test_every_motionlm_key_is_read_and_it_shares_the_wayformer_encoder(variant):
  config = womd_motionlm.get_config(variant)
  _assert_every_key_read(config)
  wayformer = womd_wayformer.get_config(variant)
  assert config.model.name == "motionlm" and "decoder" not in config.model
  for shared in ("encoder", "pnf", "d_model", "num_heads", "ffn_dim"):
    assert config.model[shared] == wayformer.model[shared], shared
  assert config.data == wayformer.data and config.train == wayformer.train


@pytest.mark.parametrize("variant", ["", "baseline", "tiny"])
def test_nuscenes_motionlm_tokens_run_at_the_records_2_hz(variant):
  from pnf_jax.models import summary  # pylint: disable=g-import-not-at-top
  from pnf_jax.train import train  # pylint: disable=g-import-not-at-top
  config = nuscenes_motionlm.get_config(variant)
  _assert_every_key_read(config)
  assert config.data.dataset == "nuscenes" and config.model.name == "motionlm"
  model = summary.abstract_model(config.model, train.batch_layout(config))
  tokens = model.motion_tokens
  assert (tokens.stride, tokens.num_steps) == (1, 12)  # 0.5 s tokens on 0.5 s steps, 6 s
  assert config.model.aggregation.num_output_modes == 10 <= config.model.motionlm.num_rollouts


def test_packed_rows_refuse_joint_pairs():
  from pnf_jax.train import train  # pylint: disable=g-import-not-at-top
  config = nuscenes_motionlm.get_config("tiny")
  assert config.data.pack_targets and not womd_motionlm.get_config("tiny").data.pack_targets
  config.model.motionlm.joint_pairs = True
  with pytest.raises(ValueError, match="pack_targets.*joint_pairs"):
    train.setup_run(config)


def _assert_every_key_read(config):
  code = _code()
  unread = []
  for path in _leaves(config):
    name = path.rsplit(".", 1)[-1]
    # An attribute read (`c.name`) or an item read (`c["name"]`, `c.get("name")`).
    pattern = rf"\.{name}\b|[\"']{name}[\"']"
    if not re.search(pattern, code):
      unread.append(path)
  assert not unread, f"config keys that no code reads (typos?): {unread}"


def test_default_is_pnf_and_baseline_is_not():
  assert womd_wayformer.get_config().model.pnf.enabled
  assert not womd_wayformer.get_config("baseline").model.pnf.enabled


@pytest.mark.parametrize("gain", ["none", "constant", "learned"])
def test_gain_ablation(gain):
  assert womd_wayformer.get_config(f"gain={gain}").model.pnf.gain == gain


def test_group_ablations():
  assert womd_wayformer.get_config("groups=scene+type").model.pnf.groups == ["type", "scene"]
  groups = womd_wayformer.get_config("no_signal").model.pnf.groups
  assert "signal" not in groups and len(groups) == 3


@pytest.mark.parametrize("delay", [0, 1, 2])
def test_mllm_delay(delay):
  assert womd_wayformer.get_config(f"delay={delay}").mllm.time_offset_s == delay


def test_tiny_keeps_the_pnf_options_and_shrinks_everything():
  tiny = womd_wayformer.get_config("gain=constant,no_scene,tiny")
  paper = womd_wayformer.get_config()
  assert tiny.model.pnf.gain == "constant" and "scene" not in tiny.model.pnf.groups
  assert tiny.model.d_model < paper.model.d_model
  assert tiny.train.num_steps < 100 and tiny.data.batch_size <= 8


@pytest.mark.parametrize("bad", ["gain=big", "groups=weather", "delay=3", "baselin", "preset=x",
                                 "delay=soon", "gain", "tiny=maybe"])
def test_unknown_variants_are_errors(bad):
  with pytest.raises(ValueError):
    womd_wayformer.get_config(bad)


def test_batch_sizes_split_over_the_test_devices():
  for variant in VARIANTS:
    config = womd_wayformer.get_config(variant)
    assert config.data.batch_size % 8 == 0 and config.data.eval_batch_size % 8 == 0, variant

