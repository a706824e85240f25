"""What the wheel ships: every template and demo file is mapped into the package, and found there."""

from __future__ import annotations

import fnmatch
import tomllib
from pathlib import Path

from prebent_cad import resources

ROOT = Path(__file__).resolve().parent.parent


def _setuptools() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]["setuptools"]


def _package_of(path: Path, package_dir: dict[str, str]) -> str | None:
    """The package a repository file is built into (by the package-dir mapping), or None."""
    for package, folder in package_dir.items():
        rel = path.relative_to(ROOT)
        if rel.is_relative_to(folder):
            parts = rel.relative_to(folder).parts[:-1]
            return ".".join([package, *parts])
    return None


def test_every_template_and_demo_file_is_built_into_the_package():
    config = _setuptools()
    package_dir, package_data = config["package-dir"], config["package-data"]
    files = [p for folder in ("templates", "fixtures/demo") for p in (ROOT / folder).rglob("*")
             if p.is_file() and "__pycache__" not in p.parts]
    assert len(files) >= 4 + 14
    for path in files:
        package = _package_of(path, package_dir)
        assert package in config["packages"], f"{path}: its folder is not a package of the wheel"
        assert any(fnmatch.fnmatch(path.name, g) for g in package_data.get(package, [])), \
            f"{path}: not matched by package-data of {package}"


def test_every_python_package_is_in_the_wheel():
    """Each folder of prebent_cad with an __init__.py is listed (setuptools builds only the
    listed packages: a missing one installs without error and fails at import)."""
    listed = set(_setuptools()["packages"])
    for init in (ROOT / "prebent_cad").rglob("__init__.py"):
        package = ".".join(init.parent.relative_to(ROOT).parts)
        assert package in listed, f"pyproject.toml: [tool.setuptools] packages lacks {package!r}"


def test_resources_are_found():
    assert resources.study_template().is_file()
    assert (resources.report_templates() / "report.html.j2").is_file()
    demo = resources.demo_study()
    assert demo.is_file() and "[[rods]]" in demo.read_text(encoding="utf-8")


def test_no_lookup_through_the_repository_root():
    """Only resources.py knows the repository layout (its fallback for an uninstalled checkout)."""
    for path in (ROOT / "prebent_cad").rglob("*.py"):
        text = path.read_text(encoding="utf-8")
        if path.name == "resources.py":
            continue
        for needle in ('"templates"', '"fixtures"', "parent.parent.parent"):
            assert needle not in text, f"{path.relative_to(ROOT)} looks up {needle} itself"


def test_the_pipeline_never_imports_the_test_data():
    """prebent_cad.testing (synthetic cohorts, phantoms) is for users' and our tests only: no
    module outside it imports it (as numpy.testing or skimage.data)."""
    import ast

    for path in (ROOT / "prebent_cad").rglob("*.py"):
        if "testing" in path.relative_to(ROOT / "prebent_cad").parts:
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.ImportFrom):
                names = [("." * node.level) + (node.module or "")] + [a.name for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            for name in names:
                assert "testing" not in name.split(".") and name not in ("synthetic", "phantoms"), \
                    f"{path.relative_to(ROOT)} imports {name}"


def test_the_study_template_points_only_to_what_an_install_has():
    """`prebent init` writes the template for a pip user, who has no docs/ folder (the wheel does
    not ship it): it named docs/guide/postop.md and docs/guide/bend.md. It names the README's
    sections instead (the README is the package's description, in every install), and each
    section it names is one of the README's headings or bold paragraph titles."""
    import re

    text = resources.study_template().read_text(encoding="utf-8")
    assert "docs/" not in text and ".md" not in text
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    titles = [m.group(1).strip() for m in re.finditer(r"^#+ (.+)$", readme, re.M)]
    titles += re.findall(r"^\*\*([^*]+?)\.\*\*", readme, re.M)
    named = re.findall(r'README: "([^"]+)"', text)
    assert len(named) >= 3, named
    for section in named:
        if section == "X":  # the header's explanation
            continue
        assert any(t.startswith(section) for t in titles), f"the template names README section {section!r}, not in {titles}"
