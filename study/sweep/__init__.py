"""Sweeps: a grid file in ``sweeps/`` -> cells -> vmapped groups -> ``results/<sweep>/*.parquet``.

Sweep file (TOML, validated on load; every file in ``sweeps/`` documents its own grid)::

    name = "scope"                 # the results folder: results/<name>/
    description = "..."
    claim = "scope"                # optional: the paper's claim it measures (schema.CLAIMS); the README's
                                   # Results block has one entry per sweep file with a claim
    seeds = [0, 1, 2]              # the seeds of every cell (a scale section may override)
    max_group = 27                 # optional: most runs (cell x seed) in one vmapped program
    ckpt_every = 50                # optional: iterations between checkpoints
    export = "checkpoints/{scale}/{target}_{backbone}.eqx"   # optional: where a done cell's
                                   # first-seed policy is copied (fields: scale, source, target,
                                   # backbone, method); sources.toml publishes source policies so
                                   # the transfer sweeps' [pretrain] finds them

    [defaults]                     # fixed settings every cell starts from (no axes here)
    source = "oli"
    target = "luna"

    [grid]                         # every key is a Cell field; a list is an axis (cartesian product)
    backbone = ["mlp", "transformer"]
    method = "lora"
    scope = ["S1", "S2", "S3"]

    [[include]]                    # extra sub-grids (baselines): also start from [defaults]
    method = "scratch"
    backbone = ["mlp", "transformer"]

    [pretrain]                     # or [[pretrain]]: source policies the transfer cells need
    robot = "oli"
    backbone = ["mlp", "transformer"]
    # ckpt = "checkpoints/{scale}/{robot}_{backbone}.eqx"   (the default; relative to results)

    [eval]                         # held-out evaluation after training (study.evaluation.evaluate.evaluate_policy)
    sets = ["static", "lafan"]     # other keys are evaluate_policy keywords (window_s, max_clips, ...)

    [scale.gpu]                    # the scale knob: sizes applied to every cell, chosen with --scale
    num_envs = 4096
    iterations = 300
    ppo.num_steps = 24
    pretrain.iterations = 20000    # pretrain.* only for the pretraining runs, eval.* for [eval]
    # pretrain.ckpt = "checkpoints/cpu_long/{robot}_{backbone}.eqx"   (this scale's sources, if not [pretrain]'s)
    [scale.cpu]
    num_envs = 8
    iterations = 4
    net.hidden = [64, 64]
    seeds = [0]

Rules. Keys are Cell fields (``study.rl.train.Cell``) with nested settings as dotted keys or
sub-tables (``ppo.num_steps``, ``net.hidden``, ``env.rewards.weights.joint_pos``);
``pair = "g1->oli"`` sets source and target. A list is an axis, except for tuple-valued fields
(``net.hidden = [64, 64]`` is one value; ``net.hidden = [[64, 64], [128, 128]]`` an axis).
Unknown keys or values are errors that list the valid ones. A key set in the chosen scale
section may not also be set in [defaults], [grid], [[include]] or [pretrain]: sizes live in
one place. Settings a method ignores are normalized (scope is ``-`` and rank unused for
scratch and full, the adapter width only matters for adapter, ...), so grid points that
differ only there collapse into one cell. A scratch cell of pair ``a->b`` is the target's own
policy trained from scratch (source = target = b) and is recorded under the pair ``a->b`` it
is the baseline for. Relative paths in a sweep file are relative to the results folder.

Scheduling. A *cell* is a grid point without its seed; its seeds run together. Cells whose
runs share static shapes (``Cell.static_key()``) and iteration count form one *group*,
trained as one vmapped program (``train.make_group``/``train.train_group``), in chunks of at
most ``max_group`` runs that never split a cell. Groups run in file order after the source
policies they need have been pretrained (or reused from ``<results>/checkpoints``).
Executors: ``inline`` (this process), ``local`` (submitit's LocalExecutor: one job at a time,
each a fresh process) and ``slurm`` (submitit: every group its own job, ``gpus_per_node`` from
the group; ``[slurm]``/``[scale.X.slurm]`` tables go to ``update_parameters``).

Results. ``results/<sweep>/{cells,curves,eval}.parquet`` as docs/CONTRACTS.md fixes them,
rewritten atomically (``study.files``) after every group; rows are
replaced by cell_id, never appended twice. Each group trains in ``runs/<group_id>/``
(checkpoints, ``curves.jsonl``, policies, ``result.json`` once finished, ``attempts.jsonl``,
and ``<cell_id>.json``, the cell's resolved config, also in the ``config_json`` column).
``events.jsonl`` beside the parquet files logs every start, skip, finish and failure.
A group's job loads its target's training clips once, digests them (``corpus.digest``) and trains
on those very clips; the digest goes into ``attempts.jsonl``, ``result.json``, the policy files and
the ``corpus`` column (a run resumed on other clips than it started on is refused).
Rerunning skips done cells, resumes running ones from their last checkpoint, retries
failed ones only with ``--retry-failed``, and evaluates done cells that lack evaluation.
``--time-budget`` stops cleanly (checkpoint, cells stay ``running``; exit code 3). ``--no-pretrain``
ends the run before anything is written if a source the cells need is absent (GPU slices: sources
come from ``sources.toml``, never from a transfer sweep's own pretraining).

Columns this module cannot fill from ``train.train_group`` are left empty (NaN), never
invented: ``collect_s``/``learn_s`` (rollout and update run as one fused program).

Modules: ``spec`` (keys, columns, valid ranges, checks), ``plan`` (load, expand, group), ``store``
(the results folder), ``job`` (one group: train, checkpoint, evaluate), ``driver`` (run), ``cli``.
"""

from study.sweep.cli import describe, main, register_cli
from study.sweep.driver import run
from study.sweep.job import build_group, run_group_job
from study.sweep.plan import CellPlan, GroupPlan, Plan, PretrainPlan, expand, group_cells, load
from study.schema import CELL_COLUMNS, CURVE_COLUMNS, EVAL_COLUMNS, REWARD_TERMS as TERMS
from study.sweep.spec import EXIT_FAILED, EXIT_INCOMPLETE, EXIT_OK, RANGES, SweepError, SweepFile
from study.sweep.store import ResultStore, events

__all__ = [
    "CELL_COLUMNS", "CURVE_COLUMNS", "EVAL_COLUMNS", "EXIT_FAILED", "EXIT_INCOMPLETE", "EXIT_OK", "RANGES", "TERMS",
    "CellPlan", "GroupPlan", "Plan", "PretrainPlan", "ResultStore", "SweepError", "SweepFile", "build_group",
    "describe", "events", "expand", "group_cells", "load", "main", "register_cli", "run", "run_group_job",
]
