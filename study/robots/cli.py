"""The ``study robots`` command: the robots table, mesh-free exports, the canonical vocabulary and
the measured soles."""

from __future__ import annotations

from study import paths
from study.robots.config import BODY_KEYS, ConfigError, GROUPS, JOINT_KEYS, names, one_line, read_config, real_names
from study.robots.model import Robot, export, load, sole_from_mjcf


def table(robots: list[Robot], failed: list[tuple[str, str]] = ()) -> str:
    """The robots table; ``failed`` rows ``(name, reason)`` follow it, marked ``not built``."""
    rows = [("robot", "model", "DoF l/a/w/h", "paper DoF", "height m", "paper", "mass kg", "paper",
             "hip incl deg", "closed chains")]
    for r in robots:
        s = r.dof_split()
        p = r.paper
        rows.append((r.name, r.model_kind, f"{r.num_joints} ({s['leg']}/{s['arm']}/{s['waist']}/{s['head']})",
                     str(p.get("dof", "-")), f"{r.height:.2f}", str(p.get("height", "-")), f"{r.mass:.1f}",
                     str(p.get("mass", "-")), f"{r.hip_inclination_deg:.1f}",
                     ", ".join(c.name for c in r.closed_chains) or "-"))
    w = [max(len(x[i]) for x in rows) for i in range(len(rows[0]))]
    w[0] = max([w[0]] + [len(n) for n, _ in failed])
    lines = ["  ".join(c.ljust(w[i]) for i, c in enumerate(row)).rstrip() for row in rows]
    lines += [f"{n.ljust(w[0])}  not built: {why}" for n, why in failed]
    return "\n".join(lines)


def vocabulary() -> str:
    """The canonical joint names and body keys a config maps (``study robots vocab``)."""
    return "\n".join([
        "joints (keys of [joints]; a closed chain's motors take free names, their serial joints these):",
        "  " + " ".join(JOINT_KEYS),
        "bodies (keys of [bodies], all required):",
        "  " + " ".join(BODY_KEYS),
        f"groups (second entry of each [joints] value): {' '.join(GROUPS)}",
    ])


def _off_vocabulary(r: Robot) -> list[str]:
    motors = {m for c in r.closed_chains for m in c.motors}
    return [n for n in r.joint_names if n not in JOINT_KEYS and n not in motors]


def _cli_robots(args) -> int:
    if args.robots:
        paths.use_robot_dir(args.robots)
    if args.action == "vocab":
        print(vocabulary())
        return 0
    if args.action == "sole":
        if not args.names:
            raise ConfigError("study robots sole: name the robot(s) with --names; valid robots: " + ", ".join(names()))
        for n in args.names:
            cur = read_config(n).get("sole")
            for side, m in zip(("left", "right"), sole_from_mjcf(n, args.assets)):
                c, h = (", ".join(f"{x:.4f}" for x in m["sole"][k]) for k in ("center", "half"))
                lo, hi = m["lo"], m["hi"]
                print(f"{n} {side} foot {m['body']}: {len(m['geoms'])} geom(s), x {lo[0]:+.4f}..{hi[0]:+.4f}, "
                      f"y {lo[1]:+.4f}..{hi[1]:+.4f}, bottom z {lo[2]:+.4f} -> "
                      f"sole = {{ center = [{c}], half = [{h}] }}")
            if m["no_mesh"]:
                print(f"{n}: meshes not loaded, primitive geoms only ({m['no_mesh']})")
            print(f"{n} config: sole = {cur}")
        return 0
    if args.action == "export":
        for n in args.names or real_names():
            print(export(n, args.folder, args.assets))
        return 0
    if args.assets is not None:  # a folder named on the command line must exist (ANY2ANY_ASSETS: per row)
        paths.check_asset_dirs(args.assets)
    built, failed, missing_assets = [], [], []
    for n in args.names or names():
        try:
            built.append(load(n, args.assets))
        except paths.AssetError as e:
            missing_assets.append(n)
            failed.append((n, one_line(e)))
        except ConfigError as e:
            failed.append((n, one_line(e)))
    no_data = not paths.asset_dirs_present(args.assets)
    if no_data and missing_assets and len(missing_assets) == len(failed):
        # A fresh machine: the built-in robots, and one line on where the real ones come from.
        print(table(built))
        where = "; ".join(f"{o} ({p})" for o, p in paths.asset_candidates(args.assets))
        print(f"not built, no robot asset folder ({where}): {', '.join(missing_assets)}; "
              f"point at the upstream robot files with --assets DIR or ANY2ANY_ASSETS=DIR")
    else:
        print(table(built, failed))
    for r in built:
        off = _off_vocabulary(r)
        if off:
            print(f"note: {r.name}: joint(s) {', '.join(off)} are not canonical names (study robots vocab); "
                  f"study align drops them")
    config_errors = len(failed) - len(missing_assets)
    return 1 if config_errors or (args.names and failed) else 0


def register_cli(sub) -> None:
    p = sub.add_parser("robots", help="table of the robots (DoF, height, mass, hip inclination), export built "
                                      "models, or the canonical joint/body names",
                       description="show: one row per robot that builds, a 'not built' row with the reason for "
                                   "the others; export: mesh-free built models; vocab: the canonical names; "
                                   "sole: measure the feet of --names robots from their MJCF collision geoms.")
    p.add_argument("action", nargs="?", choices=("show", "export", "vocab", "sole"), default="show")
    p.add_argument("folder", nargs="?", default="build/robots", help="export: output folder")
    p.add_argument("--names", nargs="*", help="robots (default: all)")
    p.add_argument("--assets", help="folder with the upstream robot files (else ANY2ANY_ASSETS, ../shared/robots)")
    p.add_argument("--robots", metavar="DIR",
                   help="folder of robot configs, searched before ANY2ANY_ROBOTS and robots/")
    p.set_defaults(func=_cli_robots)
