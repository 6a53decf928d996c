"""`python -m experiments <subcommand> [flags]`: the project's command-line entry point.

Each subcommand is a module with a frozen `Config` dataclass and `run(config)`; flags map one to
one onto the config's fields. Third-party output is quiet (`experiments.logs`): no Warp banner or
per-kernel "Module ... load" lines, and MJX-Warp's solver / line-search iteration-limit warnings
counted and reported once at the end instead of printed one by one; `--verbose` (before or after
the subcommand) shows them all.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import textwrap

from experiments import logs
from experiments.cli import add_config_arguments, config_from_args
from lfd_common.sharding import is_main_process

# subcommand -> (module, one-line description)
SUBCOMMANDS = {
    "quickstart": ("experiments.quickstart", "the main job: the whole pipeline on a CPU laptop, with a results table"),
    "demos": ("experiments.demos", "scripted-expert demonstrations of a scene -> dataset (.npz), with progress"),
    "hsmm-skills": ("experiments.hsmm_skills", "learn two 2-D TP-HSMM skills, sequence them at new task parameters, plot"),
    "train": ("experiments.train", "train one armdn variant on one scene's demonstrations, several seeds in one vmap"),
    "eval": ("experiments.evaluate", "closed-loop evaluation of a train run folder: success with 95%% intervals, plots"),
    "sweep": ("experiments.sweep", "the armdn paper table: variants x scenes x seeds (x learning rates), trained in one vmap, evaluated closed loop"),
    "paper-table": ("experiments.paper_table", "the armdn paper table (JSON, Markdown, plots) from sweep run folders"),
    "hsmm-scenes": ("experiments.hsmm_scenes", "TP-HSMM skills sequenced in the MJX pick_place / stack scenes vs independent execution"),
    "side-by-side": ("experiments.side_by_side", "armdn and hsmm on the same pick_place / stack episodes"),
    "plot": ("experiments.plot", "(re)draw the plots of a sweep or eval run folder"),
    "bench": ("experiments.bench", "run the benchmarks: one JSON each and a Markdown table"),
}


VERBOSE_HELP = ("show third-party output in full: Warp's banner and its per-kernel 'Module ... load' lines, "
                "and each of MJX-Warp's solver / line-search iteration-limit warnings (by default they are "
                "counted and reported once)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m experiments",
        description="Learning manipulation skills from demonstrations: auto-conditioned recurrent MDNs (armdn) "
                    "and task-parameterised HSMMs (hsmm) in batched MJX Sawyer scenes (envs).",
    )
    parser.add_argument("--verbose", action="store_true", help=VERBOSE_HELP)
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND", required=True)
    for name, (module_name, text) in SUBCOMMANDS.items():
        module = importlib.import_module(module_name)
        p = sub.add_parser(name, help=text, description=(module.__doc__ or text).strip(),
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        add_config_arguments(p, module.Config)
        p.add_argument("--verbose", action="store_true", default=argparse.SUPPRESS, help=VERBOSE_HELP)
        p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    module = args._module
    try:
        config = config_from_args(module.Config, args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    verbose = bool(getattr(args, "verbose", False)) or logs.verbose()
    logs.quiet_third_party(show_all=verbose)
    with logs.filtering(show_all=verbose) as stdout_filter:
        module.run(config)
        hits = stdout_filter.take()  # what the command did not report itself
    if hits and is_main_process():  # under several processes, process 0 alone prints
        print(textwrap.fill(logs.describe(hits, args.command), width=100))
        print(textwrap.fill("Note on solver limits: " + logs.NOTE, width=100))
    return 0


if __name__ == "__main__":
    sys.exit(main())
