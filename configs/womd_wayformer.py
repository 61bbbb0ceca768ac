r"""Wayformer + Plug-and-Forecast on the Waymo Open Motion Dataset, at the paper's model size.

  python -m pnf_jax.main --config=configs/womd_wayformer.py --workdir=/tmp/pnf \
    --config.data.train_files='/data/womd/training/training_tfexample.tfrecord-*' \
    --config.data.eval_files='/data/womd/validation/validation_tfexample.tfrecord-*' \
    --config.data.sidecar_dir=/data/womd/sidecars/gemini_k0

With no data configured (`data.train_files` empty), `pnf_jax.main` runs the synthetic demo:
this file's `demo` variant, with the command line's overrides applied to it.

Variants, `--config=configs/womd_wayformer.py:a,b,key=value` (pnf_jax/config_args.py):
  baseline      no PnF (no MLLM features; sidecars are not read)
  gain=G        the PnF gain: none | constant | learned (the paper's tanh(MLP(z)))
  groups=A+B    PnF uses only these reasoning groups (type, signal, intention, scene)
  no_G          PnF without reasoning group G (e.g. no_signal)
  delay=S       MLLM answers from images S seconds old (0, 1 or 2)
  preset=P      model preset (paper, unitraj_parity, tiny)
  demo          the synthetic demo's data, model and run sizes
  tiny          tiny model, batches and run lengths, for tests
"""

from __future__ import annotations

from ml_collections import config_dict

from pnf_jax import config_args
from pnf_jax.data.synthetic.config import get_synthetic_config
from pnf_jax.mllm import vocab
from pnf_jax.mllm.config import get_mllm_config
from pnf_jax.models import presets

_DELAYS = (0, 1, 2)


def get_config(arg: str = "") -> config_dict.ConfigDict:
  """The experiment config of variant `arg` (see the module docstring)."""
  arg = config_args.parse_arg(arg, baseline=False, gain="", groups="", delay=0, preset="paper",
                              demo=False, tiny=False, **{f"no_{g}": False for g in vocab.GROUPS})
  config = config_dict.ConfigDict()
  config.data = _data_config()
  config.model = presets.get_model_config(arg.preset)
  config.train = _train_config()
  config.eval = _eval_config()
  config.checkpoint = _checkpoint_config()
  config.logging = _logging_config()
  config.mllm = get_mllm_config()
  config.demo = _demo_section()
  if arg.demo:
    _demo(config)
  if arg.tiny:
    _tiny(config)
  # The PnF and MLLM variants last: they hold whatever sizes the others chose.
  pnf = config.model.pnf
  pnf.enabled = not arg.baseline
  pnf.embed_fan_in_agent = vocab.ACTIVE_AGENT_COLUMNS
  pnf.embed_fan_in_scene = vocab.ACTIVE_SCENE_COLUMNS
  if arg.gain:
    if arg.gain not in presets.PNF_GAINS:
      raise ValueError(f"gain={arg.gain!r}: expected one of {presets.PNF_GAINS}")
    pnf.gain = arg.gain
  if arg.groups:
    groups = arg.groups.split("+")
    unknown = set(groups) - set(vocab.GROUPS)
    if unknown:
      raise ValueError(f"groups: unknown {sorted(unknown)}; expected some of {vocab.GROUPS}")
    pnf.groups = [g for g in vocab.GROUPS if g in groups]
  pnf.groups = [g for g in pnf.groups if not arg[f"no_{g}"]]
  if arg.delay not in _DELAYS:
    raise ValueError(f"delay={arg.delay}: expected one of {_DELAYS}")
  config.mllm.time_offset_s = arg.delay
  return config


def _data_config() -> config_dict.ConfigDict:
  c = config_dict.ConfigDict()
  c.dataset = "womd"  # the records' timing (womd_spec.TIMINGS); configs/nuscenes_wayformer.py
  c.train_files = ""  # a path, glob or comma list (local or gs://); "" runs the synthetic demo
  c.eval_files = ""  # the validation split: every evaluation and choice reads it
  c.test_files = ""  # evaluated once, by the final state only ("" none)
  c.sidecar_dir = ""  # the MLLM sidecars of both splits (tools/annotate.py); PnF needs them
  # In each record: 20000 for WOMD v1.0/v1.1, 30000 for v1.2+; 0 reads it from the first record.
  c.num_roadgraph_samples = 0
  c.num_targets = 8  # targets per scenario (tracks_to_predict)
  c.num_agents = 32  # context agents per target, the target included
  c.num_polylines = 256  # nearest roadgraph segments per target
  c.points_per_polyline = 20
  c.batch_size = 32  # scenarios per step, all processes together
  c.eval_batch_size = 32
  c.shuffle_buffer = 256  # records
  c.seed = 0  # the shuffle order; with the step count it fixes the data position on resume
  c.skip_corrupt = False  # True: skip the rest of a corrupt file and count it, not stop
  c.parse_batch_size = 8  # records per parse call; several calls run in parallel
  c.num_parallel_calls = -1  # -1: tf.data's autotune
  # Keep the transformed training scenarios in memory after their first pass: for datasets
  # that fit in memory (the demo's).
  c.cache_examples = False
  # Transform each training shard once into this folder and read those files from then on
  # (pnf_jax/data/preprocessed.py): the same batches; "" reads the raw shards every epoch.
  c.preprocessed_dir = ""
  # With preprocessed_dir: its files hold each shard's valid targets num_targets to a row, not
  # one scenario to a row, so that no slot is padding (preprocessed.pack_targets): for data
  # whose scenarios fill few slots (nuScenes). Not with motionlm.joint_pairs (a row's targets
  # come from several scenarios).
  c.pack_targets = False
  # A built womd_pnf TFDS dataset (its version folder; pnf_jax/data/tfds), whose splits the
  # files above name as tfds:train, tfds:validation, tfds:test.
  c.tfds_dir = ""
  # Training input on several processes: "files", each reads its own shards (reading scales with
  # the hosts); "rows", each reads every shard and keeps its rows of each global batch, so the
  # batches do not depend on the process count (pnf_jax/data/pipeline.py).
  c.process_sharding = "files"
  return c


def _train_config() -> config_dict.ConfigDict:
  c = config_dict.ConfigDict()
  c.num_steps = 200_000
  c.learning_rate = 2e-4  # the peak, after warmup
  c.warmup_steps = 1000
  c.lr_schedule = "cosine"  # or "step"
  c.lr_end_fraction = 0.01  # cosine: the final rate as a fraction of the peak
  c.lr_step_boundaries = [0.6, 0.8]  # step: fractions of num_steps where the rate is multiplied
  c.lr_step_factor = 0.5  # step: the multiplier at each boundary
  c.adam_b1 = 0.9
  c.adam_b2 = 0.999
  c.weight_decay = 0.01
  c.grad_clip_norm = 1.0  # 0: no clipping
  c.ema_decay = 0.0  # > 0: evaluate an exponential moving average of the parameters
  c.seed = 0  # parameter initialisation and dropout
  # "float32" or "bfloat16" (accelerators): parameters and float inputs are cast inside the
  # step; the float32 master parameters, the loss and the optimizer stay float32.
  c.compute_dtype = "float32"
  c.num_devices = -1  # devices of the data-parallel mesh; -1: all
  c.prefetch = 2  # batches placed on the devices ahead of the step
  # JAX's persistent compilation cache: a restarted run loads its programs from here ("" =
  # none, unless JAX_COMPILATION_CACHE_DIR names one).
  c.compilation_cache_dir = ""
  c.log_every_steps = 100
  c.eval_every_steps = 10_000  # the last step is always evaluated
  return c


def _eval_config() -> config_dict.ConfigDict:
  c = config_dict.ConfigDict()
  c.max_batches = -1  # -1: the whole eval split
  c.checkpoint = "best"  # what --mode=evaluate / predict use: "latest", "best" or a step
  return c


def _checkpoint_config() -> config_dict.ConfigDict:
  c = config_dict.ConfigDict()
  c.every_steps = 2000  # also after every evaluation and at the end
  c.max_to_keep = 3  # the latest checkpoints kept for resuming (the best one besides)
  c.best_metric = "minADE"  # the leaderboard metric that ranks checkpoints; "" = none
  c.best_mode = "min"  # "min" or "max" (e.g. for mAP)
  c.async_save = True
  return c


def _logging_config() -> config_dict.ConfigDict:
  c = config_dict.ConfigDict()
  c.tensorboard = True
  c.progress_bar = True
  # Scenes drawn per evaluation (the split's first ones): workdir/viz/ and TensorBoard; 0: none.
  c.eval_pictures = 4
  return c


def _demo_section() -> config_dict.ConfigDict:
  """What the synthetic demo generates and how it runs its two runs (read by the demo only)."""
  c = config_dict.ConfigDict()
  c.data_dir = ""  # the generated dataset's folder; "" = one keyed by its settings under
  # $PNF_JAX_CACHE (default ~/.cache/pnf_jax)
  # Three disjoint splits: train; validation, on which every setting of the demo is chosen;
  # test, the headline, read once by each run's final state.
  c.num_train_scenarios = 1600
  c.num_validation_scenarios = 1000
  c.num_test_scenarios = 2000
  c.num_shards = 4
  c.num_workers = 0  # generator processes; 0: one for small sets, else the CPU count
  c.seed = 0  # of the generated scenes
  c.synthetic = get_synthetic_config()  # the scene generator
  # Train the baseline and +PnF runs at once, one process each, on CPU-only hosts with a core
  # per run and this much available memory (XLA runs the demo's small step on about one core).
  c.side_by_side = True
  c.side_by_side_min_available_gb = 8.0
  c.compilation_cache = True  # keep the runs' programs in $PNF_JAX_CACHE/jax_compilation
  c.pictures = 3  # the report's scenes where +PnF gained most, and as many where it lost most
  return c


def _demo(config: config_dict.ConfigDict) -> None:
  """The demo's sizes: two runs that fit in minutes on a laptop CPU (docs/benchmarks.md)."""
  d = config.data
  d.num_targets, d.num_agents, d.num_polylines, d.points_per_polyline = 4, 16, 64, 10
  d.batch_size, d.eval_batch_size = 16, 40
  d.cache_examples = True  # many epochs over a small split
  m = config.model
  m.d_model, m.ffn_dim, m.num_heads, m.dropout = 64, 128, 2, 0.0
  m.encoder.num_latents, m.encoder.num_self_attention_layers = 16, 1
  # One token per polyline, agent and light slot: the step fits the time budget.
  m.encoder.roadgraph_tokens = "polylines"
  m.encoder.agent_tokens = "agents"
  m.encoder.traffic_light_tokens = "lights"
  m.decoder.num_modes, m.decoder.num_layers = 16, 1
  # Modes anchored on endpoint clusters keep one meaning from the first step, which a run this
  # short needs; MultiPath++'s aggregation of them.
  m.decoder.intention_points = "kmeans"
  m.aggregation.method = "multipath"
  # The PnF gain stays the paper's learned gate (closed at initialisation, so +PnF starts as
  # the baseline): chosen on the validation split over "none" and "constant".
  t = config.train
  t.num_steps, t.learning_rate, t.warmup_steps, t.eval_every_steps = 1500, 2e-3, 40, 1500
  config.checkpoint.every_steps = 250


def _tiny(config: config_dict.ConfigDict) -> None:
  """A run of seconds for tests: tiny model, batches, run length and demo dataset."""
  pnf = config.model.pnf.to_dict()
  config.model = presets.get_model_config("tiny")
  config.model.pnf.update(pnf)
  d = config.data
  d.num_targets, d.num_agents, d.num_polylines, d.points_per_polyline = 2, 8, 16, 4
  d.batch_size = d.eval_batch_size = 8
  d.shuffle_buffer = 16
  t = config.train
  t.num_steps, t.warmup_steps, t.log_every_steps, t.eval_every_steps = 6, 2, 2, 3
  t.learning_rate = 1e-3
  config.checkpoint.every_steps = 2
  config.checkpoint.max_to_keep = 2
  config.logging.progress_bar = False
  config.demo.num_train_scenarios = 16
  config.demo.num_validation_scenarios = config.demo.num_test_scenarios = 8
  config.demo.num_shards = 2
