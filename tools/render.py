r"""Writes the images (and prompts) the MLLM requests of a scenario would carry: see what the
model sees before paying for it.

  python tools/render.py --input=../shared/fixtures/womd/motion_data_one_example.tfrecord \
      --out=/tmp/render                      # the first scenario of the first shard
  python tools/render.py --input='DIR/validation.tfrecord-*' --scenario_id=ID --out=DIR \
      --mllm.bev.orientation=north_up --mllm.bev.metres_per_pixel=0.2
  python tools/render.py --input=... --scenario_id=ID --out=DIR --mllm.images=camera \
      --mllm.camera.log_dir=LOGS

Every `config.mllm` field can be set as --mllm.<field>=... (pnf_jax/mllm/config.py); the
requests are planned exactly as tools/annotate.py plans them (`--mllm.images=auto` renders the
bird's-eye view here). OUT/<scenario_id>/ gets, per request, NN_<kind>.txt (the prompt) and
NN_<kind>_<i>.png|jpg (its images, in the order sent), plus requests.json (kind, agent slots,
files, estimated input tokens under --mllm.backend's rule).
"""

from __future__ import annotations

import json
import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

from absl import app, flags  # noqa: E402

from pnf_jax import cli  # noqa: E402
from pnf_jax.data import files  # noqa: E402
from pnf_jax.mllm import annotate  # noqa: E402
from pnf_jax.mllm import config as config_lib  # noqa: E402
from pnf_jax.mllm.images import codec, create  # noqa: E402

_MLLM = cli.define_config_dict("mllm", config_lib.get_mllm_config(), "render")
_INPUT = flags.DEFINE_string("input", None, "Shards: a path, glob or comma list.", required=True)
_SCENARIO = flags.DEFINE_string("scenario_id", "", "The scenario ('' = the first record).")
_OUT = flags.DEFINE_string("out", None, "Output folder.", required=True)


@cli.user_errors_as_one_line("render")
def main(argv):
  del argv
  c = _MLLM.value
  if c.images == "auto":
    c.images = "bev"
  source = create.create_image_source(c)
  for shard in files.list_shards(_INPUT.value):
    arrays = annotate.read_shard_arrays(shard, int(c.time_offset_s))
    ids = arrays.scenario_ids
    if not ids or (_SCENARIO.value and _SCENARIO.value not in ids):
      continue
    record = ids.index(_SCENARIO.value) if _SCENARIO.value else 0
    planned = annotate.plan_requests(shard, arrays, c, source, records=[record])
    out = os.path.join(_OUT.value, ids[record])
    os.makedirs(out, exist_ok=True)
    index = []
    for n, p in enumerate(planned):
      req = p.request
      stem = f"{n:02d}_{req.kind}"
      with open(os.path.join(out, stem + ".txt"), "w", encoding="utf-8") as f:
        f.write(req.prompt)
      names = []
      for i, data in enumerate(req.images):
        ext = "png" if codec.mime_type(data) == "image/png" else "jpg"
        names.append(f"{stem}_{i}.{ext}")
        with open(os.path.join(out, names[-1]), "wb") as f:
          f.write(data)
      index.append({"kind": req.kind, "agent_slots": list(req.agent_slots),
                    "prompt": stem + ".txt", "images": names,
                    "estimated_input_tokens": annotate.estimate_tokens(req, c)[0]})
    with open(os.path.join(out, "requests.json"), "w", encoding="utf-8") as f:
      json.dump({"shard": shard, "record": record, "scenario_id": ids[record],
                 "images": source.name, "requests": index}, f, indent=1)
    print(f"{out}: {len(planned)} requests, "
          f"{sum(len(r['images']) for r in index)} images ({source.name})")
    return 0
  print(f"error: scenario {_SCENARIO.value!r} is in none of the shards of {_INPUT.value}"
        if _SCENARIO.value else f"error: no records in {_INPUT.value}", file=sys.stderr)
  return 1


if __name__ == "__main__":
  app.run(main, flags_parser=cli.absl_flags_parser("render"))
