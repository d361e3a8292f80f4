"""The docs site's generated pages hold every env option and every subcommand, from the code."""

from __future__ import annotations

import dataclasses

from vform_cli.docs_pages import cli_page, env_config_page, write_pages
from vform_cli.main import _SUBCOMMANDS
from vform_env.config import EnvConfig


def test_the_env_options_page_lists_every_field_with_its_doc():
    page = env_config_page()
    for f in dataclasses.fields(EnvConfig):
        row = next(line for line in page.splitlines() if line.startswith(f"| `{f.name}` |"))
        assert EnvConfig.field_doc(f.name).split()[0] in row
    assert "| `robot_radius` | `0.3` | length |" in page


def test_the_cli_page_is_every_subcommands_help(tmp_path):
    page = cli_page()
    for module in _SUBCOMMANDS:
        assert f"## `vform {module.removesuffix('_cmd')}`" in page
    assert "--max-steps" in page and "(default: dmpc)" in page
    write_pages(tmp_path)
    assert (tmp_path / "cli.md").read_text() == page
