"""The ``hgar`` command: one entry point over each package's own subcommands.

A subcommand is a typed arguments dataclass and the function that runs it, both in the package that owns
the work (``hgar_env.data.collect``, ``hgar_policy.train``, ``finetune.train``, ...). This module turns every
such dataclass into an ``argparse`` parser once (``build_parser``): a field's type gives the option's
kind, its ``Literal`` values the choices, its default the default (a field without one is required) and
the string literal under it (its attribute docstring) the help; the fields the dataclass names in
``COMMON`` come first, the rest under "advanced options". It imports a subcommand's module only when that
subcommand runs, so ``hgar collect`` never loads torch, and it owns what every command does alike: a
mistake on the command line or in the inputs (``hgar_env.errors.UserError``) ends in one line on stderr
and exit status 2; Ctrl-C, or SIGTERM (a job scheduler's notice), ends in one line saying what was kept,
exit status 130; any other exception is a bug and shows its traceback.

    python -m hgar_app.cli pretrain ...     # the same as ``hgar pretrain ...`` (torchrun runs it so)
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import dataclasses
import functools
import importlib
import inspect
import signal
import sys
import textwrap
import types
import typing
from typing import Literal

from hgar_env.errors import UserError

# subcommand -> (module, arguments dataclass, function run with it, one-line help)
COMMANDS = {
    "quickstart": ("hgar_app.quickstart", "QuickstartArgs", "cli",
                   "the whole pipeline on a small default: collect, pretrain, eval, finetune, eval, report"),
    "collect": ("hgar_env.data.collect", "CollectArgs", "cli", "record scripted-expert demonstrations into a dataset"),
    "pretrain": ("hgar_policy.train", "TrainArgs", "cli", "imitation pretraining of H-GAR on a dataset"),
    "eval": ("hgar_policy.evaluation.evaluate", "EvalArgs", "cli",
             "closed-loop evaluation of a policy over fixed seeds, with a report"),
    "compare": ("hgar_policy.evaluation.report", "CompareArgs", "cli", "one table and bar plot of several evaluation runs"),
    "finetune": ("finetune.train", "FinetuneArgs", "cli", "RL fine-tuning of a checkpoint from rewards (qc or DPPO, per-task recipe)"),
    "merge": ("hgar_env.data.merge", "MergeArgs", "cli", "several demonstration datasets pooled into one (PushT's into PushT-M's)"),
    "export": ("hgar_env.data.export", "ExportArgs", "cli", "a dataset in a community format (Minari, LeRobot)"),
    "import": ("hgar_env.data.lerobot_format", "ImportArgs", "import_cli", "a LeRobotDataset as one of our datasets"),
    "study": ("hgar_app.study", "StudyArgs", "cli",
              "train and evaluate a named set of variants (the paper's tables) at one budget: one table, one plot"),
}


class _Parser(argparse.ArgumentParser):
    """argparse, with its errors on one line (``prog: message``) instead of the usage block."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"{self.prog}: {message} (see {self.prog} --help)\n")


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass: the string literal on the line(s) under each field."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body
        for node, after in zip(body, body[1:]):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and isinstance(after, ast.Expr)
                    and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)):
                docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _kind(hint) -> tuple[type, tuple | None]:
    """A field's type (``X | None`` read as ``X``) -> (the option's type, its choices or None)."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    if typing.get_origin(hint) is Literal:
        choices = typing.get_args(hint)
        return type(choices[0]), choices
    return hint, None


def build_parser(cls: type, prog: str, description: str = "") -> argparse.ArgumentParser:
    """An argparse parser for the arguments dataclass ``cls`` (see the module docstring)."""
    parser = _Parser(prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    hints, docs = typing.get_type_hints(cls), field_docs(cls)
    common = getattr(cls, "COMMON", None)  # the options most users need; the rest go under "advanced options"
    names = {f.name for f in dataclasses.fields(cls)}
    if common is not None and not set(common) <= names:
        raise TypeError(f"{cls.__name__}.COMMON names no field {sorted(set(common) - names)}")
    advanced = parser.add_argument_group("advanced options") if common is not None else parser
    for f in dataclasses.fields(cls):
        group = parser if common is None or f.name in common else advanced
        kind, choices = _kind(hints[f.name])
        flag = "--" + f.name.replace("_", "-")
        help_ = docs.get(f.name, "").replace("%", "%%")  # argparse formats help texts: a % is literal here
        if not help_:
            raise TypeError(f"{cls.__name__}.{f.name} has no docstring: every option needs a help text")
        required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
        default = None if required else (f.default if f.default is not dataclasses.MISSING else f.default_factory())
        if kind is bool:  # a None default (decided later, e.g. by a recipe) says so in its help
            shown = "" if default is None and "default" in help_ else f" (default: {'on' if default else 'off'})"
            group.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help_ + shown)
            continue
        if typing.get_origin(kind) in (list, tuple):  # several values, e.g. run directories
            kind = typing.get_args(kind)[0]
            extra = {"nargs": "+"}
        else:
            extra = {}
        if choices:
            extra["choices"] = choices
        if f.metadata.get("positional"):
            parser.add_argument(f.name, type=kind, help=help_, **extra)
            continue
        if required:
            help_ += " (required)"
        elif default is not None:
            help_ += f" (default: {default})".replace("%", "%%")
        elif "default" not in help_:
            help_ += " (default: none)"
        metavar = None if choices else {int: "N", float: "X"}.get(kind, "STR")
        group.add_argument(flag, dest=f.name, type=kind, default=default, required=required, metavar=metavar,
                           help=help_, **extra)
    return parser


def parse(cls: type, argv: list[str], prog: str, description: str = ""):
    """``argv`` -> an instance of ``cls``; a bad value ends the process with one line and exit 2."""
    parser = build_parser(cls, prog, description)
    try:
        return cls(**vars(parser.parse_args(argv)))
    except UserError as err:  # the dataclass's own checks (__post_init__)
        parser.exit(2, f"{prog}: {err}\n")


def _usage() -> str:
    lines = ["usage: hgar <command> [options]", "", "commands:"]
    lines += [f"  {name:<10} {text}" for name, (*_, text) in COMMANDS.items()]
    return "\n".join(lines + ["", "`hgar <command> --help` describes a command's options."])


@contextlib.contextmanager
def _sigterm_as_ctrl_c():
    """SIGTERM (a scheduler's notice, ``kill``) stops a command as Ctrl-C does, so it keeps what Ctrl-C
    keeps, instead of dying with nothing saved. Outside the main thread, signals are left alone."""
    def interrupt(signum, frame):
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, interrupt)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name = argv[0]
    if name not in COMMANDS:
        print(f"hgar: unknown command {name!r}; valid: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    module_name, cls_name, func_name, text = COMMANDS[name]
    prog = f"hgar {name}"
    try:
        module = importlib.import_module(module_name)
        try:
            args = parse(getattr(module, cls_name), argv[1:], prog, text[0].upper() + text[1:] + ".")
        except SystemExit as done:  # --help, or a bad option (already reported on one line)
            return int(done.code or 0)
        with _sigterm_as_ctrl_c():
            return getattr(module, func_name)(args) or 0
    except KeyboardInterrupt as stop:  # the command's own message says what it kept
        print(f"\n{prog}: interrupted; {stop or 'nothing was kept'}", file=sys.stderr)
        return 130
    except UserError as err:  # a bad input found once the work began (a dataset, a checkpoint)
        print(f"{prog}: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
