"""A sweep file loaded and expanded at one scale into cells, pretraining runs and vmapped groups
(``load``, ``expand``, ``group_cells``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence
import copy
import dataclasses
import hashlib
import itertools
import json
import math
import tomllib

from study import paths
from study.schema import check_claim
from study.policy import peft
from study.rl import train
from study.sweep.spec import (
    EXPORT_FIELDS, SCALE_SPECIAL, SweepError, SweepFile, TOP_KEYS, LEAVES, check_eval, check_export,
    check_pretrain, check_range, check_slurm, check_table, valid_choices, flatten, is_axis,
)


def load(path) -> SweepFile:
    """Read and validate a sweep file (every scale section is checked by expanding it)."""
    path = Path(path)
    if not path.is_file():
        raise SweepError(f"sweep file {path} does not exist")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SweepError(f"{path}: not valid TOML: {e}") from e
    where = str(path)
    unknown = sorted(set(raw) - set(TOP_KEYS))
    if unknown:
        raise SweepError(f"{where}: unknown top-level key(s) {unknown}; valid: {', '.join(TOP_KEYS)}")
    name = raw.get("name")
    if not (isinstance(name, str) and name and all(c.isalnum() or c in "_-" for c in name)):
        raise SweepError(f"{where}: `name` (the results folder) must be a non-empty word of letters, digits, _ or -; "
                         f"got {name!r}")
    claim = check_claim(raw.get("claim", ""), where, SweepError)
    choices = valid_choices()
    seeds = check_range("seeds", raw.get("seeds", [0]), where)
    max_group = raw.get("max_group")
    if max_group is not None:
        max_group = check_range("max_group", max_group, where)
    ckpt_every = check_range("ckpt_every", raw.get("ckpt_every", 50), where)
    export = check_export(raw.get("export", ""), where)

    def table(v, what):
        if not isinstance(v, dict):
            raise SweepError(f"{where}: [{what}] must be a table")
        return v

    defaults = check_table(flatten(table(raw.get("defaults", {}), "defaults"), f"{where} [defaults]"),
                            f"{where} [defaults]", choices, axes_ok=False)
    grids = []
    if "grid" in raw:
        g = table(raw["grid"], "grid")
        grids.append((f"{where} [grid]", check_table(flatten(g, f"{where} [grid]"), f"{where} [grid]", choices, True)))
    inc = raw.get("include", [])
    if not (isinstance(inc, list) and all(isinstance(x, dict) for x in inc)):
        raise SweepError(f"{where}: include must be an array of tables ([[include]])")
    for i, t in enumerate(inc):
        w = f"{where} [[include]] #{i + 1}"
        grids.append((w, check_table(flatten(t, w), w, choices, True)))
    if not grids:
        raise SweepError(f"{where}: no cells: give a [grid] table and/or [[include]] tables")
    pre = raw.get("pretrain", [])
    pre = [pre] if isinstance(pre, dict) else pre
    if not (isinstance(pre, list) and all(isinstance(x, dict) for x in pre)):
        raise SweepError(f"{where}: pretrain must be a table ([pretrain]) or an array of tables ([[pretrain]])")
    pretrain = []
    for i, t in enumerate(pre):
        w = f"{where} [pretrain]" + (f" #{i + 1}" if len(pre) > 1 else "")
        pretrain.append(check_pretrain(t, w, choices))
    ev = check_eval(table(raw.get("eval", {}), "eval"), f"{where} [eval]")
    slurm = check_slurm(table(raw.get("slurm", {}), "slurm"), f"{where} [slurm]")
    scales_raw = table(raw.get("scale", {}), "scale")
    if not scales_raw:
        raise SweepError(f"{where}: no [scale.<name>] section (e.g. [scale.cpu] and [scale.gpu])")
    scales = {}
    for sname, st in scales_raw.items():
        w = f"{where} [scale.{sname}]"
        st = table(st, f"scale.{sname}")
        special = {k: st[k] for k in SCALE_SPECIAL if k in st}
        pre_t = dict(table(special.get("pretrain", {}), f"scale.{sname}.pretrain"))
        pre_ckpt = pre_t.pop("ckpt", None)  # where this scale's sources live, e.g. another scale's exports
        if pre_ckpt is not None and (not isinstance(pre_ckpt, str) or not pre_ckpt.endswith(".eqx")):
            raise SweepError(f"{w}: pretrain.ckpt must be a .eqx path (may use {{robot}}, {{backbone}}, {{scale}}), "
                             f"got {pre_ckpt!r}")
        cell = check_table(flatten({k: v for k, v in st.items() if k not in SCALE_SPECIAL}, w), w, choices, False)
        for k in cell:
            for tw, t in [(f"{where} [defaults]", defaults)] + list(grids) + [(f"{where} [pretrain]", p) for p in pretrain]:
                if k in t:
                    raise SweepError(f"{w}: {k} is also set in {tw.removeprefix(where).strip()}; set it in one place "
                                     f"(sizes belong in the scale sections)")
        s = {"cell": cell,
             "seeds": check_range("seeds", special["seeds"], w) if "seeds" in special else seeds,
             "max_group": check_range("max_group", special["max_group"], w) if "max_group" in special else max_group,
             "ckpt_every": check_range("ckpt_every", special["ckpt_every"], w) if "ckpt_every" in special
             else ckpt_every,
             "pretrain": check_table(flatten(pre_t, w, label="pretrain."), w, choices, False, label="pretrain."),
             "pretrain_ckpt": pre_ckpt,
             "eval": check_eval(table(special.get("eval", {}), f"scale.{sname}.eval"), w, label="eval."),
             "slurm": check_slurm(table(special.get("slurm", {}), f"scale.{sname}.slurm"), w, label="slurm.")}
        scales[sname] = s
    sf = SweepFile(path=path, name=name, description=str(raw.get("description", "")), claim=claim, seeds=seeds,
                   max_group=max_group, ckpt_every=ckpt_every, defaults=defaults, grids=tuple(grids),
                   pretrain=tuple(pretrain), eval=ev, slurm=slurm, scales=scales, export=export)
    for sname in scales:  # every scale must expand to valid cells
        expand(sf, sname, results=Path("/nonexistent-results"))
    return sf


@dataclass(frozen=True)
class CellPlan:
    """One parquet cell: a grid point without its seed. ``cell`` is the trained config (seed = first seed)."""

    cell_id: str
    index: int
    record: dict  # the cells.parquet grid keys (source and pair as declared)
    cell: train.Cell
    seeds: tuple
    settings: dict  # the declared settings (flat), for logs and wandb config
    pretrain: str | None  # key of the PretrainPlan it needs
    export: Path | None = None  # where its first-seed policy is copied once done (SweepFile.export)

    @property
    def members(self) -> tuple:
        return tuple(dataclasses.replace(self.cell, seed=s) for s in self.seeds)


@dataclass(frozen=True)
class PretrainPlan:
    key: str  # "robot/backbone"
    robot: str
    backbone: str
    ckpt: Path
    cell: train.Cell
    run_dir: Path


@dataclass(frozen=True)
class GroupPlan:
    """Cells trained as one vmapped program: ``members`` are the runs, ``member_index[i][j]`` is the
    member of cell i's seed j."""

    group_id: str
    cells: tuple
    members: tuple
    member_index: tuple
    run_dir: Path


@dataclass(frozen=True)
class Plan:
    sweep: SweepFile
    scale: str
    results: Path
    folder: Path
    cells: tuple  # every cell of the grid
    selected: tuple  # after --only
    pretrains: dict
    max_group: int | None
    ckpt_every: int
    eval: dict
    slurm: dict
    collapsed: int  # grid points merged into an equal cell

    @property
    def name(self) -> str:
        return self.sweep.name


def canonical(x) -> str:
    return json.dumps(x, sort_keys=True, default=list, separators=(",", ":"))


def short_hash(x, n: int = 8) -> str:
    return hashlib.sha1(canonical(x).encode()).hexdigest()[:n]


def _set_path(d: dict, path: str, value) -> None:
    parts = path.split(".")
    for p in parts[:-1]:
        d = d[p]
    d[parts[-1]] = list(value) if isinstance(value, tuple) else value


def _normalize(d: dict) -> dict:
    """Reset settings the cell's method ignores to their defaults (so equal runs are one cell)."""
    base = train.Cell()
    m = d["method"]
    if m != "lora":
        for k in ("rank", "max_rank", "alpha", "rslora"):
            d[k] = getattr(base, k)
    if m != "adapter":
        d["adapter_dim"] = base.adapter_dim
    if m != "prefix":
        d["prefix_len"] = base.prefix_len
    if m not in peft.PEFT_METHODS:
        d["scope"] = peft.NO_SCOPE
    if m == "scratch":
        d["align"] = "aligned"
        d["source_ckpt"] = ""
    return d


def _resolve_path(p: str, results: Path, scale: str, **fmt) -> Path:
    p = Path(p.format(scale=scale, **fmt))
    return p if p.is_absolute() else results / p


def _cell_from(d: dict, where: str) -> train.Cell:
    try:
        return train.Cell.from_dict(d)
    except (ValueError, TypeError) as e:
        raise SweepError(f"{where}: {e}") from e


def expand(sf: SweepFile, scale: str, results=None, only: Sequence[str] = ()) -> Plan:
    """Expand a sweep file at a scale into cells (and the pretraining runs they need)."""
    if scale not in sf.scales:
        raise SweepError(f"{sf.path}: no scale {scale!r}; defined: {', '.join(sf.scales)}")
    sc = sf.scales[scale]
    results = Path(results) if results is not None else paths.RESULTS_DIR
    folder = results / sf.name
    base_dict = json.loads(canonical(dataclasses.asdict(train.Cell())))

    # pretraining runs
    pretrains: dict[str, PretrainPlan] = {}
    for entry in sf.pretrain:
        for bb in entry["backbones"]:
            d = copy.deepcopy(base_dict)
            for p, v in list(sf.defaults.items()) + list(sc["cell"].items()) + list(entry["cell"].items()) \
                    + list(sc["pretrain"].items()):
                if p in ("source", "target", "pair", "method", "backbone", "align", "source_ckpt", "rank", "scope",
                         "data_fraction"):
                    continue
                _set_path(d, p, v)
            d.update(source=entry["robot"], target=entry["robot"], backbone=bb, method="scratch", seed=entry["seed"])
            d = _normalize(d)
            key = f"{entry['robot']}/{bb}"
            w = f"{sf.path} [pretrain] {key}"
            if key in pretrains:
                raise SweepError(f"{w}: declared twice")
            cell = _cell_from(d, w)
            ckpt = _resolve_path(sc.get("pretrain_ckpt") or entry["ckpt"], results, scale, robot=entry["robot"],
                                 backbone=bb)
            same = [k for k, pre in pretrains.items() if pre.ckpt == ckpt]
            if same:  # e.g. a scale's pretrain.ckpt without {robot} or {backbone}
                raise SweepError(f"{w}: its checkpoint {ckpt} is also {same[0]}'s; give each source its own "
                                 f"path (use {{robot}} and {{backbone}} in ckpt)")
            h = short_hash({k: v for k, v in cell.to_dict().items() if k != "source_ckpt"})
            pretrains[key] = PretrainPlan(key=key, robot=entry["robot"], backbone=bb, ckpt=ckpt, cell=cell,
                                          run_dir=results / "checkpoints" / "runs" / f"{entry['robot']}_{bb}-{h}")

    cells: list[CellPlan] = []
    seen: dict[str, int] = {}
    collapsed = 0
    raw_points = []
    for where, table in sf.grids:
        axes = [(k, v) for k, v in table.items() if is_axis(k, v)]
        fixed = {k: v for k, v in table.items() if not is_axis(k, v)}
        if "pair" in table and ("source" in table or "target" in table):
            raise SweepError(f"{where}: give either pair or source/target, not both")
        for combo in itertools.product(*[v for _, v in axes]):
            pt = dict(fixed)
            pt.update(zip([k for k, _ in axes], combo))
            raw_points.append((where, pt))
    for where, pt in raw_points:
        settings = {**sf.defaults, **pt}
        if "pair" in pt:
            settings.pop("source", None)
            settings.pop("target", None)
        d = copy.deepcopy(base_dict)
        for p, v in list(settings.items()) + list(sc["cell"].items()):
            if p == "pair":
                d["source"], d["target"] = v.split("->")
            else:
                _set_path(d, p, v)
        d = _normalize(d)
        declared_source = d["source"]
        pre_key = None
        if d["method"] != "scratch":
            if not d["source_ckpt"]:
                pre_key = f"{d['source']}/{d['backbone']}"
                if pre_key not in pretrains:
                    have = ", ".join(pretrains) or "none"
                    raise SweepError(f"{where}: cell {d['source']}->{d['target']} ({d['method']}, {d['backbone']}) "
                                     f"needs a pretrained {pre_key} policy: declare it in [pretrain] "
                                     f"(declared: {have}) or set source_ckpt")
                pre = pretrains[pre_key]
                d["source_ckpt"] = str(pre.ckpt)
                _check_compatible(pre.cell, d, where)
            else:
                d["source_ckpt"] = str(_resolve_path(d["source_ckpt"], results, scale))
        else:
            d["source"] = d["target"]  # scratch: the target's own policy
        d["seed"] = sc["seeds"][0]
        cell = _cell_from(d, where)
        try:
            cell.static_key()  # PeftSpec validation (scope, ranks)
        except ValueError as e:
            raise SweepError(f"{where}: {e}") from e
        record = {"source": declared_source, "target": cell.target, "pair": f"{declared_source}->{cell.target}",
                  "backbone": cell.backbone, "method": cell.method, "recipe": cell.recipe,
                  "align": cell.align == "aligned", "action_units": cell.action_units, "rank": cell.rank if cell.method == "lora" else None, "scope": cell.peft_spec.scope,
                  "data_fraction": cell.data_fraction, "gpus": cell.gpus, "num_envs": cell.num_envs,
                  "iterations": cell.iterations}
        ident = {"record": record, "cell": {k: v for k, v in cell.to_dict().items() if k not in ("seed", "source_ckpt")},
                 "seeds": list(sc["seeds"])}
        h = short_hash(_with_task_version(ident, cell))
        if h in seen:
            collapsed += 1
            continue
        seen[h] = len(cells)
        cells.append(CellPlan(cell_id=h, index=len(cells), record=record, cell=cell, seeds=tuple(sc["seeds"]),
                              settings={k: (list(v) if isinstance(v, tuple) else v) for k, v in settings.items()},
                              pretrain=pre_key))
    # readable ids from the cell alone (adding cells to a grid never renames the others), then the hash
    cells = [dataclasses.replace(c, cell_id=_slug(c.record) + "-" + c.cell_id) for c in cells]
    if sf.export:
        owner: dict[Path, str] = {}
        for i, c in enumerate(cells):
            r = c.record
            dst = _resolve_path(sf.export, results, scale, source=r["source"], target=r["target"],
                                backbone=r["backbone"], method=r["method"])
            if dst in owner:
                raise SweepError(f"{sf.path}: export {sf.export!r} sends cells {owner[dst]} and {c.cell_id} to one "
                                 f"file {dst}; add fields ({', '.join(EXPORT_FIELDS)}) to tell them apart")
            owner[dst] = c.cell_id
            cells[i] = dataclasses.replace(c, export=dst)
    selected = _select(cells, only)
    return Plan(sweep=sf, scale=scale, results=results, folder=folder, cells=tuple(cells), selected=tuple(selected),
                pretrains=pretrains, max_group=sc["max_group"], ckpt_every=sc["ckpt_every"],
                eval={**sf.eval, **sc["eval"]}, slurm={**sf.slurm, **sc["slurm"]}, collapsed=collapsed)


def _slug(r: dict) -> str:
    toks = [r["pair"].replace("->", "-"), r["backbone"], r["method"]]
    if r.get("recipe", "paper") != "paper":
        toks.append(r["recipe"])
    if not r["align"]:
        toks.append("noalign")
    if r.get("action_units", "normalized") != "normalized" and r["method"] != "scratch":
        toks.append(r["action_units"])
    if r["scope"] != peft.NO_SCOPE:
        toks.append(r["scope"])
    if r["rank"] is not None:
        toks.append(f"r{r['rank']}")
    if r["data_fraction"] != 1.0:
        toks.append(f"df{r['data_fraction']:g}")
    if r["gpus"] != 1:
        toks.append(f"g{r['gpus']}")
    return "-".join(toks)


def _check_compatible(pre: train.Cell, d: dict, where: str) -> None:
    """A transfer cell must use the network its pretrained source policy has."""
    p = pre.to_dict()
    for path in ("backbone", "net", "env.history"):
        a, b = p, d
        for part in path.split("."):
            a, b = a[part], b[part]
        if canonical(a) != canonical(b):
            raise SweepError(f"{where}: {path} = {b!r} differs from the pretrained source policy's {a!r}; "
                             f"set it in [defaults] or the scale section so both use it")


def _match(v, s: str) -> bool:
    if isinstance(v, bool):
        return s.lower() in ("true", "1", "yes", "aligned") if v else s.lower() in ("false", "0", "no", "none")
    if isinstance(v, (int, float)) and v is not None:
        try:
            return math.isclose(float(s), float(v))
        except ValueError:
            return False
    if isinstance(v, (list, tuple)):
        return s.replace(" ", "") in (canonical(list(v)), ",".join(map(str, v)))
    return str(v) == s


def _select(cells: Sequence[CellPlan], only: Sequence[str]) -> list[CellPlan]:
    """``--only KEY=VAL[,VAL...]``: same key ORs its values, different keys AND."""
    if not only:
        return list(cells)
    want: dict[str, list[str]] = {}
    for o in only:
        if "=" not in o:
            raise SweepError(f"--only {o!r}: expected KEY=VALUE")
        k, v = o.split("=", 1)
        want.setdefault(k.strip(), []).extend(x.strip() for x in v.split(","))
    valid = ["cell_id", "source", "pair", "scope", "rank"] + [p for p in LEAVES]
    for k in want:
        if k not in valid:
            raise SweepError(f"--only {k}: unknown key; valid: {', '.join(sorted(set(valid)))}")

    def value(c: CellPlan, k):
        if k == "cell_id":
            return c.cell_id
        if k in ("source", "pair", "scope", "rank"):
            return c.record[k]
        d = c.cell.to_dict()
        for part in k.split("."):
            d = d[part]
        return d

    out = [c for c in cells if all(any(_match(value(c, k), s) for s in vs) for k, vs in want.items())]
    if not out:
        raise SweepError(f"--only {' '.join(only)} selects no cell of the grid")
    return out


def group_cells(cells: Sequence[CellPlan], max_group: int | None = None, run_root=None) -> list[GroupPlan]:
    """Cells whose runs share static shapes and iteration count -> vmapped groups (chunks of whole cells)."""
    buckets: dict[tuple, list[CellPlan]] = {}
    for c in cells:
        buckets.setdefault((c.cell.static_key(), c.cell.iterations), []).append(c)
    out = []
    for bucket in buckets.values():
        chunks, cur, n = [], [], 0
        for c in bucket:
            k = len(c.seeds)
            if max_group is not None and k > max_group:
                raise SweepError(f"cell {c.cell_id} has {k} seeds, more than max_group = {max_group}")
            if cur and max_group is not None and n + k > max_group:
                chunks.append(cur)
                cur, n = [], 0
            cur.append(c)
            n += k
        if cur:
            chunks.append(cur)
        out += [group_plan(ch, run_root) for ch in chunks]
    return out


def _with_task_version(ident: dict, cell) -> dict:
    """A cell's or group member's identity with the task version its cell trains. Versions up to 2
    are left out: ids were made without the version until then, and those cells keep theirs."""
    return ident | {"task_version": cell.task_version} if cell.task_version > 2 else ident


def group_plan(cells: Sequence[CellPlan], run_root=None) -> GroupPlan:
    members, index, keys = [], [], {}
    for c in cells:
        idx = []
        for m in c.members:
            k = canonical(m.to_dict())
            if k not in keys:
                keys[k] = len(members)
                members.append(m)
            idx.append(keys[k])
        index.append(tuple(idx))
    m0 = members[0]
    ident = [_with_task_version({k: v for k, v in m.to_dict().items() if k != "source_ckpt"}, m) for m in members]
    gid = f"{m0.method}-{m0.target}-{m0.backbone}-k{len(members)}-{short_hash(ident)}"
    run_dir = (Path(run_root) / gid) if run_root is not None else Path("runs") / gid
    return GroupPlan(group_id=gid, cells=tuple(cells), members=tuple(members), member_index=tuple(index),
                     run_dir=run_dir)
