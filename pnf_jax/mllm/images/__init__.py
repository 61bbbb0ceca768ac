"""What the MLLM sees: rendered top-down maps (public WOMD) or calibrated camera frames.

  source.py  `Images` and the `ImageSource` interface; `NoImages` (text only)
  scene.py   the rendering inputs of a shard (boxes with history, roadgraph, lights)
  bev.py     bird's-eye-view renderings (`BevImages`)
  camera_rig.py       calibrated cameras, frames and ego poses; the rig.json log format
  camera_geometry.py  box projection, clipping, occlusion by nearer boxes, camera choice
  camera.py           camera frames with red numbered boxes and crops (`CameraImages`)
  codec.py   deterministic PNG, JPEG above a byte budget, MIME from the bytes
  tokens.py  each provider's rule for the input tokens of an image
  create.py  `config.mllm.images` -> the source of a run
"""
