r"""Wayformer + Plug-and-Forecast on the Waymo Open Motion Dataset.

Run (with no data path set, this is the one-command synthetic demo; see pnf_jax/train/demo.py):

  python -m pnf_jax.main --config=configs/womd_wayformer.py --workdir=/tmp/pnf

On real WOMD shards and their MLLM sidecars:

  python -m pnf_jax.main --config=configs/womd_wayformer.py --workdir=/tmp/pnf \
    --config.data.train_files='/data/womd/training/training_tfexample.tfrecord-*' \
    --config.data.eval_files='/data/womd/validation/validation_tfexample.tfrecord-*' \
    --config.data.sidecar_dir=/data/womd/sidecars

Variants: `get_config(arg)` takes comma-separated tokens, e.g.
`--config=configs/womd_wayformer.py:baseline` or `...:gain=constant,tiny`:
  baseline          no PnF (no MLLM features; sidecars are not read)
  gain=G            PnF gain ablation, G in none | constant | learned (default learned)
  groups=A+B        PnF uses only these reasoning groups (type, signal, intention, scene)
  no_G              PnF without reasoning group G (e.g. no_signal)
  delay=S           MLLM answers from images S seconds old (0, 1 or 2; default 0)
  preset=P          model preset (paper, unitraj_parity, tiny; default paper)
  tiny              tiny model, batches and run lengths for tests
"""

from __future__ import annotations

from ml_collections import config_dict

from pnf_jax.data.synthetic.config import get_synthetic_config
from pnf_jax.mllm.config import get_mllm_config
from pnf_jax.models import presets

_GAINS = presets.PNF_GAINS
_GROUPS = presets.PNF_GROUPS
_DELAYS = (0, 1, 2)


def _data_config() -> config_dict.ConfigDict:
  """The input pipeline (keys fixed by the project's contracts)."""
  c = config_dict.ConfigDict()
  c.train_files = ""  # path, glob or comma list; "" = the synthetic demo
  c.eval_files = ""
  c.sidecar_dir = ""  # MLLM sidecar shards; "" = none (PnF runs then need the demo)
  c.num_roadgraph_samples = 20000
  c.num_targets = 8
  c.num_agents = 32
  c.num_polylines = 256
  c.points_per_polyline = 20
  c.batch_size = 32  # global (all processes); split evenly over processes and devices
  c.eval_batch_size = 32  # global, like batch_size
  c.shuffle_buffer = 256
  c.seed = 0  # shuffle order; with the step, fixes the data position on resume
  c.skip_corrupt = False
  c.parse_batch_size = 8
  c.num_parallel_calls = -1  # -1: tf.data autotune
  # Keep the transformed training scenarios in memory after their first pass (later epochs
  # skip read, parse and transform). For small datasets only: about 0.10 MB per scenario at
  # the demo's sizes, 0.9 MB at the default sizes (eval-only tracks are not kept).
  c.cache_examples = False
  # Preprocess each training shard once into this folder (its transformed scenarios, MLLM
  # multi-hots joined; pnf_jax/data/preprocessed.py) and read those files from then on: the
  # same batches, with no parse or transform after the first pass. "" = read the raw shards.
  # About 0.9 MB per scenario at the default sizes (a raw WOMD record is about 1.2 MB).
  c.preprocessed_dir = ""
  return c


def _train_config() -> config_dict.ConfigDict:
  c = config_dict.ConfigDict()
  c.num_steps = 200_000
  c.learning_rate = 2e-4  # peak, after warmup
  c.warmup_steps = 1000
  c.lr_schedule = "cosine"  # "cosine" or "step"
  c.lr_end_fraction = 0.01  # cosine: final lr as a fraction of the peak
  c.lr_step_boundaries = [0.6, 0.8]  # step: fractions of num_steps where lr is multiplied
  c.lr_step_factor = 0.5  # step: multiplier at each boundary
  c.adam_b1 = 0.9
  c.adam_b2 = 0.999
  c.weight_decay = 0.01
  c.grad_clip_norm = 1.0  # 0: no clipping
  c.ema_decay = 0.0  # 0: no EMA; e.g. 0.999 evaluates an EMA of the parameters
  c.seed = 0  # parameter initialisation and dropout
  # "float32" or "bfloat16" (accelerators): the step casts parameters and float inputs to it;
  # the float32 master parameters, the loss and the optimizer stay float32.
  c.compute_dtype = "float32"
  c.num_devices = -1  # devices of the data-parallel mesh; -1: all
  c.prefetch = 2  # batches placed on the devices ahead of the step
  # JAX's persistent compilation cache: a restarted run loads its compiled programs from here
  # ("" = none, unless JAX_COMPILATION_CACHE_DIR names one; see demo.compilation_cache).
  c.compilation_cache_dir = ""
  c.log_every_steps = 100
  c.eval_every_steps = 10_000  # the last step is always evaluated
  return c


def _eval_config() -> config_dict.ConfigDict:
  c = config_dict.ConfigDict()
  c.max_batches = -1  # -1: the whole eval split
  # Which checkpoint `--mode=evaluate` / `--mode=predict` use: "latest", "best" or a step.
  c.checkpoint = "best"
  return c


def _checkpoint_config() -> config_dict.ConfigDict:
  c = config_dict.ConfigDict()
  c.every_steps = 2000  # also saved after every evaluation and at the end
  c.max_to_keep = 3  # latest checkpoints kept for resuming (the best one is kept besides)
  c.best_metric = "minADE"  # leaderboard-average metric ranking checkpoints; "" = none
  c.best_mode = "min"  # "min" or "max" (e.g. for mAP)
  c.async_save = True
  return c


def _logging_config() -> config_dict.ConfigDict:
  c = config_dict.ConfigDict()
  c.tensorboard = True
  c.progress_bar = True
  return c


def _demo_config() -> config_dict.ConfigDict:
  """Sizes of the synthetic demo: two small runs that fit in minutes on a laptop CPU."""
  # The figures below were measured on the 2-core x86_64 of the sessions before 2026-12-18, with
  # NMS aggregation, unless they name the AMD EPYC (README: the two machines' reports differ).
  c = config_dict.ConfigDict()
  c.data_dir = ""  # synthetic dataset cache; "" = $PNF_JAX_CACHE or ~/.cache/pnf_jax
  # 1600 training scenarios (with 800 the runs overfit more: 20 epochs in 1000 steps; 3200
  # did not help either: at 1500 steps, seeds 0/1/2, +PnF ahead on minADE by +0.113 / -0.003
  # / +0.001 and both runs worse in seeds 1 and 2).
  # 2000 held out. The larger of the two runs' standard errors (delete-one jackknife; mAP 100
  # blocks) in the demo's seed-0 runs, scored on the first N scenarios of one validation split:
  #   N      minADE   minFDE   mAP      +PnF ahead by (minADE, minFDE, mAP)
  #   1200   0.025    0.066    0.028    +0.022, +0.055, +0.028
  #   1600   0.020    0.053    0.028    +0.025, +0.058, +0.029
  #   2000   0.020    0.051    0.025    +0.027, +0.075, +0.028
  #   2400   0.018    0.046    0.025    +0.027, +0.080, +0.025
  # So seed 0 leads by more than both SEs on all three at 1600 and 2000, on mAP only at 1200,
  # and at 2400 its mAP lead is 0.0002 short (the minADE SE falls slower than 1/sqrt(N): a
  # few hard scenarios dominate it). The demo's seeds 1 and 2 lead by less at every N (minADE
  # +0.006..+0.017, mAP -0.028..+0.005). 1200 -> 2000 costs about 30 s (generation, two
  # evaluations and their SEs).
  c.num_train_scenarios = 1600
  c.num_eval_scenarios = 2000
  c.num_shards = 4
  c.num_workers = 0  # generator processes; 0 = auto (1 for small sets, else the CPU count)
  c.seed = 0  # of the generated scenes
  c.model_preset = "tiny"
  c.d_model = 64
  c.num_latents = 16
  c.num_modes = 16
  # (The standard errors quoted below, up to the 1500-step comment, are the 20-block jackknife
  # estimates of their day, before 8a73fda; noisy by about +-20%.)
  # The demo's PnF gain ("" = model.pnf.gain, the paper's learned tanh(MLP(z))). Plain addition:
  # in 1000 steps the learned gate, closed at initialisation, hardly opens (alpha ~ 0.1-0.2 at
  # the end). Measured (before the map fix of 5f40595, when 7 of 8 scenarios had no map),
  # minADE gain over the baseline in seeds 0/1/2: "none" +0.074 / +0.040 / -0.000, "learned"
  # +0.042 / +0.025 / -0.023. With the map, "none": +0.079 / -0.060 / -0.033. The paper finds
  # the two equivalent after full training (0.531 vs 0.529 minADE). `:gain=G` sets this too.
  c.pnf_gain = "none"
  # The decoder's mode queries ("" = model.decoder.intention_points). "kmeans": each mode is
  # anchored on an endpoint cluster of the training split (MTR's intention points), so modes
  # keep one meaning from step 0 and the runs diverge less. Measured with misperceive answers,
  # 1600 held-out scenarios, runs pinned to one core, seeds 0/1/2: +PnF ahead on minADE by
  # +0.054/+0.028/+0.059 (paired se 0.006-0.010), mAP +0.010/+0.029/+0.055; but seed 0 unpinned
  # (the demo's own run): -0.010. With "none" (800 held out), seeds 0/1: +0.053/-0.177.
  c.intention_points = "kmeans"
  # The map tokens ("" = model.encoder.roadgraph_tokens, Wayformer's "points"). "polylines":
  # one token per polyline (its points max-pooled), 10x fewer map tokens at the demo's sizes:
  # the train step 147 -> 95 ms on a 2-core x86_64 (bench/train.py), so 1500 steps cost what
  # 1000 did. Measured, pinned one run per core, 1600 held out, seeds 0/1/2, baseline minADE:
  # points, 1000 steps 1.000/1.083/1.021; polylines, 1500 steps 0.927/0.914/0.915 (the seeds
  # 0.013 apart, not 0.08). +PnF ahead by (paired se): minADE +0.015 (0.012) / +0.044 (0.009)
  # / +0.024 (0.007), minFDE +0.030/+0.083/+0.103, mAP +0.010 (0.016) / +0.041 (0.020) /
  # +0.027 (0.015). At 2000 steps (seeds 0/1) the lead shrank: minADE +0.019/+0.012, mAP
  # +0.001/+0.010, and the demo would take over 9 minutes in turn. The demo's own runs
  # (unpinned, 1200 held out) at seeds 0/1/2: minADE +0.022/+0.006/+0.009, minFDE
  # +0.055/-0.027/+0.013, mAP +0.028/-0.028/+0.001.
  c.roadgraph_tokens = "polylines"
  # The agent and traffic-light tokens ("" = model.encoder.agent_tokens / traffic_light_tokens,
  # Wayformer's "steps"): "agents" / "lights" pool each agent's / light slot's history steps
  # into one token, so the encoder reads 96 tokens, not 416 (16 agents x 11 steps, 64
  # polylines, 11 steps x 16 light slots, of which 11% valid). On the 2-core AMD EPYC, side by
  # side, the demo from a cached dataset took 14:11 with per-step tokens and 9:56 with these
  # (seed 2; 1500 steps in 7:10-7:20 per run). +PnF ahead, 2000 held out, seeds 0/1/2
  # (paired se; the runs' own se 0.019 / 0.049 / 0.022-0.026): minADE +0.034 (0.006) / +0.030
  # (0.005) / +0.056 (0.005), minFDE +0.063 (0.018) / +0.050 (0.013) / +0.114 (0.015), mAP
  # +0.029 (0.014) / +0.036 (0.009) / +0.047 (0.014): by more than both runs' SEs on all three
  # in every seed. With per-step tokens (same machine, multipath): minADE +0.009 / +0.042 /
  # +0.014, mAP +0.006 / +0.021 / -0.003.
  c.agent_tokens = "agents"
  c.traffic_light_tokens = "lights"
  # The mode aggregation ("" = model.aggregation.method, MTR's NMS). "multipath": the NMS picks
  # seed 6 centroids that 3 rounds of probability-weighted k-means refit (MultiPath++; close to
  # Wayformer's trajectory aggregation). Re-scoring the same checkpoints (2000 held out, 2-core
  # AMD EPYC, seeds 0/1/2), nms -> multipath, minADE: baseline 0.865 -> 0.824, 0.933 -> 0.905,
  # 0.911 -> 0.872; +PnF 0.857 -> 0.815, 0.900 -> 0.864, 0.878 -> 0.858. minFDE (by 0.07-0.12)
  # and MissRate are lower in all six runs too, mAP higher in four. +PnF's lead moves within
  # its noise: minADE +0.008/+0.033/+0.032 -> +0.009/+0.042/+0.014.
  c.aggregation = "multipath"
  # 1500 steps (24,000 scenario samples): about 5 CPU-minutes per run on a 2-core x86_64
  # (train + evaluate); the runs are not converged, which is the price of the 10-minute budget.
  # Neither answer dropout nor an EMA steadies +PnF's lead at this length (pinned, 1600 held
  # out, minADE lead in seeds 0/1/2): model.pnf.answer_dropout=0.2 +0.037 / -0.004 / +0.063
  # against +0.015 / +0.044 / +0.024 without; train.ema_decay=0.99 (seed 0) +0.017.
  c.num_steps = 1500
  c.learning_rate = 2e-3
  c.warmup_steps = 40
  c.batch_size = 16
  c.eval_batch_size = 40
  c.eval_every_steps = 1500  # evaluation only at the end
  # Train the baseline and +PnF runs at once, one process each, where that is faster: CPU-only
  # hosts with 2 or more cores (XLA runs the demo's small step on about one core). Side by side
  # the demo peaks at 5.3 GiB of RSS summed over its processes (4.4 GiB PSS: the libraries
  # they share counted once; 6:50 from an empty cache on a 2-core x86_64), in turn at 3.2 GiB
  # (8:42), so it goes side by side only with this much memory available.
  c.side_by_side = True
  c.side_by_side_min_available_gb = 8.0
  c.checkpoint_every_steps = 250
  # The runs keep their compiled programs in $PNF_JAX_CACHE/jax_compilation (unless
  # train.compilation_cache_dir or JAX_COMPILATION_CACHE_DIR names a cache): on the 2-core AMD
  # EPYC the runs' first step then comes 15 s after they start, not 36 s, from the demo's
  # second run on (side by side).
  c.compilation_cache = True
  # The training split is transformed once and kept in memory (data.cache_examples): the
  # demo's runs take many epochs over it.
  c.cache_examples = True
  c.num_targets = 4
  c.num_agents = 16
  c.num_polylines = 64
  c.points_per_polyline = 10
  return c


def get_config(arg: str = "") -> config_dict.ConfigDict:
  """The experiment config; `arg` selects a variant (see the module docstring)."""
  tokens = [t.strip() for t in (arg or "").split(",") if t.strip()]
  options = dict(t.split("=", 1) if "=" in t else (t, "") for t in tokens)

  config = config_dict.ConfigDict()
  config.data = _data_config()
  config.model = presets.get_model_config(options.pop("preset", "paper"))
  config.model.pnf.enabled = True
  config.train = _train_config()
  config.eval = _eval_config()
  config.checkpoint = _checkpoint_config()
  config.logging = _logging_config()
  config.mllm = get_mllm_config()
  config.synthetic = get_synthetic_config()
  config.demo = _demo_config()

  if "baseline" in options:
    options.pop("baseline")
    config.model.pnf.enabled = False
  if "gain" in options:
    gain = options.pop("gain")
    if gain not in _GAINS:
      raise ValueError(f"gain={gain!r}: expected one of {_GAINS}")
    config.model.pnf.gain = gain
    config.demo.pnf_gain = gain
  if "groups" in options:
    groups = options.pop("groups").split("+")
    unknown = set(groups) - set(_GROUPS)
    if unknown:
      raise ValueError(f"groups: unknown {sorted(unknown)}; expected some of {_GROUPS}")
    config.model.pnf.groups = [g for g in _GROUPS if g in groups]
  for group in _GROUPS:
    if f"no_{group}" in options:
      options.pop(f"no_{group}")
      config.model.pnf.groups = [g for g in config.model.pnf.groups if g != group]
  if "delay" in options:
    delay = int(options.pop("delay"))
    if delay not in _DELAYS:
      raise ValueError(f"delay={delay}: expected one of {_DELAYS}")
    config.mllm.time_offset_s = delay
  if "tiny" in options:
    options.pop("tiny")
    _make_tiny(config)
  if options:
    raise ValueError(f"unknown config variant(s) {sorted(options)} in {arg!r}")
  return config


def _make_tiny(config: config_dict.ConfigDict) -> None:
  """A few-second run for tests: tiny model, batches and run length."""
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
  dm = config.demo
  # The demo at the same tiny sizes (one set of compiled programs serves tests of both).
  dm.num_train_scenarios, dm.num_eval_scenarios, dm.num_shards = 16, 8, 2
  dm.d_model, dm.num_latents = config.model.d_model, config.model.encoder.num_latents
  dm.num_modes = config.model.decoder.num_modes
  dm.intention_points = ""  # the model's (none): the train tests' compiled programs serve too
  dm.roadgraph_tokens = ""  # the model's (points), likewise
  dm.agent_tokens = dm.traffic_light_tokens = ""  # the model's (steps), likewise
  dm.num_targets, dm.num_agents = d.num_targets, d.num_agents
  dm.num_polylines, dm.points_per_polyline = d.num_polylines, d.points_per_polyline
  dm.batch_size, dm.eval_batch_size = d.batch_size, d.eval_batch_size
  dm.num_steps, dm.warmup_steps, dm.learning_rate = 24, t.warmup_steps, t.learning_rate
  dm.eval_every_steps, dm.checkpoint_every_steps = 24, 12
