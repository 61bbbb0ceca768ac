r"""Packs `--mode=predict` output into the WOMD motion-prediction challenge's submission.

  python -m pnf_jax.main --config=configs/womd_wayformer.py --mode=predict --workdir=RUN \
    --config.data.eval_files='/data/womd/testing/testing_tfexample.tfrecord-*' ...
  python tools/export_submission.py --predictions='RUN/predictions/predictions_step*_process*.npz' \
    --out=submission.tar.gz --account_name=you@example.com --unique_method_name=pnf_wayformer \
    --authors='A. Author,B. Author' --affiliation=LAB --public_model_names=gemini-1.5-flash
  python tools/export_submission.py --validate=submission.tar.gz \
    --split_files='/data/womd/testing/testing_tfexample.tfrecord-*'

The predictions must be of the whole split (every process's file of one checkpoint) with
`data.num_targets` at least the split's tracks_to_predict per scenario (8 for WOMD). Before
writing, the submission is validated against the split's records (`--split_files`, by default
the predictions' eval files): every scenario and tracks_to_predict object once, finite values,
at most 6 modes, the required header fields; a failure names what is wrong and writes nothing.
The parameter count comes from the predictions file; a run whose model read MLLM answers
(PnF) must name the MLLM (--public_model_names).
"""

from __future__ import annotations

from absl import app, flags

from pnf_jax import cli
from pnf_jax.eval import womd_submission
from pnf_jax.train import submission

_PREDICTIONS = flags.DEFINE_string("predictions", "", "Predictions files (path, glob or comma "
                                   "list): every process's file of one checkpoint.")
_OUT = flags.DEFINE_string("out", "submission.tar.gz", "The tar.gz to write.")
_VALIDATE = flags.DEFINE_string("validate", "", "Validate this tar.gz against --split_files "
                                "and exit (nothing is written).")
_SPLIT = flags.DEFINE_string("split_files", "", "The split's WOMD tf.Example shards; default: "
                             "the predictions' eval files.")
_NUM_SHARDS = flags.DEFINE_integer("num_shards", 8, "Protos in the archive.")
_ACCOUNT = flags.DEFINE_string("account_name", "", "The email registered at waymo.com/open.")
_METHOD = flags.DEFINE_string("unique_method_name", "", "Short, unique method name.")
_AUTHORS = flags.DEFINE_list("authors", [], "Authors.")
_AFFILIATION = flags.DEFINE_string("affiliation", "", "Affiliation.")
_DESCRIPTION = flags.DEFINE_string("description", "Plug-and-Forecast: MLLM answers fused "
                                   "into a motion forecaster", "One-line description.")
_LINK = flags.DEFINE_string("method_link", "", "Link to the paper or code.")
_CAMERA = flags.DEFINE_bool("uses_camera_data", False, "The model read the dataset's cameras "
                            "(the MLLM answers here come from renderings of the records).")
_LIDAR = flags.DEFINE_bool("uses_lidar_data", False, "The model read the dataset's lidar.")
_MODELS = flags.DEFINE_list("public_model_names", [], "The public models used (the MLLM that "
                            "answered, when PnF read answers).")
_PARAMS = flags.DEFINE_string("num_model_parameters", "", "E.g. 7.3M; default: the "
                              "predictions file's parameter count.")


def _header(metadata: dict) -> womd_submission.Header:
  return submission.header_of(
      metadata, account_name=_ACCOUNT.value, unique_method_name=_METHOD.value,
      num_model_parameters=_PARAMS.value, authors=_AUTHORS.value,
      affiliation=_AFFILIATION.value, description=_DESCRIPTION.value, method_link=_LINK.value,
      uses_lidar_data=_LIDAR.value, uses_camera_data=_CAMERA.value,
      public_model_names=_MODELS.value)


@cli.user_errors_as_one_line("export_submission")
def main(argv):
  del argv
  if _VALIDATE.value:
    if not _SPLIT.value:
      raise app.UsageError("--validate needs --split_files (the split's tf.Example shards)")
    print(submission.check(_VALIDATE.value, _SPLIT.value))
    return
  if not _PREDICTIONS.value:
    raise app.UsageError("give --predictions (or --validate)")
  print(submission.export(_PREDICTIONS.value, _OUT.value, _header, _SPLIT.value,
                          _NUM_SHARDS.value))


if __name__ == "__main__":
  app.run(main, flags_parser=cli.absl_flags_parser("export_submission"))
