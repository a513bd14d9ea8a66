"""The documentation hook that shows the committed results' figures (docs/hooks/results_figures.py):
which images of a page it takes, and a tiny strict build that copies exactly the figures shown
and fails on a figure the repository does not hold."""

from __future__ import annotations

import importlib.util
import logging
from pathlib import Path

import pytest

pytest.importorskip("mkdocs")

from mkdocs.commands.build import build  # noqa: E402
from mkdocs.config import load_config  # noqa: E402
from mkdocs.exceptions import Abort  # noqa: E402

HOOK = Path(__file__).resolve().parents[2] / "docs" / "hooks" / "results_figures.py"


def _hook():
    spec = importlib.util.spec_from_file_location("results_figures", HOOK)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_images_a_page_shows_under_results():
    page = "\n".join(
        [
            "![curves](2d-block/learning_curves.png)",  # beside the page: results/2d-block/...
            "![maps](<2d-block/maps__a_hidden=10__0.png>){ width=400 }",  # angle brackets, attributes
            "![again](2d-block/learning_curves.png)",  # shown twice, listed once
            "![up and back](../results/planner/2d-block-v1.png)",
            "![asset](../assets/logo.png)",  # the site's own file, outside results/
            "![web](https://example.org/x.png) ![data](data:image/png;base64,AAAA) ![abs](/results/x.png)",
            "a [link](2d-block/report.md), not an image",
            "```md",
            "![in a code block](2d-block/not-a-figure.png)",
            "```",
            "- a list item with a code block:",
            "    ~~~",
            "    ![also text](2d-block/not-either.png)",
            "    ~~~",
        ]
    )
    assert _hook().shown_results("results/table2.md", page) == [
        "results/2d-block/learning_curves.png",
        "results/2d-block/maps__a_hidden=10__0.png",
        "results/planner/2d-block-v1.png",
    ]
    assert _hook().shown_results("index.md", "![c](results/2d-block/c.png) ![o](../results/x.png)") == ["results/2d-block/c.png"]


def _site(root: Path, page: str) -> Path:
    """A repository with a results/ folder, one results page, and mkdocs.yml using the hook.
    MkDocs' own check of a missing image is quieted, so that what fails the build is the hook."""
    (root / "docs" / "results").mkdir(parents=True)
    (root / "docs" / "index.md").write_text("# Home\n")
    (root / "docs" / "results" / "run.md").write_text(page)
    (root / "results" / "camp").mkdir(parents=True)
    (root / "results" / "camp" / "shown.png").write_bytes(b"\x89PNG shown")
    (root / "results" / "camp" / "not-shown.png").write_bytes(b"\x89PNG not shown")
    (root / "mkdocs.yml").write_text(
        "site_name: t\ntheme:\n  name: mkdocs\nnav:\n  - index.md\n  - results/run.md\n"
        f"hooks:\n  - {HOOK}\n"
        "validation:\n  links:\n    not_found: info\n"
    )
    return root / "mkdocs.yml"


def _build(config_file: Path) -> Path:
    config = load_config(str(config_file), strict=True, site_dir=str(config_file.parent / "site"))
    build(config)
    return Path(config.site_dir)


def test_a_strict_build_copies_the_figures_shown_and_only_those(tmp_path):
    site = _build(_site(tmp_path, "# Run\n\n![shown](camp/shown.png)\n"))
    assert (site / "results" / "camp" / "shown.png").read_bytes() == b"\x89PNG shown"
    assert not (site / "results" / "camp" / "not-shown.png").exists()
    assert '<img alt="shown" src="../camp/shown.png"' in (site / "results" / "run" / "index.html").read_text()


def test_a_figure_the_repository_does_not_hold_fails_the_strict_build(tmp_path, caplog):
    config_file = _site(tmp_path, "# Run\n\n![shown](camp/shown.png)\n![gone](camp/missing.png)\n")
    with caplog.at_level(logging.WARNING, logger="mkdocs"), pytest.raises(Abort, match="strict mode"):
        _build(config_file)
    assert "'results/run.md' shows the figure 'results/camp/missing.png', which the repository does not hold" in caplog.text
