"""mkdocs hook: serve the repository's results/ (benchmark tables and figures) under results/ in the site.

The benchmark pages link `results/solvers.png` etc.; those files are written by `coopload bench` into
the repository's results/, outside docs/, so they are added to the site's files here (read, not copied
into docs/). Markdown files there become plain files, not pages.
"""

from pathlib import Path

from mkdocs.structure.files import File, InclusionLevel

RESULTS = Path(__file__).resolve().parent.parent / "results"
KINDS = {".png", ".md", ".json"}


def on_files(files, config):
    if not RESULTS.is_dir():
        return files
    for path in sorted(RESULTS.iterdir()):
        if path.is_file() and path.suffix in KINDS:
            uri = f"results/{path.name}"
            f = File.generated(config, uri, abs_src_path=str(path), inclusion=InclusionLevel.NOT_IN_NAV)
            files.append(f)
    return files
