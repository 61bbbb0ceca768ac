r"""Command line: train and evaluate, evaluate a checkpoint, or write predictions.

  python -m pnf_jax.main --config=configs/womd_wayformer.py --workdir=/tmp/pnf \
    --config.data.train_files=... --config.data.eval_files=... --config.data.sidecar_dir=...
  python -m pnf_jax.main --config=configs/womd_wayformer.py:baseline --workdir=/tmp/base ...
  python -m pnf_jax.main --config=... --workdir=/tmp/pnf --mode=evaluate --config.eval.checkpoint=best
  python -m pnf_jax.main --config=... --workdir=/tmp/pnf --mode=predict
  python -m pnf_jax.main --config=... --workdir=/tmp/pnf --mode=gate_opening

With no `config.data.train_files`, training runs the synthetic demo (pnf_jax/train/demo.py):
the config file's `demo` variant, with the command line's overrides applied to it.
On several hosts (TPU pod slices, multi-node GPU) pass --distributed on every process.
"""

from absl import app
from absl import flags
from absl import logging
from ml_collections import config_flags
from ml_collections.config_flags import config_path

# Neither imports JAX: the heap policy must be set before JAX starts its threads.
from pnf_jax import cli
from pnf_jax import config_args
from pnf_jax.train import host_memory

_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Config file, e.g. configs/womd_wayformer.py[:variant].", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Directory for checkpoints, logs and reports.")
_MODE = flags.DEFINE_enum("mode", "train_and_evaluate",
                          ["train_and_evaluate", "evaluate", "predict", "gate_opening"],
                          "What to run (gate_opening: how far the PnF gates are open at each "
                          "kept checkpoint, on the eval split).")
_DISTRIBUTED = flags.DEFINE_bool("distributed", False,
                                 "Call jax.distributed.initialize() (multi-host runs).")
_COORDINATOR = flags.DEFINE_string(
    "coordinator_address", "", "With --distributed where no cluster is detected (e.g. processes "
    "on one machine): host:port of process 0's coordinator.")
_NUM_PROCESSES = flags.DEFINE_integer("num_processes", 0, "With --coordinator_address: how "
                                      "many processes.")
_PROCESS_ID = flags.DEFINE_integer("process_id", -1, "With --coordinator_address: this "
                                   "process's index.")
_RETAIN_HEAP = flags.DEFINE_bool(
    "retain_heap", True,
    "Where no JAX GPU/TPU plugin is installed: keep freed memory in the process heap instead "
    "of returning it to the OS (pnf_jax/train/host_memory.py); saves the per-step page faults "
    "of CPU training, holds the peak memory.")
flags.mark_flags_as_required(["config", "workdir"])


def demo_config():
  """The config file again with its `demo` variant, and the command line's overrides."""
  path, _, arg = flags.FLAGS["config"].config_filename.partition(":")
  tokens = [t for t in arg.split(",") if t.strip()]
  if "demo" not in tokens:
    tokens.append("demo")
  config = config_args.load_config_file(path).get_config(",".join(tokens))
  for key, value in config_flags.get_override_values(flags.FLAGS["config"]).items():
    config_path.set_value(key, config, value)
  return config


@cli.user_errors_as_one_line("pnf_jax.main")
def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  try:  # ml_collections reports a config file that failed to load only when it is used
    _CONFIG.value.get("data")
  except OSError as e:
    raise ValueError(f"--config={flags.FLAGS['config'].config_filename}: "
                     f"{str(e).splitlines()[-1].strip()}") from None
  if _RETAIN_HEAP.value:
    host_memory.retain_freed_memory_on_cpu()
  # JAX, TensorFlow and the training code load only now: after the heap policy, and not at
  # all for --help. The demo's parent process never loads TensorFlow (pnf_jax.train.demo).
  import jax  # pylint: disable=g-import-not-at-top
  if _DISTRIBUTED.value:
    # CPU devices of several processes reduce over gloo (the CPU client's collectives).
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    explicit = {}
    if _COORDINATOR.value:
      explicit = dict(coordinator_address=_COORDINATOR.value,
                      num_processes=_NUM_PROCESSES.value, process_id=_PROCESS_ID.value)
    jax.distributed.initialize(**explicit)
  logging.info("JAX %s: process %d of %d, devices %s", jax.__version__, jax.process_index(),
               jax.process_count(), jax.devices())
  config, workdir = _CONFIG.value, _WORKDIR.value
  if config.data.get("dataset") == "nuscenes":  # the tree's splits, converted once
    if jax.process_count() > 1:  # conversion and the challenge's scoring are one process's
      raise ValueError("nuScenes runs on one process (its splits fit one host); leave out "
                       "--distributed")
    from pnf_jax.data.nuscenes import prepare  # pylint: disable=g-import-not-at-top
    prepare.point_config_at_converted(config, progress=config.logging.progress_bar)
    # Training only: a checkpoint evaluated later must be given the answers it was trained on.
    if (_MODE.value == "train_and_evaluate" and config.model.pnf.enabled
        and not config.data.sidecar_dir):
      from pnf_jax.train import sidecars  # pylint: disable=g-import-not-at-top
      config.data.sidecar_dir = sidecars.nuscenes_label_sidecars(config)
  if _MODE.value == "train_and_evaluate" and not config.data.train_files:
    from pnf_jax.train import demo  # pylint: disable=g-import-not-at-top
    demo.run_demo(demo_config(), workdir)
    return
  from pnf_jax.train import train  # pylint: disable=g-import-not-at-top
  if _MODE.value == "evaluate":
    train.evaluate(config, workdir)
  elif _MODE.value == "predict":
    train.predict(config, workdir)
  elif _MODE.value == "gate_opening":
    for step, stats in train.gate_opening(config, workdir)["checkpoints"].items():
      print(f"checkpoint step {step}: " + ", ".join(f"{k} {v:.4g}" for k, v in stats.items()))
  else:
    train.train_and_evaluate(config, workdir)


if __name__ == "__main__":
  app.run(main, flags_parser=cli.absl_flags_parser("pnf_jax.main"))
