"""End to end on the tiny config: train, checkpoint, SIGTERM, SIGKILL, resume, evaluate, predict.

One uninterrupted reference run (8 fake CPU devices) is shared by the tests. The interrupted
run gets SIGTERM (final save, clean return), is restarted through `python -m pnf_jax.main` in
a subprocess and SIGKILLed right after its next checkpoint, then resumed in process: it must
land on exactly the reference parameters. A 1-device run must match the 8-device one.
"""

import glob
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
import types

import jax
import ml_collections
import numpy as np
import pytest
import tensorflow as tf
from PIL import Image

from configs import womd_motionlm, womd_wayformer
from pnf_jax.train import logs, predict, scene_compare, train
from pnf_jax.data import womd_spec

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
# Long enough that a kill lands before the end; equal to the tiny demo's steps so that the demo
# test reuses these compiled programs.
NUM_STEPS = 24


def _config(dataset, **train_overrides):
  train_glob, eval_glob, sidecar_dir = dataset
  config = womd_wayformer.get_config("tiny")
  config.data.train_files, config.data.eval_files = train_glob, eval_glob
  config.data.sidecar_dir = sidecar_dir
  config.train.num_steps = NUM_STEPS
  config.train.eval_every_steps = NUM_STEPS // 2
  config.train.log_every_steps = 4
  config.checkpoint.every_steps = 3
  config.checkpoint.max_to_keep = 2
  config.train.update(train_overrides)
  return config


def _overrides(config) -> list[str]:
  """The command-line flags that turn the tiny config into `config`."""
  flat = {"data.train_files": config.data.train_files, "data.eval_files": config.data.eval_files,
          "data.sidecar_dir": config.data.sidecar_dir,
          "train.num_steps": config.train.num_steps,
          "train.eval_every_steps": config.train.eval_every_steps,
          "train.log_every_steps": config.train.log_every_steps,
          "checkpoint.every_steps": config.checkpoint.every_steps,
          "checkpoint.max_to_keep": config.checkpoint.max_to_keep}
  return [f"--config.{k}={v}" for k, v in flat.items()]


def _final_params(config, workdir):
  run = train.setup_run(config)
  with train.make_checkpointer(config, workdir) as ckpt:
    state, position = ckpt.restore(ckpt.latest_step(), run.abstract_state)
  return jax.device_get(state.params), position


@pytest.fixture(scope="module")
def reference(dataset, tmp_path_factory, compilation_cache_env):
  del compilation_cache_env  # only its side effect: identical programs compile once
  workdir = str(tmp_path_factory.mktemp("reference"))
  config = _config(dataset)
  metrics = train.train_and_evaluate(config, workdir)
  params, position = _final_params(config, workdir)
  return {"config": config, "workdir": workdir, "metrics": metrics, "params": params,
          "position": position}


def test_run_writes_metrics_logs_and_checkpoints(reference):
  workdir, metrics = reference["workdir"], reference["metrics"]
  for key in ("minADE", "minFDE", "MissRate", "mAP", "SoftmAP", "minADE_stderr",
              "TYPE_VEHICLE_5/minADE"):
    assert np.isfinite(metrics[key]), key
  assert metrics["num_scenarios"] > 0
  records = [json.loads(l) for l in open(os.path.join(workdir, "eval", "metrics.jsonl"))]
  assert [r["step"] for r in records] == [NUM_STEPS // 2, NUM_STEPS]
  assert records[-1]["metrics"]["minADE"] == pytest.approx(metrics["minADE"])
  assert glob.glob(os.path.join(workdir, "tensorboard", "events.out.tfevents.*"))
  assert reference["position"].step == reference["position"].batches_consumed == NUM_STEPS
  with train.make_checkpointer(reference["config"], workdir) as ckpt:
    # max_to_keep=2 latest, plus the best evaluated step
    assert ckpt.latest_step() == NUM_STEPS
    assert set(ckpt.all_steps()) >= {NUM_STEPS - 3, NUM_STEPS}
    assert ckpt.best_step() in (NUM_STEPS // 2, NUM_STEPS)
  assert json.load(open(os.path.join(workdir, "config.json")))["train"]["num_steps"] == NUM_STEPS
  # Each evaluation drew the split's first scenes, the same ones each time, into viz/ and
  # TensorBoard.
  count = reference["config"].logging.eval_pictures
  drawn = [sorted(os.listdir(os.path.join(workdir, "viz", f"eval_{s}")))
           for s in (NUM_STEPS // 2, NUM_STEPS)]
  assert len(drawn[0]) == count and drawn[0] == drawn[1]
  images = [v for e in tf.compat.v1.train.summary_iterator(glob.glob(os.path.join(
      workdir, "tensorboard", "events.out.tfevents.*"))[0]) for v in e.summary.value
      if v.tag == "eval/scenes"]
  assert len(images) == 2 and images[0].metadata.plugin_data.plugin_name == "images"
  pngs = tf.make_ndarray(images[-1].tensor)[2:]
  assert len(pngs) == count and pngs[0] == open(os.path.join(
      workdir, "viz", f"eval_{NUM_STEPS}", drawn[1][0]), "rb").read()


def test_saved_runs_draw_chosen_scenes_side_by_side(reference, tmp_path):
  workdir = reference["workdir"]
  changes = scene_compare.scenario_changes(workdir, workdir, "eval")
  assert changes and all(d == 0 for _, d in changes)
  worst = scene_compare.highest_min_ade(workdir, "eval")
  assert [v for _, v in worst] == sorted((v for _, v in worst), reverse=True)
  wanted = [worst[0][0], worst[-1][0]]
  paths = scene_compare.render_runs({"a": workdir, "b": workdir}, wanted, str(tmp_path),
                                    checkpoint="latest")
  assert [os.path.basename(p) for p in paths] == [f"{s}.png" for s in wanted]
  with Image.open(paths[0]) as im:
    width = im.size[0]
    pixels = np.asarray(im.convert("RGB"))
  half = (width - 6) // 2
  below_titles = pixels[30:]  # "a (step N)" | "b (step N)", then one run's picture twice
  np.testing.assert_array_equal(below_titles[:, :half], below_titles[:, half + 6:])
  with pytest.raises(FileNotFoundError, match="config.json not found"):
    scene_compare.render_runs({"a": str(tmp_path)}, wanted, str(tmp_path))


def test_evaluate_and_predict_a_checkpoint(reference):
  config = reference["config"]
  config.eval.checkpoint = "latest"
  metrics = train.evaluate(config, reference["workdir"])
  assert metrics["minADE"] == pytest.approx(reference["metrics"]["minADE"], rel=1e-6)
  path = train.predict(config, reference["workdir"])
  got = predict.read_predictions(path)
  assert len(got) > 0 and got.trajectory.shape[1:] == (6, 80, 2)
  assert got.metadata["checkpoint_step"] == NUM_STEPS
  # The GT in the file lets minADE be recomputed without the dataset (up to 2 Hz sampling).
  assert np.isfinite(got.trajectory).all()


def test_motionlm_with_pnf_trains_evaluates_and_forecasts_the_same_from_its_checkpoint(
    dataset, tmp_path, compilation_cache_env):
  """The MotionLM config through the same loop: it trains on the sidecars, its evaluation
  samples rollouts keyed by scenario, so the checkpoint's evaluation equals the run's."""
  del compilation_cache_env
  base = _config(dataset)
  config = womd_motionlm.get_config("tiny")
  config.data, config.train, config.checkpoint = base.data, base.train, base.checkpoint
  config.train.num_steps, config.train.eval_every_steps = 4, 4
  assert config.model.pnf.enabled and config.model.name == "motionlm"
  metrics = train.train_and_evaluate(config, str(tmp_path))
  assert np.isfinite(metrics["minADE"]) and metrics["num_scenarios"] > 0
  config.eval.checkpoint = "latest"
  again = train.evaluate(config, str(tmp_path))
  assert again["minADE"] == pytest.approx(metrics["minADE"], rel=1e-6)
  assert again["mAP"] == pytest.approx(metrics["mAP"], rel=1e-6, abs=1e-9)


def _latest_finished_step(workdir) -> int:
  steps = [int(os.path.basename(p)) for p in glob.glob(os.path.join(workdir, "checkpoints", "*"))
           if os.path.basename(p).isdigit()]
  return max(steps, default=0)


def test_sigterm_then_sigkill_then_resume_matches_uninterrupted(reference, tmp_path,
                                                                compilation_cache_env):
  config, workdir = reference["config"], str(tmp_path / "interrupted")

  # 1. SIGTERM (in process, from a watcher thread once a checkpoint exists): the loop saves
  #    the step it reached and returns.
  def send_sigterm():
    deadline = time.monotonic() + 300
    while _latest_finished_step(workdir) == 0 and time.monotonic() < deadline:
      time.sleep(0.01)
    os.kill(os.getpid(), signal.SIGTERM)

  watcher = threading.Thread(target=send_sigterm, daemon=True)
  watcher.start()
  train.train_and_evaluate(config, workdir)
  watcher.join()
  with train.make_checkpointer(config, workdir) as ckpt:
    stopped_at = ckpt.latest_step()
  assert 0 < stopped_at < NUM_STEPS, "the run ended before SIGTERM: lengthen it"

  # 2. `python -m pnf_jax.main` resumes; SIGKILL as soon as it has saved past that step.
  cmd = [sys.executable, "-m", "pnf_jax.main", "--config=configs/womd_wayformer.py:tiny",
         f"--workdir={workdir}", *_overrides(config)]
  proc = subprocess.Popen(cmd, cwd=REPO, env=compilation_cache_env, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True)
  deadline = time.monotonic() + 240
  while _latest_finished_step(workdir) <= stopped_at:
    if proc.poll() is not None:
      pytest.fail(f"training exited early ({proc.returncode}):\n{proc.stdout.read()[-3000:]}")
    if time.monotonic() > deadline:
      proc.kill()
      pytest.fail("no checkpoint appeared in time")
    time.sleep(0.01)
  proc.send_signal(signal.SIGKILL)
  out, _ = proc.communicate(timeout=60)
  assert f"resumed at step {stopped_at}" in out, out[-3000:]
  assert _latest_finished_step(workdir) < NUM_STEPS, "the run ended before SIGKILL: lengthen it"

  # 3. Resume in process to the end: exactly the uninterrupted parameters and metrics.
  metrics = train.train_and_evaluate(config, workdir)
  params, position = _final_params(config, workdir)
  assert position == reference["position"]
  jax.tree.map(np.testing.assert_array_equal, params, reference["params"])
  assert metrics["minADE"] == reference["metrics"]["minADE"]


def _train_losses(workdir):
  return logs.read_scalars(os.path.join(workdir, "tensorboard"), "train/loss")["train/loss"]


def _is_softmax_shift_bias(path) -> bool:
  """Biases that add one shift to every input of a softmax: attention key biases, and the mode
  logit head's bias (one value for all modes)."""
  keys = jax.tree_util.keystr(path)
  return "bias" in keys and ("kv_proj" in keys or "qkv_proj" in keys or "logit_head" in keys)


def test_one_device_matches_eight_devices(reference, dataset, tmp_path):
  assert reference["config"].train.num_devices == -1 and jax.device_count() == 8
  config = _config(dataset, num_devices=1)
  workdir = str(tmp_path / "one_device")
  metrics = train.train_and_evaluate(config, workdir)
  one, _ = _final_params(config, workdir)
  # Same data and steps; only the order of the cross-device sums differs.
  one_losses, eight_losses = _train_losses(workdir), _train_losses(reference["workdir"])
  assert sorted(one_losses) == sorted(eight_losses) == list(range(4, NUM_STEPS + 1, 4))
  for step, loss in one_losses.items():
    assert loss == pytest.approx(eight_losses[step], rel=1e-5), step
  assert metrics["minADE"] == pytest.approx(reference["metrics"]["minADE"], rel=1e-4)
  assert metrics["mAP"] == pytest.approx(reference["metrics"]["mAP"], rel=1e-3, abs=1e-6)
  # Parameters agree except the softmax-shift biases: softmax ignores a shift shared by all
  # keys (or modes), so their true gradient is 0 and Adam scales float round-off into steps.
  compared = 0
  for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(one),
                          jax.tree.leaves(reference["params"])):
    if not _is_softmax_shift_bias(path):
      np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5, err_msg=jax.tree_util.keystr(path))
      compared += 1
  assert compared > 0.8 * len(jax.tree.leaves(one))


def _free_port() -> int:
  import socket  # pylint: disable=g-import-not-at-top
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


def _start_two_processes(config, workdir, env):
  """The tiny run of `config` as 2 local processes (jax.distributed on 127.0.0.1, gloo), 4 CPU
  devices each: the 8 devices of the in-process reference, over one mesh."""
  port = _free_port()
  return [subprocess.Popen(
      [sys.executable, "-m", "pnf_jax.main", "--config=configs/womd_wayformer.py:tiny",
       f"--workdir={workdir}", "--distributed", f"--coordinator_address=127.0.0.1:{port}",
       "--num_processes=2", f"--process_id={i}", *_overrides(config),
       "--config.data.process_sharding=rows"], cwd=REPO, env={**env, "JAX_NUM_CPU_DEVICES": "4"},
      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]


def test_two_processes_train_as_one_and_resume_after_kill_9(reference, tmp_path,
                                                             compilation_cache_env):
  """Two processes with process_sharding "rows" train the reference's run (same config, same
  8 devices in all): the same losses; one orbax checkpoint written between them; a kill -9 of
  one process, then a restart of both, resumes exactly; the evaluation records pooled over
  the processes give the reference's metrics, and so does one process evaluating the
  checkpoint."""
  config, workdir = reference["config"], tmp_path / "two"
  runs = _start_two_processes(config, workdir, compilation_cache_env)
  deadline = time.monotonic() + 300
  while _latest_finished_step(workdir) == 0:  # the first cooperative checkpoint
    if any(r.poll() is not None for r in runs) or time.monotonic() > deadline:
      for r in runs:
        r.kill()
      pytest.fail("no checkpoint before the end:\n" + runs[0].communicate()[0][-3000:])
    time.sleep(0.01)
  runs[1].send_signal(signal.SIGKILL)
  try:  # its peer, left alone for a moment (it must not break the checkpoint), then killed
    runs[0].wait(timeout=2)
  except subprocess.TimeoutExpired:
    runs[0].send_signal(signal.SIGKILL)
  for r in runs:
    r.communicate(timeout=60)
  killed_at = _latest_finished_step(workdir)
  assert 0 < killed_at < NUM_STEPS, "the run ended before the kill: lengthen it"

  runs = _start_two_processes(config, workdir, compilation_cache_env)
  outputs = [r.communicate(timeout=300)[0] for r in runs]
  for r, out in zip(runs, outputs):
    assert r.returncode == 0, out[-3000:]
  assert f"resumed at step {killed_at}" in outputs[0], outputs[0][-3000:]
  losses, expected = _train_losses(str(workdir)), _train_losses(reference["workdir"])
  assert sorted(losses) == sorted(expected)
  for step, loss in losses.items():
    assert loss == pytest.approx(expected[step], rel=1e-5), step
  pooled = json.load(open(workdir / "eval" / f"metrics_eval_{NUM_STEPS}.json"))
  pooled = pooled.get("metrics", pooled)
  config.eval.checkpoint = "latest"
  alone = train.evaluate(config, str(workdir))
  assert pooled["num_scenarios"] == alone["num_scenarios"] == reference["metrics"][
      "num_scenarios"]
  for key in ("minADE", "minFDE", "MissRate", "mAP"):
    assert pooled[key] == pytest.approx(alone[key], rel=1e-5, abs=1e-7), key
    assert pooled[key] == pytest.approx(reference["metrics"][key], rel=1e-4, abs=1e-6), key


def test_intention_points_are_fitted_on_the_training_split_and_checkpointed(dataset, tmp_path,
                                                                            monkeypatch):
  config = _config(dataset, num_steps=2, eval_every_steps=2)
  config.model.decoder.intention_points = "kmeans"
  config.model.loss.mode_assignment = "intention_point"
  run = train.setup_run(config)
  fitted = train.fit_intention_points(run)
  k = config.model.decoder.num_modes
  assert fitted.shape == (womd_spec.NUM_AGENT_TYPES, k, 2) and np.isfinite(fitted).all()
  # The points are final positions of the training targets (vehicles here: tens of metres).
  assert np.abs(fitted[1]).max() > 5.0 and len(np.unique(fitted[1], axis=0)) > 1
  workdir = str(tmp_path / "anchored")
  metrics = train.train_and_evaluate(config, workdir)
  assert np.isfinite(metrics["minADE"])
  with train.make_checkpointer(config, workdir) as ckpt:
    state, _ = ckpt.restore(ckpt.latest_step(), run.abstract_state)
  stored = [leaf for path, leaf in jax.tree_util.tree_leaves_with_path(state.model_state)
            if "intention_points" in jax.tree_util.keystr(path)]
  assert len(stored) == 1
  np.testing.assert_array_equal(jax.device_get(stored[0]), fitted)  # not trained, restored
  # With a cache folder, the first fresh run fits and keeps the points, later ones reuse them
  # without reading the data (the demo's two runs fit once).
  config.model.decoder.intention_points_cache_dir = str(tmp_path / "fits")
  cached_run = train.setup_run(config)
  np.testing.assert_array_equal(train.fit_intention_points(cached_run), fitted)

  def no_reading(*args, **kwargs):
    raise AssertionError("the cached fit read the training split again")

  monkeypatch.setattr(train.pipeline, "iterate_batches", no_reading)
  np.testing.assert_array_equal(train.fit_intention_points(cached_run), fitted)
  # A rewritten training file (here: a new mtime) is a new fit.
  shard = train.files_lib.list_shards(config.data.train_files)[0]
  st = os.stat(shard)
  os.utime(shard, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
  try:
    with pytest.raises(AssertionError, match="read the training split"):
      train.fit_intention_points(cached_run)
  finally:
    os.utime(shard, ns=(st.st_atime_ns, st.st_mtime_ns))


def test_a_run_keeps_its_compiled_programs_in_the_configured_cache(tmp_path):
  """train.compilation_cache_dir: the run's programs are written there; a cache that JAX has
  already (here: the first one) is kept."""
  script = textwrap.dedent("""
      import sys
      import jax
      from configs import womd_wayformer
      from pnf_jax.train import train
      config = womd_wayformer.get_config("tiny")
      config.train.compilation_cache_dir = sys.argv[1]
      jax.block_until_ready(train.setup_run(config).create_state())
      train.use_compilation_cache(sys.argv[2])
      print(jax.config.jax_compilation_cache_dir)
  """)
  env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
  env.update(JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", JAX_PLATFORMS="cpu",
             TF_CPP_MIN_LOG_LEVEL="2")
  first, second = tmp_path / "first", tmp_path / "second"
  done = subprocess.run([sys.executable, "-c", script, str(first), str(second)], cwd=REPO,
                        env=env, capture_output=True, text=True, timeout=300)
  assert done.returncode == 0, done.stderr[-3000:]
  assert done.stdout.split()[-1] == str(first)
  assert os.listdir(first) and not second.exists()


def test_training_on_an_empty_file_fails_before_the_workdir_is_made(dataset, tmp_path):
  empty = tmp_path / "empty.tfrecord"
  empty.write_bytes(b"")
  config = _config(dataset)
  config.data.train_files, config.data.sidecar_dir = str(empty), ""
  config.model.pnf.enabled = False
  workdir = str(tmp_path / "run")
  t0 = time.monotonic()
  with pytest.raises(ValueError, match="is empty: nothing to train on") as err:
    train.train_and_evaluate(config, workdir)
  assert "empty.tfrecord" in str(err.value) and time.monotonic() - t0 < 120
  assert not os.path.exists(workdir)  # checked before the workdir is made


def test_a_stop_request_ends_an_evaluation_pass_between_batches(monkeypatch, tmp_path):
  served = []

  def endless(*args, **kwargs):
    while True:
      served.append(1)
      yield None, None, None, None

  monkeypatch.setattr(train, "infer", endless)
  monkeypatch.setattr(train, "add_records", lambda *args: None)
  with pytest.raises(train.EvaluationStopped):
    run = types.SimpleNamespace(config=ml_collections.ConfigDict({"data": {"dataset": "womd"}}))
    train.evaluate_state(run, None, None, str(tmp_path), stop=lambda: len(served) >= 3)
  assert len(served) == 3 and not os.listdir(tmp_path)  # no records file of a partial pass


def test_gate_opening_of_a_run_without_pnf_is_a_clear_error(tmp_path):
  with pytest.raises(ValueError, match="no PnF gates"):
    train.gate_opening(womd_wayformer.get_config("tiny,baseline"), str(tmp_path))
