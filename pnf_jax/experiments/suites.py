"""The suites of runs behind the paper's tables: what each row trains and which table reads it.

A suite is a list of `Row`s (each trained once per seed) and the tables that compare them.
Rows are config variants of the experiment's config file (configs/womd_wayformer.py's
`baseline`, `gain=`, `groups=`, `no_G`, `delay=`) and overrides of it; the MotionLM rows use the
MotionLM config file beside it. A table names its rows, so one run serves several tables (the
+PnF run is the learned gain, every group and the k = 0 point of the latency curve).

  paper   Table 1 (baseline, +PnF per model), the gain ablation, each reasoning group alone
          and removed, the latency curve (answers 0, 1, 2 s old), the simulated answers'
          accuracy swept and the ORACLE, and the reference run of the hardest split.
  smoke   at the `tiny` sizes, the fewest rows that make every table and figure (one group
          removed, answers 2 s old, the ORACLE), in seconds a run.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from pnf_jax.mllm import vocab

# The reference run: a baseline of its own seed, on which the hardest split is selected, so
# that the selection favours neither of the runs it compares.
REFERENCE_SEED = 1000
# Each simulated accuracy of the quality sweep besides the config's own (the +PnF row's).
ACCURACIES = (1.0, 0.85, 0.7, 0.5)
DELAYS = (1, 2)


@dataclasses.dataclass(frozen=True)
class Row:
  """One configuration of a suite.

  key: its unique name, also its folder (`DIR/runs/<key>/seed_<s>`).
  label: how the tables name it.
  model: "wayformer" (the experiment's config file) or "motionlm" (the MotionLM file beside).
  variant: config-variant tokens added to the file's (e.g. "baseline", "gain=none").
  overrides: (config path, value) pairs set after the command line's overrides.
  simulated_only: meaningful only with the simulated MLLM (its accuracy, the ORACLE): left out
    on real data.
  seed: a fixed seed for every `--seeds` (the reference run), or None.
  """
  key: str
  label: str
  model: str = "wayformer"
  variant: str = ""
  overrides: tuple[tuple[str, Any], ...] = ()
  simulated_only: bool = False
  seed: int | None = None

  @property
  def pnf(self) -> bool:
    return "baseline" not in self.variant.split(",")


@dataclasses.dataclass(frozen=True)
class Table:
  """A comparison of rows, each against its baseline row at the same seed.

  baseline: the row every row is compared with, unless `against` names one per row (Table 1:
    each model's +PnF against its own baseline); a row compared with itself is a baseline.
  kind: how it is drawn: "table" (rows of metrics), "curve" (rows at abscissae `x`: the
    latency and quality figures).
  x: per row, its abscissa (seconds, accuracy), or a label for a point off the axis (ORACLE).
  """
  key: str
  title: str
  baseline: str
  rows: tuple[str, ...]
  against: tuple[str, ...] = ()
  kind: str = "table"
  x: tuple[Any, ...] = ()
  x_label: str = ""

  def baseline_of(self, row: str) -> str:
    return self.against[self.rows.index(row)] if self.against else self.baseline


@dataclasses.dataclass(frozen=True)
class Suite:
  name: str
  rows: tuple[Row, ...]
  tables: tuple[Table, ...]

  def row(self, key: str) -> Row:
    return {r.key: r for r in self.rows}[key]


def _accuracy_key(accuracy: float) -> str:
  return f"accuracy_{accuracy:g}"


def get_suite(name: str, models: tuple[str, ...] = ("wayformer", "motionlm"),
              base_accuracy: float = 0.85) -> Suite:
  """The suite `name` ("paper" or "smoke") with Table 1 over `models`.

  base_accuracy: the simulated accuracy of the config (the +PnF row's), which the quality
  sweep reuses instead of training it again.
  """
  if name not in ("paper", "smoke"):
    raise ValueError(f"--suite={name!r}: expected paper or smoke")
  unknown = set(models) - {"wayformer", "motionlm"}
  if unknown or "wayformer" not in models:
    raise ValueError(f"models {list(models)}: expected wayformer, optionally with motionlm")
  smoke = name == "smoke"
  delays = (2,) if smoke else DELAYS
  accuracies = () if smoke else tuple(a for a in ACCURACIES if a != base_accuracy)
  rows = []
  for model in models:
    rows += [Row(f"{model}_baseline", f"{_NAMES[model]}", model, "baseline"),
             Row(f"{model}_pnf", f"{_NAMES[model]} + PnF", model)]
  rows += [Row("gain_none", "gain none (plain addition)", variant="gain=none")]
  if not smoke:
    rows += [Row("gain_constant", "gain constant (tanh c)", variant="gain=constant")]
  alone = () if smoke else vocab.GROUPS
  removed = ("intention",) if smoke else vocab.GROUPS
  rows += [Row(f"only_{g}", f"{g} alone", variant=f"groups={g}") for g in alone]
  rows += [Row(f"no_{g}", f"without {g}", variant=f"no_{g}") for g in removed]
  rows += [Row(f"delay_{k}", f"answers {k} s old", variant=f"delay={k}") for k in delays]
  rows += [Row(_accuracy_key(a), f"simulated accuracy {a:g}",
               overrides=(("mllm.simulated.accuracy", a),), simulated_only=True)
           for a in accuracies]
  rows += [Row("oracle", "ORACLE (intentions read from the future)",
               overrides=(("mllm.simulated.knowledge", "future_oracle"),), simulated_only=True),
           Row("reference", f"reference baseline (seed {REFERENCE_SEED})", variant="baseline",
               seed=REFERENCE_SEED)]

  main = [r for m in models for r in (f"{m}_baseline", f"{m}_pnf")]
  gains = ["gain_none"] + ([] if smoke else ["gain_constant"]) + ["wayformer_pnf"]
  sweep = sorted([(base_accuracy, "wayformer_pnf")] + [(a, _accuracy_key(a)) for a in accuracies])
  tables = (
      Table("main", "Table 1: baseline and + PnF", "wayformer_baseline", tuple(main),
            against=tuple(f"{m}_baseline" for m in models for _ in range(2))),
      Table("gain", "The PnF gain", "wayformer_baseline", tuple(gains)),
      # The paper's claim is learned >= none: the two compared head to head, paired.
      Table("gain_vs_none", "The PnF gain against plain addition (gain none)", "gain_none",
            tuple(g for g in gains if g != "gain_none")),
      Table("groups", "Reasoning groups: each alone and each removed", "wayformer_baseline",
            ("wayformer_pnf",) + tuple(f"only_{g}" for g in alone)
            + tuple(f"no_{g}" for g in removed)),
      Table("latency", "Latency: answers from images k seconds old", "wayformer_baseline",
            ("wayformer_pnf",) + tuple(f"delay_{k}" for k in delays), kind="curve",
            x=(0,) + delays, x_label="age of the MLLM answers (s)"),
      Table("quality", "Simulated answer quality", "wayformer_baseline",
            tuple(k for _, k in sweep) + ("oracle",), kind="curve",
            x=tuple(a for a, _ in sweep) + ("ORACLE",), x_label="simulated accuracy"),
  )
  return Suite(name, tuple(rows), tables)


_NAMES = {"wayformer": "Wayformer", "motionlm": "MotionLM"}
