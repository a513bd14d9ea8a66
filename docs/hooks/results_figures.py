"""MkDocs hook: the site shows the committed results' figures.

A campaign's figures are committed beside its report under the repository's `results/`
folder, outside the site's sources (`docs/`). A page shows one by its path as if that folder
were the site's `results/` section, which holds the results pages:

    ![learning curves](2d-block/learning_curves.png)              in docs/results/beyond-the-paper.md
    ![learning curves](results/2d-block/learning_curves.png)      in docs/index.md

Before the pages are read, `on_files` adds to the site every file of `results/` that a page
shows as an image, so it is copied to the same path in the built site (and nothing else of
`results/`, whose run folders are large). An image a page shows that `results/` does not
hold is a warning naming the page and the path, and the strict build (`mkdocs build
--strict`) fails on it, as the link check fails on a missing page.
"""

from __future__ import annotations

import logging
import posixpath
import re
from pathlib import Path

from mkdocs.structure.files import File, Files

log = logging.getLogger("mkdocs.hooks.results_figures")  # under "mkdocs": a strict build counts its warnings

FOLDER = "results"  # the repository's folder, and the site's section that mirrors it
_IMAGE = re.compile(r"!\[[^\]]*\]\(\s*<?([^)\s>]+)")  # ![alt](path) or ![alt](<path>), a title or attributes after it
_FENCE = re.compile(r"^[ \t]*(`{3,}|~{3,}).*?^[ \t]*\1", re.M | re.S)  # a fenced code block (in a list too): its images are text


def shown_results(page_uri: str, markdown: str) -> list[str]:
    """The site paths under `results/` of the images a page shows (e.g.
    "results/2d-block/learning_curves.png"), in the order it shows them; `page_uri` is the
    page's path in the site's sources ("results/table2.md"). URLs, absolute paths and images
    outside `results/` are not this hook's."""
    found = []
    for target in _IMAGE.findall(_FENCE.sub("", markdown)):
        if re.match(r"[a-zA-Z][a-zA-Z0-9+.-]*:|/", target):  # a URL (http:, data:) or a site-absolute path
            continue
        uri = posixpath.normpath(posixpath.join(posixpath.dirname(page_uri), target.split("#")[0].split("?")[0]))
        if uri.startswith(FOLDER + "/") and uri not in found:
            found.append(uri)
    return found


def add_results_figures(files: Files, root: Path, site_dir: str, use_directory_urls: bool) -> list[tuple[str, str]]:
    """Add to `files` each file of `root`/results that a page of `files` shows (an image the
    site's sources already hold is theirs); returns (page, path) for each one `root`/results
    does not hold, each also logged as a warning."""
    missing = []
    pages = [f for f in files if f.is_documentation_page()]
    for page in pages:
        for uri in shown_results(page.src_uri, page.content_string):
            if files.get_file_from_path(uri) is not None:
                continue
            if (root / uri).is_file():
                files.append(File(uri, src_dir=str(root), dest_dir=site_dir, use_directory_urls=use_directory_urls))
            else:
                missing.append((page.src_uri, uri))
                log.warning("Doc file '%s' shows the figure '%s', which the repository does not hold", page.src_uri, uri)
    return missing


def on_files(files: Files, config) -> Files:
    root = Path(config.config_file_path).resolve().parent  # the repository: mkdocs.yml sits at its root
    add_results_figures(files, root, config.site_dir, config.use_directory_urls)
    return files
