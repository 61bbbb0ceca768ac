r"""Command line: train and evaluate, evaluate a checkpoint, or write predictions.

  python -m pnf_jax.main --config=configs/womd_wayformer.py --workdir=/tmp/pnf
  python -m pnf_jax.main --config=configs/womd_wayformer.py:baseline --workdir=/tmp/base \
    --config.train.num_steps=1000
  python -m pnf_jax.main --config=... --workdir=/tmp/pnf --mode=evaluate --config.eval.checkpoint=best
  python -m pnf_jax.main --config=... --workdir=/tmp/pnf --mode=predict

With no `config.data.train_files`, `train_and_evaluate` runs the synthetic demo (pnf_jax/train/demo.py).
On several hosts (TPU pod slices, multi-node GPU) pass --distributed on every process.
"""

from absl import app
from absl import flags
from absl import logging
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Config file, e.g. configs/womd_wayformer.py[:variant].", lock_config=True)
_WORKDIR = flags.DEFINE_string("workdir", None, "Directory for checkpoints, logs and reports.")
_MODE = flags.DEFINE_enum("mode", "train_and_evaluate",
                          ["train_and_evaluate", "evaluate", "predict"], "What to run.")
_DISTRIBUTED = flags.DEFINE_bool("distributed", False,
                                 "Call jax.distributed.initialize() (multi-host runs).")
_RETAIN_HEAP = flags.DEFINE_bool(
    "retain_heap", True,
    "Where no JAX GPU/TPU plugin is installed: keep freed memory in the process heap instead "
    "of returning it to the OS (pnf_jax/train/host_memory.py); saves the per-step page faults of "
    "CPU training, holds the peak memory.")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
  if len(argv) > 1:
    raise app.UsageError(f"unexpected arguments: {argv[1:]}")
  from pnf_jax.train import host_memory
  if _RETAIN_HEAP.value:
    host_memory.retain_freed_memory_on_cpu()  # before JAX and TF start their threads
  import jax  # after flag parsing, so --help stays fast
  if _DISTRIBUTED.value:
    jax.distributed.initialize()
  logging.info("JAX %s: process %d of %d, devices %s", jax.__version__, jax.process_index(),
               jax.process_count(), jax.devices())
  config, workdir = _CONFIG.value, _WORKDIR.value
  if _MODE.value == "train_and_evaluate" and not config.data.train_files:
    from pnf_jax.train import demo  # it loads the training code (and TensorFlow) only when it needs it
    demo.run_demo(config, workdir)
    return
  from pnf_jax.train import train
  if _MODE.value == "evaluate":
    train.evaluate(config, workdir)
  elif _MODE.value == "predict":
    train.predict(config, workdir)
  else:
    train.train_and_evaluate(config, workdir)


if __name__ == "__main__":
  app.run(main)
