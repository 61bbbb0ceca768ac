"""Model configurations (ml_collections only): `get_model_config(preset)`.

Presets:
  paper: the paper's Wayformer size (about 7.3M parameters without PnF; see
    `tools/model_summary.py --preset paper`), with PnF enabled and the learned gain.
  unitraj_parity: the sizes of UniTraj's public Wayformer (d_model 256, 4 heads, FFN 1024,
    192 latents, 1 cross + 2 self-attention encoder layers, 8 decoder layers, 64 queries),
    PnF off, no traffic-light tokens, so it does the same work as UniTraj on the same shapes
    (`bench/train_step.py --preset unitraj_parity` feeds UniTraj's input shapes).
  tiny: a few thousand parameters for tests.

Every size here is read by the model (`pnf_jax.models.factory.create_model`); the input sizes
(agents, steps, polylines, future length, multi-hot widths) come from the `BatchLayout`.
"""

from __future__ import annotations

from ml_collections import config_dict

PRESETS = ("paper", "unitraj_parity", "tiny")
PNF_GAINS = ("none", "constant", "learned")  # pnf_jax/models/pnf.py says what each does
# The reasoning groups PnF uses by default: every group of the MLLM vocabulary
# (`pnf_jax.mllm.vocab.GROUPS`, checked by tests/models/test_pnf.py); the config's variants
# select among them.
PNF_GROUPS = ("type", "signal", "intention", "scene")


def _base_config() -> config_dict.ConfigDict:
  c = config_dict.ConfigDict()
  c.name = "wayformer"
  c.d_model = 256
  c.num_heads = 4
  c.ffn_dim = 1024
  c.dropout = 0.1  # residual dropout in every attention layer and MLP
  c.attention_dropout = 0.0  # dropout on attention probabilities
  c.remat = False  # rematerialise each transformer layer in the backward pass
  # The XLA:CPU kernels (pnf_jax/models/cpu_kernels.py): "auto" uses them with the CPU backend
  # and the standard ops (nnx.Linear, jax.nn.dot_product_attention, ...) elsewhere; "on", "off".
  c.cpu_kernels = "auto"

  c.encoder = config_dict.ConfigDict()
  c.encoder.num_latents = 192
  # Perceiver-style early fusion: cross-attention layer i (from the latents to all input
  # tokens) runs before self-attention layer i, for i < num_cross_attention_layers.
  c.encoder.num_cross_attention_layers = 1
  c.encoder.num_self_attention_layers = 2
  c.encoder.use_traffic_lights = True
  # "points": a token per roadgraph point (Wayformer); "polylines": one per polyline (its
  # points max-pooled, as VectorNet and MTR), points_per_polyline times fewer map tokens.
  c.encoder.roadgraph_tokens = "points"
  # "steps": a token per agent and history step (Wayformer); "agents": one per agent (its steps
  # max-pooled, as MTR's agent encoder), num_history times fewer agent tokens.
  c.encoder.agent_tokens = "steps"
  # "steps": a token per traffic-light slot and step (Wayformer); "lights": one per slot (its
  # steps max-pooled). WOMD has 16 slots, mostly empty, so per-step tokens are mostly padding.
  c.encoder.traffic_light_tokens = "steps"
  c.encoder.fusion = "early"  # one of pnf_jax.models.encoder.FUSIONS: "early", "late", "factorized"

  c.decoder = config_dict.ConfigDict()
  c.decoder.num_modes = 64  # K learned mode queries
  # Each decoder layer: cross-attention from the queries to the encoding, then self-attention
  # among the queries (both with an MLP), as in UniTraj's Perceiver decoder.
  c.decoder.num_layers = 8
  # Mode means = prior + offset_scale_m * head output (pnf_jax/models/trajectory_prior.py):
  # "constant_velocity" (the target's current velocity held) or "none" (raw positions).
  c.decoder.trajectory_prior = "constant_velocity"
  c.decoder.offset_scale_m = 1.0
  # "constant": offsets in offset_scale_m at every step; "linear": times the step's time in
  # seconds (a velocity-like offset; see pnf_jax/models/trajectory_prior.py).
  c.decoder.offset_growth = "constant"
  # "none": learned mode queries only; "kmeans": each mode is also anchored on an endpoint
  # cluster of its target's type, fitted on the training split at the start of a fresh run
  # (pnf_jax/models/intention_points.py).
  c.decoder.intention_points = "none"
  c.decoder.intention_fit_endpoints = 20_000  # final positions the k-means is fitted on
  # Where fits are kept and reused by fresh runs with the same files and settings; "" = fit
  # in every fresh run (the fit reads the first intention_fit_endpoints targets' tracks).
  c.decoder.intention_points_cache_dir = ""

  c.pnf = config_dict.ConfigDict()
  c.pnf.enabled = False
  c.pnf.gain = "learned"  # one of PNF_GAINS
  c.pnf.gain_hidden_dim = 8  # hidden width of the 2-layer gain MLP f_a / f_S
  c.pnf.initial_gain = 0.0  # alpha at initialisation ("learned", "constant"); 0: a closed gate
  c.pnf.agent = True  # the agent-level (VSA) path
  c.pnf.scene = True  # the scene-level (SC) path
  # Training only: drop each agent's / scene's answers whole with this probability, as if that
  # agent or scene had not been annotated.
  c.pnf.answer_dropout = 0.0
  # Init variance of the answer embeddings is 1/fan_in: 0 takes the multi-hot width (D_a,
  # D_s); N > 0 takes N, e.g. the columns one row activates (see pnf_jax/models/pnf.py).
  c.pnf.embed_fan_in_agent = 0
  c.pnf.embed_fan_in_scene = 0
  c.pnf.groups = list(PNF_GROUPS)  # enabled reasoning groups; other columns are masked out

  c.loss = config_dict.ConfigDict()
  c.loss.regression_weight = 1.0
  # "mean": the winner's NLL averaged over its valid future steps; "sum": summed over them. The
  # sum grows with the horizon and swamps the mode cross-entropy in the clipped gradient; the
  # mean keeps both terms on one scale whatever the horizon.
  c.loss.nll_reduction = "mean"
  c.loss.classification_weight = 1.0
  # Which mode a target trains (regression and classification label): "closest_trajectory"
  # (the mode whose trajectory is closest) or "intention_point" (the mode whose intention point
  # is nearest the final position, MTR; needs decoder.intention_points).
  c.loss.mode_assignment = "closest_trajectory"
  # The mode classifier's label: "winner" (one-hot on the trained mode) or "soft"
  # (softmax(-mean displacement / soft_target_temperature_m) over the modes).
  c.loss.classification_target = "winner"
  c.loss.soft_target_temperature_m = 1.0
  c.loss.log_std_min = -1.609  # sigma >= 0.2 m
  c.loss.log_std_max = 5.0
  c.loss.rho_limit = 0.5
  # Each target's weight in the loss by its type (vehicle, pedestrian, cyclist); the loss is
  # the weighted mean over the batch's targets. The leaderboard averages the three types with
  # equal weight while vehicles are most of the targets: weights above 1 for the rarer types
  # move training towards that average.
  c.loss.type_weights = (1.0, 1.0, 1.0)

  c.aggregation = config_dict.ConfigDict()
  c.aggregation.num_output_modes = 6
  c.aggregation.method = "nms"  # "nms" (MTR-style) or "multipath" (NMS seeds + k-means refit)
  c.aggregation.nms_threshold = 2.5  # metres between endpoints for suppression
  c.aggregation.multipath_iterations = 3
  c.aggregation.temperature = 1.0  # mode probabilities = softmax(logits / temperature)
  return c


def get_model_config(preset: str = "paper") -> config_dict.ConfigDict:
  """Returns the model ConfigDict of `preset` (one of PRESETS)."""
  c = _base_config()
  if preset == "paper":
    c.encoder.num_self_attention_layers = 2
    c.decoder.num_layers = 3
    c.pnf.enabled = True
  elif preset == "unitraj_parity":
    c.encoder.use_traffic_lights = False
    c.decoder.trajectory_prior = "none"  # UniTraj regresses raw positions
    c.decoder.offset_scale_m = 1.0
    c.attention_dropout = 0.1  # UniTraj drops attention probabilities (p=0.1)
    c.dropout = 0.0
  elif preset == "tiny":
    c.d_model = 32
    c.num_heads = 2
    c.ffn_dim = 64
    c.dropout = 0.0
    c.encoder.num_latents = 8
    c.encoder.num_cross_attention_layers = 1
    c.encoder.num_self_attention_layers = 1
    c.decoder.num_modes = 8
    c.decoder.num_layers = 1
    c.pnf.enabled = True
    c.pnf.gain_hidden_dim = 4
  else:
    raise ValueError(f"unknown model preset {preset!r}; expected one of {PRESETS}")
  return c


def default_input_sizes(preset: str) -> dict:
  """BatchLayout sizes a preset is summarised and benchmarked with when no data config is given.

  unitraj_parity reproduces UniTraj's shapes: 32 context agents + the target over 21 history
  steps and 384 polylines of 30 points (33*21 + 384*30 = 12,213 tokens), 60 future steps, one
  target per example. The others use the WOMD layout (the multi-hot widths come from the
  vocabulary when PnF is on).
  """
  if preset == "unitraj_parity":
    return dict(num_targets=1, num_agents=33, num_history=21, num_future=60, num_polylines=384,
                points_per_polyline=30)
  if preset == "tiny":
    return dict(num_targets=2, num_agents=4, num_history=3, num_future=6, num_polylines=3,
                points_per_polyline=4, num_traffic_lights=2)
  if preset == "paper":
    return {}
  raise ValueError(f"unknown model preset {preset!r}; expected one of {PRESETS}")


def as_motionlm(model_config: config_dict.ConfigDict) -> config_dict.ConfigDict:
  """The MotionLM model config of a Wayformer one: the same width, encoder and PnF; the GMM
  decoder, its loss terms and its aggregation method give way to the token decoder
  (`pnf_jax.models.motionlm`), its sampling and the rollout aggregation."""
  c = config_dict.ConfigDict(model_config.to_dict())
  c.name = "motionlm"
  del c.decoder
  c.loss = config_dict.ConfigDict({"type_weights": model_config.loss.type_weights})
  c.aggregation = config_dict.ConfigDict()
  c.aggregation.num_output_modes = model_config.aggregation.num_output_modes
  c.aggregation.nms_threshold = model_config.aggregation.nms_threshold  # metres, endpoints
  c.aggregation.kmeans_iterations = 3  # k-means rounds on the rollouts' endpoints

  m = c.motionlm = config_dict.ConfigDict()
  m.num_layers = 3  # decoder layers: causal self-attention, cross-attention, MLP
  m.token_interval_s = 0.5  # one token per 0.5 s (2 Hz), a whole number of record steps
  m.num_bins = 13  # per axis: 13 x 13 actions (+ a start token)
  # The grid's reach on each axis: the largest change of displacement per token step. 2 m per
  # 0.5 s step is 8 m/s^2, beyond a car's braking; finer bins would fail harder manoeuvres.
  m.max_delta_m = 2.0
  # Rollouts sampled per target at inference, aggregated into num_output_modes modes; each
  # mode's score is its share of them, so more rollouts resolve the scores more finely.
  m.num_rollouts = 64
  m.temperature = 1.0  # 0: greedy (every rollout the same)
  m.top_k = 0  # sample among the top_k actions only; 0: all
  m.top_p = 1.0  # nucleus: the fewest most probable actions holding top_p; 1: all
  m.kv_cache = True  # False reruns the whole sequence at every step (same tokens, slower)
  # True: targets 2p and 2p+1 are decoded jointly in 2p's frame (WOMD's interactive pairs,
  # data.num_targets=2 on that split); False: each target alone (the marginal task).
  m.joint_pairs = False
  m.sample_seed = 0  # with the scenario id and target index, keys each example's rollouts
  return c
