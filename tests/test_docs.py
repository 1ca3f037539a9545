"""The repository stands alone: its docs cite no file outside it, every relative link resolves, and the
install keeps the default test run lean."""

import re
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_docs_cite_nothing_outside_the_repository(doc):
    text = doc.read_text()
    assert "../shared" not in text and "FACTS.md" not in text
    for target in re.findall(r"\]\(([^)#]+)\)", text):  # markdown links and images
        if "://" in target:
            continue
        assert (doc.parent / target).exists(), f"{doc.name} links {target}, which the repository lacks"


def _anchors(doc: Path) -> set[str]:
    """The anchors GitHub gives ``doc``'s headings: lower case, punctuation dropped, spaces to hyphens."""
    headings = re.findall(r"^#+ (.+)$", re.sub(r"```.*?```", "", doc.read_text(), flags=re.S), flags=re.M)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in headings}


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_link_to_a_section_names_one_that_exists(doc):
    for target, anchor in re.findall(r"\]\(([^)#]*)#([^)]+)\)", doc.read_text()):
        if "://" in target:
            continue
        linked = (doc.parent / target) if target else doc
        assert anchor in _anchors(linked), f"{doc.name} links {target}#{anchor}, a section {linked.name} lacks"


def test_sources_cite_no_file_outside_the_repository():
    for path in [*ROOT.glob("hgar_*/**/*.py"), *ROOT.glob("finetune/*.py"), *ROOT.glob("benchmarks/*.py"), *ROOT.glob("experiments/*.py"),
                 *ROOT.glob("tests/*.py"), *ROOT.glob("examples/*.py")]:
        if path.name == "test_docs.py":
            continue
        text = path.read_text()
        assert "FACTS.md" not in text and "../shared" not in text, path


def test_the_paper_is_cited_by_title_and_arxiv_id():
    readme = (ROOT / "README.md").read_text()
    assert "arXiv:2511.17079" in readme and "H-GAR: A Hierarchical Interaction Framework" in readme


def test_the_dev_extra_holds_test_needs_only_and_the_readme_names_the_cpu_wheel_index():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    dev = " ".join(project["optional-dependencies"]["dev"])
    assert "transformers" not in dev and "diffusers" not in dev
    assert "https://download.pytorch.org/whl/cpu" in (ROOT / "README.md").read_text()
