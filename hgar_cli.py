"""The ``hgar`` command: one entry point that dispatches to each package's own subcommands.

It sits above the three packages and imports a subcommand's module only when that subcommand runs, so
``hgar collect`` never loads torch and the packages keep their layering (hgar_env < hgar_policy <
finetune).
"""

from __future__ import annotations

import importlib
import sys

# subcommand -> (module, function, one-line help)
COMMANDS = {
    "quickstart": ("finetune.quickstart", "main", "the whole pipeline on a small default: collect, pretrain, eval, finetune, eval, report"),
    "collect": ("hgar_env.collect", "main", "record scripted-expert demonstrations into a dataset"),
    "pretrain": ("hgar_policy.train", "main", "imitation pretraining of H-GAR on a dataset"),
    "eval": ("hgar_policy.evaluate", "main", "closed-loop evaluation of a policy over fixed seeds, with a report"),
    "compare": ("hgar_policy.report", "compare_main", "one table and bar plot of several evaluation runs"),
    "finetune": ("finetune.train", "main", "RL fine-tuning (DPPO) of a checkpoint's refiner from rewards"),
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: hgar <command> [options]\n\ncommands:")
        for name, (_, _, text) in COMMANDS.items():
            print(f"  {name:<10} {text}")
        print("\n`hgar <command> --help` describes a command's options.")
        return 0 if argv else 2
    name = argv[0]
    if name not in COMMANDS:
        print(f"hgar: unknown command {name!r}; valid: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    module, func, _ = COMMANDS[name]
    return getattr(importlib.import_module(module), func)(argv[1:]) or 0


if __name__ == "__main__":
    sys.exit(main())
