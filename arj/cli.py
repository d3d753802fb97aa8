"""Layer 4: the ``arj`` command.

    arj run STUDY [--config FILE] [--out DIR] [key=value ...]   run one study, results in DIR
    arj sweep SPEC [--out DIR] [--devices K] [--cpu-devices N] [--seeds N] [key=value ...]   run / resume
    arj sweep SPEC --summary [--metric NAME]                     its table, sorted, and a plot
    arj bench NAME [ARGS ...]                                    run benchmarks/NAME.py
    arj demo [--out DIR] [key=value ...]                         the main job on its defaults
    arj studies                                                  list the studies and their config files

User errors (an unknown study, a bad key, an out-of-range value, a missing file, a malformed spec) print
one line ``arj: error: ...`` and exit with status 2; ``arj --debug ...`` shows the traceback instead.
Every entry point is ``main(argv) -> int`` (the console script exits with its value).
"""
from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import importlib
import importlib.util
import runpy
import sys
from pathlib import Path

from arj.config import ConfigError, load_config, save_config
from arj.io import FileFormatError, atomic_write_json

__all__ = ["main", "build_parser", "STUDIES", "DEMO_STUDY", "run_study", "study_module", "UserError"]

REPO = Path(__file__).resolve().parent.parent

# study name -> (module, config class name). Each module has ``run(config, out_dir=None, progress=True)``
# returning a JSON-serialisable dict; sweepable ones also have ``SWEEP_ADAPTER`` (see arj.sweep).
STUDIES: dict[str, tuple[str, str]] = {
    "uq1d": ("arj.experiments.uq1d", "Uq1dConfig"),
    "reach": ("arj.experiments.reach", "ReachConfig"),
    "oneshot": ("arj.experiments.oneshot", "OneshotConfig"),
    "exploration": ("arj.experiments.exploration", "ExplorationConfig"),
    "ringpeg": ("arj.experiments.ringpeg", "RingpegConfig"),
    "demo": ("arj.experiments.demo", "DemoConfig"),
}

# What ``arj demo`` runs (on its defaults, config file configs/<study>.toml if present). The align-and-repeat
# issue switches this to its pipeline's study name; nothing else needs to change.
DEMO_STUDY = "demo"


class UserError(ValueError):
    """An error in what the user asked for; printed as one line, no traceback."""


def _available(name: str) -> bool:
    return importlib.util.find_spec(STUDIES[name][0]) is not None


def study_module(name: str):
    """``(module, config class)`` of study ``name``; ``UserError`` for an unknown or missing study."""
    if name not in STUDIES:
        avail = sorted(n for n in STUDIES if _available(n))
        raise UserError(f"unknown study {name!r}; available studies: {', '.join(avail)}")
    mod_name, cls_name = STUDIES[name]
    if not _available(name):
        raise UserError(f"study {name!r} is not available in this version of arj ({mod_name} is missing)")
    mod = importlib.import_module(mod_name)
    if not hasattr(mod, cls_name) or not hasattr(mod, "run"):
        raise UserError(f"study {name!r}: {mod_name} has no {cls_name} config class or no run()")
    return mod, getattr(mod, cls_name)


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
              progress: bool = True) -> tuple[dict, Path]:
    """Resolve the config (defaults < ``config_file`` < ``overrides``), save it as ``OUT/config.toml``, run the
    study with stdout / stderr copied to ``OUT/log.txt``, make sure ``OUT/results.json`` exists. Returns
    ``(results, OUT)``. Raises ``UserError`` / ``ConfigError`` for bad input (before anything runs)."""
    mod, cls = study_module(study)
    cfg = load_config(cls, config_file, overrides)
    out = Path(out_dir) if out_dir is not None else default_out_dir(study)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    save_config(cfg, out / "config.toml")
    with _logging_to(out / "log.txt"):
        print(f"arj run {study} -> {out}", file=sys.stderr)
        results = mod.run(cfg, out_dir=out, progress=progress)
    if not (out / "results.json").exists():
        atomic_write_json(out / "results.json", results)
    return results, out


def _cmd_run(args) -> int:
    _, out = run_study(args.study, args.config, args.overrides, args.out, progress=not args.quiet)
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
                               seeds=seeds, overrides=args.overrides)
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
    out = args.out or default_out_dir("demo")
    results, out = run_study(DEMO_STUDY, cfg_file if cfg_file.is_file() else None, args.overrides, out,
                             progress=not args.quiet)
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
    d.add_argument("overrides", nargs="*", metavar="key=value", help="dotted config overrides")
    d.set_defaults(func=_cmd_demo)

    st = sub.add_parser("studies", help="list the studies", description="List the studies and their config files.")
    st.set_defaults(func=_cmd_studies)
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
    except (UserError, ConfigError, FileFormatError, FileNotFoundError) as e:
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
