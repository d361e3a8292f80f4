"""The docs site's pages generated from the code at every build (a Sphinx extension,
``docs/conf.py``), so that they cannot drift from it:

* ``generated/env_config.md``: every :class:`vform_env.EnvConfig` field (name, default,
  whether it scales with the length scale, its doc with its unit), from the fields'
  declarations (:func:`vform_model.validation.options_of`);
* ``generated/cli.md``: every ``vform`` subcommand's ``--help``, from the argument parsers
  themselves (:func:`vform_cli.main.build_parser`), so flags and defaults stay in sync.

Written only when their text changes (an unchanged page keeps its time stamp, so Sphinx does
not rebuild it).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from vform_cli.main import build_parser
from vform_env.config import EnvConfig
from vform_model.validation import options_of

__all__ = ["cli_page", "env_config_page", "setup", "write_pages"]


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _default(value) -> str:
    if isinstance(value, float) and value == math.pi / 4:
        return "pi / 4"
    return "the scenario's" if value is None else f"`{value!r}`"


def env_config_page() -> str:
    lines = [
        "# Env options (`EnvConfig`)",
        "",
        "Every option of the env, as `vform_env.parallel_env(scenario, **options)`, `--set "
        "KEY=VALUE` and `--grid KEY=V1,V2` take them. Generated from the fields' declarations "
        "(`vform_env.config`); *scales* marks the lengths and speeds that `length_scale` "
        "multiplies when left at their defaults.",
        "",
        "| option | default | scales | what it is |",
        "|---|---|---|---|",
    ]
    for f in options_of(EnvConfig):
        scales = f.metadata["scales"] or ""
        lines.append(
            f"| `{f.name}` | {_cell(_default(f.default))} | {scales} | "
            f"{_cell(f.metadata['doc'])} |"
        )
    return "\n".join(lines) + "\n"


def cli_page() -> str:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    lines = [
        "# Command line (`vform`)",
        "",
        "Each subcommand's `--help`, generated from its argument parser: the flags and their "
        "defaults as the installed `vform` has them.",
        "",
        "```text",
        parser.format_help().rstrip(),
        "```",
    ]
    for name, command in sub.choices.items():
        lines += ["", f"## `vform {name}`", "", "```text", command.format_help().rstrip(), "```"]
    return "\n".join(lines) + "\n"


def write_pages(folder: Path) -> None:
    """Writes the generated pages into ``folder`` (created if missing)."""
    folder.mkdir(exist_ok=True)
    for name, text in (("env_config.md", env_config_page()), ("cli.md", cli_page())):
        path = folder / name
        if not path.exists() or path.read_text(encoding="utf-8") != text:
            path.write_text(text, encoding="utf-8")


def setup(app):
    """Sphinx's entry: the pages are written into ``generated/`` of the docs' source folder
    before it is read."""
    app.connect("builder-inited", lambda app: write_pages(Path(app.srcdir) / "generated"))
    return {"parallel_read_safe": True, "parallel_write_safe": True}
