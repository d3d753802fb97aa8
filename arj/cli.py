"""Layer 4: the ``arj`` command.

    arj run STUDY [--config FILE] [--out DIR] [--force] [key=value ...]   run one study, results in DIR
    arj sweep SPEC [--out DIR] [--devices K] [--cpu-devices N] [--seeds N] [key=value ...]   run / resume
    arj sweep SPEC --summary [--metric NAME]                     its table, sorted, and a plot
    arj bench NAME [ARGS ...]                                    run benchmarks/NAME.py
    arj demo [--out DIR] [key=value ...]                         the main job on its defaults
    arj studies                                                  list the studies and their config files

User errors (an unknown study, a bad key, an out-of-range value, a missing, unreadable or non-TOML config
file, a malformed spec, a corrupted input file, an unusable or non-empty ``--out``) print one line
``arj: error: ...`` and exit with status 2; ``arj --debug ...`` shows the traceback instead. ``--out`` must be
a missing or empty folder unless ``--force`` (which moves the earlier contents aside, see
``arj.io.claim_out_dir``); without ``--out`` each run gets a fresh ``runs/STUDY-TIMESTAMP[-k]``.
Every entry point is ``main(argv) -> int`` (the console script exits with its value).
"""
from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import runpy
import sys
from pathlib import Path

from arj.config import ConfigError, load_config, save_config
from arj.experiments.registry import DEMO_STUDY, STUDIES, UserError, available as _available, study_module
from arj.io import FileFormatError, OutDirError, atomic_write_json, claim_out_dir

__all__ = ["main", "build_parser", "STUDIES", "DEMO_STUDY", "run_study", "study_module", "UserError"]

REPO = Path(__file__).resolve().parent.parent



class _Tee:
    def __init__(self, *streams):
        self.streams = streams

    def write(self, s):
        for st in self.streams:
            st.write(s)
        return len(s)

    def flush(self):
        for st in self.streams:
            st.flush()

    def isatty(self):
        return bool(getattr(self.streams[0], "isatty", lambda: False)())


@contextlib.contextmanager
def _logging_to(path: Path):
    """Copy everything written to stdout / stderr into ``path`` (appended)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8") as log:
        old_out, old_err = sys.stdout, sys.stderr
        sys.stdout, sys.stderr = _Tee(old_out, log), _Tee(old_err, log)
        try:
            yield
        finally:
            sys.stdout, sys.stderr = old_out, old_err


def default_out_dir(study: str) -> Path:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{study}-{stamp}"


def run_study(study: str, config_file: str | Path | None = None, overrides=(), out_dir: str | Path | None = None,
              progress: bool = True, force: bool = False, resume: bool = False) -> tuple[dict, Path]:
    """Resolve the config (defaults < ``config_file`` < ``overrides``), save it as ``OUT/config.toml``, run the
    study with stdout / stderr copied to ``OUT/log.txt``, make sure ``OUT/results.json`` exists. Returns
    ``(results, OUT)``. Raises ``UserError`` / ``ConfigError`` / ``OutDirError`` for bad input (before anything
    runs). ``OUT`` must be missing or empty (``arj.io.claim_out_dir``): a folder holding anything is refused
    unless ``force``, which first moves it aside to ``OUT.replaced-TIMESTAMP``; the default
    (``default_out_dir``) takes the next free ``-2``, ``-3``, ... name instead. ``resume``: continue the
    interrupted run in ``out_dir`` (studies with ``check_resume``, which checks the folder first)."""
    mod, cls = study_module(study)
    cfg = load_config(cls, config_file, overrides)
    if resume:
        if out_dir is None or force or not hasattr(mod, "check_resume"):
            raise UserError(f"--resume: needs --out DIR, no --force, and a study that resumes (ringpeg), got {study}")
        out = mod.check_resume(cfg, out_dir)     # before anything is written there
    elif out_dir is None:
        out = claim_out_dir(default_out_dir(study), unique=True)
    else:
        out = claim_out_dir(out_dir, force=force)
    save_config(cfg, out / "config.toml")
    with _logging_to(out / "log.txt"):
        print(f"arj run {study} -> {out}" + (" (resumed)" if resume else ""), file=sys.stderr)
        results = mod.run(cfg, out_dir=out, progress=progress, **({"resume": True} if resume else {}))
    if not (out / "results.json").exists():
        atomic_write_json(out / "results.json", results)
    return results, out


def _cmd_run(args) -> int:
    results, out = run_study(args.study, args.config, args.overrides, args.out, progress=not args.quiet,
                             force=args.force, resume=args.resume)
    mod, _ = study_module(args.study)
    if hasattr(mod, "summary_lines") and isinstance(results, dict):
        for line in mod.summary_lines(results):   # the study's headline (uq1d, ringpeg)
            print(line)
    print(f"results: {out / 'results.json'}")
    return 0


def _cmd_studies(args) -> int:
    for name, (mod, cls) in sorted(STUDIES.items()):
        cfg_file = REPO / "configs" / f"{name}.toml"
        state = "" if _available(name) else "  (not available yet)"
        print(f"{name:12s} {mod}.{cls}  config: {cfg_file if cfg_file.exists() else '(defaults)'}{state}")
    return 0


def _cmd_sweep(args) -> int:
    from arj import sweep

    seeds = args.seeds
    if args.cpu_devices is not None:
        sweep.use_cpu_devices(args.cpu_devices)
    if args.summary:
        sweep.print_summary(args.spec, out_dir=args.out, metric=args.metric, seeds=seeds, overrides=args.overrides)
    else:
        path = sweep.run_sweep(args.spec, out_dir=args.out, progress=not args.quiet, devices=args.devices,
                               seeds=seeds, overrides=args.overrides, force=args.force)
        print(f"results: {path}")
    return 0


def _cmd_bench(args) -> int:
    bench_dir = REPO / "benchmarks"
    script = bench_dir / f"{args.name}.py"
    if not args.name.isidentifier() or not script.is_file():
        names = sorted(p.stem for p in bench_dir.glob("*.py")) if bench_dir.is_dir() else []
        raise UserError(f"unknown benchmark {args.name!r}; benchmarks: {', '.join(names) or '(none in this install)'}")
    old_argv = sys.argv
    sys.argv = [str(script), *args.args]
    try:
        runpy.run_path(str(script), run_name="__main__")
    except SystemExit as e:   # a benchmark's own argparse / sys.exit
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        sys.argv = old_argv
    return 0


def _cmd_demo(args) -> int:
    """The main job: ``DEMO_STUDY`` on its config file (``configs/<study>.toml``) or defaults."""
    cfg_file = REPO / "configs" / f"{DEMO_STUDY}.toml"
    results, out = run_study(DEMO_STUDY, cfg_file if cfg_file.is_file() else None, args.overrides, args.out,
                             progress=not args.quiet, force=args.force)
    if args.quiet and isinstance(results, dict) and isinstance(results.get("table"), str):
        print(results["table"])  # the align-and-repeat studies print their table themselves unless quiet
    table = results.get("summary", {}).get("mean_over_seeds") if isinstance(results, dict) else None
    if table:
        print(_format_headline(table))
    print(f"results: {Path(out) / 'results.json'}")
    return 0


def _format_headline(table: dict) -> str:
    """A short text table of ``summary.mean_over_seeds`` ({size: {method: {metric: value}}})."""
    cols = ("all.nll", "ood_auroc", "fit_id.r2", "fit_ood.r2", "all.miscal_area", "id.rmse")
    lines = [f"{'N':>6} {'method':>14} " + " ".join(f"{c:>15}" for c in cols)]
    for size, row in table.items():
        for name, vals in row.items():
            lines.append(f"{size:>6} {name:>14} " + " ".join(f"{vals.get(c, float('nan')):>15.4g}" for c in cols))
    return "\n".join(lines)


def _key_values(items, what: str) -> dict:
    """``['depth=/cam/depth', ...]`` -> dict; UserError naming ``what`` for an item without ``=``."""
    out = {}
    for it in items or ():
        key, sep, val = it.partition("=")
        if not sep or not key or not val:
            raise UserError(f"{what} {it!r}: expected KEY=NAME")
        out[key] = val
    return out


def _cmd_import(args) -> int:
    """``arj import FORMAT SRC --out demo.npz``: a recording -> an ``arj.demo`` file (docs/recordings.md)."""
    from arj.imitation import recordings as rec
    from arj.imitation.demo import save_demo

    out = Path(args.out)
    if out.exists() and not args.force:
        raise OutDirError(f"--out {out}: exists; choose a new file or pass --force to replace it")
    opts = {"task": args.task, "control_dt": args.control_dt, "interaction_start": args.interaction_start,
            "scan_frames": args.scan_frames, "tolerance": args.tolerance, "object_threshold": args.object_threshold}
    if args.spec is not None:
        try:
            opts["spec"] = [float(x) for x in args.spec.split(",")]
        except ValueError as e:
            raise UserError(f"--spec {args.spec!r}: expected 7 comma-separated numbers (m)") from e
    if args.format == "rosbag":
        opts["topics"] = _key_values(args.topic, "--topic")
        opts["frames"] = _key_values(args.frame, "--frame")
    elif args.topic or args.frame:
        raise UserError("--topic / --frame: only for the rosbag format")
    if args.format == "lerobot":
        opts.update(episode=0 if args.episode is None else args.episode, mapping=args.mapping)
    elif args.episode is not None or args.mapping is not None:
        raise UserError("--episode / --mapping: only for the lerobot format")
    if args.twist is not None:
        if args.format == "folder":
            raise UserError("--twist: only for the rosbag and lerobot formats (a folder stores its twists)")
        opts["twist"] = args.twist
    demo, rep = rec.import_recording(args.format, args.src, **opts)
    save_demo(out, demo)
    print(f"imported {args.format} {args.src}: {rep.scan_frames} of {rep.frames} depth frames in the scan "
          f"({rep.dropped} dropped: no camera pose within {args.tolerance} s), {rep.steps} interaction rows at "
          f"{rep.control_dt} s from t = {rep.interaction_start:.3f} s (twists from the {rep.twist}), "
          f"V(h_demo) = {demo.v_demo} cells")
    print(f"demo: {out}")
    return 0


def _cmd_export(args) -> int:
    """``arj export FORMAT demo.npz --out DIR``: an ``arj.demo`` file -> a recording (docs/recordings.md)."""
    from arj.imitation import recordings as rec
    from arj.imitation.demo import load_demo

    demo = load_demo(args.demo)
    out = Path(args.out)
    if out.exists():
        claim_out_dir(out)        # refuses a non-empty folder or a file
        if args.format == "rosbag":
            out.rmdir()           # rosbags writes the bag folder itself
    opts = {} if args.format == "lerobot" else {"frame_period": args.frame_period}   # lerobot: one frame rate
    if args.format == "rosbag":
        opts.update(storage=args.storage, depth_encoding=args.depth_encoding)
    path = rec.export_recording(args.format, demo, out, **opts)
    print(f"exported {args.demo} as {args.format}: {path}")
    return 0


def _cmd_show(args) -> int:
    """``arj show RUN_DIR``: a run's table / headline, config and figure paths (prints only, opens nothing)."""
    import json

    run = Path(args.run_dir)
    res_path = run / "results.json"
    if not run.is_dir():
        raise FileNotFoundError(f"{run}: no such run folder")
    if not res_path.is_file():
        raise FileNotFoundError(f"{res_path}: missing (is {run} a results folder of `arj run`?)")
    try:
        results = json.loads(res_path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise FileFormatError(f"{res_path}: not valid JSON ({e})") from e
    study = results.get("study") if isinstance(results, dict) else None
    print(f"run: {run}" + (f"  (study {study})" if study else ""))
    tables = sorted(run.glob("table_*.txt"))
    if isinstance(results, dict) and isinstance(results.get("table"), str):
        print(results["table"].rstrip())
    for t in tables:
        print(f"--- {t.name}")
        print(t.read_text(encoding="utf-8", errors="replace").rstrip())
    if study in STUDIES and _available(study):
        mod, _ = study_module(study)
        if hasattr(mod, "summary_lines"):
            for line in mod.summary_lines(results):
                print(line)
    cfg = run / "config.toml"
    if cfg.is_file():
        print(f"--- config: {cfg}")
        print(cfg.read_text(encoding="utf-8", errors="replace").rstrip())
    figs = sorted(p for ext in ("png", "pdf", "svg", "mp4") for p in run.rglob(f"*.{ext}"))
    print("figures: " + (", ".join(str(p) for p in figs) if figs else "(none)"))
    return 0


def _add_recording_commands(sub) -> None:
    """The ``import``, ``export`` and ``show`` subcommands."""
    formats = ("folder", "rosbag", "lerobot")
    im = sub.add_parser("import", help="a recording (image folder, ROS 2 bag, LeRobot dataset) -> demo.npz",
                        description="Import a recording as an arj.demo file (docs/recordings.md): split into the "
                        "scan and the interaction, time-synchronised, resampled to the control period, checked.")
    im.add_argument("format", choices=formats)
    im.add_argument("src", help="the recording: an image folder (recording.json), a bag folder or a LeRobot "
                    "dataset folder (meta/info.json)")
    im.add_argument("--out", required=True, help="the demo file to write (.npz)")
    im.add_argument("--force", action="store_true", help="replace an existing --out file")
    im.add_argument("--task", help="'reach' or the object's task (default: stored in the recording)")
    im.add_argument("--spec", help="heightmap spec x_min,x_max,y_min,y_max,pixel_size,z_max,z_min in m "
                    "(default: stored in the recording)")
    im.add_argument("--control-dt", type=float, help="control period in s (default: stored, else the median "
                    "twist period)")
    im.add_argument("--interaction-start", type=float, help="s from the first message: frames before it are "
                    "the scan (default: the first twist)")
    im.add_argument("--scan-frames", type=int, help="use the first N depth frames as the scan")
    im.add_argument("--tolerance", type=float, default=0.005, help="time-sync tolerance in s (default 0.005)")
    im.add_argument("--object-threshold", type=float, help="object height threshold in m (default: stored / arj's)")
    im.add_argument("--topic", action="append", metavar="KEY=NAME",
                    help="rosbag topic override, KEY in depth, info, twist, gripper, meta")
    im.add_argument("--frame", action="append", metavar="KEY=NAME",
                    help="rosbag tf frame override, KEY in world, camera, ee")
    im.add_argument("--episode", type=int, help="lerobot: the episode_index to import (default 0)")
    im.add_argument("--mapping", help="lerobot: a TOML file naming the features (docs/recordings.md)")
    im.add_argument("--twist", choices=("topic", "poses"),
                    help="rosbag / lerobot: the recorded twists or twists differentiated from the EE poses "
                    "(default: the recorded ones when present)")
    im.set_defaults(func=_cmd_import)

    ex = sub.add_parser("export", help="demo.npz -> a recording (image folder, ROS 2 bag)",
                        description="Export an arj.demo file as an image folder or a ROS 2 bag (docs/recordings.md).")
    ex.add_argument("format", choices=formats)
    ex.add_argument("demo", help="the demo file (.npz)")
    ex.add_argument("--out", required=True, help="a missing or empty folder")
    ex.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="rosbag storage (default mcap)")
    ex.add_argument("--depth-encoding", choices=("16UC1", "32FC1"), default="16UC1",
                    help="rosbag depth: 16UC1 mm (RealSense, default) or 32FC1 m (lossless)")
    ex.add_argument("--frame-period", type=float, default=0.1, help="s between scan frames (default 0.1)")
    ex.set_defaults(func=_cmd_export)

    sh = sub.add_parser("show", help="print a run's table, config and figure paths",
                        description="Print a results folder's table / headline, config and figure paths; opens "
                        "nothing (no display needed).")
    sh.add_argument("run_dir", help="a folder written by `arj run` / `arj demo`")
    sh.set_defaults(func=_cmd_show)


class _Parser(argparse.ArgumentParser):
    """argparse, but errors print one line (``arj: error: ...`` with a hint) instead of the usage block."""

    def error(self, message):
        self.exit(2, f"arj: error: {message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="arj", description="align-and-repeat imitation and uncertainty studies in JAX")
    p.add_argument("--debug", action="store_true", help="show tracebacks for errors")
    sub = p.add_subparsers(dest="cmd", required=True, metavar="COMMAND", parser_class=_Parser)

    r = sub.add_parser("run", help="run one study", description="Run one study and write DIR/results.json, "
                       "DIR/config.toml (the resolved config), its figures and DIR/log.txt.")
    r.add_argument("study", help=f"one of: {', '.join(sorted(STUDIES))}")
    r.add_argument("--config", help="TOML config file (default: the study's built-in defaults)")
    r.add_argument("--out", help="results folder (default: runs/STUDY-TIMESTAMP)")
    r.add_argument("--quiet", action="store_true", help="no progress output")
    r.add_argument("--force", action="store_true",
                   help="use a non-empty --out anyway: its earlier contents are first moved to OUT.replaced-TIMESTAMP")
    r.add_argument("--resume", action="store_true",
                   help="continue the interrupted run in --out (same config; ringpeg: finished seeds are kept)")
    r.add_argument("overrides", nargs="*", metavar="key=value",
                   help="dotted config overrides, TOML values, e.g. model.members=10 data.sizes=[20]")
    r.set_defaults(func=_cmd_run)

    s = sub.add_parser("sweep", help="run (or summarise) a hyperparameter sweep",
                       description="Run the sweep SPEC (TOML, see sweeps/), resuming where a killed run stopped. "
                       "Runs that differ only in traced hyperparameters train in one vmapped call, sharded over "
                       "the devices. --summary prints the table sorted by the metric and saves OUT/summary.png.")
    s.add_argument("spec", help="sweep spec TOML, e.g. sweeps/uq1d_lr_seeds.toml")
    s.add_argument("--out", help="sweep folder (default: runs/sweep-NAME)")
    s.add_argument("--summary", action="store_true", help="print the results table and plot; train nothing")
    s.add_argument("--metric", help="dotted metric to sort by (default: the spec's metric)")
    s.add_argument("--devices", type=int, metavar="K", help="use only the first K devices (default: all)")
    s.add_argument("--cpu-devices", type=int, metavar="N",
                   help="on CPU, split the host into N JAX devices (one per core) to shard runs over")
    s.add_argument("--seeds", type=int, help="replace the spec's seeds by 0..N-1")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--force", action="store_true",
                   help="use a non-empty --out that is not this sweep's folder (moved to OUT.replaced-TIMESTAMP)")
    s.add_argument("overrides", nargs="*", metavar="key=value", help="extra overrides for every run")
    s.set_defaults(func=_cmd_sweep)

    b = sub.add_parser("bench", help="run a benchmark script",
                       description="Run benchmarks/NAME.py (it prints one JSON object as its last line).")
    b.add_argument("name", help="benchmark name, e.g. sweep")
    b.add_argument("args", nargs=argparse.REMAINDER, help="arguments passed to the benchmark")
    b.set_defaults(func=_cmd_bench)

    d = sub.add_parser("demo", help="the main job on its defaults",
                       description=f"Run the main job ({DEMO_STUDY}) on its default config; writes DIR like "
                       "`arj run`.")
    d.add_argument("--out", help="results folder (default: runs/demo-TIMESTAMP)")
    d.add_argument("--quiet", action="store_true", help="no progress output")
    d.add_argument("--force", action="store_true",
                   help="use a non-empty --out anyway: its earlier contents are first moved to OUT.replaced-TIMESTAMP")
    d.add_argument("overrides", nargs="*", metavar="key=value", help="dotted config overrides")
    d.set_defaults(func=_cmd_demo)

    st = sub.add_parser("studies", help="list the studies", description="List the studies and their config files.")
    st.set_defaults(func=_cmd_studies)
    _add_recording_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``), run the command, return the exit status."""
    parser = build_parser()
    try:
        # overrides may come after options (`arj run uq1d --out D a=1 b=2`): argparse leaves those over
        args, extra = parser.parse_known_args(argv)
        bad = [a for a in extra if a.startswith("-") or not hasattr(args, "overrides")]
        if bad:
            parser.error(f"unrecognized arguments: {' '.join(bad)}")
        if extra:
            args.overrides = [*args.overrides, *extra]
    except SystemExit as e:        # --help (0) or a usage error (2), already printed
        return e.code if isinstance(e.code, int) else 0
    from arj.jaxcache import enable_compilation_cache

    enable_compilation_cache()
    try:
        return args.func(args)
    except (UserError, ConfigError, FileFormatError, OutDirError, FileNotFoundError) as e:
        if args.debug:
            raise
        msg = str(e).replace("\n", " ")
        print(f"arj: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("arj: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
