"""The ``python -m arj.experiments.<study>`` entry point shared by the studies (``arj run STUDY`` is the full
command line; this is its short form with a study's own one-line summary)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Callable

__all__ = ["study_main", "prepare_out_dir"]


def prepare_out_dir(config, out_dir) -> Path | None:
    """A study's output folder: None when ``out_dir`` is None, else the folder, created, with the study's
    ``config.toml`` (``arj.config.save_config``, atomic) written into it first."""
    from arj.config import save_config

    if out_dir is None:
        return None
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    save_config(config, out / "config.toml")
    return out


def study_main(argv, *, study: str, config_cls, run: Callable, summarize: Callable[[dict], list[str]],
               default_out: str, help_overrides: str) -> int:
    """Parse ``[--config FILE] [--out DIR] [--quiet] [key=value ...]``, run the study, print ``summarize(results)``
    lines. Bad configs print one line and return 2."""
    from arj import config as cfglib

    ap = argparse.ArgumentParser(prog=f"python -m arj.experiments.{study}",
                                 description=f"Run the {study} study (same as `arj run {study}`).")
    ap.add_argument("--config", default=None, help="TOML config (default: built-in defaults)")
    ap.add_argument("--out", default=default_out, help=f"output folder (default {default_out})")
    ap.add_argument("--quiet", action="store_true", help="no progress line")
    ap.add_argument("overrides", nargs="*", help=f"dotted key=value overrides, e.g. {help_overrides}")
    args = ap.parse_args(argv)
    try:
        config = cfglib.load_config(config_cls, args.config, args.overrides)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    from arj.jaxcache import enable_compilation_cache

    enable_compilation_cache()
    res = run(config, args.out, progress=not args.quiet)
    for line in summarize(res):
        print(line)
    print(f"wrote {Path(args.out) / 'results.json'}")
    return 0
